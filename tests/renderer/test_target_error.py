"""A quality target instead of a sample count (render.target_error): the render stops at the first batch whose
estimated rel-MSE is at most the target, the estimate it reports is close to the error measured against a
converged render, and a tighter target takes more samples."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from hairlook.quality.metrics import rel_mse
from hairlook.schema.job import TARGET_ERROR_SPP_CAP, with_target_error
from support import build_job, prepare_scene, read_exr, run_hairpt

pytestmark = pytest.mark.usefixtures("hairpt_path")

BASE = build_job(render={"width": 48, "height": 40, "spp": 512, "max_bounces": 3, "spp_per_batch": 8})


def _render(tmp_path, name, job):
    d = tmp_path / name
    d.mkdir(parents=True, exist_ok=True)
    (d / "job.json").write_text(json.dumps(job))
    scene = prepare_scene(d / "job.json", d / "out")
    run_hairpt("render", scene, "--out", d / "out", check=True)
    ch, attrs = read_exr(d / "out" / "render.exr")
    rgb = np.stack([ch[c] for c in "RGB"], -1).astype(np.float64)
    return rgb, json.loads((d / "out" / "metrics.json").read_text()), attrs


def test_render_stops_when_its_estimate_reaches_the_target(tmp_path):
    ref, _, _ = _render(tmp_path, "ref", {**copy.deepcopy(BASE), "render": {**BASE["render"], "spp": 1024,
                                                                              "seed": 5}})
    loose, tight = copy.deepcopy(BASE), copy.deepcopy(BASE)
    loose["render"]["target_error"] = 0.004
    tight["render"]["target_error"] = 0.0008
    a, ma, attrs = _render(tmp_path, "loose", loose)
    b, mb, _ = _render(tmp_path, "tight", tight)
    for m in (ma, mb):
        assert m["counts"]["target_error_reached"] == 1
        assert m["counts"]["error_estimate"] <= (0.004 if m is ma else 0.0008)
    # it stopped early, and a tighter target took more samples
    assert ma["counts"]["error_estimate_spp"] < mb["counts"]["error_estimate_spp"] < 512
    assert ma["counts"]["samples_traced"] == ma["counts"]["error_estimate_spp"] * 48 * 40
    # the estimate holds: within a factor of 2 of the rel-MSE measured against a converged render
    for img, m in ((a, ma), (b, mb)):
        measured = rel_mse(img, ref)
        assert 0.5 < m["counts"]["error_estimate"] / measured < 2.0, (m["counts"]["error_estimate"], measured)
    assert attrs["hairlook:spp"] == 512  # the cap, as asked


def test_query_parameter_rewrites_the_job():
    doc = {"render": {"width": 64}}
    out = with_target_error(doc, 0.01)
    assert out["render"] == {"width": 64, "target_error": 0.01, "spp": TARGET_ERROR_SPP_CAP} and doc == {"render": {"width": 64}}
    assert with_target_error({"render": {"spp": 32}}, 0.01)["render"]["spp"] == 32  # the job's own cap stays
    assert with_target_error([], 0.01) == []
