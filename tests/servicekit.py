"""A real service for the tests that talk HTTP (api/, client/, web/): `python -m hairlook serve` in a subprocess on
a free port, its data in a temporary folder, the real hairpt (lavapipe on CI) unless told otherwise; started when
/healthz answers, stopped (SIGINT) by its owner. With the Celery queue (CeleryService): its broker a database of
the session's redis-server and `hairlook worker` processes (CeleryWorker) rendering for it."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import httpx
import pytest

from support import REPO_ROOT, VENV_PYTHON, build_job, free_port, hairpt_env

FINAL = {"succeeded", "failed", "canceled"}
WEB_TOKEN = "lookdev-token"       # the write token of the page tests' shared service (tests/web/conftest.py)


def tiny_job(**render) -> dict:
    """A render of a few seconds at most on lavapipe: 24x24 pixels, 2 spp unless told; rendered every time
    (``reuse`` false unless told: the tests submit the same tiny job again and again and watch it run)."""
    return build_job(render={"width": 24, "height": 24, "spp": 2, "reuse": False, **render})


def processes_mentioning(text: str) -> list[int]:
    """Pids of processes whose command line contains ``text`` (a job's tmp folder names its hairpt)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd:
            pids.append(int(entry.name))
    return pids


def renderer_processes(data_dir: Path) -> list[int]:
    """Pids of the hairpt processes of the service whose data folder is ``data_dir``: its warm renderers
    (``hairpt serve --pipeline-cache <data_dir>/pipeline-cache``) and one-shot renders (``--out <data_dir>/tmp/...``)."""
    return [pid for pid in processes_mentioning(str(data_dir)) if _is_hairpt(pid)]


def _is_hairpt(pid: int) -> bool:
    try:
        argv0 = (Path("/proc") / str(pid) / "cmdline").read_bytes().split(b"\0")[0]
    except OSError:
        return False
    return Path(argv0.decode(errors="replace")).name == "hairpt"


def rendering(job: dict) -> bool:
    """The job is running and its renderer has reported progress (it is really rendering)."""
    return job["status"] == "running" and (job.get("progress") or 0) > 0


class Server:
    def __init__(self, data_dir: Path, *, workers: int | None = 1, **env: str):
        self.data_dir = data_dir
        self.workers = workers
        self.env = hairpt_env(HAIRLOOK_DATA_DIR=str(data_dir), **env)
        for k in ("HAIRLOOK_DATABASE_URL", "HAIRLOOK_API_TOKEN", "HAIRLOOK_WORKERS", "HAIRLOOK_ASSET_ROOTS"):
            if k not in env:
                self.env.pop(k, None)
        self.proc: subprocess.Popen | None = None
        self.log_path = data_dir.parent / f"{data_dir.name}-server.log"
        self.client: httpx.Client | None = None

    @property
    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def start(self, timeout: float = 60.0) -> Server:
        self.port = free_port()
        args = [str(VENV_PYTHON), "-m", "hairlook", "serve", "--port", str(self.port)]
        if self.workers is not None:
            args += ["--workers", str(self.workers)]
        log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(args, cwd=REPO_ROOT, env=self.env, stdout=log, stderr=subprocess.STDOUT)
        log.close()
        self.client = httpx.Client(base_url=f"http://127.0.0.1:{self.port}", timeout=30.0)
        return self.wait_healthy("hairlook serve", timeout)

    def wait_healthy(self, what: str, timeout: float) -> Server:
        """Until /healthz answers 200; a failure naming ``what`` with the log when it exits or times out."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                pytest.fail(f"{what} exited with {self.proc.returncode}:\n{self.log[-4000:]}")
            try:
                if self.client.get("/healthz").status_code == 200 and self._workers_ready():
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        pytest.fail(f"{what} did not answer /healthz (with its workers registered) in {timeout} s:\n"
                    f"{self.log[-4000:]}")

    def _workers_ready(self) -> bool:
        """Every embedded worker has registered (its renderer warmed up first)."""
        expected = self.client.get("/healthz").json().get("workers", 0)
        if not expected:
            return True
        listed = self.client.get("/v1/workers").json()["workers"]
        return sum(1 for w in listed if w.get("embedded")) >= expected

    def stop(self, timeout: float = 30.0) -> int | None:
        """Ctrl-C (SIGINT); returns the exit code (SIGKILL after ``timeout``: then a failure is raised)."""
        if self.client is not None:
            self.client.close()
        if self.proc is None or self.proc.poll() is not None:
            return None if self.proc is None else self.proc.returncode
        self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"hairlook serve did not stop within {timeout} s of SIGINT:\n"
                                 f"{self.log[-4000:]}") from None

    def kill9(self) -> None:
        assert self.proc is not None
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)
        if self.client is not None:
            self.client.close()

    # ------------------------------------------------------------------------------------------ helpers
    def submit(self, job: dict, **params) -> dict:
        r = self.client.post("/v1/jobs", json=job, params=params)
        assert r.status_code == 201, r.text
        return r.json()

    def wait(self, job_id: str, until=lambda j: j["status"] in FINAL, timeout: float = 90.0) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            j = self.client.get(f"/v1/jobs/{job_id}").json()
            if until(j):
                return j
            if time.monotonic() > deadline:
                raise AssertionError(f"job {job_id} still {j['status']} after {timeout} s: {j}\n{self.log[-3000:]}")
            time.sleep(0.1)


# ------------------------------------------------------------------------------------------------ in process
def app_settings(data_dir: Path, **fields):
    """Settings of a service in ``data_dir`` (SQLite store there), nothing taken from the caller's HAIRLOOK_*
    service variables: no tokens, no asset roots, the embedded queue, unless ``fields`` say otherwise."""
    from hairlook.config import Settings

    base = {"data_dir": data_dir, "database_url": None, "api_token": (), "worker_token": (), "asset_roots": None,
            "queue": "embedded", "workers": 0}
    return Settings(**{**base, **fields})


class InProcessService:
    """The service's app (hairlook.api.app.create_app with app_settings, start_workers=False) behind starlette's
    TestClient, for the tests where a server process adds nothing: routes, validation, 4xx bodies, listings,
    pagination, tokens, OpenAPI. Nothing renders (jobs stay queued). ``client`` is an httpx client like
    Server.client (base URL http://testserver; a server error is a 500 response, as over HTTP)."""

    def __init__(self, data_dir: Path, **fields):
        import warnings

        with warnings.catch_warnings():     # starlette's note that it would rather drive httpx2
            warnings.filterwarnings("ignore", message="Using `httpx` with `starlette.testclient`")
            from starlette.testclient import TestClient

        from hairlook.api.app import create_app

        self.data_dir = Path(data_dir)
        self.settings = app_settings(self.data_dir, **fields)
        self.app = create_app(self.settings, start_workers=False)
        self.client = TestClient(self.app, raise_server_exceptions=False)

    def __enter__(self) -> InProcessService:
        self.client.__enter__()          # the lifespan: opens the store
        return self

    def __exit__(self, *exc) -> None:
        self.client.__exit__(*exc)

    def submit(self, job: dict, **params) -> dict:
        r = self.client.post("/v1/jobs", json=job, params=params)
        assert r.status_code == 201, r.text
        return r.json()


# ------------------------------------------------------------------------------------------------ Celery
WORKER_TOKEN = "worker-secret-7c1d"
API_TOKEN = "api-secret-91ab"


class CeleryWorker:
    """`python -m hairlook worker` in its own session (so kill -9 of the group takes its prefork child too)."""

    def __init__(self, root: Path, name: str, server_url: str, broker: str, **env: str):
        self.name = name
        self.data_dir = root / name
        self.log_path = root / f"{name}-worker.log"
        env = {"HAIRLOOK_WORKER_TOKEN": WORKER_TOKEN, **env}
        self.env = hairpt_env(HAIRLOOK_DATA_DIR=str(self.data_dir), HAIRLOOK_SERVER=server_url,
                              HAIRLOOK_BROKER_URL=broker, **env)
        for k in ("HAIRLOOK_DATABASE_URL", "HAIRLOOK_API_TOKEN", "HAIRLOOK_QUEUE"):
            self.env.pop(k, None)
        self.proc: subprocess.Popen | None = None

    def start(self, *args: str) -> CeleryWorker:
        log = open(self.log_path, "ab")
        self.proc = subprocess.Popen([str(VENV_PYTHON), "-m", "hairlook", "worker", *args], cwd=REPO_ROOT,
                                     env=self.env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        log.close()
        return self

    @property
    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def children(self) -> list[int]:
        """The prefork pool's process (the one that runs the task and hairpt's parent)."""
        if self.proc is None:
            return []
        try:
            text = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children").read_text()
        except OSError:
            return []
        return [int(p) for p in text.split()]

    def kill_group(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()


def wait_registered(s: Server, n: int, timeout: float = 60.0) -> list[dict]:
    """The Celery workers in /v1/workers once there are at least ``n``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ws = [w for w in s.client.get("/v1/workers").json()["workers"] if w["id"].endswith("-celery")]
        if len(ws) >= n:
            return ws
        time.sleep(0.2)
    raise AssertionError(f"{n} worker(s) did not register within {timeout} s:\n{s.log[-3000:]}")


class CeleryService:
    """`hairlook serve` on the Celery queue, its broker a database of its own in the session's redis-server, and
    the `hairlook worker` processes that render for it (tokens API_TOKEN and WORKER_TOKEN, lease 3 s)."""

    def __init__(self, root: Path, redis):
        self.root = root
        self.redis = redis
        self.db = redis.database()
        self.broker = redis.url_for(self.db)
        self.server: Server | None = None
        self.workers: list[CeleryWorker] = []

    def start(self, name: str = "api", **env: str) -> Server:
        env = {"HAIRLOOK_QUEUE": "celery", "HAIRLOOK_BROKER_URL": self.broker, "HAIRLOOK_WORKER_TOKEN": WORKER_TOKEN,
               "HAIRLOOK_API_TOKEN": API_TOKEN, "HAIRLOOK_LEASE_S": "3", **env}
        self.server = Server(self.root / name, workers=None, **env)
        self.server.start()
        self.server.client.headers["Authorization"] = f"Bearer {API_TOKEN}"
        return self.server

    def worker(self, name: str, *args: str, **env: str) -> CeleryWorker:
        assert self.server is not None, "start the API first"
        w = CeleryWorker(self.root, name, f"http://127.0.0.1:{self.server.port}", self.broker,
                         **{"HAIRLOOK_LEASE_S": "3", **env})
        self.workers.append(w)
        return w.start(*args)

    def stop(self) -> None:
        for w in self.workers:
            w.stop()
        if self.server is not None:
            self.server.stop()
