"""Fixtures of the store tests: every store test runs on a real SQLite file and on a real PostgreSQL server.

The PostgreSQL server is Debian's (``/usr/lib/postgresql/<version>/bin``), started once per session in a
temporary data directory on a free port (unix socket in the same directory), as the ``postgres`` user when the
tests run as root (PostgreSQL refuses to run as root), and stopped at the end. Each test gets a fresh database
of its own. Missing binaries fail the PostgreSQL tests with the install hint; they are not skipped.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
import uuid
from datetime import UTC, datetime, timedelta
from pathlib import Path

import psycopg
import pytest

from hairlook.store import open_store

BACKENDS = ("sqlite", "postgresql")
PG_INSTALL_HINT = ("PostgreSQL server binaries (initdb, postgres) not found under /usr/lib/postgresql/*/bin: "
                   "install them with `apt-get install postgresql` (Debian 12: postgresql-15), the store "
                   "tests run on PostgreSQL as well as SQLite")


def pg_bin_dir() -> Path | None:
    preferred = Path("/usr/lib/postgresql/15/bin")
    candidates = [preferred, *sorted(Path("/usr/lib/postgresql").glob("*/bin"), reverse=True)]
    for d in candidates:
        if (d / "initdb").is_file() and (d / "postgres").is_file():
            return d
    return None


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PostgresServer:
    """One throwaway PostgreSQL cluster: initdb into a temporary folder, postgres in the foreground."""

    def __init__(self, bindir: Path):
        self.bindir = bindir
        self.root = Path(tempfile.mkdtemp(prefix="hairlook-store-pg-"))
        self.data = self.root / "data"
        self.sock = self.root / "sock"
        self.log = self.root / "postgres.log"
        self.port = 0
        self.proc: subprocess.Popen | None = None
        # PostgreSQL refuses to run as root: then the cluster belongs to the postgres user.
        self.as_user = "postgres" if os.geteuid() == 0 else None
        self.sock.mkdir()
        if self.as_user:
            for p in (self.root, self.sock):
                shutil.chown(p, self.as_user, self.as_user)

    def _run_kw(self) -> dict:
        kw: dict = {"cwd": self.root, "env": {**os.environ, "LC_ALL": "C", "LANG": "C"}}
        if self.as_user:
            kw.update(user=self.as_user, group=self.as_user, extra_groups=[])
            kw["env"]["HOME"] = str(self.root)
        return kw

    def start(self) -> None:
        init = subprocess.run([str(self.bindir / "initdb"), "-D", str(self.data), "--username=postgres",
                               "--auth=trust", "--encoding=UTF8", "--no-locale", "--no-sync"],
                              capture_output=True, text=True, **self._run_kw())
        if init.returncode != 0:
            pytest.fail(f"initdb failed ({init.returncode}):\n{init.stdout}\n{init.stderr}", pytrace=False)
        for _ in range(3):
            self.port = _free_port()
            if self._launch():
                return
        pytest.fail(f"postgres did not start; log:\n{self.log.read_text(errors='replace')[-4000:]}",
                    pytrace=False)

    def _launch(self) -> bool:
        log = open(self.log, "ab")
        if self.as_user:
            shutil.chown(self.log, self.as_user, self.as_user)
        self.proc = subprocess.Popen(
            [str(self.bindir / "postgres"), "-D", str(self.data), "-p", str(self.port), "-k", str(self.sock),
             "-c", "listen_addresses=127.0.0.1", "-c", "fsync=off", "-c", "synchronous_commit=off",
             "-c", "full_page_writes=off", "-c", "max_connections=200"],
            stdout=log, stderr=subprocess.STDOUT, **self._run_kw())
        log.close()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                return False
            try:
                with psycopg.connect(self.dsn("postgres"), connect_timeout=2) as conn:
                    conn.execute("SELECT 1")
                return True
            except psycopg.OperationalError:
                time.sleep(0.1)
        self.stop()
        return False

    def dsn(self, dbname: str) -> str:
        return f"host=127.0.0.1 port={self.port} user=postgres dbname={dbname}"

    def url(self, dbname: str) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{dbname}"

    def create_database(self) -> str:
        name = f"t_{uuid.uuid4().hex[:16]}"
        with psycopg.connect(self.dsn("postgres"), autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return name

    def drop_database(self, name: str) -> None:
        with psycopg.connect(self.dsn("postgres"), autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)      # fast shutdown
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None

    def cleanup(self) -> None:
        self.stop()
        shutil.rmtree(self.root, ignore_errors=True)


@pytest.fixture(scope="session")
def pg_server():
    bindir = pg_bin_dir()
    if bindir is None:
        pytest.fail(PG_INSTALL_HINT, pytrace=False)
    server = PostgresServer(bindir)
    try:
        server.start()
        yield server
    finally:
        server.cleanup()


@pytest.fixture(params=BACKENDS)
def backend(request) -> str:
    return request.param


@pytest.fixture
def db_url(backend, request, tmp_path):
    """A URL of an empty database of this test's backend (SQLite: a file under tmp_path)."""
    if backend == "sqlite":
        yield f"sqlite:///{tmp_path / 'db' / 'jobs.db'}"
        return
    server = request.getfixturevalue("pg_server")
    name = server.create_database()
    yield server.url(name)
    server.drop_database(name)


class FakeClock:
    """A test clock: every reading is 1 ms after the previous one (so creation order is strict);
    ``advance(s)`` moves it on. Thread-safe."""

    def __init__(self, start: datetime = datetime(2030, 1, 1, tzinfo=UTC), step_s: float = 0.001):
        self._now = start
        self._step = timedelta(seconds=step_s)
        self._lock = threading.Lock()

    def __call__(self) -> datetime:
        with self._lock:
            now = self._now
            self._now += self._step
            return now

    def peek(self) -> datetime:
        with self._lock:
            return self._now

    def advance(self, seconds: float) -> None:
        with self._lock:
            self._now += timedelta(seconds=seconds)


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def store(db_url, clock):
    """A migrated Store on this test's backend, on the fake clock."""
    s = open_store(db_url, clock=clock)
    yield s
    s.close()
