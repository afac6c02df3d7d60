"""The durable job store of the render service: jobs, batches, assets and workers in SQL (SQLAlchemy 2,
Alembic migrations). SQLite in WAL mode by default, PostgreSQL by URL.

    store = open_store("sqlite:///var/lib/hairlook/jobs.db")     # or "postgresql://user:pw@host/db"
    job, created = store.submit(document, priority=5, idempotency_key=key)
    job = store.claim("worker-1", {"gpu", "native_lss"}, lease_s=60)      # None: nothing to do
    while rendering:
        hb = store.heartbeat(job.id, "worker-1", lease_s=60, progress=p)
        if not hb: abandon the output (the lease is lost)
        if hb.cancel_requested: stop; store.canceled(job.id, "worker-1")
    store.succeed(job.id, "worker-1", result_dir, timings, device)   # False: lost the lease, discard output
    store.requeue_expired()                                          # the reaper, every few seconds

Layout: status.py (JobStatus and THE transition table), models.py (tables), migrations/ (Alembic, run by
migrate.upgrade), jobs.py (every job state change, each one guarded SQL statement), catalog.py (batches,
assets, workers), benchmarks.py (benchmark runs of the performance dashboard, job time budgets), records.py
(the frozen dataclasses handed out), cursor.py (pagination), db.py (engines, open_store), errors.py (what the
API maps to 404 / 409 / 400).

Choices:
* attempts count claims: claim does attempts += 1, so a killed worker's attempt is counted without any report;
  a lost lease or a transient failure requeues only while attempts < max_attempts.
* retry (failed | canceled -> queued) resets attempts to 0: a client's retry gets the full max_attempts again
  (keeping them would fail an exhausted job on its first transient error). The previous error is cleared.
* cancel of a running job sets cancel_requested; the worker sees it on heartbeat and acknowledges with
  canceled(); if it dies first, requeue_expired makes the job canceled, not queued.
* an Idempotency-Key is global and must come with the same submission (document, priority, tags, requires,
  time_limit_s, max_attempts, batch_id); anything else raises IdempotencyConflict. Callers that serve several
  clients namespace the key (e.g. "<client>:<key>").
* listing is newest first by (created_at, id); the cursor is that position, opaque (cursor.py).
* deleting (the retention policy, hairlook.worker.retention) is guarded in SQL like every change: delete_jobs
  takes only jobs in a final state (never a queued or running one; their idempotency keys go with them),
  delete_batch only a batch no job belongs to, delete_asset only an asset no job's document or batch's spec names.
* times come from the store's clock (system UTC by default, injectable): the hosts sharing a store need NTP
  and leases far longer than their clock skew.

Imports nothing of hairlook above schema / config / errors (pyproject's import-linter layers).
"""

from hairlook.store.benchmarks import BenchRunRecord, HistoryPoint, JobBudgetRecord
from hairlook.store.catalog import content_id
from hairlook.store.db import create_store_engine, open_store
from hairlook.store.errors import (
    IdempotencyConflict,
    InvalidArgument,
    InvalidCursor,
    InvalidTransition,
    NotFound,
    StoreError,
)
from hairlook.store.jobs import LEASE_LOST_ERROR, LEASE_LOST_KIND
from hairlook.store.models import BATCH_KINDS
from hairlook.store.records import AssetRecord, BatchRecord, FinishedJob, Heartbeat, JobRecord, WorkerRecord
from hairlook.store.status import FINAL_STATES, RETRYABLE, TRANSITIONS, JobStatus, check_transition
from hairlook.store.store import Store

__all__ = [
    "BATCH_KINDS", "FINAL_STATES", "LEASE_LOST_ERROR", "LEASE_LOST_KIND", "RETRYABLE", "TRANSITIONS",
    "AssetRecord", "BatchRecord", "BenchRunRecord", "FinishedJob", "Heartbeat", "HistoryPoint", "IdempotencyConflict",
    "InvalidArgument", "InvalidCursor", "InvalidTransition", "JobBudgetRecord", "JobRecord", "JobStatus", "NotFound", "Store",
    "StoreError", "WorkerRecord", "check_transition", "content_id", "create_store_engine", "open_store",
]
