"""Native LSS (VK_NV_ray_tracing_linear_swept_spheres), correct by construction before a device selects it.

What runs everywhere: the LSS geometry hairpt would build (`hairpt probe-lss-geometry`: the host-side index
building, no device needed) leaves LOD-dead segments out and carries the end-caps mode of geometry.end_caps;
the devices document reports the features native LSS needs and, without them, why it is not offered. What needs
a device that exposes the extension (none here: skipped with that reason): lss renders what lss_emulated renders.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from support import prepare_scene, read_exr, render_job, run_hairpt, write_job_file

NO_LSS = "no device exposes VK_NV_ray_tracing_linear_swept_spheres"


def _lss_geometry(tmp_path, name: str, **job) -> tuple[dict, dict, list[np.ndarray]]:
    scene_json = prepare_scene(write_job_file(tmp_path, f"{name}.json", **job), tmp_path / name)
    out = tmp_path / f"{name}_lss.json"
    run_hairpt("probe-lss-geometry", scene_json, out, check=True)
    scene = json.loads(scene_json.read_text())
    verts = [np.fromfile(scene_json.parent / g["vertices_file"], "<f4").reshape(-1, 4) for g in scene["grooms"]]
    return {**json.loads(out.read_text()), "dir": scene_json.parent}, scene, verts


@pytest.mark.parametrize("end_caps", ["chained", "none"])
def test_lss_geometry_leaves_dead_lod_segments_out(tmp_path, end_caps):
    """zero_radius LOD keeps the dropped strands with radius 0 at every vertex: degenerate for native LSS, so they
    are not LSS primitives (the emulation keeps its zero-volume boxes, unchanged)."""
    lod = {"strand_fraction": 0.3, "degenerate_mode": "zero_radius", "segment_budget": None}
    geo, scene, verts = _lss_geometry(tmp_path, "zr", lod=lod, geometry={"mode": "lss_emulated", "end_caps": end_caps})
    assert geo["end_caps"] == end_caps and scene["geometry"]["end_caps"] == end_caps
    for g, sg, v in zip(geo["grooms"], scene["grooms"], verts, strict=True):
        segs = np.fromfile(geo["dir"] / sg["segments_file"], "<u4").reshape(-1, 4)
        assert g["segments_emitted"] == sg["segments_emitted"] == segs.shape[0]
        assert g["primitives"] == sg["segments"] < sg["segments_emitted"], "only the live segments"
        assert g["dead"] == sg["segments_emitted"] - sg["segments"]
        assert g["indexing_mode"] == "successive" and g["end_caps_mode"] == end_caps
        index, seg = np.asarray(g["index"]), np.asarray(g["segment"])
        assert index.shape == seg.shape == (g["primitives"],)
        # primitive k is segment seg[k] (hair.rchit's table), in the segment order, from vertex index[k]
        assert np.array_equal(index, segs[seg, 0]) and np.all(np.diff(seg) > 0)
        live = (v[segs[:, 0], 3] > 0) | (v[segs[:, 0] + 1, 3] > 0)
        assert np.array_equal(np.flatnonzero(live), seg)


def test_lss_geometry_without_dead_segments_is_every_segment(tmp_path):
    geo, scene, _ = _lss_geometry(tmp_path, "rb", lod={"strand_fraction": 0.3, "degenerate_mode": "rebuild"})
    g, sg = geo["grooms"][0], scene["grooms"][0]
    assert g["dead"] == 0 and g["primitives"] == sg["segments"] == sg["segments_emitted"]
    assert g["segment"] == list(range(g["primitives"])) and g["end_caps_mode"] == "chained"


def test_emulated_blas_keeps_dead_segments_and_reports_end_caps(tmp_path):
    """lss_emulated is unchanged by the native exclusion: one box per emitted segment, dead ones included."""
    job = write_job_file(tmp_path, "j.json", lod={"strand_fraction": 0.3, "degenerate_mode": "zero_radius"},
                         geometry={"mode": "lss_emulated", "end_caps": "none"},
                         render={"width": 16, "height": 16, "spp": 1})
    m = render_job(job, tmp_path / "out")["metrics"]
    assert m["end_caps"] == "none"
    g = m["grooms"][0]
    assert m["counts"]["hair_blas_primitives"] == g["segments_emitted"] > g["segments"]


def test_devices_report_what_native_lss_needs(device_list):
    for d in device_list:
        for k in ("lss_extension", "lss_feature", "maintenance5", "lss_radius_format", "lss_vertex_format",
                  "native_lss"):
            assert isinstance(d[k], bool), k
        # native LSS only with every part it uses; otherwise the reason, naming the first missing part
        needs = (d["ray_tracing_pipeline"] and d["lss_extension"] and d["lss_feature"] and d["maintenance5"] and
                 d["lss_radius_format"] and d["lss_vertex_format"])
        assert d["native_lss"] == needs
        if d["native_lss"]:
            assert "native_lss_reason" not in d
        else:
            assert isinstance(d["native_lss_reason"], str) and d["native_lss_reason"]
        if not d["lss_extension"]:
            assert not d["lss_feature"] and not d["lss_radius_format"]
            if d["ray_tracing_pipeline"]:
                assert "VK_NV_ray_tracing_linear_swept_spheres" in d["native_lss_reason"]


def test_lss_without_native_names_the_reason(tmp_path, has_native_lss, device_list):
    if has_native_lss:
        pytest.skip("a device with native LSS is present")
    job = write_job_file(tmp_path, "lss.json", geometry={"mode": "lss"}, render={"width": 8, "height": 8, "spp": 1})
    proc = run_hairpt("render", prepare_scene(job, tmp_path / "lss"), "--out", tmp_path / "lss")
    assert proc.returncode == 4
    err = json.loads(proc.stdout.strip().splitlines()[-1])
    selected = next(d for d in device_list if d["selected"])
    assert err["kind"] == "no_device" and selected["native_lss_reason"] in err["message"]


# ------------------------------------------------------------------------------------- on a device with native LSS
def _beauty(exr) -> tuple[np.ndarray, np.ndarray]:
    ch, _ = read_exr(exr)
    return np.stack([ch[c] for c in "RGB"], -1).astype(np.float64), ch["A"].astype(np.float64)


@pytest.mark.parametrize("end_caps", ["chained", "none"])
def test_native_lss_renders_what_the_emulation_renders(tmp_path, has_native_lss, end_caps):
    """The same job, lss and lss_emulated, both end-caps modes. Noise bound: two emulated renders with different
    seeds set the scale of pure Monte Carlo noise, rms_noise = rms(emulated seed 1 - emulated seed 2) over the
    image; lss and lss_emulated with the same seed may differ at most by that (1.25x; the same geometry differs
    only by float rounding of hit points, which decorrelates paths no more than another seed), coverage (alpha,
    primary rays only) within 0.01 per pixel on average and the image mean within 2 %."""
    if not has_native_lss:
        pytest.skip(NO_LSS)
    base = {"render": {"width": 64, "height": 64, "spp": 16, "max_bounces": 3, "seed": 1}}
    out = {}
    for name, mode, seed in (("lss", "lss", 1), ("emu", "lss_emulated", 1), ("emu2", "lss_emulated", 2)):
        job = write_job_file(tmp_path, f"{name}.json", geometry={"mode": mode, "end_caps": end_caps},
                             render={**base["render"], "seed": seed})
        r = render_job(job, tmp_path / name)
        assert r["metrics"]["geometry_mode"] == mode and r["metrics"]["end_caps"] == end_caps
        out[name] = _beauty(r["exr"])
    (lss, a_lss), (emu, a_emu), (emu2, _) = out["lss"], out["emu"], out["emu2"]
    rms_noise = np.sqrt(np.mean((emu - emu2) ** 2))
    rms = np.sqrt(np.mean((lss - emu) ** 2))
    assert rms <= 1.25 * rms_noise, f"lss vs lss_emulated rms {rms:.4g} > 1.25 x noise {rms_noise:.4g}"
    assert np.mean(np.abs(a_lss - a_emu)) < 0.01
    assert abs(lss.mean() - emu.mean()) <= 0.02 * emu.mean()
