"""The client tests run `hairlook submit|jobs|job ...` against a real service: the Server of tests/servicekit.py
(`hairlook serve` on a free port, data in tmp_path; its renders on the stand-in renderer, since the client never
looks at pixels). ``ck.run`` calls the command line's ``main`` in this process (its own environment, working
folder, stdout and stderr: what a subprocess would get, without the interpreter's start-up); ``ck.start`` runs
`python -m hairlook` as a subprocess (the waiting submits that run beside the test, and the entry point itself)."""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
from pathlib import Path
from types import SimpleNamespace

import pytest

import servicekit as api
from support import REPO_ROOT, VENV_PYTHON, hairpt_env, standin_env

Server = api.Server
TOKEN = "tok-client-7f3a9c"


def cli_env(**extra: str) -> dict:
    """The CLI's environment: none of the caller's HAIRLOOK_SERVER / HAIRLOOK_API_TOKEN, plus ``extra``."""
    env = hairpt_env()
    for k in ("HAIRLOOK_SERVER", "HAIRLOOK_API_TOKEN"):
        env.pop(k, None)
    env.update(extra)
    return env


def run_cli(*args: str, cwd: Path | None = None, env: dict | None = None, timeout: float = 180.0):
    """`hairlook ARGS` in this process -> CompletedProcess (text); the token never appears in its output.
    (``timeout`` is the subprocess form's; in process the command's own time limits apply.)"""
    from hairlook.cli import main

    out, err = io.StringIO(), io.StringIO()
    saved_env, saved_cwd = dict(os.environ), os.getcwd()
    os.environ.clear()
    os.environ.update(env if env is not None else cli_env())
    os.chdir(cwd or REPO_ROOT)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main([str(a) for a in args])
            except SystemExit as e:          # argparse's usage errors
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    finally:
        os.chdir(saved_cwd)
        os.environ.clear()
        os.environ.update(saved_env)
    proc = subprocess.CompletedProcess(["hairlook", *map(str, args)], code, out.getvalue(), err.getvalue())
    assert TOKEN not in proc.stdout + proc.stderr, "the token was printed"
    return proc


def start_cli(*args: str, cwd: Path | None = None, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen([str(VENV_PYTHON), "-m", "hairlook", *map(str, args)], cwd=cwd or REPO_ROOT,
                            env=env if env is not None else cli_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


@pytest.fixture(scope="session")
def ck():
    """What the client tests share (conftest modules are not importable by name)."""
    return SimpleNamespace(api=api, Server=Server, tiny_job=api.tiny_job, free_port=api.free_port, TOKEN=TOKEN,
                           run=run_cli, start=start_cli, env=cli_env)


@pytest.fixture(scope="module")
def auth_server(tmp_path_factory):
    """A service with one worker whose writes need a bearer token (TOKEN is the second of two)."""
    s = Server(tmp_path_factory.mktemp("client") / "svc", workers=1, HAIRLOOK_API_TOKEN=f"other-token,{TOKEN}",
               **standin_env())
    s.start()
    yield s
    s.stop()


@pytest.fixture(scope="module")
def queue_server(tmp_path_factory):
    """A service without workers (jobs stay queued) and without tokens."""
    s = Server(tmp_path_factory.mktemp("client-queue") / "svc", workers=0)
    s.start()
    yield s
    s.stop()


@pytest.fixture
def url():
    return lambda server: f"http://127.0.0.1:{server.port}"

