"""The render-time model behind time budgets (hairlook.quality.cost_model) and the budget rule that uses it
(hairlook.quality.budget.choose_for_job): behaviour, not speed. Nothing here renders: the samples are built
from documents and synthetic metrics."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from benchkit import trade_doc
from hairlook.quality import budget, cost_model
from hairlook.quality.knobs import apply_knobs, standard_job
from hairlook.tools import bench_post
from support import demo_scene_job


def demo_job(width: int = 256, height: int = 256, spp: int = 16, strands: int = 2000, segments: int = 16,
             **render) -> dict:
    return demo_scene_job(width, height, spp, strands, segments, **render)


TRUE_US = {"fixed": 20.0, "seg": 0.3, "px": 0.4, "smp_bg": 2.0, "smp_mesh": 5.0, "smp_hair": 30.0}


def true_theta() -> np.ndarray:
    """A lavapipe-like parameter vector (the model's own form) that synthetic samples are drawn from."""
    th = np.array([p.prior for p in cost_model.PRIORS])
    idx = {n: i for i, n in enumerate(cost_model.NAMES)}
    for k, v in TRUE_US.items():
        th[idx[k]] = math.log(v * (1.0 if k == "fixed" else 1e-3))
    th[idx["b_bounce"]] = 1.2
    th[idx["b_seg"]] = 0.3
    return th


def synthetic_sample(doc: dict, theta: np.ndarray, scale: float = 1.0, ident: str | None = None,
                     cold: bool = False) -> cost_model.Sample:
    """A finished job as the store holds it (document, metrics, timings) whose time is the model's own
    prediction under ``theta`` times ``scale``."""
    job = cost_model.validate_job(doc)
    seg = cost_model.estimate_segments(job).segments
    f = cost_model.features(job, seg, "lss_emulated", cold=cold)
    t = float(cost_model._total(theta, cost_model._columns([f]))[0]) * scale
    metrics = {"counts": {"segments": seg}, "geometry_mode": "lss_emulated", "device": {"backend": "lavapipe"},
               "cache": {"scenes": {"budget_bytes": 0 if cold else 1 << 30}, "geometry": {"hit": False}},
               "timings_ms": {"total": t}}
    return cost_model.Sample.from_job(doc, metrics, {"timings_ms": {"total": t}, "seconds": {}}, ident)


def varied_docs(n: int, seed: int = 3) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        side = int(rng.choice([64, 96, 128, 192, 256, 384]))
        d = demo_job(side, side, int(rng.choice([1, 2, 4, 8, 16, 32])),
                     strands=int(rng.choice([1000, 2000, 4000, 8000])), segments=int(rng.choice([8, 16, 32])),
                     max_bounces=int(rng.choice([0, 2, 4, 6, 8])), max_opaque_bounces=int(rng.choice([1, 2, 4])))
        d["scene"]["camera"]["position"] = [0, -float(rng.choice([3.5, 4.5, 6.0])), 0.6]
        out.append(d)
    return out


# ------------------------------------------------------------------------------------------------ features
def test_segments_are_estimated_from_the_groom_source_and_lod():
    est = cost_model.estimate_segments
    assert est(demo_job(strands=2000, segments=16)).segments == 32000 and est(demo_job()).known
    half = demo_job()
    half["lod"] = {"strand_fraction": 0.5}
    assert est(half).segments == 16000
    budgeted = demo_job()
    budgeted["lod"] = {"segment_budget": 5000}
    assert est(budgeted).segments == 5000
    capped = demo_job()
    capped["lod"] = {"max_strands": 100}
    assert est(capped).segments == 1600
    f = demo_job()
    f["scene"]["grooms"][0]["source"] = "file:head.hair"
    assert est(f).segments == cost_model.REF_SEGMENTS and not est(f).known
    assert est(f, {"file:head.hair": 90000}).segments == 90000       # as a finished job reported it


def test_frame_coverage_follows_the_camera_and_the_strand_count():
    def cov(doc):
        return cost_model.frame_coverage(cost_model.validate_job(doc))

    sparse, dense = cov(demo_job(strands=500)), cov(demo_job(strands=20000))
    assert 0.0 < sparse[0] < dense[0] <= 1.0 and sparse[2]
    near, far = demo_job(), demo_job()
    near["scene"]["camera"]["position"] = [0, -3.0, 0.6]
    far["scene"]["camera"]["position"] = [0, -9.0, 0.6]
    assert cov(near)[0] > cov(demo_job())[0] > cov(far)[0]
    away = demo_job()
    away["scene"]["camera"]["look_at"] = [0, -9.0, 0.6]                # looking away from the head
    assert cov(away)[:2] == (0.0, 0.0)
    bald = demo_job()
    bald["scene"]["grooms"] = []
    assert cov(bald)[0] == 0.0 and cov(bald)[1] > 0.15                  # the head alone


# ------------------------------------------------------------------------------------------------ the model
@pytest.mark.parametrize("samples", ["priors", "fitted"])
def test_predictions_grow_with_pixels_spp_bounces_and_segments(samples):
    model = cost_model.fit([] if samples == "priors" else
                           [synthetic_sample(d, true_theta()) for d in varied_docs(40)], "lavapipe")

    def t(**kw):
        return model.predict(demo_job(**kw)).total_ms

    sizes = [t(width=s, height=s) for s in (64, 128, 256, 512, 1024)]
    spps = [t(spp=s) for s in (1, 4, 16, 64, 256)]
    bounces = [t(max_bounces=b) for b in (0, 2, 6, 16)]
    segs = [t(strands=s) for s in (1000, 4000, 16000, 64000)]
    for series in (sizes, spps, bounces, segs):
        assert all(b > a for a, b in zip(series, series[1:], strict=False)), series
    # the per-sample work dominates big renders: 4x the samples is about 4x the time
    assert 3.0 < t(spp=1024) / t(spp=256) <= 4.0
    assert 3.0 < t(width=2048, height=2048, spp=64) / t(width=1024, height=1024, spp=64) <= 4.0


def test_the_fit_recovers_the_model_it_was_drawn_from():
    train, test = varied_docs(60, seed=1), varied_docs(20, seed=2)
    model = cost_model.fit([synthetic_sample(d, true_theta(), ident=f"j{i}") for i, d in enumerate(train)],
                           "lavapipe")
    for d in test:
        want = float(cost_model._total(true_theta(), cost_model._columns([
            cost_model.features(cost_model.validate_job(d), cost_model.estimate_segments(d).segments,
                                "lss_emulated")]))[0])
        assert model.predict(d).total_ms == pytest.approx(want, rel=0.15)
    assert model.jobs == 60 and model.newest == "j59" and not model.cold
    assert model.fit_error["median"] < 0.05


def test_refitting_on_slower_jobs_moves_the_coefficients_and_the_predictions():
    docs = varied_docs(30)
    fast = cost_model.fit([synthetic_sample(d, true_theta()) for d in docs], "lavapipe")
    slow = cost_model.fit([synthetic_sample(d, true_theta(), scale=3.0) for d in docs], "lavapipe")
    assert slow.explain()["sample_us_hair"] > 2.0 * fast.explain()["sample_us_hair"]
    ratio = slow.predict(demo_job()).total_ms / fast.predict(demo_job()).total_ms
    assert 2.5 < ratio < 3.5
    # recency: newer jobs outweigh older ones
    mixed = cost_model.fit([synthetic_sample(d, true_theta()) for d in docs] * 4
                           + [synthetic_sample(d, true_theta(), scale=3.0) for d in docs] * 20, "lavapipe")
    assert mixed.predict(demo_job()).total_ms > 0.8 * slow.predict(demo_job()).total_ms


def test_a_process_start_counts_only_where_the_workers_are_one_shot():
    docs = varied_docs(20)
    warm = cost_model.fit([synthetic_sample(d, true_theta()) for d in docs], "lavapipe")
    cold = cost_model.fit([synthetic_sample(d, true_theta(), cold=True) for d in docs], "lavapipe")
    assert not warm.cold and cold.cold
    assert warm.predict(demo_job()).parts["cold"] == 0.0 < cold.predict(demo_job()).parts["cold"]
    assert not cost_model.fit([], "lavapipe").cold      # no job yet: the service's default, a warm renderer
    assert cost_model.fit([], "lavapipe", cold_default=True).cold


def test_samples_of_unusable_jobs_are_skipped():
    doc = demo_job()
    assert cost_model.Sample.from_job(doc, {}, {"timings_ms": {"total": 100.0}, "reused_from": "abc"}) is None
    assert cost_model.Sample.from_job(doc, {}, {"seconds": {}}) is None             # no time
    assert cost_model.Sample.from_job({"render": {"spp": -1}}, {}, {"timings_ms": {"total": 5.0}}) is None
    s = cost_model.Sample.from_job(doc, {}, {"timings_ms": {"total": 100.0}, "seconds": {"denoise": 0.5}})
    assert s.actual_ms == 600.0 and s.features["segments"] == 32000      # denoise counts; segments estimated


# ------------------------------------------------------------------------------------------------ budgets
def _rows():
    body = bench_post.build_post(trade_doc(), commit="c", branch="b")
    return budget.trade_rows(body["results"], body["settings"]), body["meta"]


def test_trade_rows_become_samples_of_the_trade_scene():
    rows, meta = _rows()
    samples = budget.trade_samples(rows, meta)
    assert len(samples) == len(rows) and all(s.kind == "trade" and s.features["cold"] for s in samples)
    assert {s.features["pixels"] for s in samples} == {48 * 48}
    assert budget.trade_samples(rows, {**meta, "source": "/jobs/mine.json"}) == []   # the scene is unknown
    scene = budget.trade_scene(meta)
    assert scene["render"]["width"] == 48 and scene == {**standard_job(quick=True), "render": scene["render"]}


def _model():
    rows, meta = _rows()
    return rows, cost_model.fit(budget.trade_samples(rows, meta), "lavapipe")


def test_a_budget_picks_the_most_accurate_setting_predicted_to_fit_this_job():
    rows, model = _model()
    doc = demo_job()
    predicted = {r.setting: model.predict(apply_knobs(doc, r.knobs)).total_ms for r in rows}
    for budget_ms in sorted(predicted.values()):
        c = budget.choose_for_job(rows, budget_ms * 1.0001, doc, model)
        fits = [r for r in rows if predicted[r.setting] <= budget_ms * 1.0001]
        assert c.setting == min(fits, key=lambda r: (r.error, predicted[r.setting])).setting
        assert c.predicted_ms == pytest.approx(predicted[c.setting]) and c.predicted_ms <= c.budget_ms
        assert c.measured_ms == {r.setting: r.time_ms for r in rows}[c.setting]
        assert c.prediction["total_ms"] == pytest.approx(c.predicted_ms)


def test_a_budget_nothing_meets_is_refused_with_the_closest_prediction():
    rows, model = _model()
    doc = demo_job()
    fastest = min(rows, key=lambda r: model.predict(apply_knobs(doc, r.knobs)).total_ms)
    t = model.predict(apply_knobs(doc, fastest.knobs)).total_ms
    with pytest.raises(budget.BudgetError) as e:
        budget.choose_for_job(rows, t * 0.9, doc, model)
    assert str(e.value) == (f"no setting fits a time budget of {t * 0.9:g} ms: the fastest setting, "
                            f"{fastest.setting!r}, is predicted at {t:.4g} ms for this job (measured at "
                            f"{fastest.time_ms:.4g} ms on the trade scene)")
    for bad in (0, -1, float("nan"), float("inf")):
        with pytest.raises(budget.BudgetError, match="time_budget_ms must be a finite number"):
            budget.choose_for_job(rows, bad, doc, model)


def test_a_bigger_job_gets_fewer_samples_for_the_same_budget():
    """The demo job (256 x 256, 2 000 strands) at a budget that fits the 64 x 64 job's 64 spp does not get
    64 spp: its own size is predicted, not the trade scene's."""
    rows, model = _model()
    small, demo = demo_job(64, 64), demo_job(256, 256)
    spp64 = next(r for r in rows if r.setting == "spp=64")
    b = model.predict(apply_knobs(small, spp64.knobs)).total_ms * 1.01
    got_small = budget.choose_for_job(rows, b, small, model)
    got_demo = budget.choose_for_job(rows, b, demo, model)
    assert got_small.knobs["spp"] == 64
    assert got_demo.knobs["spp"] < got_small.knobs["spp"]
    assert got_demo.predicted_ms <= b and got_demo.predicted_ms != got_demo.measured_ms


def test_the_table_rule_without_a_model_is_unchanged():
    rows, _ = _rows()
    assert budget.choose(rows, 1000).setting == "interactive"   # measured times, Pareto rows
    doc = copy.deepcopy(demo_job())
    assert budget.apply_choice(doc, budget.choose(rows, 1000))["render"]["spp"] == 8


def test_the_budget_bench_job_set_spans_sizes_samples_and_segments():
    """`hairlook bench budget`'s jobs (nothing rendered here): at least 40, unlike the trade scene, each with
    one trade setting's knobs, over 64^2..1024^2 pixels, 1..256 spp and up to 2.4 M segments, deterministic."""
    from hairlook.tools import budget_bench

    jobs = budget_bench.budget_jobs(48, seed=19)
    assert len(jobs) == 48 and jobs == budget_bench.budget_jobs(48, seed=19)
    names = {n for n, _ in budget_bench.trade_settings()}
    assert {j["setting"] for j in jobs} <= names and len({j["setting"] for j in jobs}) >= 20
    px = [j["document"]["render"]["width"] * j["document"]["render"]["height"] for j in jobs]
    spp = [j["document"]["render"]["spp"] for j in jobs]
    seg = [cost_model.estimate_segments(j["document"]).segments for j in jobs]
    assert min(px) == 64 * 64 and max(px) == 1024 * 1024
    assert min(spp) == 1 and max(spp) == 256
    assert max(seg) == 2_400_000 and sum(s >= 32000 for s in seg) >= 40
    assert all(cost_model.validate_job(j["document"]) for j in jobs)


def test_a_quality_target_counts_the_samples_it_took():
    doc = demo_job(spp=1024)
    doc["render"]["target_error"] = 0.01
    s = cost_model.Sample.from_job(doc, {"counts": {"segments": 32000, "samples_traced": 65536 * 24}},
                                   {"timings_ms": {"total": 900.0}})
    assert s.features["spp"] == 24 and s.submit_features["spp"] == 24 and not s.features["adaptive"]
    plain = cost_model.Sample.from_job(demo_job(spp=1024), {"counts": {"segments": 32000}},
                                       {"timings_ms": {"total": 900.0}})
    assert plain.features["spp"] == 1024
