"""The store's tables (SQLAlchemy 2 declarative). The migrations (migrations/versions/: 0001_initial.py, then
each later revision) create exactly this schema; tests/store/test_migrations.py compares the two.

The store reads and writes these tables through Core statements (hairlook.store.jobs, catalog); no ORM object
ever leaves the package (callers get hairlook.store.records).
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    CheckConstraint,
    Double,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

from hairlook.store.columns import StatusType, UTCDateTime
from hairlook.store.status import JobStatus

# Deterministic constraint names on every backend (migrations can then name what they alter).
NAMING_CONVENTION = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

BATCH_KINDS = ("wedge", "turntable")

STATUS_VALUES_SQL = ", ".join(f"'{s.value}'" for s in JobStatus)
BATCH_KINDS_SQL = ", ".join(f"'{k}'" for k in BATCH_KINDS)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)


class Batch(Base):
    """A group of jobs made from one spec (a wedge's combinations, a turntable's frames)."""

    __tablename__ = "batches"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)           # uuid4 hex
    kind: Mapped[str] = mapped_column(String(16))                           # BATCH_KINDS
    spec: Mapped[Any] = mapped_column(JSON, nullable=False)                 # the batch request as submitted
    created_at: Mapped[datetime] = mapped_column(UTCDateTime())
    contact_sheet: Mapped[str | None] = mapped_column(Text)                 # the contact sheet's path, once made

    __table_args__ = (
        CheckConstraint(f"kind IN ({BATCH_KINDS_SQL})", name="kind"),
        Index(None, "created_at", "id"),
    )


class Job(Base):
    """One render job: the document as submitted and everything its life adds."""

    __tablename__ = "jobs"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)           # uuid4 hex
    status: Mapped[JobStatus] = mapped_column(StatusType())
    priority: Mapped[int] = mapped_column(Integer)                          # higher is claimed first
    tags: Mapped[list[str]] = mapped_column(JSON, nullable=False)           # list of strings
    batch_id: Mapped[str | None] = mapped_column(String(32), ForeignKey("batches.id"))
    document: Mapped[Any] = mapped_column(JSON, nullable=False)             # the job exactly as submitted
    requires: Mapped[str | None] = mapped_column(String(64))                # capability: native_lss, gpu, ...
    time_limit_s: Mapped[float | None] = mapped_column(Double())
    idempotency_key: Mapped[str | None] = mapped_column(String(255), unique=True)
    attempts: Mapped[int] = mapped_column(Integer)                          # claims so far (each counts)
    max_attempts: Mapped[int] = mapped_column(Integer)
    lease_owner: Mapped[str | None] = mapped_column(String(255))            # worker id holding the lease
    lease_expires_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    heartbeat_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    worker: Mapped[str | None] = mapped_column(String(255))                 # worker of the latest attempt
    device: Mapped[str | None] = mapped_column(String(255))                 # device that rendered the result
    progress: Mapped[float] = mapped_column(Double())                       # 0..1 of the latest attempt
    error: Mapped[str | None] = mapped_column(Text)                         # the latest attempt's error
    error_kind: Mapped[str | None] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime())
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime())      # latest claim
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime())     # reaching a final state
    timings: Mapped[Any | None] = mapped_column(JSON, nullable=True)
    result_dir: Mapped[str | None] = mapped_column(Text)                    # the one published output folder
    cancel_requested: Mapped[bool] = mapped_column(Boolean)
    # the distributed queue: when this queued attempt's message was last sent (None: not yet; reset to None
    # whenever the job goes back to queued, so the dispatcher sends it again)
    dispatched_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    # reuse (hairlook.worker.reuse): the content hash of everything that can change a pixel of the result, set
    # with it; and, on a job answered from an earlier result instead of rendering, the job that rendered it
    reuse_key: Mapped[str | None] = mapped_column(String(64))
    reused_from: Mapped[str | None] = mapped_column(String(32))
    # who submitted it (the API's client namespace), for the quota of queued jobs per client
    client: Mapped[str | None] = mapped_column(String(64))

    __table_args__ = (
        CheckConstraint(f"status IN ({STATUS_VALUES_SQL})", name="status"),
        CheckConstraint("progress >= 0 AND progress <= 1", name="progress"),
        CheckConstraint("attempts >= 0", name="attempts"),
        CheckConstraint("max_attempts >= 1", name="max_attempts"),
        # claim: WHERE status = 'queued' ORDER BY priority DESC, created_at, id
        Index(None, "status", "priority", "created_at"),
        # requeue_expired: WHERE status = 'running' AND lease_expires_at < now
        Index(None, "status", "lease_expires_at"),
        # list_jobs: ORDER BY created_at DESC, id DESC, optionally filtered by status or batch
        Index(None, "created_at", "id"),
        Index(None, "status", "created_at", "id"),
        Index(None, "batch_id", "created_at", "id"),
        # the dispatcher: WHERE status = 'queued' AND (dispatched_at IS NULL OR dispatched_at < :stale)
        Index(None, "status", "dispatched_at"),
        # reuse: WHERE reuse_key = :key AND status = 'succeeded'
        Index(None, "reuse_key", "status"),
        # retention (hairlook.worker.retention): final jobs ORDER BY finished_at, id, optionally finished_at < :t
        Index(None, "finished_at", "id"),
        # the quota of queued jobs per client: WHERE client = :c AND status = 'queued'
        Index("ix_jobs_client_status", "client", "status"),
    )


class Asset(Base):
    """An uploaded input file, named by the SHA-256 of its content (the same bytes are stored once)."""

    __tablename__ = "assets"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)           # sha256 hex of the content
    filename: Mapped[str] = mapped_column(Text)
    kind: Mapped[str] = mapped_column(String(32))                           # hair, obj, usd, envmap ...
    size: Mapped[int] = mapped_column(BigInteger)                           # bytes
    created_at: Mapped[datetime] = mapped_column(UTCDateTime())

    __table_args__ = (
        CheckConstraint("size >= 0", name="size"),
        Index(None, "created_at", "id"),
    )


class Worker(Base):
    """A worker process as it last reported itself."""

    __tablename__ = "workers"

    id: Mapped[str] = mapped_column(String(255), primary_key=True)          # chosen by the worker
    name: Mapped[str] = mapped_column(String(255))
    devices: Mapped[Any] = mapped_column(JSON, nullable=False)              # its devices (list of objects)
    queues: Mapped[Any] = mapped_column(JSON, nullable=False)               # capabilities / queues it serves
    heartbeat_at: Mapped[datetime] = mapped_column(UTCDateTime())
    current_job: Mapped[str | None] = mapped_column(String(32), ForeignKey("jobs.id"))


class BenchRun(Base):
    """One posted benchmark result (BMF JSON of `hairlook bench` / `hairlook trade`): where and when it ran."""

    __tablename__ = "bench_runs"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)           # uuid4 hex
    time: Mapped[datetime] = mapped_column(UTCDateTime())                   # when it was measured
    received_at: Mapped[datetime] = mapped_column(UTCDateTime())            # when the service stored it
    commit: Mapped[str] = mapped_column(String(64))
    branch: Mapped[str] = mapped_column(String(255))
    device: Mapped[str] = mapped_column(String(255))                        # the device's name
    device_class: Mapped[str] = mapped_column(String(64))                   # hairpt's backend: lavapipe, nvidia
    has_table: Mapped[bool] = mapped_column(Boolean)                        # holds table/<mode> benchmarks
    has_trade: Mapped[bool] = mapped_column(Boolean)                        # holds trade/<setting> benchmarks
    settings: Mapped[Any | None] = mapped_column(JSON, nullable=True)       # trade rows: benchmark -> knobs
    meta: Mapped[Any | None] = mapped_column(JSON, nullable=True)           # free-form (scene, runs, ...)

    __table_args__ = (
        Index(None, "time", "id"),
        Index(None, "device", "branch", "time"),
        Index(None, "device_class", "has_trade", "time"),
    )


class BenchResult(Base):
    """One measure of one benchmark of a run: BMF's {value, lower_value, upper_value}."""

    __tablename__ = "bench_results"

    run_id: Mapped[str] = mapped_column(String(32), ForeignKey("bench_runs.id", ondelete="CASCADE"),
                                        primary_key=True)
    benchmark: Mapped[str] = mapped_column(String(255), primary_key=True)
    measure: Mapped[str] = mapped_column(String(255), primary_key=True)
    value: Mapped[float] = mapped_column(Double())
    lower_value: Mapped[float | None] = mapped_column(Double())
    upper_value: Mapped[float | None] = mapped_column(Double())

    __table_args__ = (
        Index(None, "benchmark", "measure"),
    )


class JobBudget(Base):
    """The quality setting a job's time budget chose from a trade table (POST /v1/jobs?time_budget_ms=)."""

    __tablename__ = "job_budgets"

    job_id: Mapped[str] = mapped_column(String(32), ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True)
    budget_ms: Mapped[float] = mapped_column(Double())
    device_class: Mapped[str] = mapped_column(String(64))
    trade_run: Mapped[str] = mapped_column(String(32), ForeignKey("bench_runs.id"))
    chosen: Mapped[str] = mapped_column(String(255))                        # the trade row's setting name
    settings: Mapped[Any] = mapped_column(JSON, nullable=False)             # the knobs applied to the document
    predicted_ms: Mapped[float] = mapped_column(Double())
    predicted_error: Mapped[float] = mapped_column(Double())                # the row's rel_mse
    created_at: Mapped[datetime] = mapped_column(UTCDateTime())


JOBS = Job.__table__
BATCHES = Batch.__table__
ASSETS = Asset.__table__
WORKERS = Worker.__table__
BENCH_RUNS = BenchRun.__table__
BENCH_RESULTS = BenchResult.__table__
JOB_BUDGETS = JobBudget.__table__
