"""`hairlook trade` (speed vs accuracy) and `render.denoise` (OIDN through pyoidn), on the real device.

The quick trade (standard scene at 48 x 48, 2 seeds per setting, 256-spp reference) runs once per module: on the
stand-in renderer for the driver (rows, frontier, files, reference cache; a few seconds), on the real one for the
physics of the table (~30 s on lavapipe, 2 cores: slow, `make test-all`). The full sweep is a benchmark
(`hairlook trade`), not a test."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hairlook.quality import knobs, metrics
from hairlook.tools import trade
from support import hairpt_env, read_exr, standin_env, write_job_file


# ------------------------------------------------------------------------------------------------ pure functions
def test_pareto_flags():
    t = [1.0, 2.0, 3.0, 2.0, 5.0, 1.0]
    e = [5.0, 3.0, 1.0, 4.0, 1.0, 6.0]
    assert metrics.pareto_flags(t, e) == [True, True, True, False, False, False]
    assert metrics.pareto_flags([1.0, float("nan")], [1.0, 0.5]) == [True, False]


def test_rel_mse_and_bias_noise_split():
    rng = np.random.default_rng(3)
    ref = np.full((32, 32, 3), 0.5)
    bias = 0.05
    imgs = [ref + bias + rng.normal(0, 0.1, ref.shape) for _ in range(8)]
    b2, noise = metrics.bias_noise(imgs, ref)
    w = 1.0 / (0.25 + metrics.REL_EPS)
    assert b2 == pytest.approx(bias * bias * w, rel=0.15)
    assert noise == pytest.approx(0.01 * w, rel=0.1)
    assert np.mean([metrics.rel_mse(x, ref) for x in imgs]) == pytest.approx(b2 + noise, rel=0.1)
    assert metrics.bias_noise(imgs[:1], ref) == (None, None)


def test_settings_and_knobs():
    job = knobs.standard_job(quick=True)
    base = knobs.knobs_of(job)
    assert base == {"mode": "lss_emulated", "bsdf": "chiang", "bounces": 6, "roulette": 3, "spp": 16,
                    "strand_fraction": 1.0, "segment_budget": None, "smooth_tangents": True, "denoise": False,
                    "adaptive": None}
    full = trade.sweep_settings(base, quick=False, native_lss=False, segments=32000)
    names = [s.name for s in full]
    assert len(names) == len(set(names))
    for b in (0, 1, 2, 4, 8, 16):
        assert f"bounces={b}" in names
    assert "mode=lss" not in names and "mode=dots" in names and "denoise=on" in names
    assert "segment_budget=8000" in names and "preview" in names
    assert "roulette=none" in names and "roulette=1" in names and "roulette=3" not in names  # 3 is the baseline
    assert knobs.apply_knobs(job, {"roulette": None})["render"]["roulette_start"] is None
    j = knobs.apply_knobs(job, {"bsdf": "far_field", "spp": 3, "denoise": True, "strand_fraction": 0.5}, seed=9)
    assert j["scene"]["grooms"][0]["material"]["model"] == "far_field"
    assert j["render"]["spp"] == 3 and j["render"]["denoise"] and j["render"]["seed"] == 9
    assert j["lod"]["strand_fraction"] == 0.5
    # adaptive rows: render.adaptive at the threshold, spp the cap, min_spp 16 (at most the cap)
    assert {"adaptive_0.1", "adaptive_0.05", "adaptive_0.02", "adaptive_0.01"} <= set(names)
    a = knobs.apply_knobs(job, {"adaptive": 0.02, "spp": 256})
    assert a["render"]["adaptive"] == {"noise_threshold": 0.02, "min_spp": 16} and a["render"]["spp"] == 256
    assert knobs.knobs_of(a)["adaptive"] == 0.02
    assert knobs.apply_knobs(job, {"adaptive": 0.05, "spp": 4})["render"]["adaptive"]["min_spp"] == 4
    ref = trade.reference_job(job, native_lss=False, ref_spp=512)
    assert ref["geometry"]["mode"] == "lss_emulated" and ref["render"]["max_bounces"] == 16
    assert ref["lod"]["segment_budget"] is None and ref["render"]["spp"] == 512
    assert ref["render"]["roulette_start"] is None  # the reference runs every path to its bounce limit
    assert ref["render"]["adaptive"] is None  # and every pixel to its spp


# ------------------------------------------------------------------------------------------------ denoise
def test_render_denoise_adds_layer(tmp_path, hairpt_path):
    job = write_job_file(tmp_path, render={"width": 48, "height": 40, "spp": 2, "denoise": True})
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "hairlook", "render", str(job), "--out", str(out), "--quiet"],
                          capture_output=True, text=True, env=hairpt_env(), timeout=300)
    assert proc.returncode == 0, proc.stderr
    ch, attrs = read_exr(out / "render.exr")
    for c in ("denoised.R", "denoised.G", "denoised.B", "R", "albedo.R", "N.X", "hair.primitive_id"):
        assert c in ch, c
        assert np.isfinite(ch[c]).all()
    assert ch["denoised.R"].shape == (40, 48)
    assert "guides=albedo,normal_mean" in attrs["hairlook:denoise"]  # the sample-averaged normal
    assert attrs["hairlook:spp"] == 2  # the renderer's header survives the rewrite
    # denoising smooths: the denoised image is much less noisy than the 2-spp beauty but keeps its level
    r, d = ch["R"].astype(np.float64), ch["denoised.R"].astype(np.float64)
    assert abs(d.mean() - r.mean()) < 0.05 * r.mean()
    assert np.abs(np.diff(d, axis=1)).mean() < np.abs(np.diff(r, axis=1)).mean()
    m = json.loads((out / "metrics.json").read_text())
    assert m["timings_ms"]["denoise"] > 0 and m["denoise"]["guides"] == ["albedo", "normal_mean"]
    assert (out / "render_denoised.png").is_file()


# ------------------------------------------------------------------------------------------------ quick trade
def _trade(out, env) -> dict:
    proc = subprocess.run([sys.executable, "-m", "hairlook", "trade", "--quick", "--json", "--out", str(out)],
                          capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout)


@pytest.fixture(scope="module")
def quick_trade(tmp_path_factory, device_list):
    """`hairlook trade --quick` on the real renderer (~30 s on lavapipe, 2 cores): the physics of the table."""
    out = tmp_path_factory.mktemp("trade")
    return out, _trade(out, hairpt_env())


@pytest.fixture(scope="module")
def standin_trade(tmp_path_factory):
    """The same sweep on the stand-in renderer (a few seconds): the driver's rows, frontier, files and reference
    cache, whatever the pixels."""
    out = tmp_path_factory.mktemp("trade-standin")
    return out, _trade(out, hairpt_env(**standin_env()))


@pytest.mark.slow
def test_quick_trade_rows(quick_trade):
    _, data = quick_trade
    _check_rows(data["rows"])
    by = {r["setting"]: r for r in data["rows"]}
    # physics the table must show: more samples -> less noise; no bounces -> strongly biased; denoise lowers
    # the error of the same render
    assert by["spp=64"]["noise"] < by["baseline"]["noise"] < by["spp=4"]["noise"]
    assert by["bounces=0"]["bias2"] > 5 * by["baseline"]["bias2"]
    assert by["denoise=on"]["rel_mse"] < by["baseline"]["rel_mse"]
    assert by["strand_fraction=0.5"]["blas_bytes"] < by["baseline"]["blas_bytes"]


def _check_rows(rows) -> None:
    assert len(rows) >= 10
    for r in rows:
        for k in ("settings", "time_ms", "rel_mse", "flip", "pareto"):
            assert k in r, k
        assert set(r["settings"]) == set(knobs.KNOBS)
        assert r["time_ms"] > 0 and np.isfinite(r["rel_mse"]) and 0 <= r["flip"] <= 1
        assert isinstance(r["pareto"], bool)
    assert any(r["pareto"] for r in rows)
    # the frontier: no row is both faster and more accurate than a frontier row
    for f in (r for r in rows if r["pareto"]):
        assert not any(o["time_ms"] < f["time_ms"] and o["rel_mse"] < f["rel_mse"] for o in rows)


def test_trade_driver_rows_files_and_reference_cache(standin_trade):
    out, data = standin_trade
    rows = data["rows"]
    _check_rows(rows)
    assert [r["setting"] for r in rows][:2] == ["baseline", "mode=dots"] and "denoise=on" in {r["setting"] for r in rows}
    summary = json.loads((out / "trade.json").read_text())["summary"]
    assert summary["reference"]["cached"] is False and summary["quick"] and summary["seeds"] == 2
    with (out / "trade.csv").open() as f:
        csv_rows = list(csv.DictReader(f))
    assert len(csv_rows) == len(rows) and "gpu_path_tracing_ms" in csv_rows[0]
    bmf = json.loads((out / "trade.bmf.json").read_text())
    assert set(bmf["trade/baseline"]) >= {"time_ms", "rel_mse", "flip", "blas_bytes"}
    assert (out / "pareto.png").stat().st_size > 1000
    report = (out / "report.md").read_text()
    assert "Best setting per time budget" in report and "Pareto frontier" in report
    ref = Path(summary["reference"]["dir"])
    assert ref.parent == out / "cache" and (ref / "render.exr").is_file(), "the reference is cached"
