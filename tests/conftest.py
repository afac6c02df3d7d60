"""Shared pytest fixtures for hairlook."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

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
    """Path of the hairpt renderer binary; skips the test when it is not built."""
    exe = os.environ.get("HAIRLOOK_HAIRPT") or (
        str(REPO_ROOT / "build" / "hairpt") if (REPO_ROOT / "build" / "hairpt").is_file() else shutil.which("hairpt"))
    if not exe or not Path(exe).is_file():
        pytest.skip("hairpt is not built")
    return exe
