"""Progressive previews through the service, real parts only: `hairlook serve` on a real uvicorn with the embedded
pool, and with the Celery queue (Debian's redis-server, a `hairlook worker` process that uploads its previews over
HTTP), the real hairpt on lavapipe.

The job's events stream sends a ``preview`` event (url, spp, ...) for each progressive preview, with more samples
each time; the URL serves that PNG while the job runs; once the job has succeeded the URL leads to the result
(303 to outputs/render.png) and the job's outputs hold no preview. Only the lease holder's previews are taken.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import httpx
import pytest

from servicekit import Server
from support import REPO_ROOT, VENV_PYTHON, build_job, hairpt_env

# 24 two-sample batches of 144 x 112: a second or more on lavapipe, several previews at >= 250 ms
SLOW = {"width": 144, "height": 112, "spp": 48, "spp_per_batch": 2, "reuse": False}
PNG = b"\x89PNG\r\n\x1a\n"


def follow(s: Server, job_id: str, on_preview=None, timeout: float = 120.0) -> list[tuple[str, dict]]:
    """Every event of the job's stream until it ends; ``on_preview(data)`` is called as each preview arrives."""
    events: list[tuple[str, dict]] = []
    name = None
    with httpx.stream("GET", f"http://127.0.0.1:{s.port}/v1/jobs/{job_id}/events", timeout=timeout,
                      headers=dict(s.client.headers)) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        for line in r.iter_lines():
            if line.startswith("event:"):
                name = line[6:].strip()
            elif line.startswith("data:"):
                data = json.loads(line[5:])
                events.append((name, data))
                if name == "preview" and on_preview is not None:
                    on_preview(data)
    return events


def check_previews(s: Server, job_id: str, events: list[tuple[str, dict]], fetched: list) -> list[dict]:
    previews = [d for n, d in events if n == "preview"]
    assert len(previews) >= 2, f"{len(previews)} preview event(s): {events}"
    spp = [p["spp"] for p in previews]
    assert spp == sorted(set(spp)) and 0 < spp[0] and spp[-1] < SLOW["spp"], spp
    for p in previews:
        assert p["url"] == f"/v1/jobs/{job_id}/progress.png?attempt=1&spp={p['spp']}"
        assert p["spp_total"] == SLOW["spp"] and (p["width"], p["height"]) == (SLOW["width"], SLOW["height"])
        assert p["attempt"] == 1 and p["id"] == job_id
    # every preview seen while the job ran was a PNG of at least the samples its event named
    assert fetched, "no preview was fetched while the job ran"
    for p, r in fetched:
        if r.status_code == 200:
            assert r.content.startswith(PNG) and r.headers["cache-control"] == "no-store"
            assert int(r.headers["x-hairlook-samples"]) >= p["spp"]
    assert sum(r.status_code == 200 for _, r in fetched) >= 1
    # the stream's order: running, previews, then the final status last
    names = [n for n, _ in events]
    assert names.index("preview") > names.index("status") and names[-1] == "status"
    assert events[-1][1]["status"] == "succeeded"
    return previews


def check_result_is_not_a_preview(s: Server, job_id: str, outputs_root: Path) -> None:
    job = s.client.get(f"/v1/jobs/{job_id}").json()
    assert job["status"] == "succeeded"
    assert not any("progress" in n for n in job["outputs"])
    r = s.client.get(f"/v1/jobs/{job_id}/progress.png", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == f"/v1/jobs/{job_id}/outputs/render.png"
    assert s.client.get(f"/v1/jobs/{job_id}/progress.png", follow_redirects=True).content == \
        s.client.get(f"/v1/jobs/{job_id}/outputs/render.png").content
    folder = outputs_root / job_id
    deadline = time.monotonic() + 5   # the progress preview is removed right after the result is recorded
    while sorted(p.name for p in folder.iterdir()) != ["1"]:
        assert time.monotonic() < deadline, sorted(p.name for p in folder.iterdir())
        time.sleep(0.01)
    assert sorted(p.name for p in (folder / "1").iterdir()) == ["metrics.json", "render.exr", "render.png"]


def test_embedded_worker_previews_reach_the_events_stream(make_server):
    s = make_server(HAIRLOOK_LEASE_S="5")
    job = s.submit(build_job(render=SLOW))
    fetched = []
    events = follow(s, job["id"], lambda d: fetched.append((d, s.client.get(d["url"]))))
    check_previews(s, job["id"], events, fetched)
    check_result_is_not_a_preview(s, job["id"], s.data_dir / "outputs")


def test_the_progress_preview_route_and_the_internal_upload_refuse_what_is_not_current(make_server, redis_server):
    # the internal API exists on the celery queue only; no worker consumes it here: the test plays the worker
    s = make_server(workers=0, HAIRLOOK_LEASE_S="5", HAIRLOOK_QUEUE="celery",
                    HAIRLOOK_BROKER_URL=redis_server.url_for(redis_server.database()))
    job = s.submit(build_job(render=SLOW))
    jid = job["id"]
    r = s.client.get(f"/v1/jobs/{jid}/progress.png")
    assert r.status_code == 404 and "queued" in r.json()["detail"]
    assert s.client.get("/v1/jobs/0123abcd/progress.png").status_code == 404
    url = f"/v1/internal/jobs/{jid}/preview"
    q = {"worker_id": "w-1", "attempt": 1, "samples": 2, "spp": 48}
    png_headers = {"Content-Type": "image/png"}
    # a queued job: nobody holds its lease
    r = s.client.post(url, params=q, content=PNG + b"x", headers=png_headers)
    assert r.status_code == 409 and "does not hold the lease" in r.json()["detail"]
    # claimed by w-1 (as a distributed worker claims): its preview is taken, a stranger's is not
    claim = s.client.post(f"/v1/internal/jobs/{jid}/claim", json={"worker_id": "w-1", "capabilities": []})
    assert claim.status_code == 200, claim.text
    assert s.client.post(url, params={**q, "worker_id": "w-2"}, content=PNG + b"x",
                         headers=png_headers).status_code == 409
    assert s.client.post(url, params={**q, "attempt": 2}, content=PNG + b"x", headers=png_headers).status_code == 409
    assert s.client.post(url, params=q, content=b"GIF89a", headers=png_headers).status_code == 422
    assert s.client.post(url, params=q, content=PNG, headers={"Content-Type": "image/gif"}).status_code == 415
    assert s.client.post(url, params={**q, "samples": -1}, content=PNG, headers=png_headers).status_code == 422
    r = s.client.post(url, params=q, content=PNG + b"frame-2", headers=png_headers)
    assert r.status_code == 200, r.text
    got = s.client.get(f"/v1/jobs/{jid}/progress.png?spp=2")
    assert got.status_code == 200 and got.content == PNG + b"frame-2" and got.headers["x-hairlook-samples"] == "2"
    # its events stream announces it
    with httpx.stream("GET", f"http://127.0.0.1:{s.port}/v1/jobs/{jid}/events", timeout=10) as ev:
        lines = []
        for line in ev.iter_lines():
            lines.append(line)
            if line.startswith("data:") and '"url"' in line:
                break
    data = json.loads(lines[-1][5:])
    assert lines[-2] == "event: preview" and data["spp"] == 2 and data["spp_total"] == 48
    # the attempt fails: its preview goes
    r = s.client.post(f"/v1/internal/jobs/{jid}/fail", json={"worker_id": "w-1", "error": "x", "kind": "internal",
                                                             "transient": False})
    assert r.status_code == 200 and r.json()["status"] == "failed"
    assert s.client.get(f"/v1/jobs/{jid}/progress.png").status_code == 404
    assert not (s.data_dir / "outputs" / jid / "progress").exists()


# ------------------------------------------------------------------------------------------------ Celery
def test_celery_worker_previews_are_uploaded_and_reach_the_events_stream(celery_stack):
    """On the session's Celery service (conftest's celery_stack): its worker uploads the previews over HTTP."""
    s, (w,) = celery_stack.server, celery_stack.workers
    job = s.submit(build_job(render=SLOW))
    fetched = []
    events = follow(s, job["id"], lambda d: fetched.append((d, s.client.get(d["url"]))))
    check_previews(s, job["id"], events, fetched)
    check_result_is_not_a_preview(s, job["id"], s.data_dir / "outputs")
    assert not list((w.data_dir / "tmp").iterdir())   # the worker keeps nothing of it


@pytest.mark.slow
def test_the_first_preview_bench_prints_medians(tmp_path):
    """`hairlook bench service --only preview` on a small job, one run each way: BMF with the claim-to-first-preview
    time (previews on) and the claim-to-final time of both services. A benchmark driver: slow (test-all); the
    service bench's driver runs in make test on the stand-in renderer (tests/tools/test_service_bench.py)."""
    job = tmp_path / "job.json"
    job.write_text(json.dumps(build_job(render={"width": 96, "height": 96, "spp": 16, "spp_per_batch": 2})))
    out = tmp_path / "bmf.json"
    r = subprocess.run([str(VENV_PYTHON), "-m", "hairlook", "bench", "service", "--only", "preview", "--runs", "1",
                        "--job", str(job), "--json", str(out)], cwd=REPO_ROOT, env=hairpt_env(),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert "first preview:" in r.stdout and "claim_to_first_preview_ms" in r.stdout and "goal <= 1000 ms" in r.stdout
    bmf = json.loads(out.read_text())
    on, off = bmf["service/first_preview/previews_on"], bmf["service/first_preview/previews_off"]
    assert {"claim_to_first_preview_ms", "claim_to_first_published_ms", "claim_to_final_ms", "previews"} <= set(on)
    assert "claim_to_first_preview_ms" not in off and off["previews"]["value"] == 0
    assert 0 < on["claim_to_first_published_ms"]["value"] <= on["claim_to_first_preview_ms"]["value"]
    assert on["claim_to_first_preview_ms"]["value"] < on["claim_to_final_ms"]["value"]
    assert on["previews"]["value"] >= 1
