"""End-to-end renders of a small scene with the real hairpt on the real Vulkan device (lavapipe on CI):
EXR channels and header, metrics.json, AOV semantics, and agreement between hair geometry modes.

Every render here is small (64x64, <= 16 spp, 500 strands x 10 segments) and takes ~1 s on 2 cores; the
module-scoped fixtures render each configuration once and share it between tests.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from support import build_job, prepare_scene, read_exr, render_job, run_hairpt, write_job_file

W = H = 64
SPP = 16
BLOCK = 8  # comparison blocks of 8x8 pixels -> 64 blocks

AOV_CHANNELS = ["albedo.R", "albedo.G", "albedo.B", "specular_albedo.R", "specular_albedo.G", "specular_albedo.B",
                "N.X", "N.Y", "N.Z", "roughness.Y", "Z", "hair.primitive_id", "hair.model_id"]
ALL_CHANNELS = ["R", "G", "B", "A", *AOV_CHANNELS]
BACKGROUND_Z = 1e10  # output.cpp: finite depth written where a pixel sees nothing

# The 'lss' fixture parameter names native LSS; it is skipped where no device has it (lavapipe has not).
MODES = ["off", "dots", "lss_emulated", "lss"]


def _job(**overrides) -> dict:
    render = {"width": W, "height": H, "spp": SPP, **overrides.pop("render", {})}
    return build_job(render=render, **overrides)


class Render:
    """One finished render: channels (name -> float32[H, W]), header attributes, metrics, prepared scene."""

    def __init__(self, out: Path, result: dict):
        self.out = out
        self.ch, self.attrs = read_exr(result["exr"])
        self.metrics = result["metrics"]
        self.events = result["events"]
        self.scene = json.loads((out / "prepared" / "scene.json").read_text())

    @property
    def beauty(self) -> np.ndarray:
        return np.stack([self.ch["R"], self.ch["G"], self.ch["B"]], axis=-1)

    @property
    def lum(self) -> np.ndarray:
        return self.beauty.mean(axis=-1)


def _render(tmp_root: Path, name: str, job: dict) -> Render:
    d = tmp_root / name
    d.mkdir(parents=True, exist_ok=True)
    (d / "job.json").write_text(json.dumps(job))
    return Render(d / "out", render_job(d / "job.json", d / "out"))


@pytest.fixture(scope="module")
def tmp_root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("renders")


@pytest.fixture(scope="module")
def render_cache(tmp_root):
    """render_cache(name, **job overrides) -> Render, rendered once per module and name."""
    cache: dict = {}

    def get(name: str, **overrides) -> Render:
        if name not in cache:
            cache[name] = _render(tmp_root, name, _job(**overrides))
        return cache[name]

    return get


@pytest.fixture(scope="module", params=MODES)
def mode_render(request, render_cache, device_list):
    mode = request.param
    if mode == "lss" and not any(d.get("native_lss") for d in device_list):
        pytest.skip("no Vulkan device reports native_lss (VK_NV_ray_tracing_linear_swept_spheres); "
                    "geometry.mode 'lss' cannot run here")
    return mode, render_cache(mode, geometry={"mode": mode})


def _segment_count(r: Render) -> int:
    return sum(g["segments_in"] for g in r.scene["grooms"])


# ---------------------------------------------------------------------------------------------- per mode
def test_channels_present_and_finite(mode_render):
    mode, r = mode_render
    missing = [c for c in ALL_CHANNELS if c not in r.ch]
    assert not missing, f"{mode}: EXR lacks channels {missing} (has {sorted(r.ch)})"
    for name, v in r.ch.items():
        assert v.shape == (H, W)
        # The renderer fills its buffers with NaN before the passes: any pixel a pass forgot shows up here.
        assert np.isfinite(v).all(), f"{mode}: channel {name} has {(~np.isfinite(v)).sum()} non-finite pixels"
    assert (r.beauty >= 0).all()
    assert ((r.ch["A"] >= 0) & (r.ch["A"] <= 1)).all()


def test_header_attributes(mode_render):
    mode, r = mode_render
    a = r.attrs
    assert a["hairlook:geometry_mode"] == mode
    assert a["hairlook:requested_geometry_mode"] == mode
    assert a["hairlook:spp"] == SPP and a["samplesPerPixel"] == SPP
    assert a["hairlook:max_bounces"] == r.scene["render"]["max_bounces"]
    assert a["hairlook:seed"] == r.scene["render"]["seed"]
    assert a["hairlook:device"] == r.metrics["device"]["name"] and a["hairlook:device"]
    assert a["hairlook:backend"] == r.metrics["device"]["backend"]
    assert a["hairlook:native_lss"] == int(r.metrics["device"]["native_lss"])
    job = json.loads(a["hairlook:job"])
    assert job["geometry"]["mode"] == mode and job["render"]["spp"] == SPP and job["render"]["width"] == W
    assert a["hairlook:timings_ms:total"] > 0 and a["renderTimeSeconds"] > 0


def test_metrics(mode_render):
    mode, r = mode_render
    m = r.metrics
    for k in ("name", "driver", "backend"):
        assert isinstance(m["device"][k], str) and m["device"][k], f"device.{k}"
    assert isinstance(m["device"]["native_lss"], bool)
    assert m["geometry_mode"] == mode
    n_seg = _segment_count(r)
    assert m["counts"]["segments_in"] == n_seg and m["counts"]["strands_in"] == 500
    t, mem = m["timings_ms"], m["memory_bytes"]
    for k in ("blas_build", "tlas_build", "hair_primary", "path_tracing", "total"):
        assert k in t and math.isfinite(t[k]) and t[k] >= 0, f"timings_ms.{k}"
    for k in ("hair_blas", "tlas", "scratch_peak", "device_peak"):
        assert k in mem and math.isfinite(mem[k]) and mem[k] >= 0, f"memory_bytes.{k}"
    assert t["path_tracing"] > 0 and t["total"] > 0 and t["tlas_build"] > 0 and t["blas_build"] > 0
    assert t["total"] >= t["path_tracing"]
    assert len(t["path_tracing_batches"]) == len([e for e in r.events if e["event"] == "progress"])
    assert mem["tlas"] > 0 and mem["scratch_peak"] > 0 and mem["device_peak"] >= mem["hair_blas"] + mem["tlas"]
    assert m["render"] == {**m["render"], "width": W, "height": H, "spp": SPP,
                           "max_bounces": r.scene["render"]["max_bounces"]}
    if mode == "off":
        # hair is not in the BVH: no hair counted, no hair BLAS, no hair visibility pass
        assert m["counts"]["segments"] == 0 and m["counts"]["strands"] == 0
        assert mem["hair_blas"] == 0 and t["hair_primary"] == 0
        assert any("hair_primary" in s for s in m["skipped"])
    else:
        assert m["counts"]["segments"] == n_seg and m["counts"]["strands"] == 500
        assert mem["hair_blas"] > 0 and t["hair_primary"] > 0
        # only the rays outside the hair's screen rectangle may be skipped (tests/renderer/test_hair_rect.py)
        assert not any("hair" in s and not s.startswith("hair_primary rays outside") for s in m["skipped"])


def test_progress_events(mode_render):
    _, r = mode_render
    prog = [e for e in r.events if e["event"] == "progress"]
    assert r.events[-1]["event"] == "done" and Path(r.events[-1]["exr"]).name == "render.exr"
    assert prog and [e["batch"] for e in prog] == list(range(1, len(prog) + 1))
    assert all(e["batches"] == len(prog) for e in prog)
    assert prog[-1]["samples"] == SPP and all(a["samples"] < b["samples"] for a, b in zip(prog[:-1], prog[1:], strict=True))


def test_ids_depth_and_normals(mode_render):
    mode, r = mode_render
    prim, model, Z = r.ch["hair.primitive_id"], r.ch["hair.model_id"], r.ch["Z"]
    N = np.stack([r.ch["N.X"], r.ch["N.Y"], r.ch["N.Z"]], axis=-1)
    hair = prim >= 0
    assert (prim == np.round(prim)).all()
    assert ((prim == -1) | hair).all(), "hair.primitive_id is a segment id or -1"
    assert (model[hair] == 0).all() and (model[~hair] == -1).all(), "one groom: model id 0 on hair, -1 elsewhere"
    if mode == "off":
        assert not hair.any()
    else:
        assert hair.mean() > 0.05, f"{mode}: hair should cover a good part of the frame ({hair.mean():.3f})"
        assert prim[hair].max() < _segment_count(r)
        assert len(np.unique(prim[hair])) > 100
    seen = Z < BACKGROUND_Z
    assert ((Z == BACKGROUND_Z) | seen).all()
    assert (Z[seen] > 0).all() and seen[hair].all()
    # something is seen -> unit normal; nothing -> zero normal
    nl = np.linalg.norm(N, axis=-1)
    assert np.allclose(nl[seen], 1.0, atol=1e-4) and (nl[~seen] == 0).all()


def test_hair_hits_lie_on_their_segment(mode_render):
    """Geometric check of hair.primitive_id + Z: the camera ray through a hair pixel's centre, at distance Z,
    lands on the segment that primitive_id names (asset order), within its radius."""
    mode, r = mode_render
    if mode == "off":   # no hair in the BVH: no pixel may name a hair segment
        assert (r.ch["hair.primitive_id"] < 0).all()
        return
    g = r.scene["grooms"][0]
    verts = np.fromfile(r.out / "prepared" / g["vertices_file"], "<f4").reshape(-1, 4).astype(np.float64)
    segs = np.fromfile(r.out / "prepared" / g["segments_file"], "<u4").reshape(-1, 4)
    first_of = {int(s[3]): int(s[0]) for s in segs}  # asset-order segment id -> first vertex (prepared order)
    cam = r.scene["camera"]
    pos, fwd, right, up = (np.asarray(cam[k]) for k in ("position", "forward", "right", "up"))
    ys, xs = np.nonzero(r.ch["hair.primitive_id"] >= 0)
    ndc_x = 2.0 * (xs + 0.5) / W - 1.0
    ndc_y = 1.0 - 2.0 * (ys + 0.5) / H
    d = fwd + ndc_x[:, None] * right + ndc_y[:, None] * up
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    x = pos + d * r.ch["Z"][ys, xs][:, None].astype(np.float64)
    fv = np.array([first_of[int(p)] for p in r.ch["hair.primitive_id"][ys, xs]])
    a, b = verts[fv, :3], verts[fv + 1, :3]
    ra, rb = verts[fv, 3], verts[fv + 1, 3]
    ab = b - a
    s = np.clip(np.einsum("ij,ij->i", x - a, ab) / np.einsum("ij,ij->i", ab, ab), 0, 1)
    dist = np.linalg.norm(x - (a + s[:, None] * ab), axis=1)
    rad = ra + s * (rb - ra)
    # round cones: on the surface (distance to the axis ~ r; a cone's surface is at most r from the axis
    # point at the same s); DOTS: on a quad through the axis (distance <= r). Slack: float32 depth at ~4 units.
    tol = 1e-4 * rad.max() + 2e-6 * 4.5
    assert (dist <= rad * 1.0 + tol).all(), f"{mode}: {(dist > rad + tol).sum()} hair pixels off their segment"
    if mode in ("lss_emulated", "lss"):
        # the entry point is on the hull: farther from the axis than the smaller end radius less float slop
        assert (dist >= np.minimum(ra, rb) * 0.5).mean() > 0.99


def test_albedo_aovs(mode_render):
    mode, r = mode_render
    alb = np.stack([r.ch[f"albedo.{c}"] for c in "RGB"], -1)
    spec = np.stack([r.ch[f"specular_albedo.{c}"] for c in "RGB"], -1)
    rough = r.ch["roughness.Y"]
    assert ((alb >= 0) & (alb <= 1.001)).all() and ((spec >= 0) & (spec <= 1.001)).all()
    assert ((rough >= 0) & (rough <= 1.001)).all()
    mesh = (r.ch["Z"] < BACKGROUND_Z) & (r.ch["hair.primitive_id"] < 0)
    # pixels whose centre sees only the grey sphere (albedo 0.18) and nothing else at all: exactly its albedo
    # where every sample's first hit is the sphere (alpha 1 and away from hair)
    if mesh.any():
        inner = mesh & (r.ch["A"] == 1)
        assert np.abs(alb[inner] - 0.18).max(axis=-1).min() < 1e-3


# ---------------------------------------------------------------------------------------------- cross-mode
@pytest.fixture(scope="module")
def renders(render_cache):
    return {
        "off": render_cache("off", geometry={"mode": "off"}),
        "dots": render_cache("dots", geometry={"mode": "dots"}),
        "dots_b": render_cache("dots_b", geometry={"mode": "dots"}, render__seed=2),
        "lss_emulated": render_cache("lss_emulated", geometry={"mode": "lss_emulated"}),
        "lss_emulated_b": render_cache("lss_emulated_b", geometry={"mode": "lss_emulated"}, render__seed=2),
    }


def _blocks(img: np.ndarray) -> np.ndarray:
    return img.reshape(H // BLOCK, BLOCK, W // BLOCK, BLOCK).mean(axis=(1, 3))


def _block_sigma(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Standard deviation of ONE render's 8x8 block mean, from two renders of the same mode with different
    seeds: pixels are independent, so var(block mean) = sum_p var_p / n^2 with var_p ~ (a_p - b_p)^2 / 2."""
    d2 = (a - b) ** 2 / 2.0
    return np.sqrt(d2.reshape(H // BLOCK, BLOCK, W // BLOCK, BLOCK).sum(axis=(1, 3))) / BLOCK**2


def test_dots_and_lss_emulated_agree_within_noise(renders):
    """DOTS (two crossed quads per segment) and emulated LSS (round cones) describe the same fibres.

    Tolerance per 8x8 block: 5 sigma of the difference of two independent renders (sigma from two seeds of
    each mode, see _block_sigma) plus a systematic allowance of 20% of the hair's own contribution
    |lss - off| in that block. The allowance is DOTS' smaller footprint: two orthogonal quads of half-width r
    project to a width 2 r max(|cos|, |sin|) of the view angle, between 71% and 100% (on average 90%) of a round
    cone's 2 r, and they have no end caps, so DOTS covers ~10% less where hair is sparse (and the same where it
    is dense), with the shading and shadowing it causes scaled alike."""
    lss, lss_b, dots, dots_b, off = (renders[k].lum for k in ("lss_emulated", "lss_emulated_b", "dots", "dots_b",
                                                             "off"))
    sigma = np.sqrt(_block_sigma(lss, lss_b) ** 2 + _block_sigma(dots, dots_b) ** 2)
    hair_part = np.abs(_blocks(lss) - _blocks(off))
    diff = np.abs(_blocks(dots) - _blocks(lss))
    tol = 5.0 * sigma + 0.2 * hair_part + 1e-3
    assert (diff <= tol).all(), (f"DOTS vs emulated LSS differ beyond noise in {(diff > tol).sum()} of "
                                 f"{diff.size} blocks; worst diff/tol {np.max(diff / tol):.2f}")
    # whole image
    sig_img = math.sqrt(float((sigma**2).sum())) / sigma.size
    d_img = abs(float(dots.mean() - lss.mean()))
    assert d_img <= 5.0 * sig_img + 0.2 * abs(float(lss.mean() - off.mean())) + 1e-3
    # and the systematic part has the expected sign/size: DOTS is not MORE hair than round cones
    cov_dots = (renders["dots"].ch["hair.primitive_id"] >= 0).mean()
    cov_lss = (renders["lss_emulated"].ch["hair.primitive_id"] >= 0).mean()
    assert 0.7 * cov_lss <= cov_dots <= 1.02 * cov_lss


def test_dots_coverage_is_inside_the_round_cones(renders):
    """DOTS quads lie inside the round-cone hull of their segment (every quad point is a convex combination
    of points of the two end spheres), so, for the same camera rays: every pixel centre that sees DOTS hair
    sees round-cone hair no farther away, and (same seed -> same jittered samples) the per-pixel coverage A
    of DOTS never exceeds that of emulated LSS. Deterministic: no noise allowance, only float slop."""
    dots, lss = renders["dots"], renders["lss_emulated"]
    hd, hl = dots.ch["hair.primitive_id"] >= 0, lss.ch["hair.primitive_id"] >= 0
    assert (hd & ~hl).sum() <= 2, f"{(hd & ~hl).sum()} pixels see DOTS hair but no round-cone hair"
    both = hd & hl
    zd, zl = dots.ch["Z"][both], lss.ch["Z"][both]
    assert (zl <= zd * (1 + 1e-5)).mean() > 0.995, "round-cone entry must not be behind the DOTS hit"
    assert (dots.ch["A"] <= lss.ch["A"] + 1e-3).mean() > 0.995
    # coverage ratio at pixel centres: DOTS' projected width is 71%..100% of the cone's (mean 90%)
    ratio = hd.sum() / hl.sum()
    assert 0.75 <= ratio <= 1.0, ratio


def test_off_differs_clearly_from_hair_modes(renders):
    off, lss, dots, lss_b = (renders[k].lum for k in ("off", "lss_emulated", "dots", "lss_emulated_b"))
    sigma_diff = _block_sigma(lss, lss_b) * math.sqrt(2)  # of a difference of two renders
    for name, img in (("lss_emulated", lss), ("dots", dots)):
        diff = np.abs(_blocks(img) - _blocks(off))
        # hair is visible: many blocks differ from the hairless render by far more than the noise (on lavapipe
        # ~20 of the 64 blocks differ by 10-30 sigma)
        strong = (diff > 8 * sigma_diff) & (diff > 0.01)
        assert strong.sum() >= 10, f"{name} looks like 'off' ({strong.sum()} blocks differ)"
        sig_img = math.sqrt(float((sigma_diff**2).sum())) / sigma_diff.size
        assert abs(float(img.mean() - off.mean())) > 10 * sig_img
    # no hair: pixels where no sample hit anything (alpha 0) are exactly the uniform environment (0.5)
    r = renders["off"]
    bg = r.ch["A"] == 0
    assert bg.mean() > 0.2 and np.allclose(r.beauty[bg], 0.5, atol=1e-3)
    assert (r.ch["Z"][bg] == BACKGROUND_Z).all()


# ---------------------------------------------------------------------------------------------- scene variants
@pytest.fixture(scope="module")
def hair_only(render_cache):
    return {m: render_cache(f"hair_only_{m}", geometry={"mode": m}, scene__meshes=[])
            for m in ("dots", "lss_emulated")}


def test_hair_only_scene(hair_only):
    for mode, r in hair_only.items():
        m = r.metrics
        assert m["counts"]["meshes"] == 0 and m["memory_bytes"]["mesh_blas"] == 0
        assert any("opaque_primary" in s for s in m["skipped"]), m["skipped"]
        assert m["timings_ms"]["opaque_primary"] == 0 and m["timings_ms"]["hair_primary"] > 0
        for name, v in r.ch.items():
            assert np.isfinite(v).all(), f"{mode}: {name} not finite in the hair-only scene"
        A = r.ch["A"]
        hair = r.ch["hair.primitive_id"] >= 0
        seen = r.ch["Z"] < BACKGROUND_Z
        assert (seen == hair).all(), "without meshes everything that is seen is hair"
        # alpha is the sample coverage of the hair: ~ the fraction of pixel centres that see hair (both
        # estimate the projected hair area; 64x64 centres vs 64x64x16 jittered samples -> ~5% noise)
        assert 0.05 < A.mean() < 0.6
        assert abs(A.mean() - hair.mean()) <= 0.15 * hair.mean(), (A.mean(), hair.mean())
        assert (A[hair] > 0).mean() > 0.95
        # where no sample hit anything, the pixel is exactly the environment
        empty = A == 0
        assert empty.mean() > 0.2 and np.allclose(r.beauty[empty], 0.5, atol=1e-3)
        assert (r.ch["hair.model_id"][hair] == 0).all() and (r.ch["hair.model_id"][~hair] == -1).all()
    a_dots, a_lss = hair_only["dots"].ch["A"], hair_only["lss_emulated"].ch["A"]
    assert (a_dots <= a_lss + 1e-3).mean() > 0.995
    assert 0.75 * a_lss.mean() <= a_dots.mean() <= a_lss.mean() + 1e-3


def test_only_z_aov(render_cache, renders):
    r = render_cache("z_only", geometry={"mode": "lss_emulated"}, render__aovs=["Z"])
    assert sorted(r.ch) == sorted(["R", "G", "B", "A", "Z"])
    assert r.metrics["render"]["aovs"] == ["Z"]
    assert any("AOV" in s for s in r.metrics["skipped"])
    full = renders["lss_emulated"]
    # same scene and seed: depth is identical and so is the beauty (AOVs do not touch the random sequence)
    assert np.array_equal(r.ch["Z"], full.ch["Z"])
    assert np.allclose(r.beauty, full.beauty, atol=1e-3) and np.allclose(r.ch["A"], full.ch["A"], atol=1e-3)


def test_no_aovs_skips_visibility_passes(render_cache, renders):
    """Model only what the picture needs: without N/Z/id AOVs neither visibility pass runs and neither its buffer
    nor the first-hit accumulation is allocated; the beauty is the same picture."""
    r = render_cache("no_aovs", geometry={"mode": "lss_emulated"}, render__aovs=[])
    assert sorted(r.ch) == ["A", "B", "G", "R"]
    m = r.metrics
    assert m["timings_ms"]["hair_primary"] == 0 and m["timings_ms"]["opaque_primary"] == 0
    assert any("visibility passes" in s for s in m["skipped"])
    npix = m["render"]["width"] * m["render"]["height"]
    saved = {s["what"]: s["bytes"] for s in m["savings"]}
    # Visibility 32 B and AovAccum 48 B per pixel (albedo + roughness, specular + count, the averaged normal)
    assert saved == {"visibility buffer": 32 * npix, "first-hit AOV accumulation buffer": 48 * npix}
    full = renders["lss_emulated"]
    assert np.allclose(r.beauty, full.beauty, atol=1e-3)


@pytest.fixture(scope="module")
def bounce_renders(render_cache):
    small = {"width": 48, "height": 48, "spp": 8, "max_opaque_bounces": 1}
    return {b: render_cache(f"bounces_{b}", geometry={"mode": "lss_emulated"}, render={**small, "max_bounces": b})
            for b in (0, 4)}


def test_more_bounces_never_darker(bounce_renders):
    """With the same seed the first vertex (camera jitter, light sample, BSDF sample) uses the same random
    numbers for 0 and 4 bounces, and later bounces only ADD non-negative contributions: per pixel, beauty with
    4 bounces >= beauty with 0 bounces, up to half-float rounding (the EXR beauty is half: 2^-11 relative)."""
    b0, b4 = bounce_renders[0], bounce_renders[4]
    for r in (b0, b4):
        assert all(np.isfinite(v).all() for v in r.ch.values())
    assert b0.attrs["hairlook:max_bounces"] == 0 and b4.attrs["hairlook:max_bounces"] == 4
    x0, x4 = b0.beauty, b4.beauty
    assert (x4 >= x0 * (1 - 2e-3) - 1e-4).all(), f"worst (b4 - b0) = {np.min(x4 - x0):.4g}"
    # and the extra bounces matter for hair (multiple scattering is what makes hair look like hair)
    hair = b4.ch["hair.primitive_id"] >= 0
    assert hair.sum() > 50 and x4[hair].mean() > 1.05 * x0[hair].mean()
    assert np.array_equal(b0.ch["hair.primitive_id"], b4.ch["hair.primitive_id"])


def test_zero_bounces_still_direct_light(render_cache):
    """max_bounces 0: no path continues past the first hair hit, but next-event estimation to the light at
    that hit still happens. With a black environment and no opaque bounces, all light is direct."""
    r = render_cache("direct_only", geometry={"mode": "lss_emulated"}, scene__meshes=[],
                     scene__environment={"type": "uniform", "radiance": [0.0, 0.0, 0.0]},
                     render={"width": 48, "height": 48, "spp": 8, "max_bounces": 0, "max_opaque_bounces": 0})
    lum, A = r.lum, r.ch["A"]
    assert np.isfinite(lum).all()
    assert (lum[A == 0] == 0).all(), "no hit and a black environment: black"
    covered = A >= 0.5
    assert covered.sum() > 20
    # ~0.013 on lavapipe for this dark (melanin 0.4) hair under irradiance 3; require clearly non-black
    assert lum[covered].mean() > 0.003, "directly lit hair must not be black with max_bounces 0"
    assert (lum[covered] > 0).mean() > 0.9


def test_auto_resolves_and_lss_fails_clearly(tmp_path, has_native_lss):
    job = write_job_file(tmp_path, "auto.json", geometry={"mode": "auto"},
                         render={"width": 16, "height": 16, "spp": 1})
    res = render_job(job, tmp_path / "auto")
    expect = "lss" if has_native_lss else "lss_emulated"
    assert res["metrics"]["geometry_mode"] == expect and res["metrics"]["requested_geometry_mode"] == "auto"
    if has_native_lss:
        pytest.skip("a device with native LSS is present: 'lss' is rendered by the mode fixture instead")
    job = write_job_file(tmp_path, "lss.json", geometry={"mode": "lss"}, render={"width": 16, "height": 16, "spp": 1})
    proc = run_hairpt("render", prepare_scene(job, tmp_path / "lss"), "--out", tmp_path / "lss")
    assert proc.returncode == 4 and "Traceback" not in proc.stderr, (proc.returncode, proc.stderr)
    assert not (tmp_path / "lss" / "render.exr").exists()
    err = json.loads(proc.stdout.strip().splitlines()[-1])
    assert err["event"] == "error" and err["kind"] == "no_device", err
    assert "geometry.mode" in err["message"] and "'lss'" in err["message"]
    assert "lss_emulated" in err["message"] or "auto" in err["message"], "the message says what to use instead"
    assert proc.stderr.strip() == f"hairpt: error: {err['message']}", "one line on stderr"


@pytest.fixture(scope="module")
def roulette_renders(tmp_root):
    """A dense blond groom (3 000 strands, melanin 0.1), 8 bounces, the sun alone (black sky): much of the light
    is multiple scattering, the part the roulette reweights. Measured on lavapipe: a shader that ends paths
    but forgets the 1/q weight renders 21 % darker, about 10 sigma of this test; the correct one within 0.1 %."""
    small = {"width": 48, "height": 48, "spp": 32, "max_bounces": 8, "max_opaque_bounces": 8}
    groom = {"source": "builtin:wavy?strands=3000&segments=10&seed=3",
             "material": {"model": "far_field", "melanin": 0.1}}
    out = {}
    for rr in (None, 1):
        for seed in (1, 2):
            job = _job(scene__grooms=[groom], render={**small, "seed": seed},
                       scene__environment={"type": "uniform", "radiance": [0.0, 0.0, 0.0]})
            job["render"]["roulette_start"] = rr  # None (JSON null) = off; build_job would drop a None
            out[(rr, seed)] = _render(tmp_root, f"roulette_{rr}_{seed}", job)
    return out


def test_russian_roulette_is_unbiased(roulette_renders):
    """Russian roulette (render.roulette_start) only reweights and ends paths: the expected image is the same.
    Whole image and 8x8 blocks: |mean with roulette - mean without| <= 5 sigma, sigma from the two seeds of
    each setting (_block_sigma, 48x48 -> 36 blocks). It must also be active: same seed, different pixels."""
    on, on_b = roulette_renders[(1, 1)].lum, roulette_renders[(1, 2)].lum
    off, off_b = roulette_renders[(None, 1)].lum, roulette_renders[(None, 2)].lum
    for r in roulette_renders.values():
        assert all(np.isfinite(v).all() for v in r.ch.values())
    assert not np.array_equal(on, off), "roulette_start 1 rendered the same pixels as roulette off"
    d2 = lambda a, b: ((a - b) ** 2 / 2.0)  # noqa: E731  per-pixel variance estimate from two seeds
    sig_img = math.sqrt(float((d2(on, on_b) + d2(off, off_b)).sum())) / on.size
    assert abs(float(on.mean() - off.mean())) <= 5.0 * sig_img + 1e-4, (on.mean(), off.mean(), sig_img)
    k, n = 8, on.shape[0] // 8

    def blocks(a):
        return a.reshape(n, k, n, k).mean(axis=(1, 3))

    def bsig(a, b):
        return np.sqrt(d2(a, b).reshape(n, k, n, k).sum(axis=(1, 3))) / k**2

    sigma = np.sqrt(bsig(on, on_b) ** 2 + bsig(off, off_b) ** 2)
    diff = np.abs(blocks(on) - blocks(off))
    assert (diff <= 5.0 * sigma + 1e-3).all(), f"worst block diff/sigma {np.max(diff / (sigma + 1e-9)):.2f}"
