"""The schema: the migration creates exactly the models' tables, on both backends; opening migrates once."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
import traceback
from pathlib import Path

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect, text
from sqlalchemy.exc import IntegrityError

from hairlook.store import open_store
from hairlook.store.db import create_store_engine, normalize_url
from hairlook.store.migrate import MIGRATIONS_DIR, alembic_config, current_revision, head_revision
from hairlook.store.models import Base

REPO = Path(__file__).resolve().parents[2]
TABLES = {"jobs", "batches", "assets", "workers", "bench_runs", "bench_results", "job_budgets"}


def test_migration_equals_models(db_url):
    with open_store(db_url) as store:
        with store.engine.connect() as conn:
            ctx = MigrationContext.configure(conn, opts={"compare_type": True, "compare_server_default": True})
            diff = compare_metadata(ctx, Base.metadata)
            names = set(inspect(conn).get_table_names())
    assert diff == []
    assert names == TABLES | {"alembic_version"}


def test_check_constraints_are_in_the_database(store):
    """autogenerate does not compare CHECK constraints: check the important ones directly."""
    with store.engine.connect() as conn:
        for status, progress in (("paused", 0), ("queued", 1.5)):
            with pytest.raises(IntegrityError):
                conn.execute(text(
                    "INSERT INTO jobs (id, status, priority, tags, document, attempts, max_attempts, progress, "
                    "created_at, cancel_requested) VALUES ('x', :status, 0, '[]', '{}', 0, 1, :progress, "
                    "CURRENT_TIMESTAMP, false)"), {"status": status, "progress": progress})
            conn.rollback()
        with pytest.raises(IntegrityError):
            conn.execute(text("INSERT INTO batches (id, kind, spec, created_at) VALUES "
                              "('b', 'sweep', '{}', CURRENT_TIMESTAMP)"))
        conn.rollback()


def test_open_twice_is_at_head_and_a_noop(db_url):
    open_store(db_url).close()
    with open_store(db_url) as store:
        assert current_revision(store.engine) == head_revision() == "0006"
        with store.engine.connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM alembic_version")).scalar() == 1


def test_concurrent_first_open_migrates_once(db_url):
    errors: list[str] = []
    stores = []

    def opener():
        try:
            stores.append(open_store(db_url))
        except BaseException:  # reported below
            errors.append(traceback.format_exc())

    threads = [threading.Thread(target=opener) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors[0]
    job, _ = stores[0].submit({"a": 1})
    assert all(s.get(job.id).id == job.id for s in stores)
    for s in stores:
        s.close()


def test_downgrade_and_upgrade_again(db_url):
    open_store(db_url).close()
    engine = create_store_engine(db_url)
    try:
        with engine.connect() as conn:
            cfg = alembic_config()
            cfg.attributes["connection"] = conn
            command.downgrade(cfg, "base")
            conn.commit()
            assert set(inspect(conn).get_table_names()) <= {"alembic_version"}
    finally:
        engine.dispose()
    with open_store(db_url) as store:
        assert TABLES <= set(inspect(store.engine).get_table_names())


def test_sqlite_settings(tmp_path):
    url = f"sqlite:///{tmp_path / 'a' / 'b' / 'jobs.db'}"
    with open_store(url) as store:
        assert (tmp_path / "a" / "b" / "jobs.db").is_file()
        with store.engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
            assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() == 30000
        with pytest.raises(IntegrityError):   # foreign keys are enforced
            with store.engine.begin() as conn:
                conn.execute(text("INSERT INTO jobs (id, status, priority, tags, document, attempts, "
                                  "max_attempts, progress, created_at, cancel_requested, batch_id) VALUES "
                                  "('x', 'queued', 0, '[]', '{}', 0, 1, 0, '2030-01-01', 0, 'nope')"))


def _connect_all_at_once(url: str, n: int) -> list[str]:
    barrier = threading.Barrier(n)
    errors: list[str] = []

    def connect():
        engine = create_store_engine(url)
        barrier.wait()
        try:
            with engine.connect() as conn:
                assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        except BaseException:  # reported by the caller
            errors.append(traceback.format_exc())
        finally:
            engine.dispose()

    threads = [threading.Thread(target=connect) for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return errors


def test_sqlite_new_file_many_first_connections(tmp_path):
    """Connections that switch a new file to WAL at the same moment: SQLite answers "database is locked" at
    once (no busy wait) to all but one; the store retries, so every connection opens and is in WAL mode."""
    for round_ in range(40):
        errors = _connect_all_at_once(f"sqlite:///{tmp_path / f'r{round_}.db'}", 6)
        assert not errors, errors[0]


def test_in_memory_sqlite():
    with open_store("sqlite://") as store:
        job, _ = store.submit({"a": 1})
        assert store.claim("w", set(), 10).id == job.id


def test_urls():
    assert normalize_url("postgresql://u:p@h/db").drivername == "postgresql+psycopg"
    assert normalize_url("postgresql+psycopg://u@h/db").drivername == "postgresql+psycopg"
    assert normalize_url("sqlite:///x.db").drivername == "sqlite"
    with pytest.raises(ValueError, match=r"^database URL 'mysql://u:\*\*\*@h/db': the job store supports "
                                         r"sqlite:/// and postgresql:// URLs only$"):
        normalize_url("mysql://u:secret@h/db")


def test_works_from_an_installed_layout(tmp_path):
    """A wheel holds the package's .py files only (no alembic.ini, no checkout, no .mako template): copy just
    those elsewhere and migrate from an unrelated working directory."""
    site = tmp_path / "site"
    src = REPO / "service" / "hairlook"
    for f in src.rglob("*.py"):
        if "__pycache__" in f.parts:
            continue
        dest = site / "hairlook" / f.relative_to(src)
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(f, dest)
    assert not (site / "hairlook" / "store" / "migrations" / "script.py.mako").exists()
    work = tmp_path / "elsewhere"
    work.mkdir()
    code = ("import json, sys; import hairlook.store as hs; from hairlook.store import open_store; "
            "s = open_store(sys.argv[1]); from sqlalchemy import inspect; "
            "print(json.dumps({'file': hs.__file__, 'tables': sorted(inspect(s.engine).get_table_names())}))")
    env = {"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"}
    proc = subprocess.run([sys.executable, "-c", code, f"sqlite:///{tmp_path / 'w.db'}"], cwd=work, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["file"].startswith(str(site))
    assert set(out["tables"]) == TABLES | {"alembic_version"}
    assert MIGRATIONS_DIR.is_relative_to(REPO / "service" / "hairlook" / "store")
