"""The service as a process: a crashing renderer, kill -9 mid-render then restart, Ctrl-C; and its bearer tokens
(the app in process)."""

from __future__ import annotations

import logging
import os
import signal
import time

from servicekit import InProcessService
from support import standin_env


def test_writes_need_the_bearer_token_and_it_is_never_logged(tmp_path, kit, caplog):
    """The app in process (routes and tokens; no workers), every log record of the service captured."""
    caplog.set_level(logging.DEBUG)
    with InProcessService(tmp_path / "auth", api_token="s3cret-token-a, s3cret-token-b") as s:
        _check_tokens(s.client, kit)
    assert caplog.records and "s3cret" not in caplog.text


def _check_tokens(c, kit) -> None:
    r = c.post("/v1/jobs", json=kit.tiny_job())
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert "bearer token is required" in r.json()["detail"]
    r = c.post("/v1/jobs", json=kit.tiny_job(), headers={"Authorization": "Bearer wrong"})
    assert r.status_code == 401 and r.json()["detail"] == "the bearer token is not valid"
    r = c.post("/v1/jobs", json=kit.tiny_job(), headers={"Authorization": "Basic s3cret-token-a"})
    assert r.status_code == 401
    r = c.post("/v1/jobs", json=kit.tiny_job(), headers={"Authorization": "Bearer s3cret-token-b"})
    assert r.status_code == 201
    job_id = r.json()["id"]
    assert c.post(f"/v1/jobs/{job_id}/cancel").status_code == 401
    assert c.post(f"/v1/jobs/{job_id}/cancel",
                  headers={"Authorization": "Bearer s3cret-token-a"}).json()["status"] == "canceled"
    assert c.post(f"/v1/jobs/{job_id}/retry").status_code == 401
    assert c.get(f"/v1/jobs/{job_id}").status_code == 200      # reads are open
    assert c.get("/v1/jobs").status_code == 200
    # Idempotency-Keys are per client (token): the same key from two clients names two jobs
    a = c.post("/v1/jobs", json=kit.tiny_job(), headers={"Authorization": "Bearer s3cret-token-a",
                                                          "Idempotency-Key": "k1"})
    b = c.post("/v1/jobs", json=kit.tiny_job(), headers={"Authorization": "Bearer s3cret-token-b",
                                                          "Idempotency-Key": "k1"})
    assert a.status_code == b.status_code == 201 and a.json()["id"] != b.json()["id"]


def test_a_crashing_renderer_fails_the_job_and_the_service_keeps_serving(make_server, kit):
    """The stand-in renderer segfaults in every render (after two progress events)."""
    s = make_server("crash", HAIRLOOK_LEASE_S="3", **standin_env("segv"))
    first = s.submit(kit.tiny_job(), max_attempts=2)
    done = s.wait(first["id"], timeout=60)
    assert done["status"] == "failed", done
    assert done["error"].startswith("renderer terminated by SIGSEGV"), done["error"]
    assert done["error_kind"] == "signal" and done["attempts"] == 2
    assert s.client.get("/healthz").json()["status"] == "ok"
    second = s.submit(kit.tiny_job(seed=5), max_attempts=1)
    assert s.wait(second["id"], timeout=60)["status"] == "failed"
    assert s.proc.poll() is None
    r = s.client.post(f"/v1/jobs/{first['id']}/retry")
    assert r.status_code == 200 and r.json()["attempts"] == 0


def test_kill_9_mid_render_then_restart_finishes_the_job_exactly_once(make_server, kit):
    s = make_server("kill9", HAIRLOOK_LEASE_S="2")
    job = s.submit(kit.tiny_job(width=32, height=32, spp=1000))   # 2-3 s on lavapipe: killed while it renders
    s.wait(job["id"], until=kit.rendering, timeout=60)
    time.sleep(0.5)
    s.kill9()
    for pid in kit.renderer_processes(s.data_dir):   # an orphaned hairpt of the killed server (none expected)
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    s.start()
    done = s.wait(job["id"], timeout=90)
    assert done["status"] == "succeeded", done
    assert done["attempts"] == 2                     # the killed attempt counted, the second one published
    assert [p.name for p in (s.data_dir / "outputs" / job["id"]).iterdir()] == ["2"]
    assert not list((s.data_dir / "tmp").glob(f"{job['id']}-*"))
    assert s.client.get(f"/v1/jobs/{job['id']}/outputs/render.exr").status_code == 200


def test_ctrl_c_during_a_render_stops_the_renderer_and_requeues_the_job(make_server, kit):
    s = make_server("sigint", HAIRLOOK_LEASE_S="3")
    job = s.submit(kit.tiny_job(width=32, height=32, spp=100000))
    s.wait(job["id"], until=kit.rendering, timeout=60)
    t0 = time.monotonic()
    assert s.stop() == 0
    assert time.monotonic() - t0 < 20
    assert not kit.renderer_processes(s.data_dir), "hairpt outlived the service"
    assert "stopping the workers" in s.log
    s.start()   # the job was handed back: queued again, with the interrupted attempt counted
    j = s.client.get(f"/v1/jobs/{job['id']}").json()
    assert j["status"] in ("queued", "running") and j["attempts"] in (1, 2)
    assert s.client.post(f"/v1/jobs/{job['id']}/cancel").status_code == 200
    assert s.wait(job["id"], timeout=30)["status"] == "canceled"
