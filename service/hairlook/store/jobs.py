"""The job queue: submission, claiming, leases, outcomes, cancel, retry, listing.

Every status change is ONE guarded SQL statement: ``UPDATE jobs SET status = <new>, ... WHERE id = :id AND
status = <old> [AND lease_owner = :worker]`` (a compare-and-set), and its (old, new) pair is checked against
hairlook.store.status.TRANSITIONS first. Whoever loses a race matches no row and is told so (False / None /
a re-read); nothing is read, decided in Python and written back unguarded, so concurrent workers and API calls
cannot lose or duplicate a job, on SQLite (one writer at a time) and PostgreSQL (row locks, READ COMMITTED)
alike.

Attempts: ``claim`` counts the attempt (attempts += 1) before the render starts, so a worker that dies has used
its attempt without having to report anything. A queued job always has attempts < max_attempts.

Results: only the lease owner's ``succeed`` publishes ``result_dir``, once (running -> succeeded). A worker
whose lease was lost (requeued after it stopped heartbeating) gets False from ``succeed`` and must discard its
output, so a retried or redelivered job never leaves two results.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Iterable, Mapping
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import (
    and_,
    bindparam,
    case,
    cast,
    delete,
    exists,
    func,
    insert,
    literal,
    null,
    or_,
    select,
    update,
)
from sqlalchemy.dialects.postgresql import JSONB
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError
from sqlalchemy.sql import ColumnElement

from hairlook.store.checks import (
    MAX_PAGE,
    canonical,
    ids_arg,
    int_arg,
    json_value,
    page_size,
    progress_arg,
    reuse_key_arg,
    seconds_arg,
    status_arg,
    tags_arg,
    text_arg,
    time_arg,
)
from hairlook.store.columns import bound_time
from hairlook.store.cursor import encode_cursor, keyset_after
from hairlook.store.errors import (
    IdempotencyConflict,
    InvalidArgument,
    InvalidTransition,
    NotFound,
    StoreError,
)
from hairlook.store.models import BATCHES, JOBS, WORKERS
from hairlook.store.records import FinishedJob, Heartbeat, JobRecord
from hairlook.store.status import FINAL_STATES, JobStatus, check_transition, retry_message

S = JobStatus
C = JOBS.c

MAX_KEY_CHARS = 255
MAX_PRIORITY = 1_000_000_000          # within a 32-bit INTEGER column
MAX_ATTEMPTS = 1000
MAX_ERROR_CHARS = 65536
LEASE_LOST_ERROR = "worker lost: lease expired"
LEASE_LOST_KIND = "lease_expired"
_RACE_RETRIES = 16   # re-reads when a guarded update lost a race (each loss means the job moved on)

# The fields a repeated Idempotency-Key must agree on.
_SUBMISSION_FIELDS = ("document", "priority", "tags", "requires", "time_limit_s", "max_attempts", "batch_id")

# Read statements built once (a route's reads then skip building and cache-keying a statement per call)
_JOB_BY_ID = select(JOBS).where(JOBS.c.id == bindparam("job_id"))


class JobOps:
    """Job methods of hairlook.store.Store (which supplies ``_engine`` and ``_clock``)."""

    _engine: Engine
    _clock: Callable[[], datetime]

    # ---------------------------------------------------------------------------------------------- helpers

    def _now(self) -> datetime:
        now = self._clock()
        if now.tzinfo is None:
            raise ValueError("the store's clock must return timezone-aware datetimes")
        return now

    def _write_one(self, stmt) -> Any | None:
        """Execute one guarded UPDATE ... RETURNING in its own transaction: the row, or None (guard failed)."""
        with self._engine.begin() as conn:
            return conn.execute(stmt).mappings().first()

    def _transition(self, job_id: str, old: JobStatus, new: JobStatus, *, owner: str | None = None,
                    **values) -> JobRecord | None:
        """The compare-and-set: ``old -> new`` if the job is still ``old`` (and leased by ``owner``)."""
        check_transition(old, new, job_id=job_id)
        guard = [C.id == job_id, C.status == old]
        if owner is not None:
            guard.append(C.lease_owner == owner)
        row = self._write_one(update(JOBS).where(*guard).values(status=new.value, **values).returning(*C))
        return None if row is None else JobRecord.from_row(row)

    @staticmethod
    def _outcome(branches: list[tuple[ColumnElement, JobStatus]], default: JobStatus,
                 value: Callable[[JobStatus], Any]) -> Any:
        """A CASE over the row's own columns choosing one value per possible outcome (status, error, ...)."""
        if not branches:
            return value(default)
        return case(*[(cond, value(st)) for cond, st in branches], else_=value(default))

    def _get_row(self, job_id: str):
        with self._engine.connect() as conn:
            return conn.execute(_JOB_BY_ID, {"job_id": job_id}).mappings().first()

    # --------------------------------------------------------------------------------------------- submit

    def submit(self, document: Mapping[str, Any], *, priority: int = 0, tags: Iterable[str] = (),
               requires: str | None = None, time_limit_s: float | None = None, max_attempts: int = 3,
               batch_id: str | None = None, idempotency_key: str | None = None,
               client: str | None = None) -> tuple[JobRecord, bool]:
        """Queue a job. Returns (record, created). With ``idempotency_key``, a repeated submission returns the
        first job and created=False; the same key with a different submission (document or any option)
        raises IdempotencyConflict. The document is stored as given (strict JSON; not validated here)."""
        if not isinstance(document, Mapping):
            raise InvalidArgument(f"document must be a JSON object (a mapping), got {type(document).__name__}")
        fields = {
            "document": json_value("document", dict(document)),
            "priority": int_arg("priority", priority, -MAX_PRIORITY, MAX_PRIORITY),
            "tags": tags_arg(tags),
            "requires": text_arg("requires", requires, limit=64, optional=True),
            "time_limit_s": seconds_arg("time_limit_s", time_limit_s, optional=True),
            "max_attempts": int_arg("max_attempts", max_attempts, 1, MAX_ATTEMPTS),
            "batch_id": text_arg("batch_id", batch_id, optional=True),
        }
        client = text_arg("client", client, limit=64, optional=True)
        key = text_arg("idempotency_key", idempotency_key, limit=MAX_KEY_CHARS, optional=True)
        if key is not None:
            first = self.find_by_idempotency_key(key)
            if first is not None:
                return self._same_submission(key, first, fields), False
        row = {
            **fields,
            "id": uuid.uuid4().hex,
            "status": S.queued,
            "idempotency_key": key,
            "attempts": 0,
            "progress": 0.0,
            "created_at": self._now(),
            "cancel_requested": False,
            "client": client,
        }
        try:
            with self._engine.begin() as conn:
                stored = conn.execute(insert(JOBS).values(row).returning(*C)).mappings().one()
        except IntegrityError:
            if key is not None:
                first = self.find_by_idempotency_key(key)   # a concurrent submission with the key won
                if first is not None:
                    return self._same_submission(key, first, fields), False
            if batch_id is not None:
                with self._engine.connect() as conn:
                    if conn.execute(select(BATCHES.c.id).where(BATCHES.c.id == batch_id)).first() is None:
                        raise NotFound("batch", batch_id) from None
            raise
        return JobRecord.from_row(stored), True

    @staticmethod
    def _same_submission(key: str, first: JobRecord, fields: dict[str, Any]) -> JobRecord:
        stored = {"document": first.document, "priority": first.priority, "tags": list(first.tags),
                  "requires": first.requires, "time_limit_s": first.time_limit_s,
                  "max_attempts": first.max_attempts, "batch_id": first.batch_id}
        differs = [f for f in _SUBMISSION_FIELDS if canonical(stored[f]) != canonical(fields[f])]
        if differs:
            raise IdempotencyConflict(key, first.id, differs)
        return first

    def find_by_idempotency_key(self, key: str) -> JobRecord | None:
        with self._engine.connect() as conn:
            row = conn.execute(select(JOBS).where(C.idempotency_key == key)).mappings().first()
        return None if row is None else JobRecord.from_row(row)

    # -------------------------------------------------------------------------------------- worker side

    def claim(self, worker_id: str, capabilities: Iterable[str], lease_s: float,
              prefer_batches: Iterable[str] = ()) -> JobRecord | None:
        """Take the next queued job this worker can run: highest priority, then (affinity) a job of one of
        ``prefer_batches`` (the batches whose geometry this worker's renderer holds), then oldest (then id). A job
        whose ``requires`` is not among ``capabilities`` is never given to this worker. The job becomes running,
        leased to ``worker_id`` for ``lease_s`` seconds, attempts += 1, started_at = now. None: nothing to do."""
        text_arg("worker_id", worker_id)
        prefer = sorted({text_arg("batch", b, limit=64) for b in prefer_batches})
        lease = seconds_arg("lease_s", lease_s)
        caps = sorted({text_arg("capability", c, limit=64) for c in capabilities})
        check_transition(S.queued, S.running)
        routable = C.requires.is_(None) if not caps else or_(C.requires.is_(None), C.requires.in_(caps))
        claimable = and_(C.status == S.queued, routable)
        for _ in range(_RACE_RETRIES):
            now = self._now()
            # PostgreSQL: FOR UPDATE SKIP LOCKED lets concurrent claimers pick different rows; SQLite ignores
            # it (its writers are serialised, the statement is atomic). The outer status guard is the CAS.
            affinity = (case((C.batch_id.in_(prefer), 0), else_=1),) if prefer else ()
            pick = (select(C.id).where(claimable)
                    .order_by(C.priority.desc(), *affinity, C.created_at.asc(), C.id.asc())
                    .limit(1).with_for_update(skip_locked=True).scalar_subquery())
            stmt = (update(JOBS).where(C.id == pick, C.status == S.queued)
                    .values(status=S.running.value, attempts=C.attempts + 1, lease_owner=worker_id,
                            lease_expires_at=now + timedelta(seconds=lease), heartbeat_at=now, started_at=now,
                            finished_at=None, worker=worker_id, device=None, progress=0.0)
                    .returning(*C))
            row = self._write_one(stmt)
            if row is not None:
                return JobRecord.from_row(row)
            with self._engine.connect() as conn:   # lost every candidate to other claimers, or none left?
                if not conn.execute(select(exists().where(claimable))).scalar():
                    return None
        return None

    def claim_job(self, job_id: str, worker_id: str, capabilities: Iterable[str],
                  lease_s: float) -> JobRecord | None:
        """Take one named job (a distributed worker's message names it): queued -> running as ``claim`` does,
        if the job is still queued and its ``requires`` is among ``capabilities``. None: it is not (already
        taken, ended, canceled, or needs another capability): the message is stale and must be dropped."""
        text_arg("job_id", job_id, limit=64)
        text_arg("worker_id", worker_id)
        lease = seconds_arg("lease_s", lease_s)
        caps = sorted({text_arg("capability", c, limit=64) for c in capabilities})
        check_transition(S.queued, S.running)
        routable = C.requires.is_(None) if not caps else or_(C.requires.is_(None), C.requires.in_(caps))
        now = self._now()
        stmt = (update(JOBS).where(C.id == job_id, C.status == S.queued, routable)
                .values(status=S.running.value, attempts=C.attempts + 1, lease_owner=worker_id,
                        lease_expires_at=now + timedelta(seconds=lease), heartbeat_at=now, started_at=now,
                        finished_at=None, worker=worker_id, device=None, progress=0.0)
                .returning(*C))
        row = self._write_one(stmt)
        return None if row is None else JobRecord.from_row(row)

    def undispatched(self, stale_before: datetime, limit: int = 500) -> list[JobRecord]:
        """Queued jobs the distributed queue has no message for: never sent since they were (re)queued, or
        sent before ``stale_before`` (the message may be lost, e.g. a broker restarted without persistence).
        Highest priority, then oldest, first."""
        limit = page_size(limit)
        stmt = (select(JOBS)
                .where(C.status == S.queued,
                       or_(C.dispatched_at.is_(None), C.dispatched_at < bound_time(stale_before)))
                .order_by(C.priority.desc(), C.created_at.asc(), C.id.asc()).limit(limit))
        with self._engine.connect() as conn:
            return [JobRecord.from_row(r) for r in conn.execute(stmt).mappings().all()]

    def mark_dispatched(self, job_id: str) -> bool:
        """The queued job's message was sent now. False: it is no longer queued (nothing changed)."""
        stmt = (update(JOBS).where(C.id == job_id, C.status == S.queued)
                .values(dispatched_at=self._now()).returning(C.id))
        return self._write_one(stmt) is not None

    def heartbeat(self, job_id: str, worker_id: str, lease_s: float,
                  progress: float | None = None) -> Heartbeat:
        """Renew the lease for ``lease_s`` seconds from now (and record progress in [0, 1]). The answer is
        falsy when the lease is lost (the worker must stop and publish nothing); ``.cancel_requested`` tells
        the holder to stop and report ``canceled``."""
        lease = seconds_arg("lease_s", lease_s)
        now = self._now()
        values: dict[str, Any] = {"lease_expires_at": now + timedelta(seconds=lease), "heartbeat_at": now}
        if progress is not None:
            values["progress"] = progress_arg(progress)
        stmt = (update(JOBS).where(C.id == job_id, C.status == S.running, C.lease_owner == worker_id)
                .values(**values).returning(C.cancel_requested))
        row = self._write_one(stmt)
        if row is None:
            return Heartbeat(held=False)
        return Heartbeat(held=True, cancel_requested=bool(row["cancel_requested"]))

    def succeed(self, job_id: str, worker_id: str, result_dir: str, timings: Mapping[str, Any] | None = None,
                device: str | None = None, *, reuse_key: str | None = None,
                reused_from: str | None = None) -> bool:
        """running -> succeeded, publishing ``result_dir`` (the job's one output folder). ``reuse_key``: what
        the result was made of (hairlook.worker.reuse; a later job with the same key may be answered from it);
        ``reused_from``: the job whose result this one is (nothing was rendered). False: the worker no longer
        holds the lease (its result must be discarded); nothing changed."""
        text_arg("result_dir", result_dir, limit=4096)
        now = self._now()
        rec = self._transition(
            job_id, S.running, S.succeeded, owner=worker_id,
            result_dir=result_dir, timings=None if timings is None else json_value("timings", dict(timings)),
            device=text_arg("device", device, optional=True), progress=1.0, finished_at=now,
            lease_owner=None, lease_expires_at=None, error=None, error_kind=None,
            reuse_key=reuse_key_arg(reuse_key), reused_from=text_arg("reused_from", reused_from, limit=32,
                                                                      optional=True))
        return rec is not None

    def find_reusable(self, reuse_key: str, exclude: str | None = None) -> JobRecord | None:
        """The latest succeeded job that rendered (was not itself reused) a result with ``reuse_key``, other
        than ``exclude``; None when there is none."""
        key = reuse_key_arg(reuse_key)
        where = [C.reuse_key == key, C.status == S.succeeded, C.reused_from.is_(None), C.result_dir.is_not(None)]
        if exclude is not None:
            where.append(C.id != exclude)
        stmt = select(JOBS).where(*where).order_by(C.finished_at.desc(), C.id.desc()).limit(1)
        with self._engine.connect() as conn:
            row = conn.execute(stmt).mappings().first()
        return None if row is None else JobRecord.from_row(row)

    def fail(self, job_id: str, worker_id: str, error: str, kind: str, transient: bool) -> JobStatus | None:
        """Report a failed attempt. Transient with attempts left: back to queued (another worker may take it);
        transient after a cancel request: canceled; otherwise failed. Returns the new status, or None when the
        worker no longer holds the lease (nothing changed)."""
        if not isinstance(error, str):
            raise InvalidArgument(f"error must be a string, got {type(error).__name__}")
        if len(error) > MAX_ERROR_CHARS:   # a renderer's whole stderr must not bloat the table
            error = error[:MAX_ERROR_CHARS - 20] + " ... [truncated]"
        kind = text_arg("kind", kind, limit=64)
        now = self._now()
        if transient:
            branches = [(C.cancel_requested.is_(True), S.canceled), (C.attempts < C.max_attempts, S.queued)]
        else:
            branches = []
        for target in {S.failed, *(st for _, st in branches)}:
            check_transition(S.running, target, job_id=job_id)
        outcome = self._outcome
        stmt = (update(JOBS)
                .where(C.id == job_id, C.status == S.running, C.lease_owner == worker_id)
                .values(status=outcome(branches, S.failed, lambda st: literal(st.value)),
                        error=outcome(branches, S.failed,
                                      lambda st: null() if st is S.canceled else literal(error)),
                        error_kind=outcome(branches, S.failed,
                                           lambda st: null() if st is S.canceled else literal(kind)),
                        lease_owner=None, lease_expires_at=None,
                        dispatched_at=None,
                        finished_at=outcome(branches, S.failed,
                                            lambda st: null() if st is S.queued else bound_time(now)),
                        started_at=outcome(branches, S.failed,
                                           lambda st: null() if st is S.queued else C.started_at))
                .returning(C.status))
        row = self._write_one(stmt)
        return None if row is None else JobStatus(row["status"])

    def canceled(self, job_id: str, worker_id: str) -> bool:
        """The lease owner acknowledges a cancel (it stopped rendering): running -> canceled. False: the lease
        is not held; nothing changed."""
        now = self._now()
        rec = self._transition(job_id, S.running, S.canceled, owner=worker_id, finished_at=now,
                               lease_owner=None, lease_expires_at=None, error=None, error_kind=None)
        return rec is not None

    def requeue_expired(self, now: datetime | None = None) -> list[str]:
        """Running jobs whose lease expired before ``now`` (default: the clock) lose their worker: back to
        queued with the attempt counted, or failed "worker lost: lease expired" when no attempt is left, or
        canceled when a cancel was requested. Returns the ids changed (oldest lease first). Each job is one
        guarded statement, so a worker heartbeating at the same moment either renews in time or loses it."""
        now = self._now() if now is None else now
        if now.tzinfo is None:
            raise ValueError("requeue_expired: now must be timezone-aware")
        with self._engine.connect() as conn:
            expired = conn.execute(
                select(C.id, C.lease_owner)
                .where(C.status == S.running, C.lease_expires_at < bound_time(now))
                .order_by(C.lease_expires_at, C.id)).all()
        branches = [(C.cancel_requested.is_(True), S.canceled), (C.attempts < C.max_attempts, S.queued)]
        for target in (S.canceled, S.queued, S.failed):
            check_transition(S.running, target)
        outcome = self._outcome
        changed: list[str] = []
        for job_id, owner in expired:
            owner_guard = C.lease_owner.is_(None) if owner is None else C.lease_owner == owner
            stmt = (update(JOBS)
                    .where(C.id == job_id, C.status == S.running, owner_guard,
                           C.lease_expires_at < bound_time(now))
                    .values(status=outcome(branches, S.failed, lambda st: literal(st.value)),
                            error=outcome(branches, S.failed,
                                          lambda st: null() if st is S.canceled else literal(LEASE_LOST_ERROR)),
                            error_kind=outcome(branches, S.failed,
                                               lambda st: null() if st is S.canceled
                                               else literal(LEASE_LOST_KIND)),
                            finished_at=outcome(branches, S.failed,
                                                lambda st: null() if st is S.queued else bound_time(now)),
                            started_at=outcome(branches, S.failed,
                                               lambda st: null() if st is S.queued else C.started_at),
                            progress=outcome(branches, S.failed,
                                             lambda st: literal(0.0) if st is S.queued else C.progress),
                            lease_owner=None, lease_expires_at=None, dispatched_at=None)
                    .returning(C.id))
            if self._write_one(stmt) is not None:
                changed.append(job_id)
        return changed

    # ---------------------------------------------------------------------------------------- client side

    def request_cancel(self, job_id: str) -> JobRecord:
        """Cancel a job. queued -> canceled at once; running -> cancel_requested (the worker sees it on its
        next heartbeat and reports ``canceled``; if its lease expires first the job becomes canceled). Already
        canceled, or running with a cancel requested: no change. Succeeded / failed: InvalidTransition.
        Returns the job as it is afterwards."""
        for _ in range(_RACE_RETRIES):
            rec = self.get(job_id)
            if rec.status is S.queued:
                done = self._transition(job_id, S.queued, S.canceled, finished_at=self._now(),
                                        error=None, error_kind=None)
                if done is not None:
                    return done
            elif rec.status is S.running:
                if rec.cancel_requested:
                    return rec
                row = self._write_one(update(JOBS)
                                      .where(C.id == job_id, C.status == S.running,
                                             C.cancel_requested.is_(False))
                                      .values(cancel_requested=True).returning(*C))
                if row is not None:
                    return JobRecord.from_row(row)
            elif rec.status is S.canceled:
                return rec
            else:
                check_transition(rec.status, S.canceled, job_id=job_id)  # raises: succeeded / failed are final
        raise StoreError(f"job {job_id}: status kept changing while canceling; try again")

    def retry(self, job_id: str) -> JobRecord:
        """failed | canceled -> queued with attempts reset to 0 (the job gets its full max_attempts again);
        error, progress, lease, start and finish times are cleared; its batch's contact sheet, made when the
        batch had ended, is no longer recorded (it is made again when the batch ends again). Other statuses:
        InvalidTransition."""
        for _ in range(_RACE_RETRIES):
            rec = self.get(job_id)
            if rec.status not in (S.failed, S.canceled):
                check_transition(rec.status, S.queued, job_id=job_id)   # queued -> queued, succeeded: refused
                raise InvalidTransition(rec.status, S.queued, retry_message(rec.status), job_id=job_id)
            done = self._transition(job_id, rec.status, S.queued,
                                    attempts=0, error=None, error_kind=None, progress=0.0, started_at=None,
                                    finished_at=None, lease_owner=None, lease_expires_at=None,
                                    cancel_requested=False, result_dir=None, timings=None,
                                    dispatched_at=None, reuse_key=None, reused_from=None)
            if done is not None:
                if done.batch_id is not None:
                    with self._engine.begin() as conn:
                        conn.execute(update(BATCHES).where(BATCHES.c.id == done.batch_id).values(contact_sheet=None))
                return done
        raise StoreError(f"job {job_id}: status kept changing while retrying; try again")

    # ----------------------------------------------------------------------------------------- retention

    @staticmethod
    def _deletable(before: datetime | None) -> list[ColumnElement]:
        """The jobs retention may delete: in a final state (a queued or running job never), finished before
        ``before`` when given."""
        where = [C.status.in_(sorted(s.value for s in FINAL_STATES)), C.finished_at.is_not(None)]
        if before is not None:
            where.append(C.finished_at < bound_time(before))
        return where

    def finished_jobs(self, before: datetime | None = None, *, limit: int = 500,
                      after: tuple[datetime, str] | None = None) -> list[FinishedJob]:
        """Jobs in a final state (succeeded, failed, canceled), oldest finished first (finished_at, then id),
        at most ``limit``: those finished before ``before`` when given; ``after``: the (finished_at, id) of the
        last job of the previous page, for the next one."""
        before = time_arg("before", before, optional=True)
        limit = page_size(limit)
        where = self._deletable(before)
        if after is not None:
            if not isinstance(after, tuple) or len(after) != 2:
                raise InvalidArgument(f"after must be a (finished_at, id) pair, got {after!r}")
            at = time_arg("after[0]", after[0])
            ident = text_arg("after[1]", after[1], limit=64)
            where.append(or_(C.finished_at > bound_time(at), and_(C.finished_at == bound_time(at), C.id > ident)))
        stmt = (select(C.id, C.status, C.batch_id, C.result_dir, C.finished_at).where(*where)
                .order_by(C.finished_at.asc(), C.id.asc()).limit(limit))
        with self._engine.connect() as conn:
            return [FinishedJob.from_row(r) for r in conn.execute(stmt).mappings().all()]

    def delete_jobs(self, job_ids: Iterable[str], *, finished_before: datetime | None = None) -> list[FinishedJob]:
        """Delete those of ``job_ids`` (at most MAX_PAGE) that are in a final state, and finished before
        ``finished_before`` when given, in one transaction; a queued or running job is never deleted (nor is an
        id that is not there: both are skipped), so a job retried meanwhile stays. A deleted job is gone with
        all it owns: its Idempotency-Key (a later submission with that key is a new job), its time budget
        (job_budgets, ON DELETE CASCADE), a worker's stale current_job (set to None). Returns the deleted
        jobs, oldest finished first: their files (result_dir, the outputs) are the caller's to remove, after
        this."""
        ids = ids_arg("job_ids", job_ids)
        before = time_arg("finished_before", finished_before, optional=True)
        if not ids:
            return []
        where = [C.id.in_(ids), *self._deletable(before)]
        with self._engine.begin() as conn:
            # first a write (SQLite: the write lock, before anything is read), then no worker row names a job
            # about to go (workers.current_job is a foreign key)
            conn.execute(update(WORKERS).where(WORKERS.c.current_job.in_(select(C.id).where(*where)))
                         .values(current_job=None))
            rows = conn.execute(delete(JOBS).where(*where)
                                .returning(C.id, C.status, C.batch_id, C.result_dir, C.finished_at)).mappings().all()
        return sorted((FinishedJob.from_row(r) for r in rows), key=lambda j: (j.finished_at, j.id))

    # ------------------------------------------------------------------------------------------- reading

    def get(self, job_id: str) -> JobRecord:
        """The job, or NotFound."""
        row = self._get_row(job_id)
        if row is None:
            raise NotFound("job", job_id)
        return JobRecord.from_row(row)

    def get_many(self, job_ids: Iterable[str]) -> dict[str, JobRecord]:
        """The jobs of ``job_ids`` that exist, by id, in one query (at most MAX_PAGE ids per call)."""
        ids = list(dict.fromkeys(job_ids))
        if len(ids) > MAX_PAGE:
            raise InvalidArgument(f"get_many: at most {MAX_PAGE} ids per call, got {len(ids)}")
        if not ids:
            return {}
        with self._engine.connect() as conn:
            rows = conn.execute(select(JOBS).where(C.id.in_(ids))).mappings().all()
        return {row["id"]: JobRecord.from_row(row) for row in rows}

    def list_jobs(self, status: JobStatus | str | None = None, tag: str | None = None,
                  batch_id: str | None = None, limit: int = 50, cursor: str | None = None,
                  documents: bool = True) -> tuple[list[JobRecord], str | None]:
        """A page of jobs, newest first (created_at DESC, id DESC), optionally one status / tag / batch.
        Returns (records, next_cursor); next_cursor is None on the last page. Pass it back unchanged (with the
        same filters) for the next page: jobs submitted meanwhile are newer than the cursor and never shift
        or repeat the rest. ``documents`` False: the records' ``document`` is None (not read nor decoded: a
        listing that does not show them)."""
        limit = page_size(limit)
        where: list[ColumnElement] = []
        if status is not None:
            where.append(C.status == status_arg(status))
        if tag is not None:
            where.append(self._has_tag(text_arg("tag", tag, limit=128)))
        if batch_id is not None:
            where.append(C.batch_id == batch_id)
        after = keyset_after(C.created_at, C.id, cursor)
        if after is not None:
            where.append(after)
        columns = list(JOBS.c) if documents else [c if c.name != "document" else null().label("document")
                                                  for c in JOBS.c]
        stmt = select(*columns).where(*where).order_by(C.created_at.desc(), C.id.desc()).limit(limit + 1)
        with self._engine.connect() as conn:
            rows = conn.execute(stmt).mappings().all()
        records = [JobRecord.from_row(r) for r in rows[:limit]]
        next_cursor = encode_cursor(records[-1].created_at, records[-1].id) if len(rows) > limit else None
        return records, next_cursor

    def _has_tag(self, tag: str) -> ColumnElement:
        if self._engine.dialect.name == "postgresql":
            return cast(C.tags, JSONB).contains([tag])
        each = func.json_each(C.tags).table_valued("value")
        return exists(select(1).select_from(each).where(each.c.value == tag))

    def queued_of(self, client: str) -> int:
        """How many of ``client``'s jobs are queued."""
        text_arg("client", client, limit=64)
        with self._engine.connect() as conn:
            return int(conn.execute(select(func.count()).select_from(JOBS)
                                    .where(C.client == client, C.status == S.queued)).scalar_one())

    def ping(self) -> None:
        """One round trip to the database (raises what the driver raises when it does not answer)."""
        with self._engine.connect() as conn:
            conn.execute(select(literal(1))).scalar()

    def counts(self) -> dict[JobStatus, int]:
        """How many jobs are in each status (every status present, 0 where none)."""
        with self._engine.connect() as conn:
            rows = conn.execute(select(C.status, func.count()).group_by(C.status)).all()
        out = {s: 0 for s in JobStatus}
        out.update({JobStatus(s): n for s, n in rows})
        return out
