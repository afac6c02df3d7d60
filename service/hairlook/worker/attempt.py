"""One attempt at one job, the same for every kind of worker: render it with ``render_job`` while a lease thread
renews the job's lease, classify whatever went wrong, report the outcome through a ``JobPort``.

A port is where the job's state lives for this worker. The embedded pool's port is the store itself
(``StorePort``); a distributed worker's port is the API over HTTP (hairlook.worker.remote), so the database
stays private to the API. Either way the rules are the same: bad input (JobError / AssetError) fails the job for
good, a RenderFailed fails it with the renderer's kind (transient kinds go back to the queue while attempts are
left), a lost lease or a client's cancel stops hairpt, and only the lease holder publishes, once.

While it renders, the attempt publishes progressive previews through the port (``JobPort.preview``; the
publisher is hairlook.worker.previews), closed before the outcome is reported, so no preview follows a result.

``publish_outputs`` is the one place a finished attempt's folder becomes the job's result: moved (``os.replace``)
to ``<outputs>/<job_id>/<attempt>/`` and recorded by ``store.succeed``; a worker that lost its lease meanwhile
gets None and the folder is removed, and the folder of an attempt whose process died between its rename and
its succeed is removed by the next attempt's publish, so a retried or redelivered job never has two results.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from hairlook.assets.access import AccessPolicy
from hairlook.errors import AssetError
from hairlook.images.denoise import DenoiseError
from hairlook.renderer import Progress, RendererNotFound, RenderFailed, render_job
from hairlook.schema.job import JobError, validate_job
from hairlook.store import Heartbeat, JobRecord, JobStatus, Store
from hairlook.worker.previews import PROGRESS_DIR, PreviewPublisher, clear_progress, write_progress
from hairlook.worker.renderers import WorkerRenderer
from hairlook.worker.reuse import Reused, publish_reused, stored_key, try_reuse

log = logging.getLogger("hairlook.worker")

PROGRESS_HEARTBEAT_S = 0.5    # the soonest a heartbeat follows a progress event
# what a finished attempt's folder holds that is not an output: the prepared scene (raw arrays as large as the
# groom) and the run's lock file
NOT_OUTPUTS = ("prepared", ".hairlook.lock")


class OutcomeHooks:
    """What the embedded pool and the Celery dispatcher share: the hooks every attempt's outcome goes to
    (a batch's contact sheet when its last job ends, metrics), and a wake-up when a job went back to queued."""

    _hooks: list[Callable[[JobRecord, JobStatus | None, float], None]]

    def wake(self) -> None:
        raise NotImplementedError

    def on_outcome(self, hook: Callable[[JobRecord, JobStatus | None, float], None]) -> None:
        self._hooks.append(hook)

    def report(self, job: JobRecord, status: JobStatus | None, seconds: float) -> None:
        for hook in self._hooks:
            try:
                hook(job, status, seconds)
            except Exception:
                log.exception("outcome hook failed")
        if status is JobStatus.queued:
            self.wake()


class JobPort(Protocol):
    """Where a worker reports on the job it holds (the store, or the API over HTTP)."""

    def heartbeat(self, job_id: str, worker_id: str, lease_s: float,
                  progress: float | None = None) -> Heartbeat: ...

    def worker_heartbeat(self, worker_id: str, current_job: str | None) -> Any: ...

    def fail(self, job_id: str, worker_id: str, error: str, kind: str, transient: bool) -> JobStatus | None: ...

    def canceled(self, job_id: str, worker_id: str) -> bool: ...

    def publish(self, job: JobRecord, worker_id: str, work: Path, timings: dict[str, Any],
                device: str | None) -> JobStatus | None: ...

    # optional: ``preview(job, worker_id, png, info)`` makes ``png`` the running job's progress preview (a port
    # without it gets none)


def strip_non_outputs(work: Path) -> None:
    for name in NOT_OUTPUTS:
        p = work / name
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)


PNG_OUTPUTS = ("render.png", "render_denoised.png")


def result_problems(work: Path) -> list[str]:
    """Why a folder of outputs that came from elsewhere (a distributed worker's upload) is not a render's result
    (empty: it is): render.exr must be an OpenEXR image with R, G and B channels, each PNG output a PNG image,
    metrics.json a JSON object. A result is served as what its name says (image/png ...): checked before it is
    published, so no forged file is."""
    from hairlook.images.io import read_exr_header

    problems = []
    exr = work / "render.exr"
    if not exr.is_file():
        problems.append("render.exr: missing (every result has its EXR)")
    else:
        try:
            spec = read_exr_header(exr)
        except OSError:
            problems.append("render.exr: not an OpenEXR image")
        else:
            missing = [c for c in ("R", "G", "B") if c not in spec.channelnames]
            if missing:
                problems.append(f"render.exr: no {', '.join(missing)} channel")
    for name in PNG_OUTPUTS:
        p = work / name
        if p.is_file():
            with open(p, "rb") as f:
                if f.read(8) != b"\x89PNG\r\n\x1a\n":
                    problems.append(f"{name}: not a PNG image")
    metrics = work / "metrics.json"
    if metrics.is_file():
        try:
            ok = isinstance(json.loads(metrics.read_text(encoding="utf-8")), dict)
        except (ValueError, UnicodeDecodeError, RecursionError):
            ok = False
        if not ok:
            problems.append("metrics.json: not a JSON object")
    return problems


def publish_outputs(store: Store, outputs: Path, job_id: str, attempt: int, worker_id: str, work: Path,
                    timings: dict[str, Any], device: str | None, *,
                    reused_from: str | None = None) -> JobStatus | None:
    """Move the finished folder ``work`` to ``outputs/<job_id>/<attempt>`` and record it as the job's result.
    None: ``worker_id`` no longer holds the lease; the folder is discarded."""
    final = outputs / job_id / str(attempt)
    final.parent.mkdir(parents=True, exist_ok=True)
    # an earlier attempt's folder is garbage: that attempt's process died between its rename and its succeed
    # (this worker holds the lease now, so no earlier attempt can still publish); the progress preview stays
    # until the result is recorded (the job is running until then), then goes with the other siblings
    _remove_other_attempts(final, keep=(PROGRESS_DIR,))
    if final.exists():
        shutil.rmtree(final)
    strip_non_outputs(work)
    _without_data_dir(work / "metrics.json", outputs.parent)
    os.replace(work, final)
    if store.succeed(job_id, worker_id, str(final), timings=timings, device=device,
                     reuse_key=stored_key(timings), reused_from=reused_from):
        _remove_other_attempts(final)   # one that a stale worker renamed in meanwhile, and the progress preview
        return JobStatus.succeeded
    log.warning("job %s: lease lost before publishing; discarding %s", job_id, final)
    shutil.rmtree(final, ignore_errors=True)
    return None


def _without_data_dir(metrics: Path, data_dir: Path) -> None:
    """metrics.json with the service's data folder written ``<data_dir>`` (the renderer reports its pipeline
    cache's path, a job's prepared scene): what a client downloads names no folder of the service."""
    try:
        text = metrics.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return
    scrubbed = text
    for root in sorted({str(data_dir), str(data_dir.resolve())}, key=len, reverse=True):
        scrubbed = scrubbed.replace(json.dumps(root)[1:-1], "<data_dir>")
    if scrubbed != text:
        metrics.write_text(scrubbed, encoding="utf-8")


def _remove_other_attempts(final: Path, keep: tuple[str, ...] = ()) -> None:
    for sibling in final.parent.iterdir():
        if sibling.name != final.name and sibling.name not in keep:
            shutil.rmtree(sibling, ignore_errors=True)


class StorePort:
    """The embedded pool's port: the store in this process, outputs published in place."""

    def __init__(self, store: Store, outputs: Path):
        self.store, self.outputs = store, outputs

    def heartbeat(self, job_id, worker_id, lease_s, progress=None):
        return self.store.heartbeat(job_id, worker_id, lease_s, progress=progress)

    def worker_heartbeat(self, worker_id, current_job):
        return self.store.worker_heartbeat(worker_id, current_job)

    def _attempt_over(self, job_id, worker_id):
        """The holder's attempt ends without a result: its progress preview goes first, so none outlives it."""
        try:
            if self.store.get(job_id).lease_owner == worker_id:
                clear_progress(self.outputs, job_id)
        except Exception:   # the outcome is what matters; a stale preview is never served (current_for)
            log.exception("job %s: progress preview not removed", job_id)

    def fail(self, job_id, worker_id, error, kind, transient):
        self._attempt_over(job_id, worker_id)
        return self.store.fail(job_id, worker_id, error, kind=kind, transient=transient)

    def canceled(self, job_id, worker_id):
        self._attempt_over(job_id, worker_id)
        return self.store.canceled(job_id, worker_id)

    def publish(self, job, worker_id, work, timings, device):
        return publish_outputs(self.store, self.outputs, job.id, job.attempts, worker_id, work, timings, device)

    def preview(self, job, worker_id, png, info):
        # only the lease holder's attempt shows progress: a lost attempt still stopping must not leave a preview
        # beside the next attempt's result
        now = self.store.get(job.id)
        if now.lease_owner == worker_id and now.attempts == job.attempts:
            write_progress(self.outputs, job.id, png, info)
        return True

    def reuse(self, job, worker_id, key, work) -> Reused | None:
        return publish_reused(self.store, self.outputs, work, job.id, job.attempts, worker_id, key)


_leases: dict[str, Lease] = {}          # job id -> the lease of its attempt running in this process
_leases_lock = threading.Lock()


def beat_now(job_id: str) -> bool:
    """Make the lease of ``job_id``'s attempt running in this process beat now (a client asked to cancel it: the
    worker hears it at once, not at its next heartbeat). False: no attempt of it runs here."""
    with _leases_lock:
        lease = _leases.get(job_id)
    if lease is None:
        return False
    lease.beat_now()
    return True


class Lease:
    """The heartbeat of one running job: renews the lease until stopped; sets ``cancel`` when the lease is lost
    (``lost``) or a client asked to cancel (``requested``)."""

    def __init__(self, port: JobPort, job: JobRecord, worker_id: str, lease_s: float, cancel: threading.Event):
        self.port, self.job_id, self.worker_id, self.lease_s = port, job.id, worker_id, lease_s
        self.cancel = cancel
        self.lost = threading.Event()
        self.requested = threading.Event()
        self.progress: float | None = None
        self._kick = threading.Event()
        self._now = threading.Event()   # beat without waiting for PROGRESS_HEARTBEAT_S (beat_now)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"lease-{job.id[:8]}", daemon=True)

    def start(self) -> None:
        with _leases_lock:
            _leases[self.job_id] = self
        self._thread.start()

    def beat_now(self) -> None:
        self._now.set()
        self._kick.set()

    def on_progress(self, p: Progress) -> None:
        self.progress = p.fraction
        self._kick.set()

    def _beat(self) -> None:
        try:
            hb = self.port.heartbeat(self.job_id, self.worker_id, self.lease_s, progress=self.progress)
        except Exception:   # a database or network hiccup: keep rendering, the next beat may get through
            log.exception("job %s: heartbeat failed", self.job_id)
            return
        try:
            self.port.worker_heartbeat(self.worker_id, self.job_id)
        except Exception:
            log.exception("%s: worker heartbeat failed", self.worker_id)
        if not hb.held:
            log.warning("job %s: lease lost; stopping the render", self.job_id)
            self.lost.set()
            self.cancel.set()
        elif hb.cancel_requested and not self.requested.is_set():
            log.info("job %s: cancel requested; stopping the render", self.job_id)
            self.requested.set()
            self.cancel.set()

    def _run(self) -> None:
        interval = self.lease_s / 3.0
        last = time.monotonic()
        while not self._stop.is_set() and not self.lost.is_set():
            kicked = self._kick.wait(max(0.05, interval - (time.monotonic() - last)))
            if self._stop.is_set():
                return
            if kicked:
                self._kick.clear()
                wait = PROGRESS_HEARTBEAT_S - (time.monotonic() - last)
                if not self._now.is_set() and wait > 0 and self._stop.wait(wait):
                    return
                self._now.clear()
            self._beat()
            last = time.monotonic()

    def stop(self) -> None:
        with _leases_lock:
            if _leases.get(self.job_id) is self:
                del _leases[self.job_id]
        self._stop.set()
        self._kick.set()
        self._thread.join(timeout=5)


def result_timings(result: Any) -> dict[str, Any]:
    timings: dict[str, Any] = {"seconds": dict(result.seconds)}
    for key in ("timings_ms", "memory_bytes"):
        if isinstance(result.metrics, dict) and key in result.metrics:
            timings[key] = result.metrics[key]
    return timings


def run_attempt(job: JobRecord, port: JobPort, worker_id: str, *, device: str | None, work: Path,
                lease_s: float, policy: AccessPolicy, job_path: Path, cancel: threading.Event,
                renderer: WorkerRenderer) -> JobStatus | None:
    """Render ``job`` (already claimed by ``worker_id``) into ``work`` and report its outcome. Returns the job's
    new status, or None when the lease was lost (nothing was reported). Never raises for a job's own failure.
    ``renderer``: what the worker renders with, made once from its settings (hairlook.worker.renderers): the warm
    renderer (or none: a ``hairpt render`` process per job), the caches and the input limits of a job."""
    lease = Lease(port, job, worker_id, lease_s, cancel)
    lease.start()
    status: JobStatus | None = None
    try:
        reuse = try_reuse(job, port, worker_id, device=device, policy=policy, job_path=job_path, work=work)
        if reuse.answered:   # an earlier job's result with this job's reuse key (hairlook.worker.reuse)
            return reuse.status
        publisher: PreviewPublisher | None = None
        try:
            document = validate_job(job.document)
            publisher = _publisher(job, port, worker_id, document.render.spp, renderer)
            try:
                result = render_job(document, work, job_path=job_path, device=device,
                                    on_progress=lease.on_progress, cancel=cancel,
                                    timeout_s=job.time_limit_s or renderer.time_limit_s,
                                    policy=policy, budget=renderer.budget(),
                                    pipeline_cache=renderer.pipeline_cache, prepare_cache=renderer.prepare_cache,
                                    session=renderer.session,
                                    on_preview=publisher.on_preview if publisher is not None else None)
            finally:
                if publisher is not None:   # before any outcome: no preview follows the result
                    publisher.close()
        except (JobError, AssetError) as e:
            status = port.fail(job.id, worker_id, str(e), kind="bad_input", transient=False)
        except RenderFailed as e:
            status = _stopped(job, port, worker_id, lease, e)
        except DenoiseError as e:
            status = port.fail(job.id, worker_id, f"the render finished but denoising failed: {e}",
                               kind="denoise", transient=False)
        except RendererNotFound as e:
            status = port.fail(job.id, worker_id, str(e), kind="no_renderer", transient=True)
        except OSError as e:
            status = port.fail(job.id, worker_id, f"the worker could not write the render: {e}",
                               kind="io", transient=True)
        except Exception as e:
            log.exception("%s: job %s: render raised", worker_id, job.id)
            status = port.fail(job.id, worker_id, f"internal error: {type(e).__name__}: {e}",
                               kind="internal", transient=False)
        else:
            lease.stop()
            if lease.lost.is_set():
                return None
            status = port.publish(job, worker_id, work, reuse.timings(result_timings(result)), device)
    finally:
        lease.stop()
    return status


def _publisher(job: JobRecord, port: JobPort, worker_id: str, spp: int,
               renderer: WorkerRenderer) -> PreviewPublisher | None:
    """The attempt's progressive previews, when the port takes them and the worker publishes them."""
    send = getattr(port, "preview", None)
    if send is None or not renderer.previews:
        return None
    return PreviewPublisher(lambda png, info: send(job, worker_id, png, info), attempt=job.attempts,
                            worker_id=worker_id, spp=spp)


def _stopped(job: JobRecord, port: JobPort, worker_id: str, lease: Lease, e: RenderFailed) -> JobStatus | None:
    if lease.lost.is_set():
        return None
    if e.kind == "canceled":
        if lease.requested.is_set():
            return JobStatus.canceled if port.canceled(job.id, worker_id) else None
        # the worker is stopping: hand the job back (a cancel requested meanwhile makes it canceled)
        return port.fail(job.id, worker_id, "the worker stopped during the render", kind="interrupted",
                         transient=True)
    return port.fail(job.id, worker_id, str(e), kind=e.kind, transient=e.transient)
