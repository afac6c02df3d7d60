import json
import math
import os
import time

import numpy as np
import pytest

from hairlook.assets.grooms import builtin_groom
from hairlook.assets.hairfile import write_groom
from hairlook.cli import main
from hairlook.errors import AssetError
from hairlook.prepare.materials import sigma_a_from_color, sigma_a_from_melanin
from hairlook.prepare.pipeline import lod_strand_count, morton_codes, prepare, prepare_groom, strand_order
from hairlook.schema.job import JobError, load_job


def _load(scene_dir, name, dtype, cols):
    return np.fromfile(scene_dir / name, dtype=dtype).reshape(-1, cols)


def test_scene_json_fields_and_files(demo_job_path, tmp_path):
    path = prepare(demo_job_path, tmp_path / "p")
    assert path == tmp_path / "p" / "scene.json"
    d = json.loads(path.read_text())
    assert d["format"] == "hairlook-prepared" and d["version"] == 3
    assert d["job_path"] == str(demo_job_path.resolve())
    assert d["job"] == load_job(demo_job_path).model_dump(mode="json")
    assert d["job"]["render"]["aovs"] and d["job"]["scene"]["grooms"][0]["material"]["r_mult"] == 1.0

    g = d["grooms"][0]
    assert g["strands_in"] == g["strands"] == 2000
    assert g["segments_in"] == g["segments"] == 32000 and g["vertices"] == 34000
    d_ = path.parent
    assert (d_ / g["vertices_file"]).stat().st_size == 34000 * 16
    assert (d_ / g["tangents_file"]).stat().st_size == 34000 * 16
    assert (d_ / g["segments_file"]).stat().st_size == 32000 * 16
    verts = _load(d_, g["vertices_file"], "<f4", 4)
    lo, hi = np.array(g["bounds"])
    assert np.all(verts[:, :3] - verts[:, 3:] >= lo - 1e-6) and np.all(verts[:, :3] + verts[:, 3:] <= hi + 1e-6)
    assert g["max_radius"] == pytest.approx(verts[:, 3].max())
    tans = _load(d_, g["tangents_file"], "<f4", 4)
    assert np.allclose(np.linalg.norm(tans[:, :3], axis=1), 1.0, atol=1e-5)
    assert tans[:, 3].min() == 0.0 and tans[:, 3].max() == 1.0
    assert np.allclose(tans[::17, 3], 0.0) and np.allclose(tans[16::17, 3], 1.0)
    segs = _load(d_, g["segments_file"], "<u4", 4)
    assert np.all(segs[:, 2] == 0)
    assert sorted(segs[:, 3].tolist()) == list(range(32000))
    m = g["material"]
    assert m["model"] == "far_field" and m["eta"] == 1.55 and m["lobe_mult"] == [1, 1, 1]
    assert m["alpha_rad"] == pytest.approx(math.radians(2.0))
    assert m["beta_m"] == 0.3 and m["beta_n"] == 0.3

    mesh = d["meshes"][0]
    assert (d_ / mesh["positions_file"]).stat().st_size == mesh["vertices"] * 16
    assert (d_ / mesh["normals_file"]).stat().st_size == mesh["vertices"] * 16
    assert (d_ / mesh["indices_file"]).stat().st_size == mesh["triangles"] * 12
    pos = _load(d_, mesh["positions_file"], "<f4", 4)
    assert np.all(pos[:, 3] == 1) and np.all(_load(d_, mesh["normals_file"], "<f4", 4)[:, 3] == 0)
    assert _load(d_, mesh["indices_file"], "<u4", 3).max() < mesh["vertices"]
    assert mesh["albedo"] == [0.18, 0.18, 0.18]

    cam = d["camera"]
    f, r, u = (np.array(cam[k]) for k in ("forward", "right", "up"))
    assert np.linalg.norm(f) == pytest.approx(1.0)
    assert np.linalg.norm(r) == pytest.approx(36 / 80) and np.linalg.norm(u) == pytest.approx(36 / 80)
    assert abs(f @ r) < 1e-12 and abs(f @ u) < 1e-12 and abs(r @ u) < 1e-12
    assert np.allclose(np.cross(r, f) / np.linalg.norm(np.cross(r, f)), u / np.linalg.norm(u))
    assert u[2] > 0 and r[0] > 0  # camera looking along +y with z up: right is +x

    light = d["lights"][0]
    assert np.allclose(light["direction"], np.array([1, -1, 2]) / math.sqrt(6))
    assert light["cos_angle"] == 1.0 and light["irradiance"] == [3.0, 3.0, 3.0]
    assert light["type"] == "directional" and light["radiance"] == [0, 0, 0] and light["position"] == [0, 0, 0]
    assert light["radius"] == 0 and light["axis_u"] == light["axis_v"] == [0, 0, 0] and light["two_sided"] is False
    assert d["render"]["light_sampling"] == "mis"
    assert d["environment"] == {"type": "uniform", "radiance": [0.5, 0.5, 0.5], "file": None, "rotation_rad": 0.0}
    # 16 spp at 256 x 256: 16 batches would be 65 536 pixel samples each, below MIN_BATCH_SAMPLES (2^18): 4 spp
    assert d["render"]["spp_per_batch"] == 4 and d["render"]["seed"] == 1
    assert d["geometry"] == {"mode": "auto", "smooth_tangents": True, "end_caps": "chained"}


def test_segment_ids_map_back_to_original_points(tmp_path, write_job):
    g0 = builtin_groom("curly", strands=500, segments=7, seed=4)
    # variable strand lengths through a .hair file
    keep = np.ones(g0.num_points, bool)
    keep[np.arange(0, 500, 3) * 8 + 7] = False  # drop the tip of every third strand
    counts = np.diff(g0.strand_offsets) - np.isin(np.arange(500), np.arange(0, 500, 3)).astype(int)
    from hairlook.assets.grooms import Groom
    g = Groom(g0.points[keep], g0.radius[keep], np.concatenate([[0], np.cumsum(counts)]).astype(np.int64))
    write_groom(tmp_path / "v.hair", g)
    job = write_job({"scene": {"grooms": [{"source": "file:v.hair", "transform": {"translate": [1, 2, 3],
                                                                                    "scale": 2.0}}]},
                     "lod": {"strand_fraction": 0.5, "thickness_compensation": False}})
    d = json.loads(prepare(job, tmp_path / "p").read_text())
    gj = d["grooms"][0]
    assert gj["name"] == "v" and gj["strands"] == 250
    verts = _load(tmp_path / "p", gj["vertices_file"], "<f4", 4)
    segs = _load(tmp_path / "p", gj["segments_file"], "<u4", 4).astype(np.int64)
    # original segment id -> original first point: point = segment + strand_original
    orig_seg_first = np.concatenate([[0], np.cumsum(counts - 1)])
    orig_strand = np.searchsorted(orig_seg_first, segs[:, 3], side="right") - 1
    orig_pt = segs[:, 3] + orig_strand
    # positions are in render space: world minus the camera position ("origin")
    expect = g.points.astype(np.float64) * 2 + [1, 2, 3] - np.asarray(d["origin"])
    assert np.allclose(verts[segs[:, 0], :3], expect[orig_pt], atol=1e-5)
    assert np.allclose(verts[segs[:, 0] + 1, :3], expect[orig_pt + 1], atol=1e-5)
    assert np.allclose(verts[segs[:, 0], 3], g.radius[orig_pt] * 2)
    # the 'strand' column is the index in the kept, reordered list: first_vertex lies inside that strand
    order = strand_order(g)[:250]  # the order is the asset's own, whatever its transform
    assert np.array_equal(orig_strand, order[segs[:, 1]])


def test_morton_order_improves_locality():
    g = builtin_groom("wavy", strands=4000, segments=16, seed=1)
    pg = prepare_groom(g)
    v = pg["vertices"][:, :3].astype(np.float64)
    segs = pg["segments"]
    mid = 0.5 * (v[segs[:, 0]] + v[segs[:, 0] + 1])
    morton_step = np.linalg.norm(np.diff(mid, axis=0), axis=1).mean()
    # input (asset) order of the same segments
    in_order = np.argsort(segs[:, 3])
    input_step = np.linalg.norm(np.diff(mid[in_order], axis=0), axis=1).mean()
    # strand order within an asset is already local along a strand, so compare with strand-major too
    assert morton_step < 0.5 * input_step
    codes = morton_codes(mid, *map(np.asarray, pg["bounds"]))
    assert np.all(np.diff(codes.astype(np.float64)) >= 0)


def test_morton_codes_bits():
    lo, hi = np.zeros(3), np.ones(3)
    c = morton_codes(np.array([[0, 0, 0], [1, 1, 1], [1, 0, 0], [0, 0, 1]], float), lo, hi)
    assert c[0] == 0 and c[1] == (1 << 63) - 1
    assert c[2] > c[3]  # x is the most significant axis


# pbrt's published absorption of the two pigments per unit concentration (HairBxDF::SigmaAFromConcentration):
# eumelanin and pheomelanin. The Cycles convention hairlook follows (../shared/REFERENCE.md) scales each pigment
# to its own unit, so its pure-pigment limits are these spectra up to a factor: the channel ratios are the same.
PBRT_EUMELANIN = np.array([0.419, 0.697, 1.37])
PBRT_PHEOMELANIN = np.array([0.187, 0.4, 1.05])


def _sa(melanin, redness):
    return np.array(sigma_a_from_melanin(melanin, redness))


def test_melanin_absorption_properties():
    for red in (0.0, 0.4, 1.0):
        assert np.all(_sa(0.0, red) == 0)             # no pigment: a clear fibre
        s = np.array([_sa(m, red) for m in np.linspace(0.0, 0.999, 60)])
        assert np.all(np.diff(s, axis=0) > 0)         # more pigment absorbs more, in every channel
        assert np.all(s[1:, 0] < s[1:, 1]) and np.all(s[1:, 1] < s[1:, 2])   # red passes most: hair, never blue
    # melanin is the fraction of light one unit of fibre absorbs: two units in a row ((1 - m)^2 passes) absorb
    # twice the optical depth
    for m in (0.1, 0.5, 0.9):
        assert _sa(1 - (1 - m) ** 2, 0.3) == pytest.approx(2 * _sa(m, 0.3))
    # the limits: redness 0 is eumelanin alone, 1 pheomelanin alone (pbrt's spectra up to scale); in between a mix
    for red, ref in ((0.0, PBRT_EUMELANIN), (1.0, PBRT_PHEOMELANIN)):
        ratio = _sa(0.6, red) / ref
        assert ratio.std() < 2e-3 * ratio.mean(), (red, ratio)
    for red in (0.25, 0.5, 0.8):
        assert _sa(0.6, red) == pytest.approx((1 - red) * _sa(0.6, 0.0) + red * _sa(0.6, 1.0))
    # pheomelanin is the red pigment: the more of it, the more blue is absorbed relative to red
    blue_to_red = [s[2] / s[0] for s in (_sa(0.6, r) for r in np.linspace(0.0, 1.0, 11))]
    assert np.all(np.diff(blue_to_red) > 0)
    # melanin 1 (no light passes) is clamped to a finite absorption, the one just below it
    assert np.all(np.isfinite(_sa(1.0, 0.5))) and _sa(1.0, 0.5) == pytest.approx(_sa(1 - 1e-4, 0.5))


def test_colour_absorption_properties():
    def sa(c, b=0.3):
        return np.array(sigma_a_from_color(c, b))

    assert np.all(sa([1.0, 1.0, 1.0]) == 0)           # white hair absorbs nothing
    levels = np.linspace(0.05, 1.0, 40)
    per_level = np.array([sa([c, c, c]) for c in levels])
    assert np.all(np.diff(per_level[:, 0]) < 0)        # a darker colour needs more absorption
    assert np.allclose(per_level, per_level[:, :1])    # channels are independent and alike
    assert sa([0.5, 0.25, 1.0])[1] == pytest.approx(4 * sa([0.5, 0.25, 1.0])[0])   # (ln c)^2: c^2 is 4x
    # Chiang's fit: the same colour takes more absorption the rougher the hair (azimuthal roughness 0..1)
    rough = [sa([0.4, 0.4, 0.4], b)[0] for b in np.linspace(0.0, 1.0, 21)]
    assert np.all(np.diff(rough) > 0)


def test_material_variants(tmp_path, write_job):
    job = write_job({"scene": {"grooms": [
        {"source": "builtin:straight?strands=5&segments=2", "material": {"melanin": 0.8, "melanin_redness": 0.5}},
        {"source": "builtin:straight?strands=5&segments=2", "material": {"absorption": [0.1, 0.2, 0.3],
                                                                         "model": "chiang", "r_mult": 2}},
        {"source": "builtin:straight?strands=5&segments=2", "material": {"color": [0.5, 0.3, 0.2],
                                                                         "azimuthal_roughness": 0.5}},
    ]}})
    d = json.loads(prepare(job, tmp_path / "p").read_text())
    mats = [g["material"] for g in d["grooms"]]
    assert mats[0]["sigma_a"] == pytest.approx(sigma_a_from_melanin(0.8, 0.5))
    assert mats[1]["sigma_a"] == [0.1, 0.2, 0.3] and mats[1]["model"] == "chiang"
    assert mats[1]["lobe_mult"] == [2.0, 1.0, 1.0]
    assert mats[2]["sigma_a"] == pytest.approx(sigma_a_from_color([0.5, 0.3, 0.2], 0.5))


def test_lod_prefix_sizes(tmp_path, write_job):
    assert lod_strand_count(1000, 1.0, None) == 1000
    assert lod_strand_count(1000, 0.25, None) == 250
    assert lod_strand_count(1000, 0.2501, None) == 251
    assert lod_strand_count(1000, 1e-9, None) == 1
    assert lod_strand_count(1000, 1.0, 10) == 10
    src = "builtin:wavy?strands=1000&segments=8&seed=2"
    full = prepare_groom(builtin_groom("wavy", strands=1000, segments=8, seed=2))
    for frac, mx, n in [(0.1, None, 100), (0.5, None, 500), (0.5, 42, 42), (1.0, None, 1000)]:
        job = write_job({"scene": {"grooms": [{"source": src}]}, "lod": {"strand_fraction": frac, "max_strands": mx,
                                                                        "thickness_compensation": False}})
        scene = json.loads(prepare(job, tmp_path / f"p{frac}{mx}").read_text())
        d = scene["grooms"][0]
        assert d["strands"] == n and d["strands_in"] == 1000
        assert d["segments"] == 8 * n and d["vertices"] == 9 * n and d["segments_in"] == 8000
        verts = _load(tmp_path / f"p{frac}{mx}", d["vertices_file"], "<f4", 4)
        # a prefix of the same random strand order as the full groom (which is in world space; the prepared
        # vertices are relative to the camera, formed in float64)
        ref = full["vertices"][: 9 * n]
        assert np.allclose(verts[:, :3] + np.asarray(scene["origin"]), ref[:, :3], atol=1e-6)
        assert np.array_equal(verts[:, 3], ref[:, 3])


def test_strand_order_is_uniform_and_deterministic():
    g = builtin_groom("straight", strands=2000, segments=2, seed=1)
    a, b = strand_order(g), strand_order(g)
    assert np.array_equal(a, b) and sorted(a.tolist()) == list(range(2000))
    assert not np.array_equal(a, np.arange(2000))
    # a prefix is a uniform sample: its mean index is near the middle
    assert abs(a[:200].mean() - 999.5) < 150


def test_prepare_errors(tmp_path, write_job):
    with pytest.raises(JobError):
        prepare(write_job({"render": {"spp": 0}}), tmp_path / "p")
    with pytest.raises(AssetError, match="missing.hair"):
        prepare(write_job({"scene": {"grooms": [{"source": "file:missing.hair"}]}}), tmp_path / "p")
    with pytest.raises(AssetError, match=r"scene.environment.file = .none.hdr.: cannot read environment map .*No such file"):
        prepare(write_job({"scene": {"environment": {"type": "latlong", "file": "none.hdr"}}}), tmp_path / "p")


def test_cli_prepare(demo_job_path, tmp_path, write_job, capsys):
    assert main(["prepare", str(demo_job_path), "--out", str(tmp_path / "o")]) == 0
    assert (tmp_path / "o" / "scene.json").is_file()
    bad = write_job({"scene": {"grooms": [{"source": "file:missing.hair"}]}})
    assert main(["prepare", str(bad), "--out", str(tmp_path / "o2")]) == 2
    assert "missing.hair" in capsys.readouterr().err


def _time_big(tmp_path, write_job):
    job = write_job({"scene": {"grooms": [{"source": "builtin:wavy?strands=50000&segments=48&seed=3"}]},
                     "lod": {"segment_budget": None}})
    t0 = time.perf_counter()
    d = json.loads(prepare(job, tmp_path / "big").read_text())["grooms"][0]
    dt = time.perf_counter() - t0
    print(f"\nprepare 50k strands x 48 segments ({d['segments']} segments): {dt:.2f} s")
    assert d["segments"] == 2_400_000
    return dt


@pytest.mark.slow
def test_prepare_timing_50k(tmp_path, write_job):
    dt = _time_big(tmp_path, write_job)
    assert dt < 20.0 * (2 if os.environ.get("CI") else 1)
