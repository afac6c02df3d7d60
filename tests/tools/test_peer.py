"""hairlook bench peer. The Cycles peer scene describes the same scene as ours: the export of a prepared scene puts
the camera in the prepared render space, so the camera sees the groom where hairpt sees it (no Blender needed: this
checks the exported files). Time to equal quality: the sweep of both renderers against their own references."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from hairlook.prepare.pipeline import prepare
from hairlook.tools import peer


def test_export_puts_camera_and_groom_in_one_space(tmp_path):
    job = peer.peer_job(strands=50, segments=4, width=32, height=32, spp=1, bounces=1)
    t = np.array([5000.0, 0.0, 0.0])   # the whole scene far from the world origin: render space != world
    job["scene"]["grooms"][0]["transform"] = {"translate": t.tolist()}
    job["scene"]["meshes"][0]["center"] = t.tolist()
    job["scene"]["camera"]["position"] = (t + [1000.0, -4.5, 0.6]).tolist()   # 1000 units from the groom
    job["scene"]["camera"]["look_at"] = (t + [0.0, 0.0, 0.2]).tolist()
    (tmp_path / "job.json").write_text(json.dumps(job))
    scene_json = prepare(tmp_path / "job.json", tmp_path / "prepared")
    scene = json.loads(scene_json.read_text())
    cfg_path = peer.export_prepared(scene_json, tmp_path / "peer", tmp_path / "peer.exr")
    cfg = json.loads(cfg_path.read_text())
    origin = np.asarray(scene["origin"], np.float64)
    assert np.abs(origin).max() > 100, "the test needs a render space away from the world origin"
    cam = cfg["camera"]
    np.testing.assert_allclose(np.asarray(cam["position"]) + origin, t + [1000.0, -4.5, 0.6], atol=1e-9)
    np.testing.assert_allclose(np.asarray(cam["look_at"]) + origin, t + [0.0, 0.0, 0.2], atol=1e-9)
    # the groom around the head sphere: about 1000 units in front of the exported camera
    pts = np.load(tmp_path / "peer" / cfg["grooms"][0]["points"]).astype(np.float64)
    rel = pts - np.asarray(cam["position"])
    assert np.abs(np.linalg.norm(rel.mean(axis=0)) - 1000.0) < 5.0
    mesh = np.load(tmp_path / "peer" / cfg["meshes"][0]["positions"]).astype(np.float64)
    np.testing.assert_allclose(mesh.mean(axis=0) + origin, t, atol=0.05)


# ------------------------------------------------------------------------------------------------------------
# Time to equal quality: the real Cycles (bpy in the peer venv, created on demand) and the real hairpt on a tiny
# scene. One sweep (1 and 4 spp, both renderers, denoised and not) serves most tests; a second call of one point
# checks that the cached references are reused. Slow (~40 s; make test-all): the peer's one run of Cycles in
# make test is tests/prepare/test_cycles_light_units.py.
# ------------------------------------------------------------------------------------------------------------
TINY = {"strands": 200, "segments": 6, "width": 32, "height": 32, "bounces": 3}
REF_SPP = 32


@pytest.fixture(scope="module")
def quality(tmp_path_factory):
    out = tmp_path_factory.mktemp("peer_quality")
    res = peer.run_quality(**TINY, out_dir=out, quality_spp=[1, 4], reference_spp=REF_SPP, runs=1, target_spp=4,
                           progress=False)
    return res, out


def test_time_to_target_interpolates_and_never_extrapolates():
    t, e = [1.0, 2.0, 4.0], [0.1, 0.01, 0.001]
    got = peer.time_to_target(t, e, 0.01 ** 0.5 * 0.1 ** 0.5)          # halfway (log-log) between points 0 and 1
    assert got["status"] == "interpolated" and math.isclose(got["time_s"], 2.0 ** 0.5, rel_tol=1e-9)
    assert peer.time_to_target(t, e, 1e-4) == {"time_s": None, "status": "not_reached", "between_spp_index": None}
    first = peer.time_to_target(t, e, 0.5)
    assert first["status"] == "first_point" and first["time_s"] == 1.0
    # not monotone: the first crossing in spp order counts
    assert peer.time_to_target([1.0, 2.0, 3.0], [0.1, 0.02, 0.05], 0.03)["between_spp_index"] == [0, 1]


@pytest.mark.slow
def test_quality_sweep_error_falls_with_spp_for_both_renderers(quality):
    res, out = quality
    v = res["variants"]
    for name in ("ours", "cycles"):
        e1, e4 = v[name]["rel_mse"]
        assert e4 < 0.6 * e1, (name, e1, e4)                      # ~1/4 expected, plus the reference's own noise
    for name in ("ours", "cycles"):                               # OIDN helps at 1 spp on both sides
        assert v[f"{name}_denoised"]["rel_mse"][0] < v[name]["rel_mse"][0]
    for r in res["references"].values():
        assert r["spp"] == REF_SPP and 0 < r["noise_rel_mse"] < v["ours"]["rel_mse"][1]
    # both renderers converge to nearly the same image: the references differ little against the noise at 1 spp
    assert res["reference_bias_rel_mse"] < 0.5 * min(v["ours"]["rel_mse"][0], v["cycles"]["rel_mse"][0])
    assert res["cycles"]["oidn"] is True
    assert (out / "peer_quality.png").stat().st_size > 1000


@pytest.mark.slow
def test_quality_time_to_target_inside_and_outside_the_sweep(quality):
    res, _ = quality
    v = res["variants"]
    # default target: ours un-denoised at 4 spp, i.e. exactly its second point
    assert res["target_rel_mse"] == v["ours"]["rel_mse"][1] and "4 spp" in res["target_from"]
    assert v["ours"]["time_to_target_s"] == pytest.approx(v["ours"]["wall_s"][1]["value"])
    inside = math.sqrt(max(v["ours"]["rel_mse"][1], v["cycles"]["rel_mse"][1])
                       * min(v["ours"]["rel_mse"][0], v["cycles"]["rel_mse"][0]))
    got = peer.apply_target(res, inside)
    for name in ("ours", "cycles"):
        d = got["variants"][name]
        assert d["time_to_target_status"] == "interpolated" and math.isfinite(d["time_to_target_s"])
        lo, hi = sorted(w["value"] for w in d["wall_s"])
        assert lo <= d["time_to_target_s"] <= hi
    r = got["ratio_time_to_target_ours_over_cycles"]
    assert r["raw"] == pytest.approx(v["ours"]["time_to_target_s"] / v["cycles"]["time_to_target_s"])
    assert r["upper_bound_terms"]["raw"] == []                       # both interpolated, no upper bound
    assert "time_to_target_s" in got["bmf"]["peer_quality/ours"]
    text = peer.format_quality({**got, "plot": "x.png"})
    assert "ours / Cycles (time to target): raw" in text


@pytest.mark.slow
def test_quality_bmf_keys(quality):
    res, _ = quality
    bmf = res["bmf"]
    for name in peer.VARIANTS:
        m = bmf[f"peer_quality/{name}"]
        for s in (1, 4):
            assert {"value", "lower_value", "upper_value"} <= set(m[f"wall_s_spp{s}"])
            assert m[f"rel_mse_spp{s}"]["value"] > 0 and f"flip_spp{s}" in m
    assert "time_to_target_s" in bmf["peer_quality/ours"]
    assert {"target_rel_mse", "bias_rel_mse_ours_vs_cycles", "ours_noise_rel_mse",
            "cycles_noise_rel_mse"} <= set(bmf["peer_quality/reference"])
    assert all(isinstance(x["value"], float) for m in bmf.values() for x in m.values())


@pytest.mark.slow
def test_quality_reference_is_cached_and_target_outside_is_not_reached(quality):
    first, out = quality
    refs = {k: Path(r["dir"]) / "reference.npy" for k, r in first["references"].items()}
    mtimes = {k: p.stat().st_mtime_ns for k, p in refs.items()}
    res = peer.run_quality(**TINY, out_dir=out, quality_spp=[1], reference_spp=REF_SPP, runs=1,
                           target_rel_mse=1e-9, progress=False)
    for k, r in res["references"].items():
        assert r["cached"] and r["seconds_this_run"] == 0.0
        assert r["noise_rel_mse"] == first["references"][k]["noise_rel_mse"]
        assert refs[k].stat().st_mtime_ns == mtimes[k]                     # not written again
    for d in res["variants"].values():
        assert d["time_to_target_s"] is None and d["time_to_target_status"] == "not_reached"
    assert "time_to_target_s" not in res["bmf"]["peer_quality/ours"]
    assert res["ratio_time_to_target_ours_over_cycles"]["best"] is None
    assert "not reached within the sweep" in peer.format_quality(res)
    assert "warning" in res                                                # 1e-9 is far below the references' noise
