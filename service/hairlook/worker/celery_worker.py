"""``hairlook worker``: a distributed render worker, one Celery worker process per device.

The main process lists the devices (``hairpt devices --json``), picks one (``--device`` index or UUID; default
the first that can trace), and consumes that device's queues (hairlook.worker.distributed.queues_for: the
any-device queue and one per capability) with one prefork child, prefetch 1. The child registers with the API
(``POST /v1/internal/workers/{id}``: the device as hairpt describes it, the queues), heartbeats while idle,
and for every message claims the named job over HTTP, fetches its uploaded assets into
``<data_dir>/assets`` (checked by SHA-256), renders with the shared attempt code (hairlook.worker.attempt,
the lease renewed over HTTP) and uploads the outputs. A child that dies (kill -9, a crash) is replaced by the
main process, and its message is put back (``task_reject_on_worker_lost``); its job comes back to the queue when
its lease expires, exactly as an embedded worker's would.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import threading
import time
import uuid
from dataclasses import replace
from pathlib import Path

from celery.signals import worker_process_init, worker_process_shutdown

from hairlook.assets.access import AccessPolicy
from hairlook.config import Settings
from hairlook.worker.attempt import run_attempt
from hairlook.worker.distributed import TASK_NAME, make_celery, queues_for
from hairlook.worker.embedded import IDLE_BEAT_S, DeviceSlot, discover_devices
from hairlook.worker.remote import ApiClient, ApiPort, localize_assets
from hairlook.worker.renderers import WorkerRenderer

log = logging.getLogger("hairlook.worker.celery")

EXIT_NO_DEVICE = 4


class WorkerRuntime:
    """The state of one worker child process: its id, the API client, its folders, the idle heartbeat."""

    def __init__(self, settings: Settings, slot: DeviceSlot, queues: list[str]):
        self.settings, self.slot, self.queues = settings, slot, queues
        self.id = f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}-celery"
        self.name = f"celery worker on {slot.name}"
        tokens = settings.worker_tokens()
        self.client = ApiClient(settings.server, tokens[0] if tokens else None)
        base = Path(settings.data_dir)
        self.tmp, self.assets = base / "tmp", base / "assets"
        for p in (self.tmp, self.assets):
            p.mkdir(parents=True, exist_ok=True)
        self.policy = AccessPolicy.within([self.assets, *(settings.asset_roots or [])])
        self.current: str | None = None
        self.renderer = WorkerRenderer.for_device(settings, slot.uuid)
        self._registered = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name="worker-heartbeat", daemon=True)

    def start(self) -> None:
        self._sweep_tmp()
        self._thread.start()

    def _sweep_tmp(self) -> None:
        """Remove the work folders of this host's dead worker processes (named ``<job>-<attempt>-<pid>``)."""
        for p in self.tmp.iterdir():
            pid = p.name.rpartition("-")[2]
            if p.is_dir() and pid.isdigit() and not _alive(int(pid)):
                shutil.rmtree(p, ignore_errors=True)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.renderer.close()
        self.client.close()

    def _register(self) -> None:
        self.client.register(self.id, name=self.name, devices=self.slot.describe(), queues=self.queues)
        self._registered.set()
        log.info("%s registered with %s (queues %s)", self.id, self.client.server, ", ".join(self.queues))

    def _beat(self) -> None:
        # the warm renderer compiles its pipelines before this worker registers (here, not in the process-init
        # signal, which Celery times out after a few seconds; a task that comes meanwhile waits for it)
        self.renderer.start()
        while not self._stop.is_set():
            try:
                if not self._registered.is_set():
                    self._register()
                elif not self.client.worker_heartbeat(self.id, self.current):
                    self._registered.clear()       # the API forgot this worker (a new database): again
                    continue
            except Exception as e:
                log.warning("%s: cannot reach the API at %s: %s", self.id, self.client.server, e)
            self._stop.wait(IDLE_BEAT_S if self._registered.is_set() else 2.0)

    def render(self, job_id: str) -> str:
        if not self._registered.is_set():
            try:
                self._register()
            except Exception as e:
                log.warning("%s: registration failed (%s); claiming anyway", self.id, e)
        job = self.client.claim(job_id, self.id, sorted(self.slot.capabilities))
        if job is None:
            return "skipped"
        t0 = time.perf_counter()
        self.current = job.id
        port = ApiPort(self.client, t0)
        work = self.tmp / f"{job.id}-{job.attempts}-{os.getpid()}"
        log.info("%s: job %s attempt %d on %s", self.id, job.id, job.attempts, self.slot.uuid or "default")
        try:
            try:
                files = {a.id: self.client.fetch_asset(a, self.assets) for a in job.assets}
            except Exception as e:
                status = port.fail(job.id, self.id, f"the worker could not fetch the job's assets: {e}",
                                   "io", True)
                return status.value if status else "lease_lost"
            job = replace(job, document=localize_assets(job.document, files))
            status = run_attempt(job, port, self.id, device=self.slot.uuid, work=work, lease_s=job.lease_s,
                                 policy=self.policy, job_path=self.assets / "job.json", cancel=threading.Event(),
                                 renderer=self.renderer)
        finally:
            shutil.rmtree(work, ignore_errors=True)
            self.current = None
            try:
                self.client.worker_heartbeat(self.id, None)     # idle at once, not at the next beat
            except Exception as e:
                log.warning("%s: cannot reach the API: %s", self.id, e)
        log.info("%s: job %s -> %s in %.2f s", self.id, job.id, status.value if status else "lease lost",
                 time.perf_counter() - t0)
        return status.value if status else "lease_lost"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


_config: tuple[Settings, DeviceSlot, list[str]] | None = None
_runtime: WorkerRuntime | None = None


def _child_init(**_kw) -> None:
    global _runtime
    if _config is None:
        return
    _runtime = WorkerRuntime(*_config)
    _runtime.start()


def _child_shutdown(**_kw) -> None:
    if _runtime is not None:
        _runtime.stop()


def render_task(job_id: str) -> str:
    """The Celery task: claim ``job_id`` over HTTP and render it (a stale message is dropped)."""
    global _runtime
    if _runtime is None:                    # a pool that does not fork (solo): the runtime lives here
        assert _config is not None, "hairlook worker: not configured"
        _runtime = WorkerRuntime(*_config)
        _runtime.start()
    if not isinstance(job_id, str) or len(job_id) > 64:
        log.error("dropping a malformed message: %r", job_id)
        return "malformed"
    try:
        return _runtime.render(job_id)
    except Exception:
        # the API stayed unreachable: the job's lease runs out and it is queued again by the API
        log.exception("job %s: the attempt could not be reported", job_id)
        return "unreported"


def pick_device(slots: list[DeviceSlot], device: str | None) -> DeviceSlot:
    """``device``: None (the first usable), a hairpt device index or a device UUID. ValueError names the
    choices."""
    if device is None:
        return slots[0]
    for s in slots:
        index = (s.info or {}).get("index")
        if (device.isdigit() and index is not None and int(device) == index) or device == s.uuid:
            return s
    choices = ", ".join(f"{(s.info or {}).get('index')}: {s.uuid} ({s.name})" for s in slots)
    raise ValueError(f"--device {device!r}: no usable device with that index or UUID (usable: {choices})")


def run_worker(settings: Settings, *, device: str | None = None, queues: list[str] | None = None,
               loglevel: str = "INFO", hostname: str | None = None) -> int:
    global _config
    slots = discover_devices(default_when_unlisted=False)
    if not slots:
        log.error("no usable Vulkan device (hairpt devices --json lists none that can trace)")
        return EXIT_NO_DEVICE
    slot = pick_device(slots, device)
    queues = queues or queues_for(slot.capabilities)
    app = make_celery(settings)
    app.task(name=TASK_NAME, acks_late=True, reject_on_worker_lost=True)(render_task)
    _config = (settings, slot, queues)
    worker_process_init.connect(_child_init, weak=False)
    worker_process_shutdown.connect(_child_shutdown, weak=False)
    node = hostname or f"hairlook-{(slot.uuid or 'default')[:8]}-{os.getpid()}@{socket.gethostname()}"
    log.info("worker on %s (%s): queues %s, API %s", slot.name, slot.uuid, ", ".join(queues), settings.server)
    app.worker_main(["worker", "--pool=prefork", "--concurrency=1", f"--queues={','.join(queues)}",
                     f"--hostname={node}", f"--loglevel={loglevel}", "--without-gossip", "--without-mingle"])
    return 0
