"""The one request pipeline, in process (an ASGI client over create_app with a temporary Settings; no server, no
worker): every JSON body goes through the job schema's strict reader, so HTTP refuses what `hairlook job validate`
refuses, for the same reason; 422s come from the app's handlers with one line per problem; the app renders and
checks with the Settings it was given, never the environment's."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest
from fastapi.testclient import TestClient

from hairlook.api.app import create_app
from hairlook.config import Settings
from hairlook.schema.job import JobError, parse_job_json
from support import build_job

JOB = build_job(render={"width": 24, "height": 24, "spp": 2})
TEXT = json.dumps(JOB)
JSON_HEADERS = {"Content-Type": "application/json"}


@pytest.fixture
def client(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path / "data"), start_workers=False)) as c:
        yield c


@pytest.fixture
def internal(tmp_path):
    """An app on the celery queue (the internal API exists there), its lifespan not run: no broker needed; a body
    is read before the route needs the store."""
    return TestClient(create_app(Settings(data_dir=tmp_path / "celery", queue="celery")))


def _cli_refusal(text: str) -> str:
    with pytest.raises(JobError) as ei:
        parse_job_json(text)
    return ei.value.errors[0].removeprefix("<json>: ")


# Strict JSON: what the job reader refuses (each JSON body, whatever route reads it).
STRICT = [
    ("duplicate_key", TEXT[:-1] + ', "render": {}}', "duplicate key"),
    ("nan", TEXT.replace('"spp": 2', '"spp": NaN'), "NaN is not JSON"),
    ("huge_int", TEXT.replace('"spp": 2', '"spp": ' + "9" * 4000), "digits"),
    ("deep", "[" * 5000 + "]" * 5000, "nested"),
]


@pytest.mark.parametrize("name, body, reason", STRICT, ids=[s[0] for s in STRICT])
def test_every_json_body_is_read_by_the_job_reader(client, internal, name, body, reason):
    expect = _cli_refusal(body)
    assert reason in expect
    benchmark = '{"commit": "c", "branch": "b", "device": "d", "results": {"x": {"t": {"value": 1}}}, "commit": "d"}'
    bodies = {"/v1/jobs": body, "/v1/batches": '{"job": ' + body + ', "wedge": [{"path": "render.spp", '
                                                                    '"values": [1]}]}'}
    for path, text in bodies.items():
        r = client.post(path, content=text, headers=JSON_HEADERS)
        assert r.status_code == 400, (path, r.status_code, r.text[:300])
        assert r.json()["detail"].startswith("malformed JSON: ") and reason in r.json()["detail"], r.text[:300]
        if path == "/v1/jobs":
            assert r.json()["detail"] == f"malformed JSON: {expect}"
    r = client.post("/v1/benchmarks", content=benchmark, headers=JSON_HEADERS)
    assert r.status_code == 400 and "duplicate key" in r.json()["detail"], r.text
    # a pydantic-model body (the internal API) is read by the same reader
    r = internal.post("/v1/internal/workers/w1", content='{"name": "a", "name": "b"}', headers=JSON_HEADERS)
    assert r.status_code == 400 and "duplicate key" in r.json()["detail"], r.text


@pytest.mark.parametrize("ctype, status", [
    ("application/json", 201), ("application/json; charset=utf-8", 201), ("application/json;charset=UTF-8", 201),
    ("application/evil+json", 415), ("application/json; charset=latin-1", 415), ("application/json; x=1", 415),
    ("text/plain", 415), (None, 415),
])
def test_json_bodies_are_application_json_in_utf_8(client, internal, ctype, status):
    headers = {"Content-Type": ctype} if ctype else {}
    r = client.post("/v1/jobs", content=TEXT.encode(), headers=headers)
    assert r.status_code == status, (ctype, r.text[:300])
    if status == 415:
        assert "application/json" in r.json()["detail"]
        r = internal.post("/v1/internal/workers/w1", content=b'{"name": "a"}', headers=headers)
        assert r.status_code in (415, 422), (ctype, r.text)   # no content type: FastAPI's own 422 for the model


def test_a_byte_order_mark_is_read_alike_over_http_and_in_the_cli(client, tmp_path):
    body = b"\xef\xbb\xbf" + TEXT.encode()
    assert client.post("/v1/jobs", content=body, headers=JSON_HEADERS).status_code == 201
    path = tmp_path / "bom.json"
    path.write_bytes(body)
    r = subprocess.run([sys.executable, "-m", "hairlook", "job", "validate", str(path)], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stdout + r.stderr


def test_422s_come_from_the_handlers_with_one_line_per_problem(client):
    bad = build_job(render={"spp": -1, "width": 0})
    r = client.post("/v1/jobs", json=bad)
    assert r.status_code == 422
    body = r.json()
    assert body["detail"] == "invalid job: 2 error(s)"
    assert any(e.startswith("render.spp") for e in body["errors"]) and any(e.startswith("render.width")
                                                                          for e in body["errors"])
    # the store's argument checks (a tag with a control character): InvalidArgument -> 422, its one line
    r = client.post("/v1/jobs", params={"tag": "a\u0001b"}, json=JOB)
    assert r.status_code == 422 and r.json()["detail"].startswith("tag must not contain control characters"), r.text
    assert r.json()["errors"] == [r.json()["detail"]]
    # a route's own refusal: the same body
    r = client.post("/v1/batches", json={"job": JOB, "wedge": [{"path": "render.spp", "values": []}]})
    assert r.status_code == 422 and r.json()["errors"] == [r.json()["detail"]], r.text


def test_a_wedge_that_replaces_files_checks_every_combination(client, tmp_path):
    """An axis over a whole groom list or the environment reaches files as surely as one over a source."""
    outside = tmp_path / "outside.hair"
    outside.write_bytes(b"not read")
    for path, value in [("scene.grooms", [{"source": f"file:{outside}"}]),
                        ("scene.environment", {"type": "latlong", "file": str(outside)})]:
        r = client.post("/v1/batches", json={"job": JOB, "wedge": [{"path": path, "values": [value]}]})
        assert r.status_code == 422, (path, r.text[:300])
        assert str(outside) in r.text and "outside the allowed asset roots" in r.text, r.text[:400]
    assert client.get("/v1/batches").json()["batches"] == []


def test_the_app_uses_the_settings_it_was_given_not_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("HAIRLOOK_MAX_JOB_BYTES", str(10 << 20))
    monkeypatch.setenv("HAIRLOOK_ASSET_ROOTS", str(tmp_path))
    inside = tmp_path / "g.hair"
    inside.write_bytes(b"x")
    settings = Settings(data_dir=tmp_path / "data", max_job_bytes=len(TEXT) + 10, asset_roots=None)
    with TestClient(create_app(settings, start_workers=False)) as c:
        assert c.post("/v1/jobs", content=TEXT, headers=JSON_HEADERS).status_code == 201
        r = c.post("/v1/jobs", content=TEXT + " " * 20, headers=JSON_HEADERS)
        assert r.status_code == 413 and str(len(TEXT) + 10) in r.json()["detail"], r.text
        # its asset roots are its own (none: only the data folder's uploads), not HAIRLOOK_ASSET_ROOTS
        r = c.post("/v1/jobs", json=build_job(scene__grooms=[{"source": f"file:{inside}"}]))
        assert r.status_code == 422 and "outside the allowed asset roots" in r.text, r.text[:400]


def test_a_worker_renders_with_the_limits_of_its_settings(tmp_path, monkeypatch):
    """The embedded worker's budget is its Settings' (max_points), whatever HAIRLOOK_MAX_POINTS says."""
    monkeypatch.setenv("HAIRLOOK_MAX_POINTS", str(50_000_000))
    settings = Settings(data_dir=tmp_path / "data", max_points=500, warm_renderer=False,
                        hairpt=os.environ.get("HAIRLOOK_HAIRPT"))
    job = build_job(scene__grooms=[{"source": "builtin:straight?strands=100&segments=9"}])
    with TestClient(create_app(settings, workers=1)) as c:
        jid = c.post("/v1/jobs", json=job).json()["id"]
        deadline = time.monotonic() + 60
        while (rec := c.get(f"/v1/jobs/{jid}").json())["status"] not in ("succeeded", "failed", "canceled"):
            assert time.monotonic() < deadline, rec
            time.sleep(0.1)
    assert rec["status"] == "failed" and rec["error_kind"] == "bad_input", rec
    assert "limit 500" in rec["error"], rec["error"]
