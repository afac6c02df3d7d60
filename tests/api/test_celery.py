"""The distributed queue with real parts: Debian's redis-server, `hairlook serve` with HAIRLOOK_QUEUE=celery on a
real uvicorn, `hairlook worker` Celery processes rendering on lavapipe and talking to the API over HTTP only.

Covered: a job renders through a worker and its outputs download; capability routing (a job that needs native
LSS never reaches a lavapipe worker, one that needs lavapipe does); the worker's registration (devices, queues)
in /v1/workers; a cancel reaches a distributed render; a lost broker message is sent again; kill -9 of worker
processes at random points over 20+ jobs leaves every job succeeded exactly once.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import time
from pathlib import Path

import OpenImageIO as oiio
import pytest

from redisserver import RedisServer
from support import REPO_ROOT, VENV_PYTHON, hairpt_env

WORKER_TOKEN = "worker-secret-7c1d"
API_TOKEN = "api-secret-91ab"


class CeleryWorker:
    """`python -m hairlook worker` in its own session (so kill -9 of the group takes its prefork child too)."""

    def __init__(self, root: Path, name: str, server_url: str, broker: str, **env: str):
        self.name = name
        self.data_dir = root / name
        self.log_path = root / f"{name}-worker.log"
        self.env = hairpt_env(HAIRLOOK_DATA_DIR=str(self.data_dir), HAIRLOOK_SERVER=server_url,
                              HAIRLOOK_BROKER_URL=broker, HAIRLOOK_WORKER_TOKEN=WORKER_TOKEN, **env)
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


@pytest.fixture
def redis(tmp_path):
    r = RedisServer(tmp_path / "redis").start()
    yield r
    r.stop()


@pytest.fixture
def celery_service(tmp_path, make_server, redis):
    """start(**env) -> the API on the Celery queue; worker(name, *args, **env) -> a started worker."""
    workers: list[CeleryWorker] = []
    holder: dict = {}

    def start(**env: str):
        env = {"HAIRLOOK_QUEUE": "celery", "HAIRLOOK_BROKER_URL": redis.url, "HAIRLOOK_WORKER_TOKEN": WORKER_TOKEN,
               "HAIRLOOK_API_TOKEN": API_TOKEN, "HAIRLOOK_LEASE_S": "3", **env}
        s = make_server("api", workers=None, **env)
        s.client.headers["Authorization"] = f"Bearer {API_TOKEN}"
        holder["server"] = s
        return s

    def worker(name: str, *args: str, **env: str) -> CeleryWorker:
        s = holder["server"]
        w = CeleryWorker(tmp_path, name, f"http://127.0.0.1:{s.port}", redis.url, HAIRLOOK_LEASE_S="3", **env)
        workers.append(w)
        return w.start(*args)

    start.worker = worker
    start.workers = workers
    yield start
    for w in workers:
        w.stop()


def _wait_registered(s, n: int, timeout: float = 60.0) -> list[dict]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ws = [w for w in s.client.get("/v1/workers").json()["workers"] if w["id"].endswith("-celery")]
        if len(ws) >= n:
            return ws
        time.sleep(0.2)
    raise AssertionError(f"{n} worker(s) did not register within {timeout} s:\n{s.log[-3000:]}")


def test_a_job_renders_on_a_celery_worker_and_capabilities_route_it(celery_service, kit, tmp_path):
    s = celery_service()
    w = celery_service.worker("w1")
    (reg,) = _wait_registered(s, 1)
    assert reg["embedded"] is False
    assert "hairlook.any" in reg["queues"] and "hairlook.lavapipe" in reg["queues"]
    assert "hairlook.native_lss" not in reg["queues"]
    dev = reg["devices"][0]
    assert dev["backend"] == "lavapipe" and dev["native_lss"] is False and dev["memory"]["device_local_bytes"] > 0

    plain = s.submit(kit.tiny_job())
    on_lavapipe = s.submit(kit.tiny_job(seed=3), requires="lavapipe")
    native = s.submit(kit.tiny_job(seed=4), requires="native_lss")
    for job in (plain, on_lavapipe):
        done = s.wait(job["id"], timeout=120)
        assert done["status"] == "succeeded", (done, w.log[-3000:])
        assert done["worker"] == reg["id"] and done["device"] == dev["uuid"] and done["attempts"] == 1
        exr = s.client.get(f"/v1/jobs/{job['id']}/outputs/render.exr")
        assert exr.status_code == 200
        path = tmp_path / f"{job['id']}.exr"
        path.write_bytes(exr.content)
        img = oiio.ImageBuf(str(path))
        assert not img.has_error and img.spec().width == 24 and img.spec().nchannels >= 3
        assert oiio.ImageBufAlgo.computePixelStats(img).max[0] > 0
        assert s.client.get(f"/v1/jobs/{job['id']}/outputs/metrics.json").json()["timings_ms"]
        assert s.client.get(f"/v1/jobs/{job['id']}/outputs/preview.png").content[:4] == b"\x89PNG"
    # the job that needs native LSS waits for a worker that has it: no lavapipe worker takes it
    time.sleep(3)
    j = s.client.get(f"/v1/jobs/{native['id']}").json()
    assert j["status"] == "queued" and j["attempts"] == 0
    # the API alone wrote the outputs; the worker's own folder holds no result
    assert (s.data_dir / "outputs" / plain["id"] / "1" / "render.exr").is_file()
    assert not list((w.data_dir / "tmp").iterdir())
    metrics = s.client.get("/metrics").text
    assert 'hairlook_render_seconds_count{outcome="succeeded"} 2.0' in metrics
    assert 'hairlook_workers{activity="idle"} 1.0' in metrics
    assert "hairlook_queue_wait_seconds_count 2.0" in metrics


def test_a_resubmitted_job_is_answered_by_the_api_without_a_render(celery_service, kit):
    """The worker keys the job, the API finds the earlier result (POST /v1/internal/jobs/{id}/reuse) and
    publishes its outputs as this job's; the worker uploads nothing."""
    s = celery_service()
    w = celery_service.worker("w1")
    _wait_registered(s, 1)
    doc = kit.tiny_job(width=16, height=16, spp=1, seed=505, reuse=True)
    first = s.wait(s.submit(doc)["id"], timeout=120)
    again = s.wait(s.submit(doc)["id"], timeout=120)
    assert first["status"] == again["status"] == "succeeded", (again, w.log[-3000:])
    assert first["reused_from"] is None and len(first["reuse_key"]) == 64
    assert again["reused_from"] == first["id"] and again["reuse_key"] == first["reuse_key"]
    assert s.client.get(f"/v1/jobs/{again['id']}/outputs/metrics.json").json()["reused"] == {"from": first["id"]}
    forced = s.wait(s.submit({**doc, "render": {**doc["render"], "reuse": False}})["id"], timeout=120)
    assert forced["status"] == "succeeded" and forced["reused_from"] is None and forced["reuse_key"] is None
    assert not list((w.data_dir / "tmp").iterdir())


def test_internal_routes_need_the_worker_token(celery_service, kit):
    s = celery_service()
    job = s.submit(kit.tiny_job())
    body = {"worker_id": "intruder", "capabilities": []}
    for headers in ({}, {"Authorization": "Bearer wrong"}):
        r = s.client.post(f"/v1/internal/jobs/{job['id']}/claim", json=body, headers=headers)
        assert r.status_code == 401
    # an API token is not a worker token when the service has worker tokens
    r = s.client.post(f"/v1/internal/jobs/{job['id']}/claim", json=body)
    assert r.status_code == 401
    assert WORKER_TOKEN not in s.log and API_TOKEN not in s.log
    ok = s.client.post(f"/v1/internal/jobs/{job['id']}/claim", json={**body, "worker_id": "bad id/.."},
                       headers={"Authorization": f"Bearer {WORKER_TOKEN}"})
    assert ok.status_code == 422 and "worker_id" in ok.text


def test_a_cancel_stops_a_distributed_render(celery_service, kit):
    s = celery_service()
    w = celery_service.worker("w1")
    _wait_registered(s, 1)
    job = s.submit(kit.tiny_job(width=32, height=32, spp=100000))
    s.wait(job["id"], until=lambda j: j["status"] == "running" and j["progress"] > 0, timeout=90)
    assert s.client.post(f"/v1/jobs/{job['id']}/cancel").status_code == 200
    done = s.wait(job["id"], timeout=30)
    assert done["status"] == "canceled", (done, w.log[-2000:])
    time.sleep(1)
    assert not kit.processes_mentioning(str(w.data_dir / "tmp" / job["id"])), "hairpt outlived the cancel"


def test_a_lost_broker_message_is_sent_again(celery_service, kit, redis):
    s = celery_service(HAIRLOOK_REDISPATCH_S="2")
    jobs = [s.submit(kit.tiny_job(seed=i)) for i in range(3)]
    deadline = time.monotonic() + 20
    while _messages(redis, "hairlook.any") < 3 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _messages(redis, "hairlook.any") == 3           # sent, nobody consumes yet
    assert redis.cli("flushall") == "OK"                     # the broker loses every message
    time.sleep(2.5)
    celery_service.worker("w1")
    for job in jobs:
        done = s.wait(job["id"], timeout=120)
        assert done["status"] == "succeeded" and done["attempts"] == 1, done


def _messages(redis, queue: str) -> int:
    """Messages waiting in a queue: the broker keeps one list per priority level (``queue``, ``queue:1`` ...)."""
    keys = [k for k in redis.cli("--raw", "keys", f"{queue}*").split() if k == queue or k.startswith(queue + ":")]
    return sum(int(redis.cli("llen", k) or 0) for k in keys)


def _kill_at_random(workers, stop_at: float, rng: random.Random, log: list[str]) -> None:
    """Kill a busy worker's render process (its prefork child) or the whole worker, then bring it back."""
    while time.monotonic() < stop_at:
        time.sleep(rng.uniform(0.8, 2.5))
        w = rng.choice(workers)
        if rng.random() < 0.5 and w.children():
            for pid in w.children():
                os.kill(pid, signal.SIGKILL)
            log.append(f"{w.name}: child")
        else:
            w.kill_group()
            log.append(f"{w.name}: whole worker")
            w.start()


def test_kill_9_of_celery_workers_over_20_jobs_loses_and_duplicates_nothing(celery_service, kit):
    s = celery_service()
    workers = [celery_service.worker("w1"), celery_service.worker("w2")]
    _wait_registered(s, 2)
    jobs = [s.submit(kit.tiny_job(width=32, height=32, spp=24, seed=i), max_attempts=10) for i in range(22)]
    rng = random.Random(20261216)
    kills: list[str] = []
    deadline = time.monotonic() + 400
    start = time.monotonic()
    # kill at random for the first part of the run, then let the rest finish
    while time.monotonic() - start < 25:
        _kill_at_random(workers, time.monotonic() + 1, rng, kills)
    assert len(kills) >= 8, kills
    for job in jobs:
        done = s.wait(job["id"], timeout=max(5.0, deadline - time.monotonic()))
        assert done["status"] == "succeeded", (done, kills)
    _assert_one_result_each(s, jobs)


def test_kill_9_of_the_embedded_service_over_20_jobs_loses_and_duplicates_nothing(make_server, kit):
    s = make_server("embedded-kill9", workers=1, HAIRLOOK_LEASE_S="2")
    jobs = [s.submit(kit.tiny_job(width=32, height=32, spp=24, seed=i), max_attempts=10) for i in range(20)]
    rng = random.Random(161220)
    kills = 0
    t0 = time.monotonic()
    while time.monotonic() - t0 < 30 and kills < 6:
        time.sleep(rng.uniform(1.0, 3.0))
        s.kill9()
        kills += 1
        s.start()
    for job in jobs:
        done = s.wait(job["id"], timeout=300)
        assert done["status"] == "succeeded", done
    assert kills >= 4
    _assert_one_result_each(s, jobs)


def _assert_one_result_each(s, jobs) -> None:
    outputs = s.data_dir / "outputs"
    for job in jobs:
        j = s.client.get(f"/v1/jobs/{job['id']}").json()
        folders = [p.name for p in (outputs / job["id"]).iterdir()]
        assert folders == [str(j["attempts"])], (job["id"], folders, j["attempts"])   # one result, the last
        assert (outputs / job["id"] / folders[0] / "render.exr").is_file()
    assert sorted(p.name for p in outputs.iterdir()) == sorted(j["id"] for j in jobs)
    listed = s.client.get("/v1/jobs", params={"status": "succeeded", "limit": 500}).json()["jobs"]
    assert len(listed) == len(jobs) and len({j["id"] for j in listed}) == len(jobs)
    assert not [p for p in (s.data_dir / "tmp").iterdir() if p.name.split("-")[0] in {j["id"] for j in jobs}]
