"""The HTTP contract (hairlook.contract), in process (create_app over a temporary Settings, no server): every JSON
answer is described by a model in the OpenAPI document; an answer is exactly its model (a view that drifts fails
at once instead of losing a key); a key only some answers have is absent from the others; the client, the
distributed worker and the artist page read the same models and the same statuses."""

from __future__ import annotations

import json
import re

import pytest
from fastapi.exceptions import ResponseValidationError
from fastapi.testclient import TestClient
from pydantic import ValidationError

from hairlook import contract
from hairlook.api.app import create_app
from hairlook.api.deps import require_worker
from hairlook.api.schema import openapi_document
from hairlook.config import Settings
from hairlook.store import FINAL_STATES, JobStatus
from support import build_job

JOB = build_job(render={"width": 24, "height": 24, "spp": 2})


@pytest.fixture
def app(tmp_path):
    return create_app(Settings(data_dir=tmp_path / "data"), start_workers=False)


@pytest.fixture
def client(app):
    with TestClient(app) as c:
        yield c


def _submit(client, **params) -> dict:
    r = client.post("/v1/jobs", json=JOB, params=params)
    assert r.status_code == 201, r.text
    return r.json()


# ------------------------------------------------------------------------------------------------ the document
def test_every_json_answer_is_a_model_of_the_contract():
    doc = openapi_document()
    schemas = doc["components"]["schemas"]
    for path, item in doc["paths"].items():
        for method, op in item.items():
            for status, r in op["responses"].items():
                body = r.get("content", {}).get("application/json")
                if body is None:
                    continue
                ref = body["schema"].get("$ref", "")
                assert ref.startswith("#/components/schemas/"), (method, path, status, body)
                name = ref.rsplit("/", 1)[1]
                if status.startswith("4"):
                    assert name == "HTTPValidationError", (method, path, status)
                elif name != "JobSchemaDocument":   # a JSON Schema document: open by nature
                    assert schemas[name].get("additionalProperties") is False, (method, path, status, name)
    assert schemas["HTTPValidationError"] == contract.ErrorBody.model_json_schema()
    assert schemas["JobStatus"]["enum"] == [s.value for s in JobStatus]
    job = schemas["Job"]["properties"]
    assert job["status"] == {"$ref": "#/components/schemas/JobStatus",
                             "description": contract.Job.model_fields["status"].description}
    assert job["created_at"]["format"] == "date-time" and job["created_at"]["type"] == "string"
    assert "budget" not in schemas["Job"]["required"] and "budget" in schemas["JobDetail"]["required"]
    assert "document" not in job and "document" in schemas["JobDetail"]["required"]


# ------------------------------------------------------------------------------------------------ the answers
def test_keys_only_some_answers_have_stay_absent_elsewhere(client):
    posted = _submit(client, tag="c")
    assert "budget" not in posted and "document" not in posted
    got = client.get(f"/v1/jobs/{posted['id']}").json()
    assert got["budget"] is None and got["document"] == JOB
    assert list(got) == [*posted, "document", "budget"]     # the record's order, then the detail's keys
    listed = client.get("/v1/jobs").json()["jobs"]
    assert [set(j) for j in listed] == [set(posted)]
    assert posted["created_at"].endswith("+00:00"), posted["created_at"]   # datetime.isoformat(), not 'Z'
    run = {"commit": "c", "branch": "b", "device": "llvmpipe (LLVM 15.0.6, 256 bits)",
           "results": {"t": {"m": {"value": 1}}}}
    r = client.post("/v1/benchmarks", json=run)
    assert r.status_code == 201, r.text
    assert r.json()["results"] == {"t": {"m": {"value": 1}}}          # no lower_value / upper_value keys
    assert "results" not in client.get("/v1/benchmarks").json()["runs"][0]
    assert "results" in client.get("/v1/benchmarks", params={"results": True}).json()["runs"][0]
    model = client.get("/v1/benchmarks/cost-model", params={"device_class": "lavapipe"}).json()
    assert "held_out" not in model and model["trade_run"] is None
    health = client.get("/healthz").json()
    assert health == {"status": "ok", "store": "sqlite", "workers": 0}


def test_a_view_that_drifts_from_its_model_fails_loudly(client, monkeypatch):
    from hairlook.api.routes import jobs

    job = _submit(client)
    real = jobs.job_view
    monkeypatch.setattr(jobs, "job_view", lambda rec, **kw: {**real(rec, **kw), "lease_owner": "w"})
    with pytest.raises(ResponseValidationError, match="lease_owner"):
        client.get(f"/v1/jobs/{job['id']}")            # a response_model route
    with pytest.raises(ValidationError, match="lease_owner"):
        client.post("/v1/jobs", json=JOB)               # a route that builds its JSONResponse (answer())
    monkeypatch.setattr(jobs, "job_view", lambda rec, **kw: {k: v for k, v in real(rec, **kw).items()
                                                             if k != "progress"})
    with pytest.raises(ResponseValidationError, match="progress"):
        client.get("/v1/jobs")


def test_the_error_body_is_the_model(client):
    for r in (client.get("/v1/jobs/nope"), client.get("/v1/jobs", params={"limit": 0}),
              client.get("/v1/jobs", params={"cursor": "x"}), client.post("/v1/jobs", content=b"{",
                                                                          headers={"Content-Type": "application/json"})):
        assert 400 <= r.status_code < 500
        contract.ErrorBody.model_validate_json(r.content)      # strict: no other key


def test_the_events_are_the_contracts(client):
    job = _submit(client)
    client.post(f"/v1/jobs/{job['id']}/cancel")
    with client.stream("GET", f"/v1/jobs/{job['id']}/events") as r:
        data = [line.removeprefix("data: ") for line in r.iter_lines() if line.startswith("data: ")]
    events = [contract.JobEvent.model_validate_json(d) for d in data]   # strict
    assert events[-1].status is JobStatus.canceled


# ------------------------------------------------------------------------------------------------ the readers
def test_the_client_reads_the_answers_with_the_contract(client):
    from hairlook.client.http import ApiError, HairlookClient

    hc = HairlookClient("http://testserver")
    hc._http = client
    job, created = hc.submit(json.dumps(JOB).encode(), tags=["one"], idempotency_key="k")
    assert created and isinstance(job, contract.Job) and job.status is JobStatus.queued
    again, created = hc.submit(json.dumps(JOB).encode(), tags=["one"], idempotency_key="k")
    assert not created and again.id == job.id
    detail = hc.get_job(job.id)
    assert isinstance(detail, contract.JobDetail) and detail.document == JOB and detail.budget is None
    jobs, cursor = hc.list_page(status=JobStatus.queued, limit=1)
    assert [j.id for j in jobs] == [job.id] and cursor is None
    assert hc.cancel_job(job.id).status in FINAL_STATES
    with pytest.raises(ApiError) as e:
        hc.get_job("nope")
    assert e.value.status == 404 and "nope" in e.value.detail
    with pytest.raises(ApiError, match="not a JobDetail"):      # a 2xx that is not the contract's
        hc._answer(contract.JobDetail, "GET", "/healthz")


def test_the_worker_reads_the_answers_with_the_contract(app, client):
    from hairlook.worker import remote
    from hairlook.worker.remote import ApiClient, ApiMismatch

    app.dependency_overrides[require_worker] = lambda: None   # the internal API, as on the celery queue
    job = _submit(client, requires="special")
    w = ApiClient("http://testserver", None)
    w.http = client
    reg = w.register("w-1", name="remote", devices=[{"name": "cpu"}], queues=["special"])
    assert isinstance(reg, contract.WorkerRegistered) and reg.id == "w-1"
    assert w.worker_heartbeat("w-1", None) is True and w.worker_heartbeat("w-2", None) is False
    claimed = w.claim(job["id"], "w-1", ["special"])
    assert claimed.id == job["id"] and claimed.document == JOB and claimed.attempts == 1 and claimed.assets == ()
    hb = w.heartbeat(job["id"], "w-1", 30.0, progress=0.5)
    assert hb.held and not hb.cancel_requested
    assert w.fail(job["id"], "w-1", "boom", "x", transient=False) is JobStatus.failed
    with pytest.raises(ApiMismatch, match="not a ClaimAnswer"):   # a 200 that is not the contract's
        remote._answer(contract.ClaimAnswer, client.get("/healthz"), "claim")


def test_the_artist_page_takes_its_statuses_from_the_enum(client):
    page = client.get("/").text
    island = re.search(r'<script type="application/json" id="job-statuses">(.*?)</script>', page).group(1)
    assert json.loads(island) == contract.job_statuses() == {
        "statuses": openapi_document()["components"]["schemas"]["JobStatus"]["enum"],
        "final": [s.value for s in JobStatus if s in FINAL_STATES]}
    select = re.search(r'<select id="filter-status".*?</select>', page, re.S).group(0)
    assert re.findall(r"<option>(\w+)</option>", select) == [s.value for s in JobStatus]
    common = client.get("/static/common.js").text
    assert "job-statuses" in common and '"succeeded", "failed"' not in common
