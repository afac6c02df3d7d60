"""Batches (a wedge's or turntable's jobs), assets (uploaded inputs, content-addressed) and workers."""

from __future__ import annotations

import hashlib
import re
import uuid
from collections.abc import Callable, Iterable, Mapping
from datetime import datetime
from typing import Any

from sqlalchemy import Text, cast, delete, exists, insert, or_, select, update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError

from hairlook.store.checks import int_arg, json_value, page_size, text_arg, time_arg
from hairlook.store.columns import bound_time
from hairlook.store.cursor import encode_cursor, keyset_after
from hairlook.store.errors import InvalidArgument, NotFound
from hairlook.store.models import ASSETS, BATCH_KINDS, BATCHES, JOBS, WORKERS
from hairlook.store.records import AssetRecord, BatchRecord, WorkerRecord

_SHA256_HEX = re.compile(r"[0-9a-f]{64}")
_HEX_RUN = re.compile(r"[0-9a-f]{64,}")
_SCAN_ROWS = 500   # documents read per round trip when looking for asset references


def _hex_ids(text: str | None) -> set[str]:
    """Every 64-character run of lower-case hex digits in ``text``: the asset ids it may name."""
    out: set[str] = set()
    for run in _HEX_RUN.findall(text or ""):
        out.update(run[i:i + 64] for i in range(len(run) - 63))
    return out


def content_id(data: bytes) -> str:
    """The id of an asset with these bytes: the SHA-256 hex digest."""
    return hashlib.sha256(data).hexdigest()


def _page(conn, table, record_cls, where: list, limit: int, cursor: str | None):
    after = keyset_after(table.c.created_at, table.c.id, cursor)
    if after is not None:
        where = [*where, after]
    stmt = (select(table).where(*where).order_by(table.c.created_at.desc(), table.c.id.desc())
            .limit(limit + 1))
    rows = conn.execute(stmt).mappings().all()
    records = [record_cls.from_row(r) for r in rows[:limit]]
    next_cursor = encode_cursor(records[-1].created_at, records[-1].id) if len(rows) > limit else None
    return records, next_cursor


class CatalogOps:
    """Batch, asset and worker methods of hairlook.store.Store."""

    _engine: Engine
    _clock: Callable[[], datetime]
    _now: Callable[[], datetime]

    def _upsert(self, table, values: dict, index: list[str], set_: dict):
        ins = (postgresql.insert if self._engine.dialect.name == "postgresql" else sqlite.insert)(table)
        return ins.values(values).on_conflict_do_update(index_elements=index, set_=set_).returning(*table.c)

    # -------------------------------------------------------------------------------------------- batches

    def create_batch(self, kind: str, spec: Mapping[str, Any]) -> BatchRecord:
        """A new batch (``kind`` "wedge" | "turntable"; ``spec`` the request as submitted, strict JSON)."""
        if kind not in BATCH_KINDS:
            raise InvalidArgument(f"batch kind must be one of {', '.join(BATCH_KINDS)}, got {kind!r}")
        if not isinstance(spec, Mapping):
            raise InvalidArgument(f"batch spec must be a JSON object (a mapping), got {type(spec).__name__}")
        row = {"id": uuid.uuid4().hex, "kind": kind, "spec": json_value("spec", dict(spec)),
               "created_at": self._now(), "contact_sheet": None}
        with self._engine.begin() as conn:
            return BatchRecord.from_row(conn.execute(insert(BATCHES).values(row).returning(*BATCHES.c))
                                        .mappings().one())

    def get_batch(self, batch_id: str) -> BatchRecord:
        with self._engine.connect() as conn:
            row = conn.execute(select(BATCHES).where(BATCHES.c.id == batch_id)).mappings().first()
        if row is None:
            raise NotFound("batch", batch_id)
        return BatchRecord.from_row(row)

    def list_batches(self, kind: str | None = None, limit: int = 50,
                     cursor: str | None = None) -> tuple[list[BatchRecord], str | None]:
        """A page of batches, newest first; cursors as in list_jobs."""
        limit = page_size(limit)
        where = [] if kind is None else [BATCHES.c.kind == kind]
        with self._engine.connect() as conn:
            return _page(conn, BATCHES, BatchRecord, where, limit, cursor)

    def set_contact_sheet(self, batch_id: str, path: str) -> BatchRecord:
        """Record the batch's contact sheet (replacing an earlier one)."""
        text_arg("path", path, limit=4096)
        with self._engine.begin() as conn:
            row = conn.execute(update(BATCHES).where(BATCHES.c.id == batch_id).values(contact_sheet=path)
                               .returning(*BATCHES.c)).mappings().first()
        if row is None:
            raise NotFound("batch", batch_id)
        return BatchRecord.from_row(row)

    def empty_batches(self, created_before: datetime, limit: int = 500) -> list[BatchRecord]:
        """Batches that no job belongs to (any more), created before ``created_before`` (a batch being submitted
        has no jobs for a moment), oldest first, at most ``limit``."""
        before = time_arg("created_before", created_before)
        limit = page_size(limit)
        no_jobs = ~exists().where(JOBS.c.batch_id == BATCHES.c.id)
        stmt = (select(BATCHES).where(BATCHES.c.created_at < bound_time(before), no_jobs)
                .order_by(BATCHES.c.created_at.asc(), BATCHES.c.id.asc()).limit(limit))
        with self._engine.connect() as conn:
            return [BatchRecord.from_row(r) for r in conn.execute(stmt).mappings().all()]

    def delete_batch(self, batch_id: str) -> BatchRecord | None:
        """Delete the batch if no job belongs to it (one guarded statement). Returns the deleted batch, or None:
        it still has jobs, or there is no such batch (nothing changed). Its folder (contact sheet, animation)
        is the caller's to remove, after this."""
        text_arg("batch_id", batch_id, limit=64)
        no_jobs = ~exists().where(JOBS.c.batch_id == batch_id)
        try:
            with self._engine.begin() as conn:
                row = conn.execute(delete(BATCHES).where(BATCHES.c.id == batch_id, no_jobs)
                                   .returning(*BATCHES.c)).mappings().first()
        except IntegrityError:   # a job joined the batch meanwhile (PostgreSQL: the foreign key stops the delete)
            return None
        return None if row is None else BatchRecord.from_row(row)

    # --------------------------------------------------------------------------------------------- assets

    def add_asset(self, asset_id: str, filename: str, kind: str, size: int) -> tuple[AssetRecord, bool]:
        """Record an asset under its content id (``content_id(bytes)``). Returns (record, created); the same
        content added again returns the first record (its filename and kind) with created=False."""
        if not isinstance(asset_id, str) or not _SHA256_HEX.fullmatch(asset_id):
            raise InvalidArgument(f"asset id must be the 64-character lower-case SHA-256 hex of the content, "
                             f"got {asset_id!r}")
        row = {"id": asset_id, "filename": text_arg("filename", filename, limit=4096),
               "kind": text_arg("kind", kind, limit=32), "size": int_arg("size", size, 0),
               "created_at": self._now()}
        try:
            with self._engine.begin() as conn:
                stored = conn.execute(insert(ASSETS).values(row).returning(*ASSETS.c)).mappings().one()
        except IntegrityError:
            return self.get_asset(asset_id), False
        return AssetRecord.from_row(stored), True

    def get_asset(self, asset_id: str) -> AssetRecord:
        with self._engine.connect() as conn:
            row = conn.execute(select(ASSETS).where(ASSETS.c.id == asset_id)).mappings().first()
        if row is None:
            raise NotFound("asset", asset_id)
        return AssetRecord.from_row(row)

    def list_assets(self, kind: str | None = None, limit: int = 50,
                    cursor: str | None = None) -> tuple[list[AssetRecord], str | None]:
        """A page of assets, newest first; cursors as in list_jobs."""
        limit = page_size(limit)
        where = [] if kind is None else [ASSETS.c.kind == kind]
        with self._engine.connect() as conn:
            return _page(conn, ASSETS, AssetRecord, where, limit, cursor)

    def _names_asset(self, asset_id: str):
        """The condition "some job's document or some batch's spec names ``asset_id``" (its text contains it)."""
        return or_(exists().where(cast(JOBS.c.document, Text).contains(asset_id)),
                   exists().where(cast(BATCHES.c.spec, Text).contains(asset_id)))

    def unreferenced_assets(self, created_before: datetime, limit: int = 500) -> list[AssetRecord]:
        """Assets created before ``created_before`` that no job's document and no batch's spec names, oldest
        first, at most ``limit``. An asset is named where its id appears in the document's text: submission
        writes it as ``file:<data_dir>/assets/<id><ext>[?query]`` into the groom and mesh sources (any other
        appearance of the id keeps the asset too). One pass over the documents and specs."""
        before = time_arg("created_before", created_before)
        limit = page_size(limit)
        named: set[str] = set()
        with self._engine.connect() as conn:
            candidates = conn.execute(select(ASSETS).where(ASSETS.c.created_at < bound_time(before))
                                      .order_by(ASSETS.c.created_at.asc(), ASSETS.c.id.asc())).mappings().all()
            if not candidates:
                return []
            for table, column in ((JOBS, JOBS.c.document), (BATCHES, BATCHES.c.spec)):
                last = ""
                while True:   # keyset pages by id: no long-open cursor, the same on both backends
                    rows = conn.execute(select(table.c.id, cast(column, Text)).where(table.c.id > last)
                                        .order_by(table.c.id).limit(_SCAN_ROWS)).all()
                    for _, text_ in rows:
                        named |= _hex_ids(text_)
                    if len(rows) < _SCAN_ROWS:
                        break
                    last = rows[-1][0]
        out = [AssetRecord.from_row(r) for r in candidates if r["id"] not in named]
        return out[:limit]

    def delete_asset(self, asset_id: str) -> AssetRecord | None:
        """Delete the asset's record if no job's document and no batch's spec names it (one guarded statement:
        a job submitted meanwhile that names it keeps it). Returns the deleted record, or None: it is named, or
        there is no such asset (nothing changed). Its file is the caller's to remove, after this."""
        if not isinstance(asset_id, str) or not _SHA256_HEX.fullmatch(asset_id):
            raise InvalidArgument(f"asset id must be the 64-character lower-case SHA-256 hex of the content, "
                                  f"got {asset_id!r}")
        with self._engine.begin() as conn:
            row = conn.execute(delete(ASSETS).where(ASSETS.c.id == asset_id, ~self._names_asset(asset_id))
                               .returning(*ASSETS.c)).mappings().first()
        return None if row is None else AssetRecord.from_row(row)

    # -------------------------------------------------------------------------------------------- workers

    def upsert_worker(self, worker_id: str, *, name: str, devices: Iterable[Any] = (),
                      queues: Iterable[str] = ()) -> WorkerRecord:
        """Register a worker, or update it when it restarts: name, devices, queues, heartbeat now, no current
        job. One statement (INSERT ... ON CONFLICT DO UPDATE)."""
        values = {"id": text_arg("worker_id", worker_id), "name": text_arg("name", name),
                  "devices": json_value("devices", list(devices)),
                  "queues": [text_arg("queue", q, limit=64) for q in queues],
                  "heartbeat_at": self._now(), "current_job": None}
        set_ = {k: v for k, v in values.items() if k != "id"}
        with self._engine.begin() as conn:
            row = conn.execute(self._upsert(WORKERS, values, ["id"], set_)).mappings().one()
        return WorkerRecord.from_row(row)

    def worker_heartbeat(self, worker_id: str, current_job: str | None = None) -> bool:
        """The worker is alive and runs ``current_job`` (None: idle). False: no such worker (upsert first)."""
        if current_job is not None:
            with self._engine.connect() as conn:
                if conn.execute(select(JOBS.c.id).where(JOBS.c.id == current_job)).first() is None:
                    raise NotFound("job", current_job)
        with self._engine.begin() as conn:
            row = conn.execute(update(WORKERS).where(WORKERS.c.id == worker_id)
                               .values(heartbeat_at=self._now(), current_job=current_job)
                               .returning(WORKERS.c.id)).first()
        return row is not None

    def get_worker(self, worker_id: str) -> WorkerRecord:
        with self._engine.connect() as conn:
            row = conn.execute(select(WORKERS).where(WORKERS.c.id == worker_id)).mappings().first()
        if row is None:
            raise NotFound("worker", worker_id)
        return WorkerRecord.from_row(row)

    def idle_queues(self, seen_since: datetime, idle_since: datetime) -> set[str]:
        """The queues of workers that are alive (a heartbeat at or after ``seen_since``) and have been idle since
        ``idle_since`` at least: no current job, and no job of theirs started or ended after it."""
        w, j = WORKERS.c, JOBS.c
        since = bound_time(idle_since)
        busy = (select(j.id).where(j.worker == w.id, (j.started_at >= since) | (j.finished_at >= since))
                .exists())
        stmt = select(w.queues).where(w.heartbeat_at >= bound_time(seen_since), w.current_job.is_(None), ~busy)
        with self._engine.connect() as conn:
            return {q for (queues,) in conn.execute(stmt).all() for q in (queues or ())}

    def list_workers(self, seen_since: datetime | None = None) -> list[WorkerRecord]:
        """Every worker (by id), or those whose last heartbeat is at or after ``seen_since``."""
        stmt = select(WORKERS).order_by(WORKERS.c.id)
        if seen_since is not None:
            stmt = stmt.where(WORKERS.c.heartbeat_at >= bound_time(seen_since))
        with self._engine.connect() as conn:
            return [WorkerRecord.from_row(r) for r in conn.execute(stmt).mappings().all()]
