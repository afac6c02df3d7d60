"""What the store hands out: plain frozen dataclasses built from rows, never ORM objects, so no caller holds a
session or a connection. ``to_json()`` gives the JSON-ready dict (ISO-8601 UTC times) an API can return."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from datetime import datetime
from enum import Enum
from functools import cache
from typing import Any

from hairlook.store.status import JobStatus


def _json_value(v: Any) -> Any:
    if isinstance(v, datetime):
        return v.isoformat()
    if isinstance(v, Enum):
        return v.value
    if isinstance(v, tuple):
        return list(v)
    return v


_PLAIN = (str, int, float, bool, type(None))


@cache
def _names(cls: type) -> tuple[str, ...]:
    """The field names of a record class (``dataclasses.fields`` walks the class on every call)."""
    return tuple(f.name for f in fields(cls))


class _Record:
    __slots__ = ()

    @classmethod
    def from_row(cls, row: Mapping[str, Any]):
        return cls(**{n: row[n] for n in _names(cls)})

    def to_json(self, omit: frozenset[str] = frozenset()) -> dict[str, Any]:
        """The record as JSON-ready values (ISO-8601 times, enum values, lists), without the fields ``omit``."""
        out = {}
        for n in _names(type(self)):
            if n in omit:
                continue
            v = getattr(self, n)
            out[n] = v if type(v) in _PLAIN else _json_value(v)   # most values are plain: no isinstance chain
        return out


@dataclass(frozen=True, slots=True)
class JobRecord(_Record):
    id: str
    status: JobStatus
    priority: int
    tags: tuple[str, ...]
    batch_id: str | None
    document: Any                     # the job exactly as submitted (parsed JSON)
    requires: str | None
    time_limit_s: float | None
    idempotency_key: str | None
    attempts: int                     # claims so far; a lost or transiently failed attempt counts
    max_attempts: int
    lease_owner: str | None           # the worker holding the lease while running
    lease_expires_at: datetime | None
    heartbeat_at: datetime | None
    worker: str | None                # the worker of the latest attempt
    device: str | None
    progress: float
    error: str | None
    error_kind: str | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    timings: Any | None
    result_dir: str | None
    cancel_requested: bool
    dispatched_at: datetime | None    # the distributed queue's last send of this queued attempt
    reuse_key: str | None             # hairlook.worker.reuse: what the result was made of (set with it)
    reused_from: str | None           # the job whose result answered this one (nothing was rendered)
    client: str | None = None         # who submitted it (the API's client namespace)

    @classmethod
    def from_row(cls, row: Mapping[str, Any]) -> JobRecord:
        kw = {n: row[n] for n in _names(cls)}
        kw["tags"] = tuple(kw["tags"] or ())
        kw["status"] = JobStatus(kw["status"])
        kw["cancel_requested"] = bool(kw["cancel_requested"])
        return cls(**kw)

    @property
    def attempts_left(self) -> int:
        return max(0, self.max_attempts - self.attempts)


@dataclass(frozen=True, slots=True)
class FinishedJob(_Record):
    """A job in a final state as the retention policy sees it (hairlook.store.Store.finished_jobs, delete_jobs)."""

    id: str
    status: JobStatus
    batch_id: str | None
    result_dir: str | None            # its published output folder (a succeeded job's), else None
    finished_at: datetime

    @classmethod
    def from_row(cls, row: Mapping[str, Any]) -> FinishedJob:
        return cls(id=row["id"], status=JobStatus(row["status"]), batch_id=row["batch_id"],
                   result_dir=row["result_dir"], finished_at=row["finished_at"])


@dataclass(frozen=True, slots=True)
class BatchRecord(_Record):
    id: str
    kind: str                         # "wedge" | "turntable"
    spec: Any
    created_at: datetime
    contact_sheet: str | None


@dataclass(frozen=True, slots=True)
class AssetRecord(_Record):
    id: str                           # sha256 hex of the content
    filename: str
    kind: str
    size: int
    created_at: datetime


@dataclass(frozen=True, slots=True)
class WorkerRecord(_Record):
    id: str
    name: str
    devices: Any
    queues: Any
    heartbeat_at: datetime
    current_job: str | None


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """The answer to a job heartbeat. Truthy while the worker still holds the lease.

    ``held`` False: the lease is lost (the job was requeued, canceled or finished elsewhere): stop and publish
    nothing. ``cancel_requested`` True (lease held): a client asked to cancel: stop and report ``canceled()``.
    """

    held: bool
    cancel_requested: bool = False

    def __bool__(self) -> bool:
        return self.held
