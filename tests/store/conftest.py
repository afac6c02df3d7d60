"""Fixtures of the store tests: every store test runs on a real SQLite file and on a real PostgreSQL server.

The PostgreSQL server is tests/pgserver.py's (Debian's binaries, started once per session, as the ``postgres``
user when the tests run as root). Each test gets a fresh database of its own. Missing binaries fail the
PostgreSQL tests with the install hint; they are not skipped.
"""

from __future__ import annotations

import threading
from datetime import UTC, datetime, timedelta

import pytest

from hairlook.store import open_store
from pgserver import pg_server  # noqa: F401 - the session's PostgreSQL server, a fixture

BACKENDS = ("sqlite", "postgresql")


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
