"""Hostile and careless clients, in process (an ASGI client over create_app): each class of hole found against the
service is tried with several instances. Nothing a client sends may produce a 500, then or later; the internal
API is closed where it should be; a token list must hold tokens."""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from benchkit import table_bmf
from hairlook.api.app import create_app
from hairlook.config import Settings
from hairlook.schema.job import ALL_AOVS
from support import build_job

JOB = build_job(render={"width": 24, "height": 24, "spp": 2})
JSON_HEADERS = {"Content-Type": "application/json"}
LONE = ["\\ud800", "\\udfff", "x\\udc00y", "\\ude00\\ud83d"]   # unpaired (and a pair in the wrong order)


@pytest.fixture
def client(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path / "data"), start_workers=False)) as c:
        yield c


def _bench(device: str = "llvmpipe (LLVM 15.0.6, 256 bits)", branch: str = "main") -> dict:
    return {"commit": "c0ffee00", "branch": branch, "device": device, "device_class": "lavapipe",
            "results": table_bmf()}


@pytest.mark.parametrize("lone", LONE)
def test_unpaired_surrogates_are_refused_everywhere_and_nothing_breaks_later(client, lone):
    """A lone surrogate is valid JSON syntax but no text: once stored, every listing of it would be a 500."""
    bench = json.dumps(_bench()).replace('"main"', f'"{lone}"')
    wedge = json.dumps({"job": JOB, "wedge": [{"path": "scene.grooms.0.name", "values": ["V"]}]}).replace(
        '"V"', f'"{lone}"')
    job = json.dumps(JOB).replace('"builtin:', f'"{lone}builtin:', 1)
    for path, body in [("/v1/benchmarks", bench), ("/v1/batches", wedge), ("/v1/jobs", job)]:
        r = client.post(path, content=body, headers=JSON_HEADERS)
        assert r.status_code == 400 and "unpaired UTF-16 surrogate" in r.json()["detail"], (path, r.text)
    for path in ("/v1/benchmarks", "/v1/jobs", "/v1/batches", "/v1/workers", "/dashboard"):
        assert client.get(path).status_code == 200, path


@pytest.mark.parametrize("text", ["$\\frac{$", "$x^$", "$$", "\\$", "a_b^c $\\alpha", "$\\mathrm{$"])
def test_math_text_in_client_strings_never_breaks_the_plots(client, text):
    for body in (_bench(device=text), _bench(branch=text)):
        assert client.post("/v1/benchmarks", json=body).status_code == 201
    for params in ({"measure": "hair_primary_ms"}, {"measure": "hair_primary_ms", "device": text},
                   {"measure": text, "branch": text}):
        r = client.get("/dashboard/history.svg", params=params)
        assert r.status_code == 200 and r.headers["content-type"].startswith("image/svg+xml"), (params, r.text[:200])
    assert client.get("/dashboard").status_code == 200


@pytest.mark.parametrize("tokens", [" , ", ",", " ,, ,", "\t,\n"])
def test_a_token_list_without_tokens_refuses_to_start(tokens, monkeypatch):
    with pytest.raises(ValidationError, match="separators but no token"):
        Settings(api_token=tokens)
    assert Settings(api_token="", worker_token=None).tokens() == ()   # unset is unset
    assert Settings(api_token=" a , b ,").tokens() == ("a", "b")
    monkeypatch.setenv("HAIRLOOK_WORKER_TOKEN", tokens)
    with pytest.raises(ValidationError, match="worker_token"):
        Settings()


def test_the_internal_api_is_off_on_the_embedded_queue_and_needs_its_own_token(tmp_path):
    register = ("/v1/internal/workers/w1", {"name": "w", "devices": [], "queues": []})
    claim = ("/v1/internal/jobs/" + "0" * 32 + "/claim", {"worker_id": "w1"})
    api = {"Authorization": "Bearer api-token"}
    embedded = TestClient(create_app(Settings(data_dir=tmp_path / "e", api_token="api-token"),
                                     start_workers=False))
    for path, body in (register, claim):
        for headers in ({}, api):
            r = embedded.post(path, json=body, headers=headers)
            assert r.status_code == 404 and "internal API is off" in r.json()["detail"], r.text
    with pytest.raises(ValueError, match="HAIRLOOK_WORKER_TOKEN"):
        create_app(Settings(data_dir=tmp_path / "c", queue="celery", api_token="api-token"))
    celery = TestClient(create_app(Settings(data_dir=tmp_path / "c", queue="celery", api_token="api-token",
                                            worker_token="worker-token")))
    for path, body in (register, claim):
        for headers in ({}, api, {"Authorization": "Bearer worker-token-not"}):
            assert celery.post(path, json=body, headers=headers).status_code == 401, (path, headers)


@pytest.mark.parametrize("render, words", [
    ({"width": 1024, "height": 1024, "spp": 1048576}, "max_samples"),
    ({"width": 16384, "height": 16384, "spp": 1}, "max_render_bytes"),
    ({"width": 12000, "height": 12000, "spp": 1, "aovs": list(ALL_AOVS)}, "max_render_bytes"),
])
def test_a_render_over_the_services_bounds_is_refused_at_submission(client, render, words):
    r = client.post("/v1/jobs", json=build_job(render=render))
    assert r.status_code == 422 and any(words in e for e in r.json()["errors"]), r.text
    wedge = {"job": JOB, "wedge": [{"path": "render.spp", "values": [2, render["spp"]]},
                                   {"path": "render.width", "values": [render["width"]]},
                                   {"path": "render.height", "values": [render["height"]]}]}
    r = client.post("/v1/batches", json=wedge)
    assert r.status_code == 422 and words in r.text, r.text[:400]
    assert client.get("/v1/jobs").json()["jobs"] == [] and client.get("/v1/batches").json()["batches"] == []
    # a deployment sets its own bounds; what fits them is taken
    assert client.post("/v1/jobs", json=build_job(render={"width": 1024, "height": 1024, "spp": 4096})).status_code == 201


# ------------------------------------------------------------------------------------------------ batches
def _wait(predicate, timeout_s=30.0):
    import time

    deadline = time.monotonic() + timeout_s
    while not (got := predicate()):
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)
    return got


def test_sheets_are_made_once_in_the_background_at_thumbnail_size(client, monkeypatch):
    """A canceled 8 x 8192² wedge: no request makes its sheet (each answers at once); the app's builder makes
    it once however many ask, from placeholders of thumbnail size (not 8 blocks of 8192²)."""
    import time

    from hairlook.batches import sheets

    made = []
    real = sheets._write_contact_sheet

    def counted(*a, **kw):
        made.append(time.monotonic())
        time.sleep(0.3)   # long enough for the requests below to overlap it
        return real(*a, **kw)

    monkeypatch.setattr(sheets, "_write_contact_sheet", counted)
    big = build_job(render={"width": 8192, "height": 8192, "spp": 1, "aovs": []})
    r = client.post("/v1/batches", json={"job": big, "wedge": [{"path": "render.seed", "values": list(range(8))}]})
    assert r.status_code == 201, r.text
    bid = r.json()["id"]
    t0 = time.monotonic()
    summary = client.post(f"/v1/batches/{bid}/cancel").json()   # queued jobs: canceled at once
    assert summary["counts"]["canceled"] == 8 and summary["done"], summary
    for _ in range(5):
        r = client.get(f"/v1/batches/{bid}/contact-sheet.png")
        assert r.status_code in (200, 404)
        if r.status_code == 404:
            assert "being made" in r.json()["detail"] and r.headers["retry-after"] == "2", r.text
        client.get(f"/v1/batches/{bid}")
    assert time.monotonic() - t0 < 5.0
    b = _wait(lambda: (x := client.get(f"/v1/batches/{bid}").json())["contact_sheet"] and x)
    assert len(made) == 1, made
    png = client.get(b["contact_sheet"])
    assert png.status_code == 200
    import struct
    w, h = struct.unpack(">II", png.content[16:24])
    assert w * h <= 8 * sheets.CELL_PIXELS * 1.3, (w, h)   # eight cells of a thumbnail each, and their labels


def test_a_retry_in_an_ended_batch_withdraws_its_sheet(client):
    r = client.post("/v1/batches", json={"job": JOB, "wedge": [{"path": "render.seed", "values": [1, 2]}]})
    bid, ids = r.json()["id"], r.json()["job_ids"]
    client.post(f"/v1/batches/{bid}/cancel")
    _wait(lambda: client.get(f"/v1/batches/{bid}").json()["contact_sheet"])
    assert client.get(f"/v1/batches/{bid}/contact-sheet.png").status_code == 200
    assert client.post(f"/v1/jobs/{ids[0]}/retry").status_code == 200
    b = client.get(f"/v1/batches/{bid}").json()
    assert b["contact_sheet"] is None and not b["done"]
    r = client.get(f"/v1/batches/{bid}/contact-sheet.png")
    assert r.status_code == 404 and "1 of 2 have" in r.json()["detail"], r.text
    # canceling the batch again cancels what is left and the sheet is made anew
    assert client.post(f"/v1/batches/{bid}/cancel").json()["counts"]["canceled"] == 2
    _wait(lambda: client.get(f"/v1/batches/{bid}").json()["contact_sheet"])
    assert client.post("/v1/batches/" + "0" * 32 + "/cancel").status_code == 404


def test_new_work_is_refused_while_the_disk_is_nearly_full(tmp_path):
    import shutil

    free = shutil.disk_usage(tmp_path).free
    with TestClient(create_app(Settings(data_dir=tmp_path / "data", min_free_bytes=free * 4),
                               start_workers=False)) as c:
        for path, kw in [("/v1/jobs", {"json": JOB}),
                         ("/v1/batches", {"json": {"job": JOB, "wedge": [{"path": "render.seed", "values": [1]}]}}),
                         ("/v1/assets", {"files": {"file": ("g.hair", b"HAIR", "application/octet-stream")}})]:
            r = c.post(path, **kw)
            assert r.status_code == 507 and "HAIRLOOK_MIN_FREE_BYTES" in r.json()["detail"], (path, r.text)
        assert c.get("/v1/jobs").status_code == 200 and c.get("/healthz").status_code == 200


# ------------------------------------------------------------------------------------------------ internal API
def test_a_forged_result_is_refused_and_a_real_one_published(tmp_path, redis_server):
    """On the celery queue, with a worker token of its own: a worker's upload is checked as images before it is
    published (an HTML page named render.png, a text named render.exr), so nothing forged is ever served."""
    import numpy as np

    from hairlook.images.io import write_exr, write_png

    worker = {"Authorization": "Bearer worker-token"}
    settings = Settings(data_dir=tmp_path / "data", queue="celery", api_token="api-token", worker_token="worker-token",
                        broker_url=redis_server.url_for(redis_server.database()))
    with TestClient(create_app(settings)) as c:
        jid = c.post("/v1/jobs", json=JOB, headers={"Authorization": "Bearer api-token"}).json()["id"]
        assert c.post("/v1/internal/workers/w-1", json={"name": "w"}, headers=worker).status_code == 200
        claim = c.post(f"/v1/internal/jobs/{jid}/claim", json={"worker_id": "w-1"}, headers=worker)
        assert claim.status_code == 200, claim.text
        attempt = claim.json()["job"]["attempts"] if "job" in claim.json() else 1

        def upload(files: dict[str, bytes]):
            return c.post(f"/v1/internal/jobs/{jid}/result", headers=worker,
                          data={"worker_id": "w-1", "attempt": str(attempt), "manifest": json.dumps(list(files)),
                                "timings": "{}", "seconds": "1"},
                          files=[("files", (n, b, "application/octet-stream")) for n, b in files.items()])

        forged = [{"render.exr": b"not an image", "render.png": b"<html><script>alert(1)</script></html>"},
                  {"render.png": b"\x89PNG\r\n\x1a\n"},
                  {"render.exr": b"\x76\x2f\x31\x01" + b"\0" * 64, "metrics.json": b"[1, 2]"}]
        for files in forged:
            r = upload(files)
            assert r.status_code == 422 and "not a render's result" in r.json()["detail"], r.text
            assert c.get(f"/v1/jobs/{jid}").json()["status"] == "running"
        exr, png = tmp_path / "render.exr", tmp_path / "render.png"
        write_exr(exr, np.full((4, 4, 3), 0.5, np.float32), ["R", "G", "B"])
        write_png(png, np.full((4, 4, 3), 128, np.uint8))
        r = upload({"render.exr": exr.read_bytes(), "render.png": png.read_bytes(), "metrics.json": b"{}"})
        assert r.status_code == 200 and r.json()["status"] == "succeeded", r.text
        got = c.get(f"/v1/jobs/{jid}/outputs/render.png")
        assert got.status_code == 200 and got.content == png.read_bytes()
        assert c.get(f"/v1/jobs/{jid}/preview").status_code == 200


def test_refusals_name_the_file_not_the_services_data_folder(client, tmp_path):
    data = str((tmp_path / "data").resolve())
    for source in ("file:missing.hair", "file:../secret.hair", "file:" + "x" * 10 + ".hair"):
        r = client.post("/v1/jobs", json=build_job(scene__grooms=[{"source": source}]))
        assert r.status_code == 422 and data not in r.text and "<data_dir>" in r.text, r.text


def test_no_answer_or_output_names_the_services_data_folder(tmp_path):
    """A job on an uploaded groom, rendered for real: its document, its metrics and its EXR header name the
    upload (asset:ID, or the file beside the job) but never the service's data folder."""
    import os
    import time

    import OpenImageIO as oiio

    from hairlook.assets.grooms import builtin_groom
    from hairlook.assets.hairfile import write_groom

    hair = tmp_path / "g.hair"
    write_groom(hair, builtin_groom("straight", strands=20, segments=4))
    data = tmp_path / "data"
    settings = Settings(data_dir=data, warm_renderer=False, hairpt=os.environ.get("HAIRLOOK_HAIRPT"))
    with TestClient(create_app(settings, workers=1)) as c:
        aid = c.post("/v1/assets", files={"file": ("g.hair", hair.read_bytes(), "application/octet-stream")}).json()["id"]
        jid = c.post("/v1/jobs", json=build_job(render={"width": 16, "height": 16, "spp": 1},
                                                 scene__grooms=[{"source": f"asset:{aid}"}])).json()["id"]
        deadline = time.monotonic() + 90
        while (rec := c.get(f"/v1/jobs/{jid}").json())["status"] not in ("succeeded", "failed", "canceled"):
            assert time.monotonic() < deadline
            time.sleep(0.1)
        assert rec["status"] == "succeeded", rec
        assert rec["document"]["scene"]["grooms"][0]["source"] == f"asset:{aid}"
        metrics = c.get(f"/v1/jobs/{jid}/outputs/metrics.json").text
        exr = tmp_path / "render.exr"
        exr.write_bytes(c.get(f"/v1/jobs/{jid}/outputs/render.exr").content)
    header = str(oiio.ImageInput.open(str(exr)).spec().getattribute("hairlook:job"))
    for root in {str(data), str(data.resolve())}:
        assert root not in metrics and root not in header and root not in json.dumps(rec)
    assert f"file:{aid}.hair" in header


def test_a_cancel_reaches_the_embedded_renderer_at_once(tmp_path):
    """A cancel of a running job on the embedded queue takes effect in under a second for a job of short batches,
    with a lease of 60 s (its periodic heartbeat 20 s apart): the worker hears it at once (the cancel route makes
    its lease beat now; a progress heartbeat would also carry it within 0.5 s) and the renderer stops at its next
    batch."""
    import os
    import time

    settings = Settings(data_dir=tmp_path / "data", lease_s=60, hairpt=os.environ.get("HAIRLOOK_HAIRPT"))
    with TestClient(create_app(settings, workers=1)) as c:
        job = build_job(render={"width": 64, "height": 64, "spp": 100000, "spp_per_batch": 4})
        jid = c.post("/v1/jobs", json=job).json()["id"]
        deadline = time.monotonic() + 60
        while (c.get(f"/v1/jobs/{jid}").json().get("progress") or 0) <= 0:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        t0 = time.monotonic()
        assert c.post(f"/v1/jobs/{jid}/cancel").status_code == 200
        while c.get(f"/v1/jobs/{jid}").json()["status"] != "canceled":
            assert time.monotonic() - t0 < 10, "the cancel took over 10 s"
            time.sleep(0.02)
        took = time.monotonic() - t0
    assert took < 1.0, took


def test_a_client_cannot_queue_more_than_its_quota(tmp_path):
    settings = Settings(data_dir=tmp_path / "data", max_queued_jobs_per_client=5, api_token="tok-a,tok-b")
    a, b = {"Authorization": "Bearer tok-a"}, {"Authorization": "Bearer tok-b"}
    with TestClient(create_app(settings, start_workers=False)) as c:
        wedge = {"job": JOB, "wedge": [{"path": "render.seed", "values": list(range(6))}]}
        r = c.post("/v1/batches", json=wedge, headers=a)   # one POST may not make more than the quota
        assert r.status_code == 429 and "max_queued_jobs_per_client" in r.json()["detail"], r.text
        assert r.headers["retry-after"]
        wedge["wedge"][0]["values"] = list(range(4))
        assert c.post("/v1/batches", json=wedge, headers=a).status_code == 201
        assert c.post("/v1/jobs", json=JOB, headers=a).status_code == 201
        r = c.post("/v1/jobs", json=JOB, headers=a)
        assert r.status_code == 429 and "5 queued job(s)" in r.json()["detail"], r.text
        # an Idempotency-Key replay adds nothing; another client has its own quota
        replay = {**a, "Idempotency-Key": "k1"}
        assert c.post("/v1/jobs", json=JOB, headers=b | {"Idempotency-Key": "k1"}).status_code == 201
        assert c.post("/v1/jobs", json=JOB, headers=b | {"Idempotency-Key": "k1"}).status_code == 200
        assert c.post("/v1/jobs", json=JOB, headers=replay).status_code == 429
        first = c.get("/v1/jobs", params={"limit": 1}).json()["jobs"][0]["id"]
        assert "client" not in c.get(f"/v1/jobs/{first}").json()
        # a canceled job frees its place
        jobs = [j for j in c.get("/v1/jobs").json()["jobs"] if j["status"] == "queued"]
        for j in jobs:
            c.post(f"/v1/jobs/{j['id']}/cancel", headers=a)
        assert c.post("/v1/jobs", json=JOB, headers=a).status_code == 201


def test_connections_are_bounded_and_the_service_recovers(tmp_path):
    """Half-sent requests hold their connections (uvicorn has no header timeout: a proxy's job), but the service
    takes at most max_connections of them: beyond it answers 503 at once, and it serves again when they go."""
    import socket

    import httpx

    from servicekit import Server

    s = Server(tmp_path / "svc", workers=0, HAIRLOOK_MAX_CONNECTIONS="8")
    s.start()
    try:
        held = []
        for _ in range(12):
            k = socket.create_connection(("127.0.0.1", s.port), timeout=5)
            k.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")   # never finished
            held.append(k)
        r = httpx.get(f"http://127.0.0.1:{s.port}/healthz", timeout=10)
        assert r.status_code == 503, r.text
        for k in held:
            k.close()
        import time
        deadline = time.monotonic() + 10
        while httpx.get(f"http://127.0.0.1:{s.port}/healthz", timeout=10).status_code != 200:
            assert time.monotonic() < deadline
            time.sleep(0.1)
    finally:
        s.stop()
