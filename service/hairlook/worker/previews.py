"""Progressive previews of a running job: the worker publishes the beauty so far after the renderer's batches, the
API shows it while the job runs.

Worker side: ``PreviewPublisher`` is ``render_job``'s ``on_preview``. It reads the renderer's frame in the callback
(hairpt replaces the file after a later batch), and one thread of its own tone-maps it exactly as the job's
render.png is (hairlook.images.io.tonemap_preview at exposure 0), encodes the PNG and hands it to the port
(``JobPort.preview``: the store's folder in the embedded pool, ``POST /v1/internal/jobs/{id}/preview`` for a
Celery worker). A frame that comes while the last is still being sent replaces the waiting one, so what is
published only ever gets more samples, and the render never waits for a client. ``close()`` (before the result
is published) drops what waits and waits for a send in flight: no preview follows the result.

Store side: ``<outputs>/<job_id>/progress/`` holds ``beauty.png`` and ``state.json`` (attempt, worker, samples,
spp, batch, size, seq, published_at), each replaced by a rename. It sits beside the attempt folders
(``<outputs>/<job_id>/<attempt>/``), never in one, so it cannot be taken for a result: publishing the result
removes it (hairlook.worker.attempt.publish_outputs removes every sibling of the result's folder), and so does a
failure or a cancel. The API serves it only while the job runs the attempt and worker that wrote it.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hairlook.images.io import tonemap_preview, write_png
from hairlook.renderer import Preview

log = logging.getLogger("hairlook.worker.previews")

PROGRESS_DIR = "progress"
PNG_NAME = "beauty.png"
STATE_NAME = "state.json"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
CLOSE_WAIT_S = 15.0          # the longest close() waits for a send in flight

Send = Callable[[bytes, dict[str, Any]], Any]


# ------------------------------------------------------------------------------------------------ store side
def progress_dir(outputs: Path, job_id: str) -> Path:
    return Path(outputs) / job_id / PROGRESS_DIR


def _replace_bytes(dest: Path, data: bytes) -> None:
    tmp = dest.with_name(f".{dest.name}.{os.getpid()}-{threading.get_ident()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, dest)


def write_progress(outputs: Path, job_id: str, png: bytes, info: dict[str, Any]) -> dict[str, Any]:
    """Make ``png`` the job's progress preview (state ``info`` plus ``published_at``): the PNG first, then its
    state, each by a rename, so a reader of the state finds a PNG at least as new. Returns the state."""
    folder = progress_dir(outputs, job_id)
    folder.mkdir(parents=True, exist_ok=True)
    state = {**info, "published_at": time.time()}
    _replace_bytes(folder / PNG_NAME, png)
    _replace_bytes(folder / STATE_NAME, json.dumps(state).encode())
    return state


def read_progress(outputs: Path, job_id: str) -> dict[str, Any] | None:
    """The state of the job's progress preview, None when there is none (or it is unreadable)."""
    try:
        state = json.loads((progress_dir(outputs, job_id) / STATE_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return state if isinstance(state, dict) else None


def progress_png(outputs: Path, job_id: str) -> Path:
    return progress_dir(outputs, job_id) / PNG_NAME


def progress_stamp(outputs: Path, job_id: str) -> int | None:
    """A number that changes whenever the progress preview is replaced (its state's mtime, ns); None: none."""
    try:
        return (progress_dir(outputs, job_id) / STATE_NAME).stat().st_mtime_ns
    except OSError:
        return None


def clear_progress(outputs: Path, job_id: str) -> None:
    """The job's attempt has ended: its progress preview goes."""
    shutil.rmtree(progress_dir(outputs, job_id), ignore_errors=True)


def current_for(state: dict[str, Any] | None, status: str, attempts: int, lease_owner: str | None) -> bool:
    """The preview belongs to the job's running attempt (status ``running``, same attempt and worker)."""
    return (state is not None and status == "running" and state.get("attempt") == attempts
            and state.get("worker_id") == lease_owner)


# ------------------------------------------------------------------------------------------------ worker side
class PreviewPublisher:
    """``on_preview`` for one attempt: the latest frame tone-mapped to PNG and handed to ``send(png, info)`` in a
    thread of its own (info: attempt, worker_id, samples, spp, batch, width, height, seq)."""

    def __init__(self, send: Send, *, attempt: int, worker_id: str, spp: int, exposure: float = 0.0):
        self._send = send
        self.base = {"attempt": int(attempt), "worker_id": worker_id, "spp": int(spp)}
        self.exposure = exposure
        self.published: list[dict[str, Any]] = []     # what was sent (its info), in order
        self._waiting: tuple[Any, Preview] | None = None
        self._closed = False
        self._cond = threading.Condition()
        self._tmp: Path | None = None      # where the PNG is encoded; made with the first preview
        self._thread = threading.Thread(target=self._run, name="preview-publisher", daemon=True)
        self._thread.start()

    def on_preview(self, p: Preview) -> None:
        """The renderer wrote a frame: read it now, publish it soon. Never raises (a preview is not worth a render)."""
        if self._closed:
            return
        try:
            rgb = p.beauty()
        except (OSError, ValueError) as e:
            log.warning("progress preview not read: %s", e)
            return
        with self._cond:
            if self._waiting is None or self._waiting[1].samples < p.samples:
                self._waiting = (rgb, p)
            self._cond.notify()

    def _run(self) -> None:
        seq = 0
        while True:
            with self._cond:
                while self._waiting is None and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                rgb, p = self._waiting
                self._waiting = None
            seq += 1
            info = {**self.base, "samples": p.samples, "batch": p.batch, "width": p.width, "height": p.height,
                    "seq": seq}
            try:
                if self._tmp is None:
                    self._tmp = Path(tempfile.mkdtemp(prefix="hairlook-progress-"))
                path = self._tmp / PNG_NAME
                write_png(path, tonemap_preview(rgb, self.exposure))
                self._send(path.read_bytes(), info)
                self.published.append(info)
            except Exception:   # a preview is a nicety: the render and its result go on without it
                log.exception("progress preview at %d samples not published", p.samples)

    def close(self) -> None:
        """No more previews: a waiting one is dropped, one being sent finishes first."""
        with self._cond:
            self._closed = True
            self._waiting = None
            self._cond.notify_all()
        if self._thread is not threading.current_thread():
            self._thread.join(CLOSE_WAIT_S)
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)


__all__ = ["PreviewPublisher", "clear_progress", "current_for", "progress_png", "progress_stamp", "read_progress",
           "write_progress"]
