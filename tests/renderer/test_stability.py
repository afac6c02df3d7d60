"""Stability at the extremes: the real hairpt on the real Vulkan device (lavapipe in CI) with extreme geometry,
cameras, materials, bounce and sample counts and image sizes. Every render must be finite everywhere (beauty and
every AOV) and, where the scene allows a hard bound, bounded by the light:

* energy bound: the scenes below are lit by a uniform environment of radiance LE only (no directional light), hair
  albedo <= 1 and mesh albedo <= 1. Every path's throughput is a product of BSDF sample weights f cos / pdf <= 1
  (tests/shaders/test_bsdf_hair.py::test04_sampling_weight_is_one_at_zero_absorption_identity guards the
  weight being 1 at sigma_a = 0), so every SAMPLE, hence every pixel, is <= LE; more bounces can only add up to
  that. Allowed: 1 % (half-float rounding of the EXR and float32 weights);
* where a sane reference exists (the same scene at the origin, the mean of short runs, dots vs round cones,
  the white furnace) the render must agree with it.

The bounds measured here (and how the code handles them) are listed in docs/STABILITY.md.
Renders are tiny (<= 48 x 48, few spp) except the ones marked slow (65,536 spp, 4096 x 4096).
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest

from support import build_job, read_exr, render_job

LE = 0.5            # environment radiance of the bounded scenes
BOUND = LE * 1.01   # per-pixel bound (1 %: half-float EXR + float32 weights)
SCENE_SIZE = 2.0    # the head sphere's diameter: what "of scene size" refers to


def _job(groom: str = "builtin:straight?strands=400&segments=8&seed=3", material: dict | None = None,
         mesh: bool = True, lights: bool = False, **render) -> dict:
    mat = {"model": "chiang", "melanin": 0.3, **(material or {})}
    r = {"width": 32, "height": 32, "spp": 4, "max_bounces": 4, "max_opaque_bounces": 1, "seed": 1, **render}
    job = build_job(scene={"grooms": [{"source": groom, "material": mat}],
                           "environment": {"type": "uniform", "radiance": [LE, LE, LE]}},
                    render=r)
    if not mesh:
        job["scene"]["meshes"] = []
    if not lights:
        job["scene"]["lights"] = []
    return job


def _render(tmp_path: Path, name: str, job: dict) -> dict:
    d = tmp_path / name
    d.mkdir(parents=True, exist_ok=True)
    (d / "job.json").write_text(json.dumps(job))
    res = render_job(d / "job.json", d / "out")
    ch, attrs = read_exr(res["exr"])
    counts = res["metrics"]["counts"]
    # hairpt replaces non-finite samples and values before writing; a stability case must need neither
    assert counts["nonfinite_samples"] == 0 and counts["nonfinite_values"] == 0, (name, counts)
    return {"ch": ch, "attrs": attrs, "metrics": res["metrics"], "job": job}


def assert_finite(r: dict, label: str = "") -> None:
    bad = [k for k, v in r["ch"].items() if not np.isfinite(v).all()]
    assert not bad, f"{label}: non-finite values in channels {bad}"
    for k in ("R", "G", "B", "A"):
        assert (r["ch"][k] >= 0).all(), f"{label}: negative {k}"


def assert_bounded(r: dict, label: str = "", hard: bool = False) -> None:
    """The energy bound. hard (non-absorbing hair, sigma_a = 0): every sample's weight is exactly 1, so every
    pixel is <= LE. Otherwise lobe selection uses the channel MEAN of A_p (bsdf_hair.glsl), so one channel's
    sample weight may exceed 1 (measured up to 1.84 at melanin 0.3, roughness 0.01) and only the expectation is
    bounded: the mean over the image of the RGB mean <= LE (1 %), and no pixel above 4 LE (no fireflies)."""
    beauty = np.stack([r["ch"][c] for c in "RGB"])
    where = np.unravel_index(beauty.argmax(), beauty.shape)
    if hard:
        assert beauty.max() <= BOUND, f"{label}: a pixel exceeds the light ({beauty.max():.4f} > {BOUND} at {where})"
        return
    assert beauty.max() <= 4 * LE, f"{label}: firefly {beauty.max():.4f} > 4 LE at {where}"
    assert beauty.mean() <= BOUND, f"{label}: the image mean {beauty.mean():.4f} exceeds the light ({LE})"


def hair_mask(r: dict) -> np.ndarray:
    return r["ch"]["hair.model_id"] >= 0


def _translated(job: dict, t) -> dict:
    """The whole scene (grooms, meshes, camera) moved by t."""
    j = copy.deepcopy(job)
    t = np.asarray(t, float)
    for g in j["scene"]["grooms"]:
        tr = g.setdefault("transform", {})
        tr["translate"] = (np.asarray(tr.get("translate", [0, 0, 0]), float) + t).tolist()
    for m in j["scene"]["meshes"]:
        m["center"] = (np.asarray(m.get("center", [0, 0, 0]), float) + t).tolist()
    c = j["scene"]["camera"]
    c["position"] = (np.asarray(c["position"], float) + t).tolist()
    c["look_at"] = (np.asarray(c["look_at"], float) + t).tolist()
    return j


def _write_hair(path: Path, strands: list[np.ndarray], radii: list[np.ndarray]) -> str:
    from hairlook.assets.hairfile import write_hair

    pts = np.concatenate(strands)
    thick = 2.0 * np.concatenate(radii)
    write_hair(path, pts, segments=np.array([len(s) - 1 for s in strands]), thickness=thick)
    return f"file:{path}"


@pytest.fixture(scope="module")
def mod_tmp(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("stability")


# ------------------------------------------------------------------------------------------------ geometry
RADII_REL = (1e-6, 1e-4, 1e-3, 1e-2, 1e-1)


@pytest.fixture(scope="module")
def radius_renders(mod_tmp, device_list):
    out = {}
    for rel in RADII_REL:
        src = f"builtin:straight?strands=300&segments=6&seed=3&radius={rel * SCENE_SIZE:.9g}&tip_radius_scale=1"
        out[rel] = _render(mod_tmp, f"radius_{rel:g}", _job(src, mesh=False, max_bounces=8))
    return out


@pytest.mark.parametrize("rel", RADII_REL)
def test_strand_radius_extremes_finite_and_bounded(radius_renders, rel):
    r = radius_renders[rel]
    assert_finite(r, f"radius {rel:g}")
    assert_bounded(r, f"radius {rel:g}")


def test_strand_radius_coverage_grows_with_radius(radius_renders):
    cov = [hair_mask(radius_renders[rel]).mean() for rel in RADII_REL]
    alpha = [radius_renders[rel]["ch"]["A"].mean() for rel in RADII_REL]
    assert all(b >= a for a, b in zip(cov, cov[1:], strict=False)), f"pixel-centre coverage {cov}"
    assert all(b >= a - 0.02 for a, b in zip(alpha, alpha[1:], strict=False)), f"alpha {alpha}"
    # 1e-6 of the scene (2e-6 units at ~4 units from the camera, 1/2000 of a pixel): practically invisible but
    # still intersectable (alpha is a jittered average, so a few sub-pixel hits may count); 0.1: a solid blob.
    assert alpha[0] < 0.02 and cov[-1] > 0.3


TRANSLATIONS = (1e3, 1e4, 1e5, 1e6)


@pytest.fixture(scope="module")
def translation_renders(mod_tmp, device_list):
    job = _job(lights=True, width=48, height=48)
    out = {0.0: _render(mod_tmp, "translate_0", job)}
    for t in TRANSLATIONS:
        out[t] = _render(mod_tmp, f"translate_{t:g}", _translated(job, [t, -0.5 * t, 0.3 * t]))
    return out


@pytest.mark.parametrize("t", TRANSLATIONS)
def test_far_from_origin(translation_renders, t):
    """The groom, head and camera moved together by up to 1e6 (the schema's coordinate bound). prepare rebases
    every position on the camera in float64 before rounding to float32 (render space), so what the GPU sees is
    the scene at the origin: the picture must not change. (Before the rebasing, float32 world coordinates were
    quantised to ulp(|p|) = |p| 2^-23: coverage IoU fell to 0.91 at 1e4, 0.53 at 1e5 and 0.28 at 1e6 for
    strands of radius 4e-3.) The bound that remains is the distance from the CAMERA: ulp(distance) must stay well
    below the strand radius, which perspective already asks of any visible strand."""
    ref, r = translation_renders[0.0], translation_renders[t]
    assert_finite(r, f"translate {t:g}")
    m0, m1 = hair_mask(ref), hair_mask(r)
    iou = (m0 & m1).sum() / max(1, (m0 | m1).sum())
    assert iou > 0.99, f"IoU {iou:.3f} at {t:g}"
    mean0, mean1 = ref["ch"]["R"].mean(), r["ch"]["R"].mean()
    assert abs(mean1 - mean0) < 0.01 * mean0, f"mean image moved {mean0:.4f} -> {mean1:.4f}"


def test_long_thin_and_short_fat_segments(tmp_path, hairpt_path):
    """Segment length / width 1000 (one segment of 1.2 at radius 6e-4) and 1 / 500 (segments of 2.3e-4 at
    radius 0.06): finite, bounded, and the round cones agree with dots in coverage."""
    cases = {"long_thin": "builtin:straight?strands=200&segments=1&length=1.2&radius=0.0006&tip_radius_scale=1",
             "short_fat": "builtin:straight?strands=40&segments=512&length=0.12&radius=0.06&tip_radius_scale=1"}
    for name, src in cases.items():
        cov = {}
        for mode in ("lss_emulated", "dots"):
            job = _job(src, mesh=False)
            job["geometry"]["mode"] = mode
            r = _render(tmp_path, f"{name}_{mode}", job)
            assert_finite(r, f"{name} {mode}")
            assert_bounded(r, f"{name} {mode}")
            cov[mode] = r["ch"]["A"].mean()
        assert cov["lss_emulated"] > 0.005
        assert abs(cov["dots"] - cov["lss_emulated"]) < 0.35 * cov["lss_emulated"] + 0.01, f"{name}: {cov}"


def test_degenerate_strands(tmp_path, hairpt_path):
    """Zero-length segments (repeated points), zero radius at the root or the tip or everywhere, one-segment
    strands, in both hair geometry modes: finite, bounded, and the non-degenerate strands still render."""
    rng = np.random.default_rng(5)
    strands, radii = [], []
    for i in range(120):
        root = np.array([rng.uniform(-0.6, 0.6), 0.0, rng.uniform(-0.6, 0.6)])
        kind = i % 6
        n = 2 if kind == 4 else 6
        pts = root + np.outer(np.linspace(0, 1, n), [0.0, 0.3, 0.6])
        r = np.full(n, 0.01)
        if kind == 0:                     # zero-length segments: every point doubled
            pts = np.repeat(pts, 2, axis=0)
            r = np.repeat(r, 2)
        elif kind == 1:
            r[0] = 0.0                    # zero radius at the root
        elif kind == 2:
            r[-1] = 0.0                   # zero radius at the tip
        elif kind == 3:
            r[:] = 0.0                    # invisible strand
        elif kind == 5:                   # all points identical (a strand of zero length)
            pts = np.repeat(root[None], n, axis=0)
        strands.append(pts)
        radii.append(r)
    src = _write_hair(tmp_path / "degenerate.hair", strands, radii)
    cam = {"position": [0.0, -3.0, 0.0], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 0.0, 1.0]}
    for mode in ("lss_emulated", "dots"):
        job = _job(src, mesh=False, max_bounces=8)
        job["scene"]["camera"].update(cam)
        job["geometry"]["mode"] = mode
        r = _render(tmp_path, f"degenerate_{mode}", job)
        assert_finite(r, f"degenerate {mode}")
        assert_bounded(r, f"degenerate {mode}")
        assert hair_mask(r).mean() > 0.02, f"{mode}: the regular strands must render"


def _parallel_strands(path: Path, n: int = 15, spacing: float = 0.05, length: float = 2.0,
                      radius: float = 0.01) -> str:
    xs = (np.arange(n) - (n - 1) / 2) * spacing
    strands = [np.stack([np.full(9, x), np.full(9, y), np.linspace(-length / 2, length / 2, 9)], axis=1)
               for x in xs for y in xs]
    return _write_hair(path, strands, [np.full(9, radius)] * len(strands))


@pytest.mark.parametrize("mode", ["lss_emulated", "dots"])
def test_grazing_rays_along_strands_and_camera_inside(tmp_path, hairpt_path, mode):
    """A grid of parallel strands along z: seen exactly along their axis and 0.1 mrad off it (grazing rays
    down the strands), and with the camera inside the groom looking across it."""
    src = _parallel_strands(tmp_path / "grid.hair")
    cams = {"along": {"position": [0.0, 0.0, 3.0], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0]},
            "grazing": {"position": [0.0, 0.0, 3.0], "look_at": [3e-4, 0.0, 0.0], "up": [0.0, 1.0, 0.0]},
            "inside": {"position": [0.025, 0.025, 0.0], "look_at": [1.0, 0.3, 0.05], "up": [0.0, 0.0, 1.0],
                       "focal_length_mm": 12.0}}
    for name, cam in cams.items():
        job = _job(src, mesh=False, max_bounces=8)
        job["scene"]["camera"] = cam
        job["geometry"]["mode"] = mode
        r = _render(tmp_path, f"{name}_{mode}", job)
        assert_finite(r, f"{name} {mode}")
        assert_bounded(r, f"{name} {mode}")
        cov = hair_mask(r).mean()
        if name == "inside":
            assert cov > 0.5, f"inside the groom most pixels see hair ({cov:.2f})"
        else:
            assert cov > 0.01, f"{name}: the strand ends must be visible ({cov:.3f})"


@pytest.mark.parametrize("mode", ["lss_emulated", "dots"])
def test_white_furnace_no_self_intersection(tmp_path, hairpt_path, mode):
    """Rays leaving a strand start on its surface (hair_ray_origin: 0.1 x thickness inside for transmission,
    min(1e-5 x scene extent, 0.1 x thickness) outside otherwise). A dense non-absorbing groom (melanin 0,
    sigma_a = 0) under a uniform sky with 64 bounces is a white furnace: hair pixels must come out at LE; a ray
    that re-hit its own strand at t ~ 0 would be trapped and darken it. Measured at 32 x 32, 16 spp: 0.5000
    (lss_emulated) and 0.4996 (dots) of 0.5 for 21 x 21 strands of radius 0.012 at spacing 0.05; with spacing
    0.02 (interpenetrating fibres, every ray starting inside a neighbour) 0.461 / 0.448: paths there need more
    than 64 bounces to leave (8 bounces give 0.30 even at spacing 0.05)."""
    src = _parallel_strands(tmp_path / "furnace.hair", n=21, spacing=0.05, radius=0.012)
    job = _job(src, material={"melanin": 0.0}, mesh=False, max_bounces=64, spp=16)
    job["scene"]["camera"] = {"position": [0.0, -3.0, 0.1], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 0.0, 1.0],
                              "focal_length_mm": 80.0}
    job["geometry"]["mode"] = mode
    r = _render(tmp_path, f"furnace_{mode}", job)
    assert_finite(r, "furnace")
    assert_bounded(r, "furnace", hard=True)
    m = hair_mask(r) & (r["ch"]["A"] > 0.99)
    assert m.sum() > 50
    lum = np.stack([r["ch"][c] for c in "RGB"]).mean(axis=0)
    assert lum[m].mean() > 0.96 * LE, f"furnace loses energy: {lum[m].mean():.4f} of {LE}"


# ------------------------------------------------------------------------------------------------ materials
MATERIAL_EXTREMES = {
    "rough_0.01": {"longitudinal_roughness": 0.01, "azimuthal_roughness": 0.01},
    "rough_1": {"longitudinal_roughness": 1.0, "azimuthal_roughness": 1.0},
    "melanin_0": {"melanin": 0.0},
    "melanin_0.9999": {"melanin": 0.9999},
    "ior_1.0001": {"ior": 1.0001},
    "ior_2.5": {"ior": 2.5},
    "tilt_-10": {"cuticle_tilt_deg": -10.0},
    "tilt_+10": {"cuticle_tilt_deg": 10.0},
    "all_low": {"longitudinal_roughness": 0.01, "azimuthal_roughness": 0.01, "melanin": 0.0, "ior": 1.0001,
                "cuticle_tilt_deg": 10.0},
}


@pytest.mark.parametrize("model", ["chiang", "far_field"])
def test_material_extremes(tmp_path, hairpt_path, model):
    """Every extreme material as its own groom of one scene (groom index = model_id), under the sky and,
    for the finiteness check, a delta key light as well."""
    names = list(MATERIAL_EXTREMES)
    grooms = []
    for i, name in enumerate(names):
        x = (i % 3 - 1) * 2.4
        z = (i // 3 - 1) * 2.4
        grooms.append({"source": "builtin:wavy?strands=150&segments=8&seed=4",
                       "transform": {"translate": [x, 0.0, z]},
                       "material": {"model": model, **MATERIAL_EXTREMES[name]}})
    base = _job(mesh=False, max_bounces=8, width=48, height=48, spp=4)
    base["scene"]["grooms"] = grooms
    base["scene"]["camera"] = {"position": [0.0, -9.0, 0.0], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 0.0, 1.0]}
    sky = _render(tmp_path, f"materials_sky_{model}", base)
    lit_job = copy.deepcopy(base)
    lit_job["scene"]["lights"] = [{"type": "directional", "direction_to_light": [0.3, -1.0, 0.4],
                                   "irradiance": 3.0}]
    lit = _render(tmp_path, f"materials_lit_{model}", lit_job)
    for r, label in ((sky, "sky"), (lit, "lit")):
        assert_finite(r, f"{model} {label}")
    assert_bounded(sky, f"{model} sky")
    ids = sky["ch"]["hair.model_id"]
    for i, name in enumerate(names):
        assert (ids == i).sum() > 5, f"{model} {name}: groom not visible"


# ------------------------------------------------------------------------------------------------ bounces / spp
def test_zero_and_64_bounces_bounded_and_monotone(tmp_path, hairpt_path):
    """Mean radiance grows with the bounce count (same seed: same primary samples) and never exceeds the sky."""
    means = []
    for b in (0, 1, 4, 64):
        r = _render(tmp_path, f"bounces_{b}", _job(material={"melanin": 0.1}, max_bounces=b, max_opaque_bounces=b,
                                                   spp=8))
        assert_finite(r, f"{b} bounces")
        assert_bounded(r, f"{b} bounces")
        means.append(float(np.mean([r["ch"][c].mean() for c in "RGB"])))
    assert all(b >= a - 0.005 for a, b in zip(means, means[1:], strict=False)), means
    assert means[-1] > means[0]


def _accumulation_check(tmp_path: Path, long_spp: int, short_spp: int, size: int) -> tuple[float, float, float]:
    """(long mean, short mean, tolerance): a long run against the mean of long/short short runs with their own
    seeds. Accumulation drift (float32 sums of many batches) would bias the long run; noise is estimated
    from the spread of the short runs."""
    common = {"width": size, "height": size, "max_bounces": 4}
    long = _render(tmp_path, f"acc_long_{long_spp}", _job(spp=long_spp, seed=1, **common))
    assert_finite(long, "long run")
    assert_bounded(long, "long run")
    k = long_spp // short_spp
    shorts = []
    for i in range(k):
        r = _render(tmp_path, f"acc_short_{long_spp}_{i}", _job(spp=short_spp, seed=100 + i, **common))
        shorts.append(np.stack([r["ch"][c] for c in "RGB"]).astype(np.float64))
    shorts = np.stack(shorts)
    long_img = np.stack([long["ch"][c] for c in "RGB"]).astype(np.float64)
    short_mean = shorts.mean(axis=0)
    # noise of the difference of the image means: the short runs' spread, scaled to the long run too
    se = shorts.mean(axis=(1, 2, 3)).std(ddof=1) / math.sqrt(k)
    tol = 5.0 * math.sqrt(2.0) * se + 2e-3 * long_img.mean()  # + half-float rounding of the EXR
    return float(long_img.mean()), float(short_mean.mean()), tol


def test_accumulation_without_drift(tmp_path, hairpt_path):
    a, b, tol = _accumulation_check(tmp_path, long_spp=4096, short_spp=512, size=6)
    assert abs(a - b) <= tol, f"long run {a:.5f} vs mean of short runs {b:.5f} (tol {tol:.5f})"


@pytest.mark.slow
def test_accumulation_without_drift_65536_spp(tmp_path, hairpt_path):
    a, b, tol = _accumulation_check(tmp_path, long_spp=65536, short_spp=4096, size=4)
    assert abs(a - b) <= tol, f"long run {a:.5f} vs mean of short runs {b:.5f} (tol {tol:.5f})"


def test_one_spp(tmp_path, hairpt_path):
    r = _render(tmp_path, "spp1", _job(spp=1, max_bounces=64))
    assert_finite(r, "1 spp")
    assert_bounded(r, "1 spp")


# ------------------------------------------------------------------------------------------------ image sizes
@pytest.mark.parametrize("size", [(1, 1), (1, 4096), (4096, 1), (3, 2)])
def test_extreme_image_sizes(tmp_path, hairpt_path, size):
    w, h = size
    job = _job(width=w, height=h, spp=1, max_bounces=2)
    r = _render(tmp_path, f"size_{w}x{h}", job)
    assert r["ch"]["R"].shape == (h, w)
    assert_finite(r, f"{w}x{h}")
    assert_bounded(r, f"{w}x{h}")


@pytest.mark.parametrize("cam", ["fisheye_1mm", "tele_2000mm", "wide_sensor"])
def test_extreme_cameras(tmp_path, hairpt_path, cam):
    c = {"fisheye_1mm": {"focal_length_mm": 1.0, "sensor_width_mm": 200.0},   # 180 - 2 atan(1/100): 179 deg
         "tele_2000mm": {"focal_length_mm": 2000.0, "sensor_width_mm": 1.0},  # 0.03 deg
         "wide_sensor": {"focal_length_mm": 10.0, "sensor_width_mm": 200.0}}[cam]
    job = _job(width=64, height=2, spp=2)
    job["scene"]["camera"].update(c)
    r = _render(tmp_path, f"cam_{cam}", job)
    assert_finite(r, cam)
    assert_bounded(r, cam)


@pytest.mark.slow
def test_4096_square(tmp_path, hairpt_path):
    """4096 x 4096 at 1 spp with the beauty only (no AOVs): 16.8 M paths on lavapipe."""
    job = _job(width=4096, height=4096, spp=1, max_bounces=1, aovs=["hair.model_id"])
    r = _render(tmp_path, "size_4096", job)
    assert r["ch"]["R"].shape == (4096, 4096)
    assert_finite(r, "4096x4096")
    assert_bounded(r, "4096x4096")
    assert hair_mask(r).mean() > 0.01


# ------------------------------------------------------------------------------------------------ properties
# Property-based checks (hypothesis) of the shipped GLSL through the compute probes. One example = one probe run
# over a batch of rays / directions, so a handful of examples covers thousands of queries cheaply.
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_PROPS = settings(max_examples=6, deadline=None, derandomize=True,
                  suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@_PROPS
@given(model=st.sampled_from(["chiang", "far_field"]), melanin=st.floats(0.0, 0.9999),
       beta_m=st.floats(0.01, 1.0), beta_n=st.floats(0.01, 1.0), tilt=st.floats(-10.0, 10.0),
       ior=st.floats(1.0001, 2.5), seed=st.integers(0, 2**31))
def test_property_bsdf_finite_and_consistent(model, melanin, beta_m, beta_n, tilt, ior, seed):
    """Any material in the schema's range: eval, pdf and samples are finite and non-negative, sampled
    directions are unit length, and no channel-mean sample weight exceeds 1."""
    from hairlook.tools import bsdf_probe as hb

    exe = hb.find_hairpt()
    probe = hb.BsdfProbe(exe)
    mat = {"model": model, "melanin": melanin, "longitudinal_roughness": beta_m, "azimuthal_roughness": beta_n,
           "cuticle_tilt_deg": tilt, "ior": ior}
    rng = np.random.default_rng(seed)
    wo, h = hb.random_wo_h(rng, 2048)
    wi = hb.uniform_sphere(rng.random(2048), rng.random(2048))
    e = probe.eval(mat, wo, wi, h)
    assert np.isfinite(e.f).all() and (e.f >= 0).all() and np.isfinite(e.pdf).all() and (e.pdf >= 0).all()
    s = probe.sample(mat, wo, h, rng.random((2048, 4)))
    assert np.isfinite(s.weight).all() and (s.weight >= 0).all() and np.isfinite(s.pdf).all()
    assert s.valid.mean() > 0.9
    assert np.allclose(np.linalg.norm(s.wi[s.valid], axis=1), 1.0, atol=1e-4)
    # the channel mean of a weight is sum_p a_p <= 1 (lobes are picked by the channel mean of A_p)
    assert s.weight[s.valid].mean(axis=1).max() <= 1.0 + 1e-3
