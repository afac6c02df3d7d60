"""Adaptive sampling (render.adaptive), rendered by the real hairpt in both path loops: a threshold of 0 is the
uniform render bit for bit; the sample_count AOV is what each pixel took and sums to the samples traced; pixels
that stop leave an image that matches the uniform reference within its noise; tiled frames check each tile."""

from __future__ import annotations

import copy
import json
import os

import numpy as np
import pytest

from support import build_job, prepare_scene, read_exr, run_hairpt

pytestmark = pytest.mark.usefixtures("hairpt_path")

BASE = build_job(render={"width": 48, "height": 40, "spp": 16, "max_bounces": 3, "aovs": ["albedo", "sample_count"]})


def _render(tmp_path, name, job, env=None):
    d = tmp_path / name
    d.mkdir(parents=True, exist_ok=True)
    (d / "job.json").write_text(json.dumps(job))
    scene = prepare_scene(d / "job.json", d / "out")
    run_hairpt("render", scene, "--out", d / "out", check=True, env=env)
    ch, _ = read_exr(d / "out" / "render.exr")
    return ch, json.loads((d / "out" / "metrics.json").read_text())


def _job(loop: str, adaptive=None, **render):
    j = copy.deepcopy(BASE)
    j["render"].update(path_loop=loop, **render)
    if adaptive is not None:
        j["render"]["adaptive"] = adaptive
    return j


@pytest.mark.parametrize("loop", ["megakernel", "wavefront"])
def test_threshold_zero_is_the_uniform_render_bit_for_bit(tmp_path, loop):
    a, ma = _render(tmp_path, "uniform", _job(loop, spp_per_batch=4))
    b, mb = _render(tmp_path, "t0", _job(loop, {"noise_threshold": 0.0, "min_spp": 4}, spp_per_batch=4))
    assert "adaptive sampling (render.adaptive off)" in ma["skipped"]
    assert not any(s.startswith("adaptive sampling") for s in mb["skipped"])
    for c in a:
        assert np.array_equal(a[c], b[c]), c
    assert np.all(b["sample_count"] == 16)
    assert mb["counts"]["samples_traced"] == 16 * 48 * 40 and mb["counts"]["adaptive_converged_pixels"] == 0


@pytest.mark.parametrize("loop", ["megakernel", "wavefront"])
def test_pixels_stop_and_the_sample_count_adds_up(tmp_path, loop):
    ch, m = _render(tmp_path, "ad", _job(loop, {"noise_threshold": 0.05, "min_spp": 8}, spp=64))
    sc = ch["sample_count"]
    assert sc.min() >= 8 and sc.max() <= 64
    assert np.all((sc - 8) % 4 == 0)          # pixels stop only at the end of a batch (min_spp / 2 = 4)
    assert sc.sum() == m["counts"]["samples_traced"]
    assert m["counts"]["adaptive_converged_pixels"] == np.count_nonzero(sc < 64) or sc.max() < 64
    assert sc.mean() < 0.8 * 64               # the background and flat pixels stopped early
    # the background (the uniform sky, no noise) converges at min_spp where its four neighbours are background too
    bg = ch["A"] == 0
    inner = bg.copy()
    inner[1:, :] &= bg[:-1, :]
    inner[:-1, :] &= bg[1:, :]
    inner[:, 1:] &= bg[:, :-1]
    inner[:, :-1] &= bg[:, 1:]
    assert inner.sum() > 100 and np.all(sc[inner] == 8)


def test_converged_adaptive_image_matches_the_uniform_reference(tmp_path):
    ref, _ = _render(tmp_path, "ref", _job("wavefront", spp=512, seed=7))
    ad, m = _render(tmp_path, "ad", _job("wavefront", {"noise_threshold": 0.02, "min_spp": 16}, spp=256))
    uni, _ = _render(tmp_path, "uni", _job("wavefront", spp=int(round(m["counts"]["adaptive_mean_spp"]))))
    rgb = lambda c: np.stack([c[k] for k in "RGB"], -1).astype(np.float64)  # noqa: E731
    r, a, u = rgb(ref), rgb(ad), rgb(uni)
    assert a.mean() == pytest.approx(r.mean(), rel=0.01)
    e_ad = np.mean((a - r) ** 2 / (r * r + 1e-2))
    e_uni = np.mean((u - r) ** 2 / (r * r + 1e-2))
    # within the noise the threshold allows, and no worse than uniform sampling of the same sample count
    assert e_ad < 0.01, e_ad
    assert e_ad < 1.2 * e_uni, (e_ad, e_uni)


def test_tiled_frame_checks_each_tile(tmp_path):
    env = {**os.environ, "HAIRPT_TEST_LIMIT_STORAGE_BUFFER_RANGE": "100000"}  # tiles of rows
    job = _job("megakernel", {"noise_threshold": 0.05, "min_spp": 8}, spp=32, width=96, height=80)
    one, m1 = _render(tmp_path, "one", job)
    tiled, mt = _render(tmp_path, "tiled", job, env=env)
    assert mt["frame"]["tiles"] > 1
    assert tiled["sample_count"].sum() == mt["counts"]["samples_traced"]
    # the same pixels stop but at the tiles' edges (a pixel's neighbours there are within its tile only)
    assert abs(mt["counts"]["samples_traced"] - m1["counts"]["samples_traced"]) < 0.05 * m1["counts"]["samples_traced"]
