"""The embedded worker pool of ``hairlook serve``: one render thread per device, a heartbeat per running job and
a reaper, all in the API's process.

Each worker loops: claim a job from the store, run one attempt (attempt.run_attempt, shared with the distributed
workers) rendering into ``<data_dir>/tmp/<job_id>-<attempt>/`` while a heartbeat thread renews the lease (every lease_s / 3, and soon
after progress moves), then publish: ``os.replace`` the finished folder to ``<data_dir>/outputs/<job_id>/<attempt>/``
and ``store.succeed``. A lost lease or a client's cancel sets the cancel Event ``render_job`` watches (hairpt's
process group is stopped). Bad input (JobError / AssetError) fails the job for good; a RenderFailed fails it with
the renderer's kind (transient kinds go back to the queue while attempts are left). The renderer runs in its
own process, so its crash is one failed attempt; every error of a worker thread is caught and logged, a worker
never dies of a job. A batch's contact sheet is written when its last job ends (batches.py). Asset files
are confined to ``<data_dir>/assets`` and the configured asset roots.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hairlook.assets.access import AccessPolicy
from hairlook.config import Settings
from hairlook.renderer import RendererNotFound, RenderFailed, list_devices
from hairlook.store import JobRecord, JobStatus, Store
from hairlook.worker.attempt import OutcomeHooks, StorePort, beat_now, run_attempt
from hairlook.worker.batches import BatchSheetHook
from hairlook.worker.renderers import WorkerRenderer

log = logging.getLogger("hairlook.worker")

IDLE_POLL_S = 1.0             # how often an idle worker looks for work when nobody wakes it
IDLE_BEAT_S = 10.0            # how often an idle worker tells the store it is alive
AFFINITY_BATCHES = 8          # the most recent batches a worker's claims prefer
STOP_GRACE_S = 15.0           # how long stop() waits for the workers to hand their jobs back

# What a job's outcome callback gets: (job, final status or None when the lease was lost, render seconds).
OutcomeHook = Callable[[JobRecord, JobStatus | None, float], None]


def service_policy(settings: Settings) -> AccessPolicy:
    """The files a job submitted to the service may read: data_dir/assets and the configured asset roots."""
    return AccessPolicy.within([Path(settings.data_dir) / "assets", *(settings.asset_roots or [])])


def data_dirs(settings: Settings) -> dict[str, Path]:
    base = Path(settings.data_dir)
    dirs = {"base": base, "tmp": base / "tmp", "outputs": base / "outputs", "assets": base / "assets",
            "batches": base / "batches"}
    for p in dirs.values():
        p.mkdir(parents=True, exist_ok=True)
    return dirs


@dataclass
class DeviceSlot:
    """What a worker renders on: the device's UUID (None: hairpt's default) and the capabilities it offers."""

    uuid: str | None
    name: str
    capabilities: frozenset[str] = field(default_factory=frozenset)
    info: dict[str, Any] | None = None     # the device as `hairpt devices --json` reports it

    def describe(self) -> list[dict[str, Any]]:
        """The worker's devices for the store (GET /v1/workers): hairpt's own description of each."""
        if self.info is not None:
            return [self.info]
        return [{"uuid": self.uuid, "name": self.name}] if self.uuid else []


def discover_devices(exe: str | None = None, *, default_when_unlisted: bool = True) -> list[DeviceSlot]:
    """The usable (can_trace) devices, by UUID. No renderer: []. A renderer that cannot list its devices: one
    slot on its default device (its renders will say what is wrong), or none with ``default_when_unlisted``
    False (a distributed worker: it would take jobs from the shared queue that it cannot render)."""
    try:
        devices = list_devices(exe=exe).devices
    except RendererNotFound as e:
        log.error("no renderer: %s", e)
        return []
    except RenderFailed as e:
        if not default_when_unlisted:
            log.error("cannot list the renderer's devices: %s", e)
            return []
        log.error("cannot list the renderer's devices (%s); one worker on the default device", e)
        return [DeviceSlot(None, "default")]
    slots = []
    for d in devices:
        if not d.can_trace:
            log.info("device %s (%s) cannot trace: %s", d.uuid, d.name, d.reason)
            continue
        caps = {d.backend, d.type, "gpu" if d.type != "cpu" else "cpu"}
        if d.native_lss:
            caps.add("native_lss")
        slots.append(DeviceSlot(d.uuid, d.name, frozenset(caps), d.model_dump(mode="json")))
    return slots


class Worker:
    """One render thread bound to one device."""

    def __init__(self, pool: WorkerPool, index: int, slot: DeviceSlot):
        self.pool = pool
        self.slot = slot
        self.id = f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}-w{index}"
        self.name = f"embedded worker {index} on {slot.name}"
        self.current: str | None = None
        self._cancel: threading.Event | None = None
        self.renderer = WorkerRenderer.for_device(pool.settings, slot.uuid)
        # affinity: the batches this worker rendered last, whose geometry its warm renderer most likely still
        # holds; its claims take their queued jobs first (within a priority)
        self.recent_batches: deque[str] = deque(maxlen=AFFINITY_BATCHES)
        self._thread = threading.Thread(target=self._loop, name=f"worker-{index}", daemon=True)

    # ------------------------------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._thread.start()

    def _register(self) -> None:
        self.pool.store.upsert_worker(self.id, name=self.name, devices=self.slot.describe(),
                                      queues=sorted(self.slot.capabilities))

    def interrupt(self) -> None:
        cancel = self._cancel
        if cancel is not None:
            cancel.set()

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)
        if not self._thread.is_alive():
            self.renderer.close()

    # ------------------------------------------------------------------------------------------ the loop
    def _loop(self) -> None:
        pool = self.pool
        self.renderer.start()   # pipelines compiled before the worker registers and claims
        while not pool.stopping.is_set():
            try:
                self._register()
                break
            except Exception:
                log.exception("%s: registration failed", self.id)
                pool.stopping.wait(IDLE_POLL_S)
        last_beat = time.monotonic()
        while not pool.stopping.is_set():
            try:
                job = pool.store.claim(self.id, self.slot.capabilities, pool.settings.lease_s,
                                       prefer_batches=self.recent_batches if self.renderer.session else ())
            except Exception:
                log.exception("%s: claim failed", self.id)
                job = None
            if job is None:
                if time.monotonic() - last_beat >= IDLE_BEAT_S:
                    last_beat = time.monotonic()
                    try:
                        pool.store.worker_heartbeat(self.id, None)
                    except Exception:
                        log.exception("%s: worker heartbeat failed", self.id)
                pool.wait_for_work()
                continue
            if job.batch_id is not None:
                if job.batch_id in self.recent_batches:
                    self.recent_batches.remove(job.batch_id)
                self.recent_batches.append(job.batch_id)
            try:
                self._run(job)
            except Exception:   # never let one job end the worker
                log.exception("%s: job %s: unexpected error", self.id, job.id)
            finally:
                self.current = None
                self._cancel = None
                last_beat = 0.0   # say "idle" at once

    def _run(self, job: JobRecord) -> None:
        pool, store = self.pool, self.pool.store
        self.current = job.id
        cancel = threading.Event()
        self._cancel = cancel
        if pool.stopping.is_set():
            cancel.set()
        try:
            store.worker_heartbeat(self.id, job.id)
        except Exception:
            log.exception("%s: worker heartbeat failed", self.id)
        tmp_root = pool.dirs["tmp"]
        for stale in tmp_root.glob(f"{job.id}-*"):   # earlier attempts are over: this worker holds the lease
            shutil.rmtree(stale, ignore_errors=True)
        work = tmp_root / f"{job.id}-{job.attempts}"
        t0 = time.perf_counter()
        log.info("%s: job %s attempt %d on %s", self.id, job.id, job.attempts, self.slot.uuid or "default device")
        try:
            status = run_attempt(job, pool.port, self.id, device=self.slot.uuid, work=work,
                                 lease_s=pool.settings.lease_s, policy=pool.policy,
                                 job_path=pool.dirs["assets"] / "job.json", cancel=cancel,
                                 renderer=self.renderer)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        seconds = time.perf_counter() - t0
        log.info("%s: job %s -> %s in %.2f s", self.id, job.id, status.value if status else "lease lost", seconds)
        pool.report(job, status, seconds)


class WorkerPool(OutcomeHooks):
    """The embedded workers (one per device slot, or ``count``) and the reaper, on one store."""

    def __init__(self, store: Store, settings: Settings, *, count: int | None = None,
                 slots: list[DeviceSlot] | None = None):
        self.store = store
        self.settings = settings
        self.count = settings.workers if count is None else count
        self._slots = slots
        self.dirs = data_dirs(settings)
        self.policy = service_policy(settings)
        self.port = StorePort(store, self.dirs["outputs"])
        self.workers: list[Worker] = []
        self.stopping = threading.Event()
        self._work = threading.Event()
        # a batch's contact sheet is written when its last job ends
        self._hooks: list[OutcomeHook] = [BatchSheetHook(store, settings)]
        self._reaper = threading.Thread(target=self._reap, name="reaper", daemon=True)

    def start(self) -> None:
        slots = self._slots if self._slots is not None else (discover_devices() if self.count != 0 else [])
        n = self.count if self.count is not None else len(slots)
        if n and not slots:
            slots = [DeviceSlot(None, "default")]
        for i in range(n):
            self.workers.append(Worker(self, i, slots[i % len(slots)]))
        for w in self.workers:
            w.start()
        self._reaper.start()
        log.info("worker pool: %d worker(s) on %s", len(self.workers),
                 ", ".join(w.slot.uuid or "default" for w in self.workers) or "no device")

    def wake(self) -> None:
        """New work is queued: idle workers look now instead of at their next poll."""
        self._work.set()

    def cancel_requested(self, job_id: str) -> None:
        """A client asked to cancel ``job_id``: the worker rendering it (if one of this pool) hears it now."""
        beat_now(job_id)

    def wait_for_work(self) -> None:
        if self._work.wait(IDLE_POLL_S):
            self._work.clear()

    def _reap(self) -> None:
        interval = max(0.5, min(5.0, self.settings.lease_s / 3.0))
        while not self.stopping.wait(interval):
            try:
                if self.store.requeue_expired():
                    self.wake()
            except Exception:
                log.exception("reaper: requeue_expired failed")

    def stop(self, timeout: float = STOP_GRACE_S) -> None:
        """Stop claiming, stop the renders (their jobs go back to the queue), wait for the threads."""
        self.stopping.set()
        self._work.set()
        for w in self.workers:
            w.interrupt()
        deadline = time.monotonic() + timeout
        for w in self.workers:
            w.join(max(0.0, deadline - time.monotonic()))
        self._reaper.join(timeout=1)

    def snapshot(self) -> list[dict[str, Any]]:
        return [{"id": w.id, "device": w.slot.uuid, "current_job": w.current} for w in self.workers]
