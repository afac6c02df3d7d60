"""The REST API against a real `hairlook serve` (uvicorn subprocess, embedded worker, real hairpt on lavapipe)."""

from __future__ import annotations

import json
import time

from support import read_exr


def test_submit_render_and_download_outputs(server, kit, tmp_path):
    job = server.submit(kit.tiny_job(), tag=["lookdev", "api"], priority=3)
    assert job["status"] == "queued" and job["priority"] == 3 and job["tags"] == ["lookdev", "api"]
    done = server.wait(job["id"])
    assert done["status"] == "succeeded", done
    assert done["attempts"] == 1 and done["progress"] == 1.0 and done["error"] is None
    assert done["device"] and done["worker"]
    assert done["timings"]["seconds"]["render"] > 0 and "timings_ms" in done["timings"]
    assert set(done["outputs"]) == {"render.exr", "metrics.json", "render.png", "preview.png"}
    assert done["document"]["render"]["width"] == 24
    assert "result_dir" not in done and "idempotency_key" not in done

    c = server.client
    r = c.get(f"/v1/jobs/{job['id']}/outputs/render.exr")
    assert r.status_code == 200 and r.headers["content-type"] == "image/x-exr"
    (tmp_path / "render.exr").write_bytes(r.content)
    channels, _ = read_exr(tmp_path / "render.exr")
    assert {"R", "G", "B"} <= set(channels) and channels["R"].shape == (24, 24)
    assert float(channels["R"].max()) > 0

    m = c.get(f"/v1/jobs/{job['id']}/outputs/metrics.json")
    assert m.status_code == 200 and "timings_ms" in m.json()
    png = c.get(f"/v1/jobs/{job['id']}/outputs/render.png")
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"

    r = c.get(f"/v1/jobs/{job['id']}/outputs/render_denoised.png")
    assert r.status_code == 404 and "did not ask for denoising" in r.json()["detail"]
    for name in ("scene.json", "..%2Fjobs.db", "prepared%2Fscene.json", "render.exr.json"):
        r = c.get(f"/v1/jobs/{job['id']}/outputs/{name}")
        assert r.status_code == 404, (name, r.text)
    # the outputs are where the worker published them, once; the tmp folder is gone
    assert [p.name for p in (server.data_dir / "outputs" / job["id"]).iterdir()] == ["1"]
    assert not list((server.data_dir / "tmp").glob(f"{job['id']}-*"))


def test_outputs_are_404_until_succeeded(server, kit):
    job = server.submit(kit.tiny_job(spp=100000))
    r = server.client.get(f"/v1/jobs/{job['id']}/outputs/render.exr")
    assert r.status_code == 404 and "outputs exist once it has succeeded" in r.json()["detail"]
    server.client.post(f"/v1/jobs/{job['id']}/cancel")
    assert server.wait(job["id"])["status"] == "canceled"


def test_events_arrive_in_order_and_end_with_the_final_status(server, kit):
    job = server.submit(kit.tiny_job(spp=64))
    events = []
    with server.client.stream("GET", f"/v1/jobs/{job['id']}/events", timeout=90) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        name = None
        for line in r.iter_lines():
            if line.startswith("event: "):
                name = line[7:]
            elif line.startswith("data: "):
                events.append((name, json.loads(line[6:])))
    statuses = [d["status"] for n, d in events if n == "status"]
    assert statuses[-1] == "succeeded" and events[-1][0] == "status", events
    assert statuses[0] in ("queued", "running") and "running" in statuses
    order = {"queued": 0, "running": 1, "succeeded": 2}
    assert [order[s] for s in statuses] == sorted(order[s] for s in statuses)
    progress = [d["progress"] for n, d in events if n == "progress"]
    assert progress and progress == sorted(progress)
    assert server.client.get("/v1/jobs/nope/events").status_code == 404


def test_bad_input_is_4xx_with_the_reason(server, kit):
    c = server.client
    bad = kit.tiny_job(spp=-1)
    r = c.post("/v1/jobs", json=bad)
    assert r.status_code == 422
    body = r.json()
    assert any("render.spp" in e and "-1" in e for e in body["errors"]), body
    assert body["detail"] == "invalid job: 1 error(s)"
    r = c.post("/v1/jobs", json={"scene": {}, "render": {"width": "big"}})
    assert r.status_code == 422 and any("render.width" in e for e in r.json()["errors"])
    r = c.post("/v1/jobs", json=[1, 2])
    assert r.status_code == 422
    r = c.post("/v1/jobs", content=b'{"scene": ', headers={"content-type": "application/json"})
    assert r.status_code == 400 and r.json()["detail"].startswith("malformed JSON")
    r = c.post("/v1/jobs", content=b'{"a": NaN}', headers={"content-type": "application/json"})
    assert r.status_code == 400
    r = c.post("/v1/jobs", content=b"\xff\xfe", headers={"content-type": "application/json"})
    assert r.status_code == 400
    r = c.post("/v1/jobs", content=b"", headers={"content-type": "application/json"})
    assert r.status_code == 400
    r = c.post("/v1/jobs", content=json.dumps(kit.tiny_job()), headers={"content-type": "text/plain"})
    assert r.status_code == 415 and "application/json" in r.json()["detail"]
    big = kit.tiny_job()
    big["padding"] = "x" * 300_000
    r = c.post("/v1/jobs", json=big)
    assert r.status_code == 413 and "200000" in r.json()["detail"]
    r = c.post("/v1/jobs", json=kit.tiny_job(), params={"priority": "high"})
    assert r.status_code == 422 and "priority" in r.json()["detail"]
    r = c.post("/v1/jobs", json=kit.tiny_job(), params={"time_limit_s": "-3"})
    assert r.status_code == 422
    r = c.post("/v1/jobs", json=kit.tiny_job(), params={"tag": ""})
    assert r.status_code == 422
    assert c.get("/v1/jobs", params={"status": "sleeping"}).status_code == 422
    r = c.get("/v1/jobs", params={"cursor": "garbage"})
    assert r.status_code == 400 and "cursor" in r.json()["detail"]
    r = c.get("/v1/jobs/does-not-exist")
    assert r.status_code == 404 and "does-not-exist" in r.json()["detail"]
    assert c.post("/v1/jobs/does-not-exist/cancel").status_code == 404
    assert c.post("/v1/jobs/does-not-exist/retry").status_code == 404


def test_file_sources_outside_the_asset_roots_are_refused(server, kit, tmp_path):
    outside = tmp_path / "outside.hair"
    outside.write_bytes(b"HAIR" + b"\0" * 124)
    job = kit.tiny_job()
    job["scene"]["grooms"][0]["source"] = f"file:{outside}"
    before = len(server.client.get("/v1/jobs", params={"limit": 500}).json()["jobs"])
    r = server.client.post("/v1/jobs", json=job)
    assert r.status_code == 422, r.text                    # refused at submission, naming the field
    (line,) = r.json()["errors"]
    assert line.startswith("scene.grooms.0.source = ") and str(outside) in line and "allowed" in line
    assert len(server.client.get("/v1/jobs", params={"limit": 500}).json()["jobs"]) == before   # none queued


def test_idempotency_key(server, kit):
    c = server.client
    job = kit.tiny_job(seed=7)
    h = {"Idempotency-Key": "idem-test-1"}
    first = c.post("/v1/jobs", json=job, headers=h)
    assert first.status_code == 201
    again = c.post("/v1/jobs", json=job, headers=h)
    assert again.status_code == 200 and again.json()["id"] == first.json()["id"]
    assert again.headers["idempotent-replayed"] == "true"
    other = c.post("/v1/jobs", json=job, headers=h, params={"priority": 9})
    assert other.status_code == 409
    assert "idem-test-1" in other.json()["detail"] and "priority" in other.json()["detail"]
    assert server.wait(first.json()["id"])["status"] == "succeeded"


def test_cancel_a_long_render_stops_hairpt_then_retry(server, kit):
    c = server.client
    job = server.submit(kit.tiny_job(width=32, height=32, spp=100000))
    marker = str(server.data_dir / "tmp" / f"{job['id']}-")
    t0 = time.monotonic()
    server.wait(job["id"], until=kit.rendering, timeout=60)
    print(f"running after {time.monotonic() - t0:.2f} s")
    t0 = time.monotonic()
    r = c.post(f"/v1/jobs/{job['id']}/cancel")
    assert r.status_code == 200 and r.json()["cancel_requested"] is True
    done = server.wait(job["id"], timeout=30)
    assert done["status"] == "canceled", done
    print(f"canceled after {time.monotonic() - t0:.2f} s")
    assert time.monotonic() - t0 < 15
    deadline = time.monotonic() + 10
    while kit.processes_mentioning(marker) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not kit.processes_mentioning(marker), "hairpt still runs after the cancel"
    # the warm renderer stopped the render and serves on: the worker is idle and a job renders at once
    deadline = time.monotonic() + 10
    while any(w.get("current_job") == job["id"] for w in c.get("/v1/workers").json()["workers"]):
        assert time.monotonic() < deadline, "the worker still holds the canceled job"
        time.sleep(0.1)
    # retry: canceled -> queued (attempts reset); cancel again while queued or running
    r = c.post(f"/v1/jobs/{job['id']}/retry")
    assert r.status_code == 200 and r.json()["status"] in ("queued", "running") and r.json()["attempts"] <= 1
    assert c.post(f"/v1/jobs/{job['id']}/cancel").status_code == 200
    assert server.wait(job["id"], timeout=30)["status"] == "canceled"


def test_invalid_transitions_are_409_with_the_reason(server, kit):
    c = server.client
    job = server.submit(kit.tiny_job())
    assert server.wait(job["id"])["status"] == "succeeded"
    r = c.post(f"/v1/jobs/{job['id']}/retry")
    assert r.status_code == 409
    assert r.json()["detail"] == "a succeeded job cannot become queued (allowed from succeeded: none, it is final)"
    r = c.post(f"/v1/jobs/{job['id']}/cancel")
    assert r.status_code == 409
    assert r.json()["detail"] == "a succeeded job cannot become canceled (allowed from succeeded: none, it is final)"


def test_listing_filters_and_pages(server, kit):
    c = server.client
    # long renders: every cancel lands before its job could finish (a warm renderer ends a tiny job in ~0.1 s)
    ids = [server.submit(kit.tiny_job(width=32, height=32, spp=100000), tag=["page-test"])["id"] for _ in range(3)]
    for i in ids:
        c.post(f"/v1/jobs/{i}/cancel")
    got, cursor = [], None
    while True:
        params = {"tag": "page-test", "limit": 2, **({"cursor": cursor} if cursor else {})}
        page = c.get("/v1/jobs", params=params).json()
        got += [j["id"] for j in page["jobs"]]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert got == ids[::-1]
    server.wait(ids[0])
    canceled = c.get("/v1/jobs", params={"status": "canceled", "tag": "page-test"}).json()["jobs"]
    assert ids[0] in [j["id"] for j in canceled] and all(j["status"] == "canceled" for j in canceled)
    assert c.get("/v1/jobs", params={"batch": "no-such-batch"}).json() == {"jobs": [], "next_cursor": None}


def test_health_metrics_workers_docs(server):
    c = server.client
    h = c.get("/healthz").json()
    assert h == {"status": "ok", "store": "sqlite", "workers": 1}
    text = c.get("/metrics").text
    assert 'hairlook_jobs{state="queued"}' in text
    assert "# TYPE hairlook_render_seconds histogram" in text and 'hairlook_workers{activity="idle"}' in text
    workers = c.get("/v1/workers").json()["workers"]
    assert len([w for w in workers if w["embedded"]]) == 1
    dev = workers[0]["devices"][0]           # as `hairpt devices --json` describes it
    assert len(dev["uuid"]) == 36 and dev["backend"] == "lavapipe" and dev["native_lss"] is False
    assert dev["name"] and "memory" in str(sorted(dev))
    assert c.get("/docs").status_code == 200
    assert c.get("/openapi.json").json()["info"]["title"] == "hairlook render service"


def test_unknown_routes_and_methods_are_4xx(server):
    c = server.client
    assert c.get("/v1/nothing").status_code == 404
    assert c.delete("/v1/jobs").status_code == 405


def test_target_error_query_renders_to_the_estimate(server, kit):
    """?target_error= asks for a quality instead of a sample count: the stored job carries render.target_error and
    the raised cap, the render stops when its estimate is reached and reports the estimate; with a time budget too
    it is a 422 naming both."""
    c = server.client
    job = {**kit.tiny_job(), "render": {"width": 32, "height": 32, "spp_per_batch": 4, "max_bounces": 2}}
    r = c.post("/v1/jobs", json=job, params={"target_error": 0.01})
    assert r.status_code == 201, r.text
    stored = c.get(f"/v1/jobs/{r.json()['id']}").json()
    assert stored["document"]["render"]["target_error"] == 0.01 and stored["document"]["render"]["spp"] == 1024
    done = server.wait(r.json()["id"])
    assert done["status"] == "succeeded", done
    m = c.get(f"/v1/jobs/{done['id']}/outputs/metrics.json").json()
    assert m["counts"]["target_error_reached"] == 1 and m["counts"]["error_estimate"] <= 0.01
    assert m["counts"]["error_estimate_spp"] < 1024
    both = c.post("/v1/jobs", json=job, params={"target_error": 0.01, "time_budget_ms": 1000})
    assert both.status_code == 422 and "target_error" in both.text and "time_budget_ms" in both.text
    assert c.post("/v1/jobs", json=job, params={"target_error": 0}).status_code == 422
