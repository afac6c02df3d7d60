"""The pure parts of the performance dashboard and of time budgets: the regression rule
(hairlook.quality.regression), the budget selection (hairlook.quality.budget) and the payload of `hairlook bench
post` (hairlook.tools.bench_post)."""

from __future__ import annotations

import math

import pytest

from benchkit import BASE, TRADE, trade_doc
from hairlook.quality import budget, regression
from hairlook.quality.regression import Point, judge, judge_series
from hairlook.tools import bench_post


# ------------------------------------------------------------------------------------------------ regression rule
def test_regression_rule_flags_a_planted_regression_not_noise():
    history = [Point(100.0 + d, 95.0 + d, 105.0 + d) for d in (0.0, 2.0, -1.0, 1.0, -2.0)]
    limit = 105.0 * (1 + regression.THRESHOLD)       # median upper bound x 1.1 = 115.5
    ok = judge(Point(112.0, 108.0, 115.0), history)
    assert ok.status == "ok" and not ok.flagged
    assert ok.baseline == 100.0 and ok.baseline_upper == 105.0 and math.isclose(ok.limit, limit)
    bad = judge(Point(116.0, 114.0, 118.0), history)
    assert bad.status == "regression" and bad.flagged and math.isclose(bad.ratio, 1.16)
    assert judge(Point(80.0), history).status == "improvement"      # below median lower 95 x 0.9
    assert judge(Point(86.0), history).status == "ok"


def test_regression_rule_baseline_is_the_last_n_runs_and_needs_a_minimum():
    assert judge(Point(500.0), [Point(1.0)] * (regression.MIN_BASELINE_RUNS - 1)).status == "no_baseline"
    old_slow = [Point(1000.0)] * 10
    recent = [Point(10.0)] * regression.BASELINE_RUNS
    v = judge(Point(20.0), old_slow + recent)           # only the last BASELINE_RUNS count
    assert v.status == "regression" and v.baseline_runs == regression.BASELINE_RUNS
    # runs without bounds: the value is its own bound
    assert judge(Point(10.9), recent).status == "ok"
    assert judge(Point(11.1), recent).status == "regression"


def test_regression_series():
    pts = [Point(10.0, 9.0, 11.0)] * 4 + [Point(30.0, 29.0, 31.0), Point(10.5, 9.5, 11.5)]
    st = [v.status for v in judge_series(pts)]
    assert st == ["no_baseline"] * 3 + ["ok", "regression", "ok"]
    assert "median" in regression.RULE and f"{regression.BASELINE_RUNS} runs" in regression.RULE


# ------------------------------------------------------------------------------------------------ budgets
def _rows():
    body = bench_post.build_post(trade_doc(), commit="c", branch="b")
    return budget.trade_rows(body["results"], body["settings"])


def test_trade_rows_and_pareto_flags():
    rows = {r.setting: r for r in _rows()}
    assert {n for n, r in rows.items() if r.pareto} == {"baseline", "spp=64", "preview", "interactive"}
    assert rows["interactive"].knobs == {**BASE, "bsdf": "far_field", "bounces": 4, "spp": 8}


@pytest.mark.parametrize("budget_ms, expected", [(160, "preview"), (400, "interactive"), (1000, "interactive"),
                                                 (1999.9, "interactive"), (2000, "baseline"),
                                                 (1e6, "spp=64")])
def test_choose_the_most_accurate_pareto_setting_that_fits(budget_ms, expected):
    c = budget.choose(_rows(), budget_ms)
    assert c.setting == expected
    row = {r[0]: r for r in TRADE}[expected]
    assert c.predicted_ms == row[1] and c.predicted_error == row[2] and c.budget_ms == budget_ms


def test_choose_refuses_with_a_reason():
    with pytest.raises(budget.BudgetError, match=r"no setting fits a time budget of 100 ms: the fastest Pareto "
                                                 r"setting, 'preview', was measured at 150 ms"):
        budget.choose(_rows(), 100)
    with pytest.raises(budget.BudgetError, match="no rows"):
        budget.choose([], 100)
    no_knobs = [budget.TradeRow(r.setting, r.time_ms, r.error, None, r.pareto) for r in _rows()]
    with pytest.raises(budget.BudgetError, match="names no knobs"):
        budget.choose(no_knobs, 5000)
    for bad in (0, -1, float("nan"), float("inf")):
        with pytest.raises(budget.BudgetError, match="time_budget_ms must be a finite number"):
            budget.choose(_rows(), bad)


def test_ties_go_to_the_faster_setting():
    rows = [budget.TradeRow("a", 10.0, 0.1, {"spp": 1}, True), budget.TradeRow("b", 5.0, 0.1, {"spp": 2}, True)]
    assert budget.choose(rows, 20).setting == "b"


def test_apply_choice_sets_the_knobs_on_the_document():
    job = {"scene": {"grooms": [{"source": "builtin:straight", "material": {"model": "chiang"}}]},
           "render": {"spp": 64, "max_bounces": 12}, "geometry": {"mode": "dots"}}
    c = budget.choose(_rows(), 1000)
    doc = budget.apply_choice(job, c)
    assert doc["render"]["spp"] == 8 and doc["render"]["max_bounces"] == 4 and doc["render"]["roulette_start"] == 3
    assert doc["scene"]["grooms"][0]["material"]["model"] == "far_field"
    assert doc["geometry"] == {"mode": "lss_emulated", "smooth_tangents": True}
    assert job["render"]["spp"] == 64            # the caller's document is not changed


def test_device_classes():
    assert budget.infer_device_class("llvmpipe (LLVM 15.0.6, 256 bits)") == "lavapipe"
    assert budget.infer_device_class("NVIDIA H200") == "nvidia"
    assert budget.infer_device_class("NVIDIA GeForce RTX 4090") == "nvidia"
    assert budget.infer_device_class("AMD Radeon RX 7900 XTX (RADV NAVI31)") == "radv"
    assert budget.infer_device_class("my toaster") is None


# ------------------------------------------------------------------------------------------------ bench post
def test_bench_post_payload_of_each_result_kind():
    bench = {"device": {"name": "llvmpipe (LLVM 15.0.6, 256 bits)", "backend": "lavapipe"}, "runs": 3,
             "bmf": {"table/dots": {"hair_primary_ms": {"value": 2.0, "lower_value": 1.5, "upper_value": 2.5}}}}
    p = bench_post.build_post(bench, commit="abc", branch="main", time="2026-12-01T00:00:00+00:00")
    assert p["device"] == "llvmpipe (LLVM 15.0.6, 256 bits)" and p["device_class"] == "lavapipe"
    assert p["results"] == bench["bmf"] and p["meta"]["runs"] == 3 and p["time"] == "2026-12-01T00:00:00+00:00"
    notes: list[str] = []
    t = bench_post.build_post(trade_doc(), commit="abc", branch="main", notes=notes)
    assert t["device_class"] == "lavapipe" and set(t["settings"]) == {f"trade/{r[0]}" for r in TRADE}
    assert "flip" not in t["results"]["trade/baseline"] and any("flip" in n for n in notes)   # NaN left out
    assert t["results"]["trade/spp=4"]["time_ms"] == {"value": 600.0, "lower_value": 570.0, "upper_value": 630.0}
    plain = bench_post.build_post({"x/y": {"m": {"value": 1}}}, commit="c", branch="b", device="NVIDIA H100")
    assert plain["device_class"] == "nvidia" and "settings" not in plain
    with pytest.raises(bench_post.PostError, match="--device is needed"):
        bench_post.build_post({"x/y": {"m": {"value": 1}}}, commit="c", branch="b")
    with pytest.raises(bench_post.PostError, match="--commit is needed"):
        bench_post.build_post(bench, commit=None, branch="b")
    with pytest.raises(bench_post.PostError, match="not a BMF measure"):
        bench_post.build_post({"x/y": {"m": 3}}, commit="c", branch="b", device="d")
