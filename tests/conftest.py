"""Shared pytest fixtures for hairlook."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from support import require_hairpt_binary, run_hairpt, write_job_file

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture
def demo_job_path() -> Path:
    return REPO_ROOT / "examples" / "demo_job.json"


@pytest.fixture
def demo_job_data(demo_job_path) -> dict:
    return json.loads(demo_job_path.read_text())


@pytest.fixture
def write_job(tmp_path):
    """write_job(data, name='job.json') -> Path of a job file in a temporary directory."""

    def _write(data: dict, name: str = "job.json") -> Path:
        p = tmp_path / name
        p.write_text(json.dumps(data))
        return p

    return _write


@pytest.fixture
def hairpt_path() -> str:
    """Path of the hairpt renderer binary (the session check has made sure there is one)."""
    return require_hairpt_binary()


@pytest.fixture
def make_job(tmp_path):
    """make_job(name='job.json', **overrides) -> Path of a small job (see build_job) in tmp_path."""

    def _make(name: str = "job.json", **overrides) -> Path:
        return write_job_file(tmp_path, name, **overrides)

    return _make


@pytest.fixture(scope="session")
def redis_server(tmp_path_factory):
    """One redis-server for the session's distributed-queue tests; each service takes a database of its own
    (``redis_server.database()``, ``redis_server.url_for(db)``)."""
    from redisserver import RedisServer

    r = RedisServer(tmp_path_factory.mktemp("redis")).start()
    yield r
    r.stop()


@pytest.fixture(scope="session")
def device_list() -> list:
    """The devices of `hairpt devices --json` (dicts)."""
    proc = run_hairpt("devices", "--json", check=True)
    return json.loads(proc.stdout)["devices"]


@pytest.fixture(scope="session")
def has_native_lss(device_list) -> bool:
    return any(d.get("native_lss") for d in device_list)


@pytest.fixture(scope="module")
def probe():
    """The BSDF probe (hairpt probe-bsdf) that runs the shipped hair BSDF GLSL."""
    from hairlook.tools import bsdf_probe as hb

    return hb.BsdfProbe(require_hairpt_binary())


# ------------------------------------------------------------------------------------------------------------
# What the suite needs. A missing part fails the run at the start instead of turning tests into skips; only
# hardware that is truly absent (native LSS) is skipped, by the tests that need it, with the reason.
# ------------------------------------------------------------------------------------------------------------
REQUIRED_MODULES = {"pxr": "usd-core (USD assets)", "pyoidn": "pyoidn (render.denoise)",
                    "flip_evaluator": "flip-evaluator (hairlook trade)", "OpenImageIO": "OpenImageIO (images)",
                    "scipy": "scipy"}


def missing_parts() -> list[str]:
    from hairlook.prepare import bvh_order
    from hairlook.renderer import find_hairpt
    from hairlook.renderer.locate import not_found_message

    out = []
    if find_hairpt() is None:
        out.append(not_found_message())
    if not bvh_order.native_available():
        out.append("libhairlook_order.so (native segment order) not found or not loadable: build renderer_cpp "
                   "(make build) or set HAIRLOOK_ORDER_LIB")
    out += [f"Python module {m} missing: install {what} (pip install -e .[dev])"
            for m, what in REQUIRED_MODULES.items() if importlib.util.find_spec(m) is None]
    return out


def pytest_sessionstart(session):
    missing = missing_parts()
    if missing:
        pytest.exit("the test suite needs every part of hairlook; missing:\n  " + "\n  ".join(missing),
                    returncode=3)
