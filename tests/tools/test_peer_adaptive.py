"""hairlook bench peer, the adaptive-sampling variant (no Blender needed): our job gets render.adaptive (Cycles'
default threshold, min_spp clamped to the spp cap, none at 1 spp) and the result reports it beside Cycles
adaptive, with the ours-adaptive / Cycles-adaptive ratios in the text and the BMF; an old four-variant result
still reads."""

from __future__ import annotations

import copy
import math

import pytest

from hairlook.schema.job import validate_job
from hairlook.tools import peer


def test_adaptive_variant_writes_render_adaptive_into_our_job():
    base = peer.peer_job(100, 4, 16, 16, 1, 4)
    j = peer.ours_quality_job(base, 32, False, adaptive=True)
    assert j["render"]["adaptive"] == {"noise_threshold": 0.01, "min_spp": 16}
    assert j["render"]["spp"] == 32                                    # render.spp is the cap
    assert peer.ours_quality_job(base, 8, True, adaptive=True)["render"]["adaptive"]["min_spp"] == 8
    assert peer.ours_quality_job(base, 2, False, adaptive=True)["render"]["adaptive"]["min_spp"] == 2
    assert "adaptive" not in peer.ours_quality_job(base, 1, False, adaptive=True)["render"]   # min_spp >= 2
    assert "adaptive" not in peer.ours_quality_job(base, 32, False)["render"]                 # uniform
    assert "adaptive" not in base["render"]                                                   # base untouched
    for spp in (2, 8, 16, 64):
        job = validate_job(peer.ours_quality_job(base, spp, True, adaptive=True))
        assert job is not None


def _variant(label: str, times: list[float], errors: list[float], spp: list[int]) -> dict:
    return {"label": label, "spp": spp, "wall_s": [{"value": t, "lower_value": t, "upper_value": t} for t in times],
            "rel_mse": errors, "flip": [0.1] * len(spp)}


def _result(variants: tuple[str, ...]) -> dict:
    spp = [4, 16, 64]
    # ours uniform 2 s / 4 spp; ours adaptive reaches the same errors in 3/4 of the time; Cycles 1 s / 4 spp
    table = {"ours": ([2.0, 8.0, 32.0], [0.08, 0.02, 0.005]),
             "ours_denoised": ([2.5, 8.5, 32.5], [0.02, 0.008, 0.003]),
             "ours_adaptive": ([1.5, 6.0, 24.0], [0.08, 0.02, 0.005]),
             "ours_adaptive_denoised": ([2.0, 6.5, 24.5], [0.02, 0.008, 0.003]),
             "cycles_uniform": ([1.0, 4.0, 16.0], [0.08, 0.02, 0.005]),
             "cycles_uniform_denoised": ([1.2, 4.2, 16.2], [0.02, 0.008, 0.003]),
             "cycles": ([1.0, 3.0, 12.0], [0.08, 0.02, 0.005]),
             "cycles_denoised": ([1.2, 3.2, 12.2], [0.02, 0.008, 0.003])}
    vs = {v: _variant(peer.VARIANT_LABELS[v], *table[v], spp) for v in variants}
    if "ours_adaptive" in vs:
        vs["ours_adaptive"]["mean_spp"] = [4.0, 16.0, 41.5]
    return {"scene": {"name": "standard", "strands": 100, "segments_per_strand": 4, "width": 16, "height": 16,
                      "bounces": 4},
            "quality_spp": spp, "runs": 1, "variants": vs,
            "references": {"ours": {"spp": 512, "noise_rel_mse": 1e-4, "cached": True, "render_s": 1.0},
                           "cycles": {"spp": 512, "noise_rel_mse": 1e-4, "cached": True, "render_s": 1.0}},
            "reference_bias_rel_mse": 1e-4, "reference_bias_minus_noise": 0.0, "plot": "x.png"}


def test_adaptive_variant_is_reported_with_its_ratio_to_cycles_adaptive():
    assert {"ours_adaptive", "ours_adaptive_denoised", "cycles_uniform", "cycles_uniform_denoised"} <= set(
        peer.VARIANTS)
    res = peer.apply_target(_result(peer.VARIANTS), 0.01)
    v = res["variants"]
    assert v["ours_adaptive"]["time_to_target_status"] == "interpolated"
    assert v["ours_adaptive"]["time_to_target_s"] == pytest.approx(0.75 * v["ours"]["time_to_target_s"])
    r = res["ratio_time_to_target_ours_over_cycles"]
    assert r["adaptive_raw"] == pytest.approx(v["ours_adaptive"]["time_to_target_s"] / v["cycles"]["time_to_target_s"])
    assert r["uniform_raw"] == pytest.approx(v["ours"]["time_to_target_s"] / v["cycles_uniform"]["time_to_target_s"])
    assert r["raw"] == pytest.approx(v["ours"]["time_to_target_s"] / v["cycles"]["time_to_target_s"])
    assert math.isfinite(r["adaptive_denoised"]) and r["upper_bound_terms"]["adaptive_denoised"] == []
    assert r["best_ours"] == "ours_adaptive_denoised" or r["best_ours"] == "ours_adaptive"
    bmf = res["bmf"]
    assert "time_to_target_s" in bmf["peer_quality/ours_adaptive"]
    assert bmf["peer_quality/ratio"]["time_to_target_ours_over_cycles_adaptive_raw"]["value"] == pytest.approx(
        r["adaptive_raw"])
    text = peer.format_quality(res)
    assert "ours (adaptive)" in text and "Cycles (uniform)" in text
    assert "ours adaptive / Cycles adaptive: raw " + f"{r['adaptive_raw']:.2f}x" in text
    assert "mean spp per pixel" in text and "64: 41.5" in text


def test_a_four_variant_result_still_reads():
    old = peer.apply_target(_result(("ours", "ours_denoised", "cycles", "cycles_denoised")), 0.01)
    r = old["ratio_time_to_target_ours_over_cycles"]
    assert "adaptive_raw" not in r and r["raw"] is not None and r["best_ours"] in ("ours", "ours_denoised")
    text = peer.format_quality(copy.deepcopy(old))
    assert "ours adaptive / Cycles adaptive" not in text and "ours / Cycles (time to target): raw" in text
