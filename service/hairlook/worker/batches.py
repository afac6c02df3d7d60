"""Batch contact sheets: when every job of a wedge batch has ended, one labelled grid of their renders.

Each job of a batch carries the tag ``wedge:NNN`` (its combination's index in the batch spec's ``combinations``).
``write_contact_sheet`` lays the combinations out as ``hairlook wedge`` does (columns: the last axis, rows: the
product of the others), a succeeded job's cell its tonemapped render.exr, any other job's cell a dark red square
labelled with its status; it writes ``<data_dir>/batches/<id>/contact_sheet.png`` (staged and renamed, so a
reader never sees half a file) and records it in the store. ``BatchSheetHook`` is the worker pool's outcome hook
that does this when a batch's last job ends; the API also calls ``ensure_contact_sheet`` when a client asks, for
jobs that ended without a worker (a queued job canceled).
"""

from __future__ import annotations

import logging
import os
import threading
from pathlib import Path
from typing import Any

import numpy as np

from hairlook.config import Settings
from hairlook.images.contact_sheet import contact_sheet
from hairlook.images.io import read_beauty, tonemap_preview
from hairlook.store import FINAL_STATES, JobRecord, JobStatus, NotFound, Store
from hairlook.tools.wedge import SHEET_PIXELS, thumbnail

log = logging.getLogger("hairlook.worker.batches")

INDEX_TAG = "wedge:"
FAILED_RGB = (110, 24, 24)
_lock = threading.Lock()


def batch_dir(settings: Settings, batch_id: str) -> Path:
    return Path(settings.data_dir) / "batches" / batch_id


def index_tag(i: int) -> str:
    return f"{INDEX_TAG}{i:03d}"


def combination_index(job: JobRecord) -> int | None:
    for t in job.tags:
        if t.startswith(INDEX_TAG) and t[len(INDEX_TAG):].isdigit():
            return int(t[len(INDEX_TAG):])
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


def _cell(job: JobRecord | None, size: tuple[int, int], max_pixels: int) -> np.ndarray:
    if job is not None and job.status is JobStatus.succeeded and job.result_dir:
        exr = Path(job.result_dir) / "render.exr"
        try:
            return thumbnail(tonemap_preview(read_beauty(exr)), max_pixels)
        except Exception as e:   # a missing or unreadable output: marked as failed, the sheet is still written
            log.warning("job %s: cannot read %s for the contact sheet: %s", job.id, exr, e)
    w, h = size
    block = np.empty((h, w, 3), np.uint8)
    block[:] = FAILED_RGB
    return thumbnail(block, max_pixels)


def _size(document: Any) -> tuple[int, int]:
    render = document.get("render", {}) if isinstance(document, dict) else {}
    w, h = render.get("width", 64), render.get("height", 64)
    return (w, h) if isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0 else (64, 64)


def write_contact_sheet(store: Store, settings: Settings, batch_id: str) -> Path | None:
    """The batch's contact sheet, written and recorded when every job has ended (None while some have not, or
    when the batch is not a wedge)."""
    batch = store.get_batch(batch_id)
    spec = batch.spec if isinstance(batch.spec, dict) else {}
    combos = spec.get("combinations")
    axes = spec.get("wedge")
    if batch.kind != "wedge" or not isinstance(combos, list) or not combos or not isinstance(axes, list):
        return None
    jobs = batch_jobs(store, batch_id)
    if len(jobs) < len(combos) or any(j.status not in FINAL_STATES for j in jobs):
        return None
    by_index = {combination_index(j): j for j in jobs}
    size = _size(spec.get("job"))
    max_pixels = SHEET_PIXELS // len(combos)
    cells = []
    for i, combo in enumerate(combos):
        job = by_index.get(i)
        label = str(combo.get("label", f"#{i}")).replace(" ", "\n")
        if job is None or job.status is not JobStatus.succeeded:
            label += f"\n{job.status.value.upper() if job else 'MISSING'}"
        cells.append((label, _cell(job, size, max_pixels)))
    cols = max(1, len(axes[-1].get("values", [])) if isinstance(axes[-1], dict) else 1)
    title = f"batch {batch_id[:8]}: " + " x ".join(
        f"{a.get('path')} ({len(a.get('values', []))})" for a in axes if isinstance(a, dict))
    folder = batch_dir(settings, batch_id)
    folder.mkdir(parents=True, exist_ok=True)
    final = folder / "contact_sheet.png"
    with _lock:
        tmp = folder / f".contact_sheet-{os.getpid()}-{threading.get_ident()}.png"
        contact_sheet(cells, cols, tmp, title=title)
        os.replace(tmp, final)
        store.set_contact_sheet(batch_id, str(final))
    log.info("batch %s: contact sheet %s (%d cells)", batch_id, final, len(cells))
    return final


def ensure_contact_sheet(store: Store, settings: Settings, batch_id: str) -> Path | None:
    """The recorded sheet when it exists, else write_contact_sheet's answer."""
    batch = store.get_batch(batch_id)
    if batch.contact_sheet and Path(batch.contact_sheet).is_file():
        return Path(batch.contact_sheet)
    return write_contact_sheet(store, settings, batch_id)


class BatchSheetHook:
    """The pool's outcome hook: after a batch job's final outcome, the batch's sheet once its last job ended."""

    def __init__(self, store: Store, settings: Settings):
        self.store, self.settings = store, settings

    def __call__(self, job: JobRecord, status: JobStatus | None, seconds: float) -> None:
        if job.batch_id is None or status not in FINAL_STATES:
            return
        try:
            write_contact_sheet(self.store, self.settings, job.batch_id)
        except NotFound:
            return
