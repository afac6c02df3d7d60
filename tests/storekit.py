"""The job store's test fixtures, for the store tests and every other test that needs a real store on both
backends: ``backend`` / ``db_url`` (a fresh SQLite file, or a fresh database of the session's PostgreSQL server,
tests/pgserver.py) and ``FakeClock``. Import the fixtures by name where they are used (as pg_server)."""

from __future__ import annotations

import threading
from datetime import UTC, datetime, timedelta

import pytest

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

    def set(self, when: datetime) -> None:
        """The next reading is ``when``."""
        with self._lock:
            self._now = when
