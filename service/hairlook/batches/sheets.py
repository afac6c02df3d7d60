"""Batch contact sheets and turntable animations: when every job of a batch has ended, one labelled grid of their
renders (and, for a turntable, the frames as an animation).

Each job of a wedge batch carries the tag ``wedge:NNN``, each job of a turntable batch ``frame:NNN`` (its index in
the batch spec's ``combinations``). ``write_contact_sheet`` lays a wedge out as ``hairlook wedge`` does (columns:
the last axis, rows: the product of the others) and a turntable's frames in a near-square grid labelled with
their angles; a succeeded job's cell is its tonemapped render.exr, any other job's cell a dark red square
labelled with its status. Cells shrink (:func:`thumbnail`) so that all of them together have at most
SHEET_PIXELS pixels, and each at most CELL_PIXELS. It writes ``<data_dir>/batches/<id>/contact_sheet.png`` and, for a turntable, first
``animation.gif`` (and ``animation.webp`` where Pillow writes WebP) with the same cells as frames, every file
staged and renamed so a reader never sees half a file, then records the sheet in the store. The worker pool's
outcome hook (hairlook.worker.batches.BatchSheetHook) does this when a batch's last job ends; for a batch whose
last job ended without a worker (a queued job canceled), the API asks its ``SheetBuilder``, which makes it in
the background. A request never makes one: it is answered with what exists. A batch's sheet is made once at a
time (a lock per batch) and not again while the one recorded is current (a retry of one of its jobs unrecords it).
Every cell is made at its thumbnail size: a job that did not render costs a small block, not one of its full
resolution.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import weakref
from pathlib import Path
from typing import Any

import numpy as np

from hairlook.batches.turntable import frame_label
from hairlook.config import Settings
from hairlook.images.animation import webp_available, write_gif, write_webp
from hairlook.images.contact_sheet import contact_sheet
from hairlook.images.io import read_beauty, tonemap_preview
from hairlook.store import FINAL_STATES, BatchRecord, JobRecord, JobStatus, Store

log = logging.getLogger("hairlook.batches.sheets")

INDEX_TAG = "wedge:"
FRAME_TAG = "frame:"
INDEX_TAGS = (INDEX_TAG, FRAME_TAG)
FAILED_RGB = (110, 24, 24)
SHEET_PIXELS = 16 << 20              # image pixels of all contact-sheet cells together (cells shrink to fit)
CELL_PIXELS = 1 << 20                # and of one cell: a sheet is an overview; each render is its job's output


def cell_pixels(cells: int) -> int:
    """The most pixels one of ``cells`` cells of a contact sheet may have."""
    return min(CELL_PIXELS, SHEET_PIXELS // max(cells, 1))
ANIMATION_PIXELS = 16 << 20          # pixels of all animation frames together (frames shrink to fit)
ANIMATION_FRAME_PIXELS = 1 << 20     # and of one frame
ANIMATIONS = {"gif": "animation.gif", "webp": "animation.webp"}


class _BatchLock:
    __slots__ = ("lock", "__weakref__")

    def __init__(self) -> None:
        self.lock = threading.Lock()


_locks_lock = threading.Lock()
_locks: weakref.WeakValueDictionary[str, _BatchLock] = weakref.WeakValueDictionary()   # batches being made


def thumbnail(img: Any, max_pixels: int) -> Any:
    """``img`` (uint8[H, W, 3]) averaged over f x f blocks, the smallest integer f with (H/f)(W/f) <= max_pixels
    (unchanged when it already fits), so a contact sheet of many renders stays bounded."""
    h, w = img.shape[:2]
    f = max(1, math.ceil(math.sqrt(h * w / max(max_pixels, 1))))
    if f == 1:
        return img
    hh, ww = max(h // f, 1), max(w // f, 1)
    block = img[:hh * f, :ww * f].astype(np.float32).reshape(hh, min(f, h), ww, min(f, w), -1)
    return np.round(block.mean(axis=(1, 3))).astype(np.uint8)


def batch_dir(settings: Settings, batch_id: str) -> Path:
    return Path(settings.data_dir) / "batches" / batch_id


def index_tag(i: int, prefix: str = INDEX_TAG) -> str:
    return f"{prefix}{i:03d}"


def frame_tag(i: int) -> str:
    return index_tag(i, FRAME_TAG)


def combination_index(job: JobRecord) -> int | None:
    """The job's index in its batch: its ``wedge:NNN`` or ``frame:NNN`` tag."""
    for t in job.tags:
        for prefix in INDEX_TAGS:
            if t.startswith(prefix) and t[len(prefix):].isdigit():
                return int(t[len(prefix):])
    return None


def batch_jobs(store: Store, batch_id: str) -> list[JobRecord]:
    """Every job of the batch (all pages)."""
    out: list[JobRecord] = []
    cursor = None
    while True:
        page, cursor = store.list_jobs(batch_id=batch_id, limit=500, cursor=cursor)
        out.extend(page)
        if cursor is None:
            return out


def _thumbnail_size(size: tuple[int, int], max_pixels: int) -> tuple[int, int]:
    """(w, h) of what ``thumbnail`` makes of an image of ``size``."""
    w, h = size
    f = max(1, math.ceil(math.sqrt(h * w / max(max_pixels, 1))))
    return max(w // f, 1), max(h // f, 1)


def _image(job: JobRecord | None, size: tuple[int, int], max_pixels: int) -> np.ndarray:
    """A succeeded job's tonemapped render, else (or when it cannot be read) a dark red block of the size its
    thumbnail at ``max_pixels`` would have (never one of the job's full resolution)."""
    if job is not None and job.status is JobStatus.succeeded and job.result_dir:
        exr = Path(job.result_dir) / "render.exr"
        try:
            return tonemap_preview(read_beauty(exr))
        except Exception as e:   # a missing or unreadable output: marked as failed, the sheet is still written
            log.warning("job %s: cannot read %s for the contact sheet: %s", job.id, exr, e)
    w, h = _thumbnail_size(size, max_pixels)
    block = np.empty((h, w, 3), np.uint8)
    block[:] = FAILED_RGB
    return block


def _cell(job: JobRecord | None, size: tuple[int, int], max_pixels: int) -> np.ndarray:
    return thumbnail(_image(job, size, max_pixels), max_pixels)


def _size(document: Any) -> tuple[int, int]:
    render = document.get("render", {}) if isinstance(document, dict) else {}
    w, h = render.get("width", 64), render.get("height", 64)
    return (w, h) if isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0 else (64, 64)


def _status_line(job: JobRecord | None) -> str:
    """'' for a succeeded job, else a label line naming its status."""
    if job is None:
        return "\nMISSING"
    return "" if job.status is JobStatus.succeeded else f"\n{job.status.value.upper()}"


def _staged(folder: Path, name: str) -> Path:
    stem, dot, ext = name.rpartition(".")
    return folder / f".{stem}-{os.getpid()}-{threading.get_ident()}{dot}{ext}"


def _write_animations(folder: Path, frames: list[np.ndarray], fps: int, batch_id: str) -> None:
    """animation.gif (and animation.webp where Pillow writes WebP), each staged and renamed."""
    writers = [("gif", write_gif)] + ([("webp", write_webp)] if webp_available() else [])
    for kind, write in writers:
        final = folder / ANIMATIONS[kind]
        tmp = _staged(folder, ANIMATIONS[kind])
        try:
            write(tmp, frames, fps)
            os.replace(tmp, final)
        except OSError as e:
            tmp.unlink(missing_ok=True)
            if kind == "gif":
                raise
            log.warning("batch %s: no %s animation: %s", batch_id, kind, e)


def _wedge_layout(batch: BatchRecord, spec: dict[str, Any], by_index: dict[int | None, JobRecord],
                  ) -> tuple[list[tuple[str, np.ndarray]], int, str] | None:
    combos, axes = spec.get("combinations"), spec.get("wedge")
    if not isinstance(combos, list) or not combos or not isinstance(axes, list) or not axes:
        return None
    size = _size(spec.get("job"))
    max_pixels = cell_pixels(len(combos))
    cells = []
    for i, combo in enumerate(combos):
        job = by_index.get(i)
        label = str(combo.get("label", f"#{i}")).replace(" ", "\n") + _status_line(job)
        cells.append((label, _cell(job, size, max_pixels)))
    cols = max(1, len(axes[-1].get("values", [])) if isinstance(axes[-1], dict) else 1)
    title = f"batch {batch.id[:8]}: " + " x ".join(
        f"{a.get('path')} ({len(a.get('values', []))})" for a in axes if isinstance(a, dict))
    return cells, cols, title


def _turntable_title(tt: dict[str, Any]) -> str:
    """Short, so that it fits above a grid of two small cells: 'turntable 360 deg camera'."""
    orbit = tt.get("orbit") or "camera"
    what = f"light {tt.get('light') or 0}" if orbit == "light" else str(orbit)
    axis = tt.get("axis", "up")
    return f"turntable {tt.get('degrees', 360.0):g} deg {what}" + (f" about {axis}" if axis != "up" else "")


def current_sheet(store: Store, batch_id: str) -> Path | None:
    """The batch's recorded contact sheet, when it has one and its file exists (it is current: a retry of one of
    the batch's jobs unrecords it)."""
    batch = store.get_batch(batch_id)
    return Path(batch.contact_sheet) if batch.contact_sheet and Path(batch.contact_sheet).is_file() else None


def _batch_lock(batch_id: str) -> _BatchLock:
    with _locks_lock:
        held = _locks.get(batch_id)
        if held is None:
            held = _locks[batch_id] = _BatchLock()
        return held


def write_contact_sheet(store: Store, settings: Settings, batch_id: str) -> Path | None:
    """The batch's contact sheet (for a turntable after its animations), written and recorded when every job has
    ended (None while some have not, or when the batch spec is not one this module lays out). One at a time per
    batch; a current sheet is not made again."""
    held = _batch_lock(batch_id)   # a strong reference while this call uses it
    with held.lock:
        return current_sheet(store, batch_id) or _write_contact_sheet(store, settings, batch_id)


def _write_contact_sheet(store: Store, settings: Settings, batch_id: str) -> Path | None:
    batch = store.get_batch(batch_id)
    spec = batch.spec if isinstance(batch.spec, dict) else {}
    combos = spec.get("combinations")
    tt = spec.get("turntable")
    if batch.kind not in ("wedge", "turntable") or not isinstance(combos, list) or not combos:
        return None
    if batch.kind == "turntable" and not isinstance(tt, dict):
        return None
    jobs = batch_jobs(store, batch_id)
    if len(jobs) < len(combos) or any(j.status not in FINAL_STATES for j in jobs):
        return None
    by_index = {combination_index(j): j for j in jobs}
    folder = batch_dir(settings, batch_id)
    if batch.kind == "wedge":
        layout = _wedge_layout(batch, spec, by_index)
        if layout is None:
            return None
        cells, cols, title = layout
        frames: list[np.ndarray] = []
    else:
        size = _size(spec.get("job"))
        n = len(combos)
        sheet_pixels = cell_pixels(n)
        anim_pixels = min(ANIMATION_FRAME_PIXELS, ANIMATION_PIXELS // n)
        cells, frames = [], []
        for i, combo in enumerate(combos):
            job = by_index.get(i)
            angle = combo.get("angle", 0.0)
            label = frame_label(i, angle if isinstance(angle, int | float) else 0.0, "\n") + _status_line(job)
            img = _image(job, size, max(sheet_pixels, anim_pixels))
            cells.append((label, thumbnail(img, sheet_pixels)))
            frames.append(thumbnail(img, anim_pixels))
        cols = max(1, math.ceil(math.sqrt(n)))
        title = _turntable_title(tt)
    folder.mkdir(parents=True, exist_ok=True)
    final = folder / "contact_sheet.png"
    if frames:
        _write_animations(folder, frames, int(tt.get("fps", 24)), batch_id)
    tmp = _staged(folder, "contact_sheet.png")
    contact_sheet(cells, cols, tmp, title=title)
    os.replace(tmp, final)
    store.set_contact_sheet(batch_id, str(final))
    log.info("batch %s: contact sheet %s (%d cells)%s", batch_id, final, len(cells),
             f", animation of {len(frames)} frames" if frames else "")
    return final


def animation_path(settings: Settings, batch_id: str, kind: str = "gif") -> Path:
    return batch_dir(settings, batch_id) / ANIMATIONS[kind]


def current_animation(store: Store, settings: Settings, batch_id: str, kind: str = "gif") -> Path | None:
    """A turntable batch's animation (``kind`` "gif" or "webp"), made with its current contact sheet; None for
    other batches, before the sheet is made, or when the kind could not be written (no WebP support)."""
    batch = store.get_batch(batch_id)
    if batch.kind != "turntable" or current_sheet(store, batch_id) is None:
        return None
    path = animation_path(settings, batch_id, kind)
    return path if path.is_file() else None


class SheetBuilder:
    """Makes batch sheets in the background, for the API: ``request(batch_id)`` returns at once; one thread makes
    the batches asked for, each once however often it was asked (a batch already waiting is not queued twice),
    and only when every job of the batch has ended and it has no current sheet. ``close()`` stops it."""

    def __init__(self, store: Store, settings: Settings):
        self.store, self.settings = store, settings
        self._cond = threading.Condition()
        self._pending: dict[str, None] = {}      # ordered, unique
        self._closed = False
        self._thread: threading.Thread | None = None

    def request(self, batch_id: str) -> None:
        with self._cond:
            if self._closed or batch_id in self._pending:
                return
            self._pending[batch_id] = None
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="batch-sheets", daemon=True)
                self._thread.start()
            self._cond.notify()

    @property
    def pending(self) -> int:
        with self._cond:
            return len(self._pending)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._pending and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                batch_id = next(iter(self._pending))
            try:
                write_contact_sheet(self.store, self.settings, batch_id)
            except Exception:   # NotFound (deleted meanwhile), an unwritable folder: logged, the next one goes on
                log.exception("batch %s: the contact sheet could not be made", batch_id)
            finally:
                with self._cond:
                    self._pending.pop(batch_id, None)

    def close(self, timeout_s: float = 10.0) -> None:
        with self._cond:
            self._closed = True
            self._pending.clear()
            self._cond.notify_all()
            thread = self._thread
        if thread is not None:
            thread.join(timeout_s)
