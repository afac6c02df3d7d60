"""The distributed queue with real parts: Debian's redis-server (one for the session, a database per service),
`hairlook serve` with HAIRLOOK_QUEUE=celery on a real uvicorn, `hairlook worker` Celery processes rendering on
lavapipe and talking to the API over HTTP only.

On the session's shared Celery service (conftest's ``celery_stack``: one API, one worker): a job renders through a
worker and its outputs download; capability routing (a job that needs native LSS never reaches a lavapipe worker,
one that needs lavapipe does); the worker's registration (devices, queues) in /v1/workers; a resubmitted job is
answered from the first result; the internal routes need the worker token; a cancel reaches a distributed render.
On services of their own: a lost broker message is sent again; kill -9 of worker processes (a render's prefork
child, a whole worker) mid-render leaves every job succeeded exactly once: a few scripted kills over 4 jobs here,
random kills over 22 jobs in the slow variant (make test-all), and kill -9 of the embedded service over 20 jobs
(slow; its short variant is test_service_lifecycle.py's kill -9 mid-render).
"""

from __future__ import annotations

import os
import random
import signal
import time

import OpenImageIO as oiio
import pytest

from servicekit import API_TOKEN, WORKER_TOKEN, wait_registered


def _metric(s, line_prefix: str) -> float:
    """The value of the /metrics sample whose line starts with ``line_prefix`` (0 when absent)."""
    for line in s.client.get("/metrics").text.splitlines():
        if line.startswith(line_prefix + " "):
            return float(line.split()[-1])
    return 0.0


def test_a_job_renders_on_a_celery_worker_and_capabilities_route_it(celery_stack, kit, tmp_path):
    s, (w,) = celery_stack.server, celery_stack.workers
    (reg,) = wait_registered(s, 1)
    assert reg["embedded"] is False
    assert "hairlook.any" in reg["queues"] and "hairlook.lavapipe" in reg["queues"]
    assert "hairlook.native_lss" not in reg["queues"]
    dev = reg["devices"][0]
    assert dev["backend"] == "lavapipe" and dev["native_lss"] is False and dev["memory"]["device_local_bytes"] > 0

    succeeded = 'hairlook_render_seconds_count{outcome="succeeded"}'
    before = {k: _metric(s, k) for k in (succeeded, "hairlook_queue_wait_seconds_count")}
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
    assert {k: _metric(s, k) - v for k, v in before.items()} == {k: 2.0 for k in before}
    assert _metric(s, 'hairlook_workers{activity="idle"}') == 1.0
    assert s.client.post(f"/v1/jobs/{native['id']}/cancel").json()["status"] == "canceled"   # the next test's queue


def test_a_resubmitted_job_is_answered_by_the_api_without_a_render(celery_stack, kit):
    """The worker keys the job, the API finds the earlier result (POST /v1/internal/jobs/{id}/reuse) and
    publishes its outputs as this job's; the worker uploads nothing."""
    s, (w,) = celery_stack.server, celery_stack.workers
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


def test_internal_routes_need_the_worker_token(celery_stack, kit):
    s = celery_stack.server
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


def test_a_cancel_stops_a_distributed_render(celery_stack, kit):
    s, (w,) = celery_stack.server, celery_stack.workers
    job = s.submit(kit.tiny_job(width=32, height=32, spp=100000))
    s.wait(job["id"], until=lambda j: j["status"] == "running" and j["progress"] > 0, timeout=90)
    assert s.client.post(f"/v1/jobs/{job['id']}/cancel").status_code == 200
    done = s.wait(job["id"], timeout=30)
    assert done["status"] == "canceled", (done, w.log[-2000:])
    time.sleep(1)
    assert not kit.processes_mentioning(str(w.data_dir / "tmp" / job["id"])), "hairpt outlived the cancel"


def test_a_lost_broker_message_is_sent_again(celery_service, kit):
    s = celery_service.start(HAIRLOOK_REDISPATCH_S="2")
    redis, db = celery_service.redis, celery_service.db
    jobs = [s.submit(kit.tiny_job(seed=i)) for i in range(3)]
    deadline = time.monotonic() + 20
    while _messages(redis, db, "hairlook.any") < 3 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _messages(redis, db, "hairlook.any") == 3        # sent, nobody consumes yet
    assert redis.cli("flushdb", db=db) == "OK"               # the broker loses every message
    time.sleep(2.5)
    celery_service.worker("w1")
    for job in jobs:
        done = s.wait(job["id"], timeout=120)
        assert done["status"] == "succeeded" and done["attempts"] == 1, done


def _messages(redis, db: int, queue: str) -> int:
    """Messages waiting in a queue: the broker keeps one list per priority level (``queue``, ``queue:1`` ...)."""
    keys = [k for k in redis.cli("--raw", "keys", f"{queue}*", db=db).split()
            if k == queue or k.startswith(queue + ":")]
    return sum(int(redis.cli("llen", k, db=db) or 0) for k in keys)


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


def _wait_rendering(s, jobs, timeout: float = 60.0) -> dict:
    """A job of ``jobs`` whose renderer has reported progress."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for job in jobs:
            j = s.client.get(f"/v1/jobs/{job['id']}").json()
            if j["status"] == "running" and (j.get("progress") or 0) > 0:
                return j
        time.sleep(0.05)
    raise AssertionError(f"no job was rendering within {timeout} s:\n{s.log[-3000:]}")


def test_kill_9_of_celery_workers_mid_render_loses_and_duplicates_nothing(celery_service, kit):
    """The short variant: two workers, 4 jobs; kill -9 of the render process (prefork child) of every busy worker
    mid-render, then of a whole worker mid-render (started again); every job succeeds exactly once. Leases of
    1.5 s, so the killed attempts go back to the queue soon (a lease lost to a late renewal is one more attempt,
    which the test allows)."""
    s = celery_service.start(HAIRLOOK_LEASE_S="1.5")
    workers = [celery_service.worker(name, HAIRLOOK_LEASE_S="1.5") for name in ("w1", "w2")]
    wait_registered(s, 2)
    jobs = [s.submit(kit.tiny_job(width=32, height=32, spp=400, seed=i), max_attempts=10) for i in range(4)]
    _wait_rendering(s, jobs)
    children = [pid for w in workers for pid in w.children()]
    assert children, "no prefork child to kill"
    for pid in children:
        os.kill(pid, signal.SIGKILL)
    _wait_rendering(s, jobs)
    workers[0].kill_group()
    workers[0].start()
    for job in jobs:
        done = s.wait(job["id"], timeout=180)
        assert done["status"] == "succeeded", (done, workers[0].log[-2000:], workers[1].log[-2000:])
    assert sum(s.client.get(f"/v1/jobs/{j['id']}").json()["attempts"] for j in jobs) > len(jobs), \
        "no kill hit a render"
    _assert_one_result_each(s, jobs)


@pytest.mark.slow
def test_kill_9_of_celery_workers_over_20_jobs_loses_and_duplicates_nothing(celery_service, kit):
    s = celery_service.start()
    workers = [celery_service.worker("w1"), celery_service.worker("w2")]
    wait_registered(s, 2)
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


@pytest.mark.slow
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
