"""/v1/benchmarks and time budgets against a real `hairlook serve` (no workers: nothing here renders).

Posting BMF results with and without the token, bad results named field by field (422) or too big (413),
listing with filters and cursors, the JSON and CSV exports round-tripping what was posted, the regression rule
over HTTP, `hairlook bench post` as CI runs it, and POST /v1/jobs?time_budget_ms= choosing from a posted
trade table with each setting timed for the job by the cost model (more in test_budget_model.py).
"""

from __future__ import annotations

import csv
import io
import json
import os
import subprocess
import time

import pytest

from benchkit import table_bmf, trade_doc
from hairlook.quality.knobs import KNOBS, apply_knobs
from servicekit import Server, tiny_job
from support import REPO_ROOT, VENV_PYTHON

TOKEN = "bench-secret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
DEVICE = "llvmpipe (LLVM 15.0.6, 256 bits)"


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    s = Server(tmp_path_factory.mktemp("bench") / "svc", workers=0, HAIRLOOK_API_TOKEN=TOKEN)
    s.start()
    yield s
    assert s.stop() == 0, s.log[-3000:]


def post(svc, results, *, headers=AUTH, **fields):
    body = {"commit": "0123456789abcdef", "branch": "main", "device": DEVICE, "results": results, **fields}
    return svc.client.post("/v1/benchmarks", json=body, headers=headers)


def test_post_needs_the_token_and_stores_the_run(svc):
    r = post(svc, table_bmf(), headers={})
    assert r.status_code == 401 and "bearer token" in r.json()["detail"]
    assert post(svc, table_bmf(), headers={"Authorization": "Bearer nope"}).status_code == 401
    r = post(svc, table_bmf(), branch="token-test", time="2026-11-01T12:00:00Z")
    assert r.status_code == 201, r.text
    run = r.json()
    assert r.headers["location"] == f"/v1/benchmarks/{run['id']}"
    assert run["device_class"] == "lavapipe" and run["has_table"] and not run["has_trade"]   # inferred class
    assert run["time"] == "2026-11-01T12:00:00+00:00" and run["results"] == table_bmf()
    got = svc.client.get(f"/v1/benchmarks/{run['id']}").json()
    assert got["results"] == table_bmf() and got["regressions"] == [] and "median" in got["rule"]
    assert svc.client.get("/v1/benchmarks/" + "0" * 32).status_code == 404


@pytest.mark.parametrize("results, fields, expected", [
    ({"table/dots": {"hair_primary_ms": {"lower_value": 1.0}}}, {},
     ["results.table/dots.hair_primary_ms.value: missing (a finite number is required)"]),
    ({"table/dots": {"hair_primary_ms": {"value": "fast"}, "blas_build_ms": {"value": True}}}, {},
     ["results.table/dots.hair_primary_ms.value: must be a number (got str 'fast')",
      "results.table/dots.blas_build_ms.value: must be a number (got bool True)"]),
    ({"table/dots": {"hair_primary_ms": 3.0}}, {},
     ["results.table/dots.hair_primary_ms: must be an object {value, lower_value, upper_value} (got 3.0)"]),
    ({"table/dots": {"m": {"value": 2.0, "lower_value": 3.0, "stddev": 1}}}, {},
     ["results.table/dots.m: unknown field(s) stddev (allowed: value, lower_value, upper_value)",
      "results.table/dots.m.lower_value: 3.0 is above the value 2.0"]),
    ([1, 2], {}, ["results: must be a non-empty BMF object"]),
    ({"b": {"m": {"value": 1}}}, {"commit": 7, "branch": "", "time": "yesterday", "colour": "red"},
     ["body: unknown field(s) colour", "commit: must be a non-empty string (got 7)",
      "branch: must be a non-empty string (got '')", "time: must be an ISO 8601 date and time with a zone"]),
    ({"b": {"m": {"value": 1}}}, {"device": "my toaster"}, ["device_class: missing, and the device name"]),
    ({"b": {"m": {"value": 1}}}, {"device_class": "Lava Pipe"}, ["device_class: must be a lower-case"]),
    ({"b": {"m": {"value": 1}}}, {"settings": {"c": {"spp": 4}, "b": {"colour": 1}}},
     ["settings.c: names no benchmark of results", "settings.b: unknown knob(s) colour"]),
    # settings beside results that are not an object (found by schemathesis: a 500 before)
    (11885, {"settings": {"b": {"spp": 4}}},
     ["results: must be a non-empty BMF object", "settings.b: names no benchmark of results"]),
])
def test_bad_results_are_422_naming_the_field(svc, results, fields, expected):
    body = {"commit": "c0ffee", "branch": "main", "device": DEVICE, "results": results, **fields}
    r = svc.client.post("/v1/benchmarks", content=json.dumps(body), headers={**AUTH,
                                                                            "Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    errors = r.json()["errors"]
    assert len(errors) == len(expected), errors
    for e, want in zip(errors, expected, strict=True):
        assert e.startswith(want), (e, want)


def test_oversized_and_malformed_bodies(svc):
    big = {f"trade/{'s' * 200}{i}": {f"{'m' * 200}{j}": {"value": 1.0} for j in range(20)} for i in range(1000)}
    r = post(svc, big)                                                 # 4.2 MB
    assert r.status_code == 413 and "at most 4000000" in r.json()["detail"]
    r = post(svc, {f"b{i}": {"m": {"value": 1.0}} for i in range(2001)})
    assert r.status_code == 422 and r.json()["errors"] == ["results: at most 2000 benchmarks (got 2001)"]
    r = post(svc, {"b": {f"m{i}": {"value": 1.0} for i in range(65)}})
    assert r.status_code == 422 and r.json()["errors"] == ["results.b: at most 64 measures (got 65)"]
    r = post(svc, {"b" * 256: {"m": {"value": 1.0}}})
    assert r.status_code == 422 and "at most 255 characters" in r.json()["errors"][0]
    r = svc.client.post("/v1/benchmarks", content=b"{nope", headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 400 and "malformed JSON" in r.json()["detail"]
    # NaN and Infinity are not JSON: refused by the one strict reader of every body, as the CLI refuses them
    for bad in ({"value": float("nan")}, {"value": 1.0, "upper_value": float("inf")}):
        r = svc.client.post("/v1/benchmarks", content=json.dumps({"commit": "c", "branch": "b", "device": DEVICE,
                                                                   "results": {"t": {"m": bad}}}),
                            headers={**AUTH, "Content-Type": "application/json"})
        assert r.status_code == 400 and "is not JSON (numbers must be finite)" in r.json()["detail"], r.text
    r = svc.client.post("/v1/benchmarks", content=b"{}", headers={**AUTH, "Content-Type": "text/plain"})
    assert r.status_code == 415


def test_list_filter_cursor_and_exports_round_trip(svc):
    posted = {}
    for i, (dev, branch) in enumerate([("NVIDIA H200", "feature"), ("NVIDIA H200", "export"),
                                       (DEVICE, "export"), ("NVIDIA H200", "export")]):
        res = {"table/dots": {"hair_primary_ms": {"value": 5.0 + i, "lower_value": 4.5 + i,
                                                  "upper_value": 5.5 + i + 1 / 3}},
               "scaling/lss_emulated": {"exponent_hair_blas_bytes": {"value": 1.0 / 3}}}
        r = post(svc, res, device=dev, branch=branch, time=f"2026-10-0{i + 1}T00:00:00+00:00")
        assert r.status_code == 201, r.text
        posted[r.json()["id"]] = res
    page = svc.client.get("/v1/benchmarks", params={"branch": "export", "limit": 2}).json()
    assert len(page["runs"]) == 2 and page["next_cursor"] and "results" not in page["runs"][0]
    rest = svc.client.get("/v1/benchmarks", params={"branch": "export", "limit": 2,
                                                    "cursor": page["next_cursor"]}).json()
    ids = [r["id"] for r in page["runs"] + rest["runs"]]
    assert len(ids) == 3 and rest["next_cursor"] is None
    times = [r["time"] for r in page["runs"] + rest["runs"]]
    assert times == sorted(times, reverse=True)                       # newest first
    only = svc.client.get("/v1/benchmarks", params={"device": "NVIDIA H200", "branch": "export"}).json()["runs"]
    assert {r["device_class"] for r in only} == {"nvidia"} and len(only) == 2
    assert svc.client.get("/v1/benchmarks", params={"cursor": "garbage"}).status_code == 400

    exported = svc.client.get("/v1/benchmarks/export.json", params={"branch": "export"})
    assert exported.status_code == 200
    runs = {r["id"]: r for r in exported.json()["runs"]}
    assert set(runs) == set(ids)
    for rid in ids:
        assert runs[rid]["results"] == posted[rid]                     # floats exactly as posted

    text = svc.client.get("/v1/benchmarks/export.csv", params={"branch": "export"})
    assert text.headers["content-type"].startswith("text/csv")
    rebuilt: dict[str, dict] = {}
    for row in csv.DictReader(io.StringIO(text.text)):
        m = {"value": float(row["value"])}
        for k in ("lower_value", "upper_value"):
            if row[k]:
                m[k] = float(row[k])
        rebuilt.setdefault(row["run_id"], {}).setdefault(row["benchmark"], {})[row["measure"]] = m
        assert row["branch"] == "export" and row["device"] == runs[row["run_id"]]["device"]
    assert rebuilt == {rid: posted[rid] for rid in ids}


def test_regression_rule_over_http(svc):
    """Five normal runs, then a normal one (not flagged) and one with DOTS hair primary 1.5x (flagged)."""
    kw = {"branch": "regress", "device": "NVIDIA H100 80GB HBM3"}
    for i in range(5):
        assert post(svc, table_bmf(1.0 + 0.01 * i), time=f"2026-12-0{i + 1}T00:00:00Z", **kw).status_code == 201
    normal = post(svc, table_bmf(1.04), time="2026-12-06T00:00:00Z", **kw).json()
    got = svc.client.get(f"/v1/benchmarks/{normal['id']}").json()
    assert got["regressions"] == []
    assert {v["status"] for v in got["verdicts"]} <= {"ok"} and len(got["verdicts"]) == 14
    slow = table_bmf(1.0)
    slow["table/dots"]["hair_primary_ms"] = {"value": 36.0, "lower_value": 35.0, "upper_value": 37.0}
    bad = post(svc, slow, time="2026-12-07T00:00:00Z", **kw).json()
    got = svc.client.get(f"/v1/benchmarks/{bad['id']}").json()
    assert [(v["benchmark"], v["measure"]) for v in got["regressions"]] == [("table/dots", "hair_primary_ms")]
    v = got["regressions"][0]
    assert v["baseline_runs"] == 5 and v["value"] > v["limit"] > v["baseline_upper"] > v["baseline"]


def test_bench_post_command(svc, tmp_path):
    result = {"device": {"name": "NVIDIA RTX 6000 Ada", "backend": "nvidia"}, "runs": 1, "bmf": table_bmf()}
    f = tmp_path / "table.json"
    f.write_text(json.dumps(result))
    env = {k: v for k, v in os.environ.items() if k not in ("GITHUB_SHA", "CI_COMMIT_SHA")}
    base = [str(VENV_PYTHON), "-m", "hairlook", "bench", "post", str(f), "--server",
            f"http://127.0.0.1:{svc.port}", "--branch", "cli"]
    p = subprocess.run(base, capture_output=True, text=True, env=env, cwd=REPO_ROOT, timeout=60)
    assert p.returncode == 1 and "HTTP 401" in p.stderr
    p = subprocess.run(base + ["--token", TOKEN], capture_output=True, text=True, env=env, cwd=REPO_ROOT,
                       timeout=60)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=REPO_ROOT).stdout.strip()
    assert out["commit"] == head and out["branch"] == "cli" and out["device_class"] == "nvidia"
    assert svc.client.get(f"/v1/benchmarks/{out['id']}").json()["results"] == table_bmf()


# ------------------------------------------------------------------------------------------------ time budgets
def _submit(svc, **params):
    return svc.client.post("/v1/jobs", json=tiny_job(), params=params, headers=AUTH)


def test_time_budget_picks_the_pareto_row(svc, tmp_path):
    r = _submit(svc, time_budget_ms=1000, device_class="lavapipe")
    assert r.status_code == 422 and "no trade table has been posted for device class 'lavapipe'" in r.text
    r = _submit(svc, time_budget_ms=1000)
    assert r.status_code == 422 and "which device class? no worker has reported a device" in r.text

    f = tmp_path / "trade.json"
    f.write_text(json.dumps(trade_doc()))
    p = subprocess.run([str(VENV_PYTHON), "-m", "hairlook", "bench", "post", str(f), "--server",
                        f"http://127.0.0.1:{svc.port}", "--branch", "main", "--commit", "7ade", "--token", TOKEN],
                       capture_output=True, text=True, cwd=REPO_ROOT, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "flip" in p.stderr                      # the NaN FLIP column was left out, with a note
    trade_run = json.loads(p.stdout)["id"]
    table = svc.client.get("/v1/benchmarks/trade", params={"device_class": "lavapipe"}).json()
    assert table["run"]["id"] == trade_run
    assert {r["setting"] for r in table["rows"] if r["pareto"]} == {"baseline", "spp=64", "preview", "interactive"}

    # each setting is timed for this job by the cost model fitted on the table (no job has finished)
    rows, model = _trade_model()
    doc = tiny_job()
    predicted = {r.setting: model.predict(apply_knobs(doc, r.knobs)).total_ms for r in rows}
    budget_ms = predicted["interactive"] * 1.01
    fits = [r for r in rows if predicted[r.setting] <= budget_ms]
    want = min(fits, key=lambda r: (r.error, predicted[r.setting]))
    r = _submit(svc, time_budget_ms=budget_ms, device_class="lavapipe")
    assert r.status_code == 201, r.text
    assert r.json()["budget"]["chosen"] == want.setting
    job = svc.client.get(f"/v1/jobs/{r.json()['id']}").json()
    assert job["budget"] == {"chosen": want.setting, "settings": job["budget"]["settings"],
                             "predicted_ms": pytest.approx(predicted[want.setting]), "predicted_error": want.error,
                             "trade_run": trade_run, "budget_ms": budget_ms, "device_class": "lavapipe",
                             "actual_ms": None, "actual_over_predicted": None}
    assert job["budget"]["settings"] == {k: v for k, v in want.knobs.items() if k in KNOBS}
    doc = job["document"]
    assert doc["render"]["spp"] == want.knobs["spp"] and doc["render"]["max_bounces"] == want.knobs["bounces"]
    assert doc["geometry"]["mode"] == want.knobs["mode"]
    assert all(g["material"]["model"] == want.knobs["bsdf"] for g in doc["scene"]["grooms"])

    big = _submit(svc, time_budget_ms=max(predicted.values()) * 1.01, device_class="lavapipe").json()
    assert big["budget"]["chosen"] == "spp=64"                        # the most accurate, when all fit
    assert big["budget"]["predicted_ms"] == pytest.approx(predicted["spp=64"])
    plain = svc.client.get(f"/v1/jobs/{_submit(svc).json()['id']}").json()
    assert plain["budget"] is None

    fastest = min(predicted, key=predicted.get)
    r = _submit(svc, time_budget_ms=predicted[fastest] * 0.5, device_class="lavapipe")
    assert r.status_code == 422
    assert (f"time_budget_ms: no setting fits a time budget of {predicted[fastest] * 0.5:g} ms: the fastest "
            f"setting, {fastest!r}, is predicted at {predicted[fastest]:.4g} ms for this job") in r.json()["detail"]
    assert _submit(svc, time_budget_ms=0, device_class="lavapipe").status_code == 422
    assert _submit(svc, time_budget_ms="inf", device_class="lavapipe").status_code == 422


def _trade_model():
    """The trade rows and the cost model the service fits on the posted table alone."""
    from hairlook.quality import budget, cost_model
    from hairlook.tools.bench_post import build_post

    p = build_post(trade_doc(), commit="7ade", branch="main")
    rows = budget.trade_rows(p["results"], p["settings"])
    return rows, cost_model.fit(budget.trade_samples(rows, p["meta"]), "lavapipe")


def test_time_budget_with_a_worker_defaults_to_its_device_class_and_reports_the_real_time(make_server):
    """One embedded worker (lavapipe): the device class comes from it, and the rendered job shows its own
    hairpt time next to the prediction."""
    s = make_server("budget-worker", workers=1, HAIRLOOK_API_TOKEN=TOKEN)
    body = {"commit": "7ade", "branch": "main", "device": DEVICE, **_trade_post_fields()}
    assert s.client.post("/v1/benchmarks", json=body, headers=AUTH).status_code == 201
    job = None
    rows, model = _trade_model()
    predicted = {r.setting: model.predict(apply_knobs(tiny_job(), r.knobs)).total_ms for r in rows}
    for _ in range(100):   # the worker registers itself shortly after the service answers
        r = s.client.post("/v1/jobs", json=tiny_job(), params={"time_budget_ms": predicted["interactive"] * 1.01},
                          headers=AUTH)
        if r.status_code == 201:
            job = r.json()
            break
        assert "no worker has reported a device" in r.text, r.text
        time.sleep(0.1)
    assert job is not None and job["budget"]["device_class"] == "lavapipe"
    done = s.wait(job["id"], timeout=120)
    assert done["status"] == "succeeded", (done["error_kind"], done["error"])
    b = done["budget"]
    assert b["predicted_ms"] == pytest.approx(predicted[b["chosen"]])
    assert isinstance(b["actual_ms"], float) and b["actual_ms"] > 0
    assert b["actual_ms"] == pytest.approx(done["timings"]["timings_ms"]["total"])
    assert b["actual_over_predicted"] == pytest.approx(b["actual_ms"] / b["predicted_ms"])
    # the finished job is the model's first job sample
    m = s.client.get("/v1/benchmarks/cost-model", params={"device_class": "lavapipe"}).json()
    assert m["jobs"] == 1 and m["newest_job"] == job["id"]


def _trade_post_fields() -> dict:
    from hairlook.tools.bench_post import build_post

    p = build_post(trade_doc(), commit="7ade", branch="main")
    return {"results": p["results"], "settings": p["settings"], "meta": p["meta"]}
