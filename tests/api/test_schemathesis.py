"""Property-based fuzzing of the REST API against a real `hairlook serve` without workers (nothing renders; every
submitted job stays queued). schemathesis generates requests for every operation of the checked-in
api/openapi.json, schema-valid and schema-invalid ones, sends them over HTTP and checks each response: never a
5xx, and the status code, content type, headers and body as documented. Once with the bearer token (writes get
through to their validation) and once without it (no write may succeed). A status code or a body the document
does not describe fails the run: the contract is generated from the app (hairlook.api.app documents its error
bodies, 401s, cursor 400s), so a gap is fixed there, not here.
"""

from __future__ import annotations

import json

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis import GenerationMode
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
# (no 5xx, status codes, content types, headers, response bodies, rejection of schema-invalid data) stays on.
EXCLUDED = [positive_data_acceptance]


@pytest.fixture(scope="module")
def fuzz_server(tmp_path_factory, kit):
    """A service with a token and no workers; two queued jobs in the store, so lists answer with records."""
    s = kit.Server(tmp_path_factory.mktemp("fuzz") / "svc", workers=0, HAIRLOOK_API_TOKEN=TOKEN,
                   HAIRLOOK_MAX_JOB_BYTES="200000", HAIRLOOK_MAX_UPLOAD_BYTES="100000")
    s.start()
    for seed in (1, 2):
        r = s.client.post("/v1/jobs", json=kit.tiny_job(seed=seed), headers=AUTH, params={"tag": "seeded"})
        assert r.status_code == 201, r.text
    yield s
    assert s.stop() == 0, s.log[-3000:]


def _base_url(server) -> str:
    return f"http://127.0.0.1:{server.port}"   # known once the service runs, so every call names it


@schema.parametrize()
@FUZZ
def test_authorised_requests_conform(fuzz_server, case):
    case.call_and_validate(base_url=_base_url(fuzz_server), headers=AUTH, excluded_checks=EXCLUDED)


@schema.parametrize()
@FUZZ
def test_unauthorised_requests_conform_and_never_write(fuzz_server, case):
    response = case.call_and_validate(base_url=_base_url(fuzz_server), excluded_checks=EXCLUDED)
    if case.method.upper() == "POST":   # every POST is a write
        assert not 200 <= response.status_code < 300, (case.method, case.formatted_path, response.status_code,
                                                       response.text[:500])


def test_405_lists_every_method_of_the_path(fuzz_server):
    for path, methods in (("/v1/jobs", {"GET", "POST"}), ("/v1/assets", {"GET", "POST"})):
        r = fuzz_server.client.request("OPTIONS", path)
        assert r.status_code == 405
        assert {m.strip() for m in r.headers.get("allow", "").split(",")} == methods, (path, r.headers)
