"""LOD: prefix selection, thickness compensation (coverage), segment budget by projected area, off-screen
divisor, vertex skip, degenerate modes, hidden-strand culling and the per-groom lod record."""

import json
import math

import numpy as np
import pytest

from hairlook.assets.grooms import Groom, builtin_groom
from hairlook.assets.hairfile import write_groom
from hairlook.prepare.lod import (
    View,
    in_frustum,
    projected_area,
    split_budget,
    vertex_skip_indices,
    virtual_area,
)
from hairlook.prepare.pipeline import camera_record, prepare, strand_order
from hairlook.schema.job import JobError, validate_job

LOD_KEYS = {"strand_fraction_applied", "strands_kept", "radius_scale", "on_screen", "projected_area",
            "budget_share", "vertex_skip", "degenerate_mode", "strands_culled_hidden"}


def _prep(write_job, tmp_path, data, name="p"):
    d = json.loads(prepare(write_job(data), tmp_path / name).read_text())
    return d, tmp_path / name


def _arr(d, gi, key, dtype="<f4", cols=4):
    return np.fromfile(d[1] / d[0]["grooms"][gi][key], dtype=dtype).reshape(-1, cols)


def test_lod_fields_validate():
    job = validate_job({})
    assert job.lod.segment_budget == 2_000_000 and job.lod.offscreen_strand_divisor == 4
    assert job.lod.thickness_compensation is True and job.lod.vertex_skip is False
    assert job.lod.degenerate_mode == "rebuild" and job.render.time == 0
    with pytest.raises(JobError, match="lod.degenerate_mode"):
        validate_job({"lod": {"degenerate_mode": "collapse"}})
    with pytest.raises(JobError, match="lod.offscreen_strand_divisor"):
        validate_job({"lod": {"offscreen_strand_divisor": 0.5}})
    validate_job({"lod": {"segment_budget": None}, "scene": {"grooms": [{"lod": {"strand_fraction": 0.1}}]}})


# ------------------------------------------------------------------------------------------------ projection
def test_projection_helpers():
    job = validate_job({"render": {"width": 200, "height": 100}})
    v = View.from_record(camera_record(job))
    assert in_frustum(v, [-0.5, -0.5, -0.5], [0.5, 0.5, 0.5])
    assert not in_frustum(v, [-0.5, -10.5, -0.5], [0.5, -9.5, 0.5])          # behind the camera (y = -4.5)
    assert not in_frustum(v, [50, 0, 0], [51, 1, 1])                           # far to the right
    a = projected_area(v, [-0.5, -0.5, -0.5], [0.5, 0.5, 0.5])
    assert 0 < a < 1
    assert projected_area(v, [-100, -4, -100], [100, 100, 100]) == 1.0        # fills the view
    assert projected_area(v, [-1, -5, -1], [1, -4, 1]) == 1.0                  # camera inside the box
    assert projected_area(v, [-0.25, -0.25, -0.25], [0.25, 0.25, 0.25]) < a / 3
    assert virtual_area(v, [-0.5, -10.5, -0.5], [0.5, -9.5, 0.5]) < virtual_area(v, [-0.5, -6.5, -0.5],
                                                                                   [0.5, -5.5, 0.5])


def test_split_budget_water_filling():
    assert split_budget(100, [10, 1000, 1000], [1, 1, 3]) == [10, 22, 67]
    g = split_budget(1000, [5000, 5000], [1, 3])
    assert g == [250, 750]
    assert split_budget(10**6, [10, 20], [0, 1]) == [10, 20]
    assert split_budget(100, [500, 500], [0, 0]) == [50, 50]


# ------------------------------------------------------------------------------------------------ budget
def test_budget_split_by_projected_area(tmp_path, write_job):
    src = "builtin:wavy?strands=4000&segments=10&seed=1"
    data = {"scene": {"grooms": [{"source": src}, {"source": src, "transform": {"scale": 0.4, "translate": [1.8, 0, 0]}}]},
            "lod": {"segment_budget": 20000, "thickness_compensation": False}}
    d, _ = _prep(write_job, tmp_path, data)
    g0, g1 = d["grooms"]
    assert g0["segments"] + g1["segments"] <= 20000
    assert g0["lod"]["on_screen"] and g1["lod"]["on_screen"]
    assert g0["lod"]["projected_area"] > g1["lod"]["projected_area"] > 0
    ratio_area = g0["lod"]["projected_area"] / g1["lod"]["projected_area"]
    ratio_seg = g0["segments"] / g1["segments"]
    assert ratio_seg == pytest.approx(ratio_area, rel=0.01)
    assert g0["lod"]["budget_share"] == pytest.approx(g0["segments"] / 20000)
    assert g0["lod"]["budget_limited"] and LOD_KEYS <= set(g0["lod"])
    # kept strands are always a prefix of the asset's random order
    full = builtin_groom("wavy", strands=4000, segments=10, seed=1)
    order = strand_order(full)
    verts = _arr((d, tmp_path / "p"), 0, "vertices_file")
    n = g0["strands"]
    roots = verts[np.arange(n) * 11, :3] + np.asarray(d["origin"])   # render space -> world
    assert np.allclose(roots, full.points[full.strand_offsets[order[:n]]], atol=1e-6)
    # no budget: everything stays
    data["lod"]["segment_budget"] = None
    d2, _ = _prep(write_job, tmp_path, data, "p2")
    assert [g["segments"] for g in d2["grooms"]] == [40000, 40000]
    assert d2["grooms"][0]["lod"]["budget_share"] is None


def test_offscreen_divisor_and_distance(tmp_path, write_job):
    src = "builtin:straight?strands=1000&segments=4"
    data = {"scene": {"grooms": [{"source": src}, {"source": src, "transform": {"translate": [0, -12, 0]}},
                                 {"source": src, "transform": {"translate": [0, -40, 0]}}]},
            "lod": {"segment_budget": None}}
    d, _ = _prep(write_job, tmp_path, data)
    g = d["grooms"]
    assert g[0]["lod"]["on_screen"] and not g[1]["lod"]["on_screen"] and not g[2]["lod"]["on_screen"]
    assert g[0]["strands"] == 1000 and g[1]["strands"] == 250 and g[2]["strands"] == 250
    assert g[1]["lod"]["projected_area"] == 0.0
    # with a binding budget the far off-screen groom gets less than the near one (distance based)
    data["lod"] = {"segment_budget": 3000}
    d, _ = _prep(write_job, tmp_path, data, "p2")
    s = [x["segments"] for x in d["grooms"]]
    assert sum(s) <= 3000 and s[0] > s[1] > s[2] >= 4
    data["lod"] = {"segment_budget": None, "offscreen_strand_divisor": 10}
    d, _ = _prep(write_job, tmp_path, data, "p3")
    assert d["grooms"][1]["strands"] == 100


# ------------------------------------------------------------------------------------------------ thickness
def _coverage(verts, offsets, lo, hi, res=384):
    """Fraction of an orthographic (x, z) image covered by the strands (discs splatted along segments)."""
    p = verts[:, [0, 2]].astype(np.float64)
    r = verts[:, 3].astype(np.float64)
    px = res / (hi - lo)
    seg_first = np.concatenate([np.arange(a, b - 1) for a, b in zip(offsets[:-1], offsets[1:], strict=True)])
    a, b, ra, rb = p[seg_first], p[seg_first + 1], r[seg_first], r[seg_first + 1]
    n = np.maximum(2, np.ceil(np.linalg.norm(b - a, axis=1) * px * 2).astype(int))
    seg = np.repeat(np.arange(a.shape[0]), n)
    t = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n - 1, n)
    c = (a[seg] + (b[seg] - a[seg]) * t[:, None] - lo) * px
    rad = (ra[seg] + (rb[seg] - ra[seg]) * t) * px
    img = np.zeros((res, res), bool)
    k = int(np.ceil(rad.max())) + 1
    for dx in range(-k, k + 1):
        for dy in range(-k, k + 1):
            ix = np.floor(c[:, 0]).astype(int) + dx
            iy = np.floor(c[:, 1]).astype(int) + dy
            ok = (ix >= 0) & (ix < res) & (iy >= 0) & (iy < res)
            hit = ok & (((ix + 0.5 - c[:, 0]) ** 2 + (iy + 0.5 - c[:, 1]) ** 2) <= rad**2)
            img[iy[hit], ix[hit]] = True
    return img.mean()


def test_thickness_compensation_keeps_coverage(tmp_path, write_job):
    """Coverage of the kept strands with compensation stays within 10 % of the full groom's (f = 1/2, 1/4);
    without compensation it falls by more than 25 % at f = 1/4."""
    src = "builtin:straight?strands=1500&segments=12&radius=0.0025&tip_radius_scale=1&seed=2"
    cov = {}
    for frac in (1.0, 0.5, 0.25):
        for comp in (True, False):
            data = {"scene": {"grooms": [{"source": src}]},
                    "lod": {"strand_fraction": frac, "thickness_compensation": comp}}
            d, out = _prep(write_job, tmp_path, data, f"c{frac}{comp}")
            g = d["grooms"][0]
            assert g["lod"]["radius_scale"] == pytest.approx(1 / frac if comp else 1.0, rel=1e-3)
            v = np.fromfile(out / g["vertices_file"], "<f4").reshape(-1, 4)
            off = np.arange(g["strands"] + 1) * 13
            cov[frac, comp] = _coverage(v, off, -1.3, 1.3)
    full = cov[1.0, True]
    assert 0.1 < full < 0.7
    for f in (0.5, 0.25):
        assert abs(cov[f, True] - full) / full < 0.10, cov
    assert cov[0.25, False] < 0.75 * full, cov


def test_radius_scale_cap(tmp_path, write_job):
    d, _ = _prep(write_job, tmp_path, {"scene": {"grooms": [{"source": "builtin:straight?strands=1000&segments=2"}]},
                                      "lod": {"strand_fraction": 0.01, "max_radius_scale": 5}})
    assert d["grooms"][0]["lod"]["radius_scale"] == 5.0 and d["grooms"][0]["strands"] == 10


# ------------------------------------------------------------------------------------------------ vertex skip
def test_vertex_skip(tmp_path, write_job):
    assert vertex_skip_indices(np.array([0, 5, 7, 11])).tolist() == [0, 2, 4, 5, 6, 7, 9, 10]
    src = "builtin:curly?strands=300&segments=9"
    base = {"scene": {"grooms": [{"source": src}]}, "lod": {"vertex_skip": True, "vertex_skip_distance": 2.0}}
    d, out = _prep(write_job, tmp_path, base)
    g = d["grooms"][0]
    assert g["lod"]["vertex_skip"] and g["lod"]["camera_distance"] >= 2.0
    assert g["segments"] == 300 * 5 and g["vertices"] == 300 * 6
    full = builtin_groom("curly", strands=300, segments=9)
    v = np.fromfile(out / g["vertices_file"], "<f4").reshape(-1, 4)
    v[:, :3] += np.asarray(d["origin"], np.float32)                    # render space -> world
    order = strand_order(full)
    # (float32 rounding of the camera-relative positions: atol 1e-5)
    assert np.allclose(v[0::6, :3], full.points[full.strand_offsets[order]], atol=1e-5)           # roots kept
    assert np.allclose(v[5::6, :3], full.points[full.strand_offsets[order + 1] - 1], atol=1e-5)   # tips kept
    segs = np.fromfile(out / g["segments_file"], "<u4").reshape(-1, 4)
    assert np.all(segs[:, 3] % 9 % 2 == 0)                      # first original segment of each skipped pair
    base["lod"]["vertex_skip_distance"] = 100.0
    assert _prep(write_job, tmp_path, base, "near")[0]["grooms"][0]["lod"]["vertex_skip"] is False
    base["lod"].update(vertex_skip_distance=2.0, degenerate_mode="zero_radius")
    assert _prep(write_job, tmp_path, base, "zr")[0]["grooms"][0]["lod"]["vertex_skip"] is False
    assert validate_job({}).lod.vertex_skip is False


# ------------------------------------------------------------------------------------------------ degenerate
def test_zero_radius_keeps_topology(tmp_path, write_job):
    src = "builtin:wavy?strands=800&segments=6&seed=5"
    rb, out_rb = _prep(write_job, tmp_path, {"scene": {"grooms": [{"source": src}]}, "lod": {"strand_fraction": 0.3}})
    zr, out_zr = _prep(write_job, tmp_path, {"scene": {"grooms": [{"source": src}]},
                                            "lod": {"strand_fraction": 0.3, "degenerate_mode": "zero_radius"}}, "zr")
    a, b = rb["grooms"][0], zr["grooms"][0]
    assert a["strands"] == b["strands"] == 240 and a["segments"] == b["segments"] == 240 * 6
    assert a["segments_emitted"] == 240 * 6 and b["segments_emitted"] == 800 * 6
    assert b["strands_emitted"] == 800 and b["vertices"] == 800 * 7
    assert b["lod"]["degenerate_mode"] == "zero_radius" and a["lod"]["degenerate_mode"] == "rebuild"
    va = np.fromfile(out_rb / a["vertices_file"], "<f4").reshape(-1, 4)
    vb = np.fromfile(out_zr / b["vertices_file"], "<f4").reshape(-1, 4)
    assert np.array_equal(vb[: 240 * 7], va)                   # live prefix identical, same radius scale
    assert np.all(vb[240 * 7:, 3] == 0) and np.all(vb[: 240 * 7, 3] > 0)
    segs = np.fromfile(out_zr / b["segments_file"], "<u4").reshape(-1, 4)
    assert segs.shape[0] == 800 * 6 and sorted(segs[:, 3].tolist()) == list(range(4800))
    # the topology is the same whatever the LOD
    zr2, out2 = _prep(write_job, tmp_path, {"scene": {"grooms": [{"source": src}]},
                                           "lod": {"strand_fraction": 0.9, "degenerate_mode": "zero_radius"}}, "zr2")
    s2 = np.fromfile(out2 / zr2["grooms"][0]["segments_file"], "<u4").reshape(-1, 4)
    assert np.array_equal(s2[:, :2], segs[:, :2])


# ------------------------------------------------------------------------------------------------ culling
def test_hidden_strands_culled(tmp_path, write_job):
    rng = np.random.default_rng(0)
    n_in, n_out = 50, 150
    roots = rng.normal(size=(n_in + n_out, 3))
    roots /= np.linalg.norm(roots, axis=1, keepdims=True)
    roots[:n_in] *= 0.5                      # inside a unit sphere
    roots[n_in:] *= 1.2                      # outside
    pts = np.stack([roots, roots * 1.1, roots * 1.2], axis=1).reshape(-1, 3).astype(np.float32)
    g = Groom(pts, np.full(pts.shape[0], 0.01, np.float32), np.arange(n_in + n_out + 1) * 3)
    write_groom(tmp_path / "c.hair", g)
    data = {"scene": {"grooms": [{"source": "file:c.hair"}], "meshes": [{"source": "builtin:sphere"}]},
            "lod": {"segment_budget": None}}
    d, _ = _prep(write_job, tmp_path, data)
    gr = d["grooms"][0]
    assert gr["lod"]["strands_culled_hidden"] == n_in and gr["strands"] == n_out and gr["strands_in"] == 200
    assert gr["lod"]["radius_scale"] == 1.0                 # culled strands are not compensated for
    data["lod"]["cull_hidden"] = False
    assert _prep(write_job, tmp_path, data, "nc")[0]["grooms"][0]["strands"] == 200
    data["lod"]["cull_hidden"] = True
    data["scene"]["meshes"][0]["animation"] = {"keyframes": [{"time": 0, "translate": [0, 0, 0]}]}
    assert _prep(write_job, tmp_path, data, "anim")[0]["grooms"][0]["lod"]["strands_culled_hidden"] == 0
    # a sphere smaller than the hidden strands' extent hides nothing of them
    data["scene"]["meshes"][0] = {"source": "builtin:sphere", "radius": 0.55}
    assert _prep(write_job, tmp_path, data, "small")[0]["grooms"][0]["lod"]["strands_culled_hidden"] == 0
    # the builtin head groom is never inside its head
    d, _ = _prep(write_job, tmp_path, {"scene": {"grooms": [{"source": "builtin:wavy?strands=500"}],
                                                 "meshes": [{"source": "builtin:sphere"}]}}, "head")
    assert d["grooms"][0]["lod"]["strands_culled_hidden"] == 0 and math.isclose(
        d["grooms"][0]["lod"]["strand_fraction_applied"], 1.0)
