"""Engines for the two supported backends and ``open_store``.

SQLite (the default: ``sqlite:///path/to/hairlook.db``): WAL journal (readers never block the one writer),
synchronous FULL (a committed job survives a power loss), foreign keys on, a 30 s busy timeout (a writer waits
for the write lock instead of failing), the file's folder created.

PostgreSQL (``postgresql://user:pass@host/db``, driven by psycopg 3; ``postgresql+psycopg://`` is the same):
READ COMMITTED, where each of the store's guarded single-statement updates is atomic.
"""

from __future__ import annotations

import functools
import json
import sqlite3
import time
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING

from sqlalchemy import create_engine, event
from sqlalchemy.engine import URL, Engine, make_url
from sqlalchemy.pool import StaticPool

from hairlook.store.errors import StoreError

if TYPE_CHECKING:
    from hairlook.store.store import Store

SQLITE_BUSY_TIMEOUT_S = 30.0
SUPPORTED = ("sqlite", "postgresql")

# Strict JSON in the JSON columns: NaN / Infinity are refused instead of stored as non-JSON text.
json_dumps = functools.partial(json.dumps, allow_nan=False)


def normalize_url(url: str | URL) -> URL:
    """The URL the store connects with: ``postgresql://`` means psycopg 3; only SQLite and PostgreSQL."""
    u = make_url(url)
    backend = u.get_backend_name()
    if backend not in SUPPORTED:
        raise ValueError(f"database URL {u.render_as_string(hide_password=True)!r}: the job store supports "
                         f"sqlite:/// and postgresql:// URLs only")
    if u.drivername == "postgresql":
        u = u.set(drivername="postgresql+psycopg")
    return u


def _sqlite_in_memory(u: URL) -> bool:
    return u.database in (None, "", ":memory:") or u.query.get("mode") == "memory"


def create_store_engine(url: str | URL, *, echo: bool = False) -> Engine:
    """An engine set up for the store (see the module docstring); no schema is created here."""
    u = normalize_url(url)
    kw: dict = {"echo": echo, "json_serializer": json_dumps}
    if u.get_backend_name() == "sqlite":
        connect_args = {"check_same_thread": False, "timeout": SQLITE_BUSY_TIMEOUT_S}
        if _sqlite_in_memory(u):
            # one shared connection, or every pooled connection would see its own empty database
            kw["poolclass"] = StaticPool
        elif not u.query.get("uri"):
            Path(u.database).expanduser().resolve().parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(u, connect_args=connect_args, **kw)
        event.listen(engine, "connect", _sqlite_on_connect)
    else:
        engine = create_engine(u, pool_pre_ping=True, **kw)
    return engine


def _sqlite_on_connect(dbapi_conn, _record) -> None:
    cur = dbapi_conn.cursor()
    try:
        cur.execute(f"PRAGMA busy_timeout = {int(SQLITE_BUSY_TIMEOUT_S * 1000)}")
        mode = _enable_wal(cur)
        if mode not in ("wal", "memory"):
            raise StoreError(f"SQLite would not switch to WAL (journal mode stays {mode!r}): the database must "
                             "be on a local filesystem")
        cur.execute("PRAGMA foreign_keys = ON")
        cur.execute("PRAGMA synchronous = FULL")   # a commit is on disk (NORMAL may lose the last on power loss)
    finally:
        cur.close()


def _enable_wal(cur) -> str:
    """PRAGMA journal_mode = WAL. Connections that convert a new file at the same moment can get "database is
    locked" at once (SQLite does not wait on this lock), so retry; once the file is in WAL mode this is a no-op."""
    deadline = time.monotonic() + SQLITE_BUSY_TIMEOUT_S
    delay = 0.002
    while True:
        try:
            return str(cur.execute("PRAGMA journal_mode = WAL").fetchone()[0]).lower()
        except sqlite3.OperationalError as e:
            if "locked" not in str(e) or time.monotonic() > deadline:
                raise
            time.sleep(delay)
            delay = min(delay * 2, 0.1)


def open_store(url: str | URL, *, clock: Callable[[], datetime] | None = None, migrate: bool = True,
               echo: bool = False) -> Store:
    """Connect to the job store at ``url``, bring its schema to the newest migration, return a Store.

    ``clock`` returns the current time (timezone-aware); the default is the system clock in UTC. Leases,
    heartbeats and timestamps all come from it, so the hosts of one store need synchronised clocks (NTP) and
    leases much longer than their skew. ``migrate=False`` skips the upgrade (the schema must be at head).
    """
    from hairlook.store.migrate import upgrade
    from hairlook.store.store import Store

    engine = create_store_engine(url, echo=echo)
    try:
        if migrate:
            upgrade(engine)
        return Store(engine, clock=clock)
    except BaseException:
        engine.dispose()
        raise
