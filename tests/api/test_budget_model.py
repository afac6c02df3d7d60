"""Time budgets predicted by the cost model (hairlook.quality.cost_model) of a real store and the service's app in
process (no workers: the finished jobs are written into the store as a worker would leave them, metrics.json in
the result folder).

* the model of a device class is refitted from the finished jobs the store holds, and its predictions follow;
* POST /v1/jobs?time_budget_ms= times each trade setting for the job at hand: a demo-sized job gets fewer
  samples than a 64 x 64 one at the same budget; a budget nothing meets is refused with the closest
  prediction;
* GET /v1/benchmarks/cost-model and the dashboard's panel show the model and its held-out error.
"""

from __future__ import annotations

import json
import math

import pytest

from benchkit import trade_doc
from hairlook.api.routes import benchmarks
from hairlook.config import Settings
from hairlook.quality import budget, cost_model
from hairlook.quality.knobs import apply_knobs
from hairlook.store import open_store
from hairlook.tools import bench_post
from servicekit import InProcessService
from support import demo_scene_job

TOKEN = "budget-secret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
DEVICE = "llvmpipe (LLVM 15.0.6, 256 bits)"


def demo_job(size: int = 256, spp: int = 16, strands: int = 2000, **render) -> dict:
    return demo_scene_job(size, size, spp, strands, reuse=False, **render)


def post_trade(store) -> object:
    p = bench_post.build_post(trade_doc(), commit="7ade", branch="main")
    return store.add_bench_run(p["results"], commit="7ade", branch="main", device=DEVICE, device_class="lavapipe",
                               settings=p["settings"], meta=p["meta"])


def finish(store, tmp_path, doc: dict, total_ms: float, name: str, backend: str = "lavapipe",
           reused_from: str | None = None) -> str:
    """A job submitted, claimed and succeeded as a worker leaves it: metrics.json in its result folder."""
    rec, _ = store.submit(doc)
    assert store.claim("w1", [], 60.0).id == rec.id
    folder = tmp_path / "results" / name
    folder.mkdir(parents=True)
    seg = cost_model.estimate_segments(doc).segments
    timings = {"timings_ms": {"total": total_ms}, "seconds": {"render": total_ms / 1e3}}
    (folder / "metrics.json").write_text(json.dumps({
        "timings_ms": {"total": total_ms}, "counts": {"segments": seg}, "geometry_mode": "lss_emulated",
        "device": {"backend": backend, "name": DEVICE},
        "cache": {"scenes": {"budget_bytes": 1 << 30}, "geometry": {"hit": False}}}))
    if reused_from:
        timings["reused_from"] = reused_from
    assert store.succeed(rec.id, "w1", str(folder), timings=timings, device=DEVICE, reused_from=reused_from)
    return rec.id


def cost_us(doc: dict) -> float:
    """A synthetic device's time for a job: 3 us per pixel-sample plus 50 ms."""
    r = doc["render"]
    return 50.0 + 3e-3 * r["width"] * r["height"] * r["spp"]


JOBS = [demo_job(size, spp, strands) for size, spp, strands in
        [(64, 4, 1000), (128, 16, 2000), (96, 8, 4000), (256, 4, 2000), (192, 2, 8000), (64, 64, 2000),
         (128, 1, 1000), (160, 16, 4000), (256, 16, 2000), (320, 2, 2000), (96, 32, 1000), (128, 8, 8000)]]


# ------------------------------------------------------------------------------------------------ refit
def test_the_model_is_refitted_from_finished_jobs_and_predictions_follow(tmp_path):
    store = open_store(f"sqlite:///{tmp_path / 'jobs.db'}")
    try:
        run = post_trade(store)
        models = benchmarks.cost_models(store)
        before = models.model(store, "lavapipe", run)
        assert before.jobs == 0 and before.trade_rows == 6
        assert models.model(store, "lavapipe", run) is before          # cached while nothing finished

        ids = [finish(store, tmp_path, d, cost_us(d), f"a{i}") for i, d in enumerate(JOBS)]
        first = models.model(store, "lavapipe", run)
        assert first is not before and first.jobs == len(JOBS) and first.newest == ids[-1]
        assert first.params != before.params
        probe = demo_job(200, 12, 3000)
        assert first.predict(probe).total_ms == pytest.approx(cost_us(probe), rel=0.35)

        # the device got 4x slower: as the new jobs finish the coefficients and predictions follow
        for i, d in enumerate(JOBS * 3):
            finish(store, tmp_path, d, 4.0 * cost_us(d), f"b{i}")
        later = models.model(store, "lavapipe", run)
        assert later.jobs == 4 * len(JOBS)
        moved = {k: later.params[k] - first.params[k] for k in first.params}
        assert max(abs(v) for v in moved.values()) > 0.5                 # the coefficients moved ...
        assert later.predict(probe).total_ms > 2.5 * first.predict(probe).total_ms   # ... and the predictions

        # another device class's jobs leave this one alone; a reused result is no sample
        finish(store, tmp_path, JOBS[0], 1e6, "nv", backend="nvidia")
        finish(store, tmp_path, JOBS[0], 1.0, "reused", reused_from=ids[0])
        again = models.model(store, "lavapipe", run)
        assert again is not later and again.jobs == later.jobs and again.params == later.params
        assert models.model(store, "nvidia", None).jobs == 1

        held = models.held_out(store, "lavapipe", run, last=5)
        assert held["jobs"] == 5 and 0.0 <= held["median"] <= held["p90"] and len(held["rows"]) == 5
    finally:
        store.close()


# ------------------------------------------------------------------------------------------------ the route
@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    """The app in process (no workers: the routes choose, nothing renders), a trade table in its store."""
    with InProcessService(tmp_path_factory.mktemp("budget") / "svc", api_token=TOKEN) as s:
        store = open_store(Settings(data_dir=s.data_dir).store_url())
        s.trade_run = post_trade(store)
        store.close()
        yield s


def _local_model() -> tuple[list, cost_model.CostModel]:
    """The model the service fits on the trade table alone (no finished jobs), fitted here the same way."""
    p = bench_post.build_post(trade_doc(), commit="7ade", branch="main")
    rows = budget.trade_rows(p["results"], p["settings"])
    return rows, cost_model.fit(budget.trade_samples(rows, p["meta"]), "lavapipe")


def _submit(svc, doc, **params):
    return svc.client.post("/v1/jobs", json=doc, params={"device_class": "lavapipe", **params}, headers=AUTH)


def test_the_budget_route_times_the_settings_for_the_jobs_own_size(svc):
    rows, model = _local_model()
    small, demo = demo_job(64), demo_job(256)
    spp64 = next(r for r in rows if r.setting == "spp=64")
    b = model.predict(apply_knobs(small, spp64.knobs)).total_ms * 1.01
    r_small, r_demo = _submit(svc, small, time_budget_ms=b), _submit(svc, demo, time_budget_ms=b)
    assert r_small.status_code == 201 and r_demo.status_code == 201, (r_small.text, r_demo.text)
    got_small, got_demo = r_small.json()["budget"], r_demo.json()["budget"]
    assert got_small["chosen"] == "spp=64" and got_small["settings"]["spp"] == 64
    assert got_demo["settings"]["spp"] < 64                                    # the bigger job gets fewer
    assert got_demo["predicted_ms"] <= b and got_small["predicted_ms"] <= b
    want = model.predict(apply_knobs(demo, {k: v for k, v in got_demo["settings"].items()})).total_ms
    assert got_demo["predicted_ms"] == pytest.approx(want, rel=1e-6)           # the job's own prediction
    table = {r.setting: r.time_ms for r in rows}
    assert got_demo["predicted_ms"] != table[got_demo["chosen"]]               # not the row as measured
    job = svc.client.get(f"/v1/jobs/{r_demo.json()['id']}").json()
    assert job["budget"]["predicted_ms"] == got_demo["predicted_ms"] and job["budget"]["actual_ms"] is None
    assert job["budget"]["actual_over_predicted"] is None
    assert job["document"]["render"]["spp"] == got_demo["settings"]["spp"]


def test_a_budget_nothing_meets_is_refused_with_the_closest_prediction(svc):
    rows, model = _local_model()
    doc = demo_job(512)
    fastest = min(rows, key=lambda r: model.predict(apply_knobs(doc, r.knobs)).total_ms)
    t = model.predict(apply_knobs(doc, fastest.knobs)).total_ms
    r = _submit(svc, doc, time_budget_ms=round(t * 0.5))
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert detail.startswith(f"time_budget_ms: no setting fits a time budget of {round(t * 0.5):g} ms: the "
                             f"fastest setting, {fastest.setting!r}, is predicted at {t:.4g} ms for this job")
    assert f"(trade run {svc.trade_run.id}, device class lavapipe)" in detail


def test_the_cost_model_endpoint_and_the_dashboard_panel(svc):
    m = svc.client.get("/v1/benchmarks/cost-model", params={"device_class": "lavapipe", "errors": "true"}).json()
    assert m["device_class"] == "lavapipe" and m["trade_rows"] == 6 and m["jobs"] == 0
    assert m["trade_run"] == svc.trade_run.id and m["held_out"]["jobs"] == 0
    assert all(math.isfinite(v) for v in m["coefficients"].values())
    page = svc.client.get("/dashboard")
    assert page.status_code == 200
    html = page.text
    assert 'id="cost-model"' in html and "lavapipe" in html
    assert "http://" not in html.split('id="cost-model"')[1] and "https://" not in html   # offline


def test_a_table_of_an_unknown_scene_on_a_class_without_jobs_is_used_as_measured(svc):
    """Nothing to fit a model on (the trade measured a job of its own, no job has finished on the class):
    the settings' measured times decide, as before the model."""
    store = open_store(Settings(data_dir=svc.data_dir).store_url())
    try:
        p = bench_post.build_post(trade_doc(), commit="7ade", branch="main")
        run = store.add_bench_run(p["results"], commit="7ade", branch="main", device="AMD Radeon (RADV)",
                                  device_class="radv", settings=p["settings"],
                                  meta={**p["meta"], "source": "/home/me/job.json"})
    finally:
        store.close()
    r = _submit(svc, demo_job(), time_budget_ms=1000, device_class="radv")
    assert r.status_code == 201, r.text
    assert r.json()["budget"]["chosen"] == "interactive" and r.json()["budget"]["predicted_ms"] == 400.0
    r = _submit(svc, demo_job(), time_budget_ms=100, device_class="radv")
    assert r.status_code == 422 and (f"the fastest Pareto setting, 'preview', was measured at 150 ms (trade run "
                                     f"{run.id}, device class radv)") in r.json()["detail"]
