"""Skinning on the device: the skin_hair.comp pass against the Python reference of the same transform, the rest
pose reproduced, and a render of an animated head with a skinned groom."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from hairlook.prepare.pipeline import prepare
from support import render_job

SRC = "builtin:wavy?strands=400&segments=8&seed=2"


def _job(tmp_path, time: float, name: str = "job.json"):
    data = {"scene": {"grooms": [{"source": SRC, "skin_to": 0}, {"source": SRC}],
                      "meshes": [{"source": "builtin:sphere", "animation": {"keyframes": [
                          {"time": 0}, {"time": 1, "rotate_deg": [30, 0, 90]}]}}]},
            "lod": {"segment_budget": None},
            "render": {"time": time, "width": 48, "height": 48, "spp": 2}}
    p = tmp_path / name
    p.write_text(json.dumps(data))
    return p


def _probe(hairpt_path, scene_json, out):
    r = subprocess.run([hairpt_path, "probe-skin", str(scene_json), str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return np.fromfile(out, "<f4").reshape(-1, 4)


def test01_gpu_skinning_matches_reference(tmp_path, hairpt_path):
    scene = prepare(_job(tmp_path, 0.5), tmp_path / "p")
    d = json.loads(scene.read_text())
    g0, g1 = d["grooms"]
    rest0 = np.fromfile(tmp_path / "p" / g0["vertices_file"], "<f4").reshape(-1, 4)
    rest1 = np.fromfile(tmp_path / "p" / g1["vertices_file"], "<f4").reshape(-1, 4)
    ref = np.fromfile(tmp_path / "p" / g0["deformed_reference_file"], "<f4").reshape(-1, 4)
    got = _probe(hairpt_path, scene, tmp_path / "v.f32")
    assert got.shape[0] == rest0.shape[0] + rest1.shape[0]
    skinned, untouched = got[: rest0.shape[0]], got[rest0.shape[0]:]
    # float32 GPU arithmetic vs the float64 reference: the deformed frame is quantised octahedrally on both sides,
    # and float32 rounding of the triangle's edges can move it to the neighbouring code (6.6e-5 rad) on the GPU:
    # one such step over strand extents up to 1.5 units is 1e-4.
    assert np.abs(skinned[:, :3] - ref[:, :3]).max() < 2e-4
    assert np.array_equal(skinned[:, 3], rest0[:, 3]), "radii are not touched by skinning"
    assert np.abs(skinned[:, :3] - rest0[:, :3]).max() > 0.1, "the head turned 45 degrees: the hair must move"
    assert np.array_equal(untouched, rest1), "a groom without skin_to stays in its rest pose"


def test02_rest_pose_reproduces_input(tmp_path, hairpt_path):
    scene = prepare(_job(tmp_path, 0.0), tmp_path / "p")
    d = json.loads(scene.read_text())
    rest0 = np.fromfile(tmp_path / "p" / d["grooms"][0]["vertices_file"], "<f4").reshape(-1, 4)
    got = _probe(hairpt_path, scene, tmp_path / "v.f32")[: rest0.shape[0]]
    # F_def == F_rest exactly (same octahedral quantisation), so only the root translation's rounding remains
    assert np.abs(got - rest0).max() < 2e-6


@pytest.mark.parametrize("mode", ["lss_emulated", "dots"])
def test03_render_animated_skinned_groom(tmp_path, hairpt_path, mode):
    job = _job(tmp_path, 0.5)
    data = json.loads(job.read_text())
    data["geometry"] = {"mode": mode}
    job.write_text(json.dumps(data))
    m = render_job(job, tmp_path / "o")["metrics"]
    assert m["timings_ms"]["skinning"] > 0
    assert not any(s.startswith("skinning") for s in m["skipped"])
    assert [g["skinned"] for g in m["grooms"]] == [True, False]
