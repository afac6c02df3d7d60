"""The worker pool's outcome hook for batches: after a batch job's final outcome, the batch's contact sheet (and a
turntable's animations) once its last job has ended (hairlook.batches.sheets.write_contact_sheet).
"""

from __future__ import annotations

from hairlook.batches.sheets import write_contact_sheet
from hairlook.config import Settings
from hairlook.store import FINAL_STATES, JobRecord, JobStatus, NotFound, Store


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
