"""api/openapi.json is generated from the app (python -m hairlook.api.schema api/openapi.json)."""

from __future__ import annotations

import json

from hairlook.api.schema import openapi_document, openapi_text
from support import REPO_ROOT


def test_checked_in_openapi_matches_the_app():
    checked_in = (REPO_ROOT / "api" / "openapi.json").read_text()
    assert checked_in == openapi_text(), \
        "api/openapi.json is out of date: run .venv/bin/python -m hairlook.api.schema api/openapi.json"


def test_openapi_lists_the_endpoints():
    paths = openapi_document()["paths"]
    for p in ("/v1/jobs", "/v1/jobs/{job_id}", "/v1/jobs/{job_id}/cancel", "/v1/jobs/{job_id}/retry",
              "/v1/jobs/{job_id}/outputs/{name}", "/v1/jobs/{job_id}/events", "/v1/workers", "/healthz",
              "/metrics"):
        assert p in paths, p
    post = paths["/v1/jobs"]["post"]
    assert "application/json" in post["requestBody"]["content"]
    assert {"201", "401", "409", "413", "415", "422"} <= set(post["responses"])
    assert json.loads(openapi_text())["info"]["title"] == "hairlook render service"
