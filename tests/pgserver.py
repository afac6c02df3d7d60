"""A real PostgreSQL server for the tests, shared by every conftest that needs one (the store tests, the API on
PostgreSQL).

The server is Debian's (``/usr/lib/postgresql/<version>/bin``), started once per session in a temporary data
directory on a free port (unix socket in the same directory), as the ``postgres`` user when the tests run as root
(PostgreSQL refuses to run as root), and stopped at the end. Tests create a fresh database each
(``create_database`` / ``drop_database``). Missing binaries fail the tests that need PostgreSQL with the install
hint; they are not skipped.

A conftest uses it with ``from pgserver import pg_server  # noqa: F401``; a test module may wrap
``acquire_server`` / ``release_server`` in a fixture of its own. Each conftest that imports the fixture registers
its own copy of it; every copy shares one cluster (counted references), so a session that runs the store and the
API tests starts PostgreSQL once.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
import threading
import time
import uuid
from pathlib import Path

import psycopg
import pytest

from support import free_port

PG_INSTALL_HINT = ("PostgreSQL server binaries (initdb, postgres) not found under /usr/lib/postgresql/*/bin: "
                   "install them with `apt-get install postgresql` (Debian 12: postgresql-15), the store "
                   "tests and the API's PostgreSQL tests need them")


def pg_bin_dir() -> Path | None:
    preferred = Path("/usr/lib/postgresql/15/bin")
    candidates = [preferred, *sorted(Path("/usr/lib/postgresql").glob("*/bin"), reverse=True)]
    for d in candidates:
        if (d / "initdb").is_file() and (d / "postgres").is_file():
            return d
    return None


class PostgresServer:
    """One throwaway PostgreSQL cluster: initdb into a temporary folder, postgres in the foreground."""

    def __init__(self, bindir: Path):
        self.bindir = bindir
        self.root = Path(tempfile.mkdtemp(prefix="hairlook-test-pg-"))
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
            self.port = free_port()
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


_shared_lock = threading.Lock()
_shared: PostgresServer | None = None
_shared_users = 0


def acquire_server() -> PostgresServer:
    """The session's cluster, started on first use; every acquire_server() needs its release_server()."""
    global _shared, _shared_users
    with _shared_lock:
        if _shared is None:
            bindir = pg_bin_dir()
            if bindir is None:
                pytest.fail(PG_INSTALL_HINT, pytrace=False)
            server = PostgresServer(bindir)
            try:
                server.start()
            except BaseException:
                server.cleanup()
                raise
            _shared = server
        _shared_users += 1
        return _shared


def release_server() -> None:
    """Drop one reference; the last one stops the cluster and removes its folder."""
    global _shared, _shared_users
    with _shared_lock:
        _shared_users -= 1
        if _shared_users <= 0 and _shared is not None:
            _shared.cleanup()
            _shared, _shared_users = None, 0


@pytest.fixture(scope="session")
def pg_server():
    """The running PostgresServer (one per session)."""
    server = acquire_server()
    try:
        yield server
    finally:
        release_server()
