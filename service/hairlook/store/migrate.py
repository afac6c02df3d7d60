"""Schema migrations, run from code: no alembic.ini, the scripts live inside the package (migrations/), so the
same call works from a checkout and from an installed wheel.

``upgrade(engine)`` takes a lock first (PostgreSQL: a transaction-level advisory lock; SQLite: BEGIN
IMMEDIATE, the database's write lock), so processes that open a new store at the same moment migrate it once.

A new revision (in a checkout; the template script.py.mako is not needed to upgrade)::

    python -c "from alembic import command; from hairlook.store.migrate import alembic_config; \\
               command.revision(alembic_config('sqlite:////tmp/x.db'), message='...', autogenerate=True)"

(run ``upgrade`` on that database first, so autogenerate compares against head).
"""

from __future__ import annotations

import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import text
from sqlalchemy.engine import URL, Connection, Engine

MIGRATIONS_DIR = Path(__file__).resolve().with_name("migrations")
_PG_LOCK_KEY = zlib.crc32(b"hairlook.store.migrate")  # any constant int8 that other users of the db won't pick


def alembic_config(url: str | URL | None = None) -> Config:
    """An alembic Config built in code: script_location inside the package; ``url`` only for alembic commands
    run by hand (upgrade() passes its own connection)."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    if url is not None:
        from hairlook.store.db import normalize_url

        rendered = normalize_url(url).render_as_string(hide_password=False)
        cfg.set_main_option("sqlalchemy.url", rendered.replace("%", "%%"))
    return cfg


def head_revision() -> str:
    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    assert head is not None
    return head


def current_revision(engine: Engine) -> str | None:
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


@contextmanager
def locked_connection(engine: Engine) -> Iterator[Connection]:
    """A connection inside a transaction that holds the migration lock; committed when the block ends."""
    with engine.connect() as conn:
        if conn.dialect.name == "sqlite":
            conn.exec_driver_sql("BEGIN IMMEDIATE")
        else:
            conn.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": _PG_LOCK_KEY})
        try:
            yield conn
        except BaseException:
            conn.rollback()
            raise
        conn.commit()


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Bring the database to ``revision`` (default: the newest), under the migration lock."""
    with locked_connection(engine) as conn:
        cfg = alembic_config()
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, revision)
