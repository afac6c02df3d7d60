"""Fixtures of the store tests: every store test runs on a real SQLite file and on a real PostgreSQL server.

The PostgreSQL server is tests/pgserver.py's (Debian's binaries, started once per session, as the ``postgres``
user when the tests run as root). Each test gets a fresh database of its own. Missing binaries fail the
PostgreSQL tests with the install hint; they are not skipped.
"""

from __future__ import annotations

import pytest

from hairlook.store import open_store
from storekit import FakeClock, backend, db_url, pg_server  # noqa: F401 - fixtures


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def store(db_url, clock):  # noqa: F811 - the fixture imported from storekit
    """A migrated Store on this test's backend, on the fake clock."""
    s = open_store(db_url, clock=clock)
    yield s
    s.close()
