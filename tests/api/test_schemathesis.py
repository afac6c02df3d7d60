"""Property-based fuzzing of the REST API: the service's app in process (create_app without workers, behind
schemathesis' ASGI client; nothing renders, every submitted job stays queued). schemathesis generates requests for
every operation of the checked-in api/openapi.json, schema-valid and schema-invalid ones, sends them to the app
and checks each response: never a 5xx, and the status code, content type, headers and body as documented. Once with the bearer token (writes get
through to their validation) and once without it (no write may succeed). A status code or a body the document
does not describe fails the run: the contract is generated from the app (hairlook.api.app documents its error
bodies, 401s, cursor 400s), so a gap is fixed there, not here.
"""

from __future__ import annotations

import datetime
import json

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis import GenerationMode
from schemathesis.core.failures import FailureGroup
from schemathesis.openapi.checks import JsonSchemaError
from schemathesis.specs.openapi.checks import positive_data_acceptance

from support import REPO_ROOT

TOKEN = "fuzz-token-1"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
MAX_EXAMPLES = 30



def checked_in_document() -> dict:
    return json.loads((REPO_ROOT / "api" / "openapi.json").read_text())


schema = schemathesis.openapi.from_dict(checked_in_document())
schema.config.update(request_timeout=20)
schema.config.generation.update(modes=[GenerationMode.POSITIVE, GenerationMode.NEGATIVE],
                                max_examples=MAX_EXAMPLES, deterministic=True)
FUZZ = settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, database=None,
                suppress_health_check=list(HealthCheck))
# positive_data_acceptance (schema-valid requests must be accepted) is off: the document describes a job body
# only as {"type": "object"} pointing at api/job.schema.json, a wedge's paths and a cursor only as strings, so
# almost every schema-valid submission is rightly an invalid job (422) or an unknown cursor. Every other check
# (no 5xx, status codes, content types, headers, response bodies against their models: not_a_server_error,
# status_code_conformance, content_type_conformance, response_headers_conformance, response_schema_conformance,
# negative_data_rejection, ...) stays on; test_the_checks_validate_response_bodies shows the body check fails.
EXCLUDED = [positive_data_acceptance]


@pytest.fixture(scope="module")
def fuzz_server(tmp_path_factory, kit):
    """The app with a token and no workers, in process; two queued jobs in the store, so lists answer with
    records. Yields schemathesis' ASGI client (a requests session on http://testserver)."""
    from schemathesis.python import asgi

    from hairlook.api.app import create_app
    from servicekit import app_settings

    settings = app_settings(tmp_path_factory.mktemp("fuzz") / "svc", api_token=TOKEN, max_job_bytes=200000,
                            max_upload_bytes=100000)
    with asgi.get_client(create_app(settings, start_workers=False)) as client:
        for seed in (1, 2):
            r = client.post("/v1/jobs", json=kit.tiny_job(seed=seed), headers=AUTH, params={"tag": "seeded"})
            assert r.status_code == 201, r.text
        yield client
    asgi.shutdown_lifespans()     # closes the store


@schema.parametrize()
@FUZZ
def test_authorised_requests_conform(fuzz_server, case):
    case.call_and_validate(base_url=fuzz_server.base_url, session=fuzz_server, headers=AUTH,
                           excluded_checks=EXCLUDED)


@schema.parametrize()
@FUZZ
def test_unauthorised_requests_conform_and_never_write(fuzz_server, case):
    response = case.call_and_validate(base_url=fuzz_server.base_url, session=fuzz_server, excluded_checks=EXCLUDED)
    if case.method.upper() == "POST":   # every POST is a write
        assert not 200 <= response.status_code < 300, (case.method, case.formatted_path, response.status_code,
                                                       response.text[:500])


def test_405_lists_every_method_of_the_path(fuzz_server):
    for path, methods in (("/v1/jobs", {"GET", "POST"}), ("/v1/assets", {"GET", "POST"})):
        r = fuzz_server.request("OPTIONS", path)
        assert r.status_code == 405
        assert {m.strip() for m in r.headers.get("allow", "").split(",")} == methods, (path, r.headers)


# ------------------------------------------------------------------------------------------------ body conformance
@pytest.fixture(scope="module")
def a_job_answer(tmp_path_factory, kit):
    """GET /v1/jobs/{id} of a queued job, from the app in process."""
    from fastapi.testclient import TestClient

    from hairlook.api.app import create_app
    from hairlook.config import Settings

    with TestClient(create_app(Settings(data_dir=tmp_path_factory.mktemp("body")), start_workers=False)) as c:
        job = c.post("/v1/jobs", json=kit.tiny_job()).json()
        return c.get(f"/v1/jobs/{job['id']}").json()


def _validate(body: dict) -> None:
    import httpx

    case = schema["/v1/jobs/{job_id}"]["GET"].Case(path_parameters={"job_id": body["id"]})
    request = httpx.Request("GET", f"http://127.0.0.1/v1/jobs/{body['id']}")
    response = httpx.Response(200, json=body, request=request)
    response.elapsed = datetime.timedelta(milliseconds=5)   # as a transport sets it
    case.validate_response(response, excluded_checks=EXCLUDED)


DRIFTS = {
    "an_unknown_key": lambda b: {**b, "lease_owner": "w-1"},
    "a_missing_key": lambda b: {k: v for k, v in b.items() if k != "progress"},
    "an_unknown_status": lambda b: {**b, "status": "paused"},
    "a_wrong_type": lambda b: {**b, "attempts": "1"},
    "a_null_that_is_never_null": lambda b: {**b, "outputs": None},
}


def test_the_checks_validate_response_bodies(a_job_answer):
    """The checks the fuzzing runs (every built-in but positive_data_acceptance) include
    response_schema_conformance, and the document's models are strict: a body its model does not describe fails."""
    _validate(a_job_answer)
    for name, drift in DRIFTS.items():
        with pytest.raises(FailureGroup) as e:
            _validate(drift(a_job_answer))
        assert any(isinstance(f, JsonSchemaError) for f in e.value.exceptions), (name, e.value)
