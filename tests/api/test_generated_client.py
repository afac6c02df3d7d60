"""scripts/check_generated_client.sh: TypeScript types generated from api/openapi.json by openapi-typescript, and a
small client written against them (scripts/generated_client/usage.ts) compiled by tsc --strict. It passes on the
checked-in document and fails on one whose models do not say what the client relies on. Slow (npm installs the
two tools once, each tsc run takes seconds): make test-all."""

from __future__ import annotations

import copy
import json
import shutil
import subprocess

import pytest

from support import REPO_ROOT

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(shutil.which("npm") is None, reason="needs node and npm (Debian: nodejs, npm)")]

SCRIPT = REPO_ROOT / "scripts" / "check_generated_client.sh"


def _check(doc_path=None) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(SCRIPT), *([str(doc_path)] if doc_path else [])], capture_output=True,
                          text=True, timeout=600, cwd=REPO_ROOT)


def test_the_generated_client_type_checks_against_the_document():
    p = _check()
    assert p.returncode == 0, p.stdout + p.stderr
    assert "type-checks" in p.stdout


def _progress_is_a_string(s):
    s["JobDetail"]["properties"]["progress"] = {"type": "string"}


def _a_status_is_gone(s):
    s["JobStatus"]["enum"].remove("canceled")


def _a_job_is_a_free_object(s):
    s["Job"]["additionalProperties"] = True


def _the_claim_has_no_lease(s):
    s["ClaimAnswer"]["properties"].pop("lease_s")
    s["ClaimAnswer"]["required"].remove("lease_s")


@pytest.mark.parametrize("wrong", [_progress_is_a_string, _a_status_is_gone, _a_job_is_a_free_object,
                                   _the_claim_has_no_lease], ids=lambda f: f.__name__.strip("_"))
def test_a_wrong_document_fails_the_check(tmp_path, wrong):
    doc = json.loads((REPO_ROOT / "api" / "openapi.json").read_text())
    bad = copy.deepcopy(doc)
    wrong(bad["components"]["schemas"])
    path = tmp_path / "openapi.json"
    path.write_text(json.dumps(bad))
    p = _check(path)
    assert p.returncode != 0, p.stdout + p.stderr
    assert "error TS" in p.stdout + p.stderr, p.stdout + p.stderr
