"""The API tests' fixtures: services built on tests/servicekit.py, stopped at teardown."""

from __future__ import annotations

import pytest

from servicekit import (
    FINAL,
    CeleryService,
    Server,
    processes_mentioning,
    renderer_processes,
    rendering,
    tiny_job,
    wait_registered,
)
from support import free_port

__all__ = ["FINAL", "Server", "free_port", "processes_mentioning", "renderer_processes", "rendering", "tiny_job"]


@pytest.fixture
def make_server(tmp_path):
    """make_server(name='svc', workers=1, **HAIRLOOK_env) -> a started Server; every one is stopped at
    teardown."""
    servers: list[Server] = []

    def _make(name: str = "svc", *, workers: int | None = 1, **env: str) -> Server:
        s = Server(tmp_path / name, workers=workers, **env)
        servers.append(s)
        return s.start()

    yield _make
    for s in servers:
        s.stop()


@pytest.fixture(scope="session")
def server(tmp_path_factory):
    """One service for the session's API tests that do not disturb each other (jobs, assets, batches, reuse,
    turntables, the web endpoints): 1 worker, lease 3 s, jobs of at most 200 kB, uploads of at most 100 kB, wedges
    of at most 8 combinations. A test follows its own jobs (ids, tags); what it counts it counts before and after."""
    s = Server(tmp_path_factory.mktemp("api") / "svc", workers=1, HAIRLOOK_LEASE_S="3",
               HAIRLOOK_MAX_JOB_BYTES="200000", HAIRLOOK_MAX_UPLOAD_BYTES="100000",
               HAIRLOOK_MAX_WEDGE_COMBINATIONS="8")
    s.start()
    yield s
    code = s.stop()
    assert code == 0, f"hairlook serve exited with {code} on SIGINT:\n{s.log[-3000:]}"


@pytest.fixture
def celery_service(tmp_path, redis_server):
    """A Celery service of the test's own (CeleryService: .start(**env) the API, .worker(name) its workers; a
    database of the session's redis-server as its broker), stopped at teardown."""
    svc = CeleryService(tmp_path, redis_server)
    yield svc
    svc.stop()


@pytest.fixture(scope="session")
def celery_stack(tmp_path_factory, redis_server):
    """One Celery service for the session's tests that do not disturb each other: the API (tokens, lease 3 s) and
    one registered worker, ``w1``. A test follows its own jobs only; counts it checks are differences."""
    svc = CeleryService(tmp_path_factory.mktemp("celery-stack"), redis_server)
    s = svc.start()
    svc.worker("w1")
    wait_registered(s, 1)
    yield svc
    svc.stop()
    assert not svc.server.proc.returncode, f"hairlook serve exited with {svc.server.proc.returncode}:\n" \
                                            f"{svc.server.log[-3000:]}"


@pytest.fixture(scope="session")
def kit():
    """The helpers above for the test modules (conftest modules are not importable by name)."""
    from types import SimpleNamespace

    return SimpleNamespace(tiny_job=tiny_job, processes_mentioning=processes_mentioning, renderer_processes=renderer_processes,
                           rendering=rendering, FINAL=FINAL,
                           Server=Server)
