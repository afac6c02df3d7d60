"""Lookdev controls (per-strand melanin / roughness jitter, tip melanin, tint, coat) and wedges.

Probe tests run shaders/hair_material.glsl's hair_params_at through hairpt probe-bsdf and compare it with the
Python mirror (hairlook.lookdev); render tests use small scenes (<= 96 x 96, few spp) on the real device."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from hairlook.prepare import lookdev
from hairlook.prepare.materials import material_record
from hairlook.schema.job import HairMaterial, JobError, validate_job
from hairlook.tools import bsdf_probe as hb
from support import REPO_ROOT, build_job, read_exr, render_job

ARTIFACTS = REPO_ROOT / "tests" / "artifacts"
SEGMENTS = 8
# Few thick strands of constant radius (about 2 pixels wide at 64 x 64): a pixel's samples and its centre ray
# (hair.primitive_id) see the same strand, so pixel statistics can be grouped by strand and segment.
GROOM = f"builtin:straight?strands=60&segments={SEGMENTS}&seed=5&radius=0.035&tip_radius_scale=1"


def _d(beta_n: float) -> float:
    b = beta_n
    return 5.969 - 0.215 * b + 2.532 * b**2 - 10.73 * b**3 + 5.574 * b**4 + 0.245 * b**5


# ---------------------------------------------------------------------------------------------------- schema
@pytest.mark.parametrize("field,value,rng", [
    ("melanin_randomize", 1.5, "[0.0, 1.0]"), ("melanin_randomize", -0.1, "[0.0, 1.0]"),
    ("roughness_randomize", 2.0, "[0.0, 1.0]"), ("tip_melanin", 1.0, "[0.0, 1.0)"),
    ("coat", 1.01, "[0.0, 1.0]"), ("coat", -1, "[0.0, 1.0]"),
])
def test_validation_names_the_field(field, value, rng):
    with pytest.raises(JobError) as ei:
        validate_job({"scene": {"grooms": [{"material": {field: value}}]}})
    msg = str(ei.value)
    assert f"scene.grooms.0.material.{field}" in msg and rng in msg and str(value) in msg, msg


def test_validation_tint():
    with pytest.raises(JobError) as ei:
        validate_job({"scene": {"grooms": [{}, {"material": {"tint": [1.0, 1.2, 0.5]}}]}})
    assert "scene.grooms.1.material.tint.1" in str(ei.value)
    with pytest.raises(JobError) as ei:
        validate_job({"scene": {"grooms": [{"material": {"tint": [1.0, 0.5]}}]}})
    assert "scene.grooms.0.material.tint" in str(ei.value)
    with pytest.raises(JobError) as ei:
        validate_job({"scene": {"grooms": [{"material": {"coat_strength": 0.5}}]}})
    assert "unknown field 'coat_strength'" in str(ei.value)


# Melanin -> sigma_a, the normalised convention (Cycles / RTXCR): pigment amount m' = -ln(1 - m),
# sigma_a = m' (1 - redness) EU + m' redness PHEO. Values below are worked out by hand from these constants.
EU = np.array([0.506, 0.841, 1.653])
PHEO = np.array([0.343, 0.733, 1.924])
# m = 0.5, redness 0: m' = ln 2 = 0.693147...
SIGMA_A_M05 = [0.350732473, 0.582936779, 1.14577229]
# m = 0.3, redness 0.4: m' = -ln 0.7 = 0.356675..., eu = 0.214005..., pheo = 0.142670...
SIGMA_A_M03_R04 = [0.157222315, 0.28455527, 0.628247246]
# tint (1, 0.5, 0.25) at beta_n = 0.4: D(0.4) = 5.7466032, sigma_a = (ln c / D)^2 (Chiang 2016, eq. 9)
TINT_SA_04 = [0.0, 0.0145488445, 0.0581953779]


def _sigma_a(rec) -> np.ndarray:
    return np.asarray(rec["sigma_a"], np.float64)


def test_defaults_leave_the_record_unchanged():
    r = material_record(HairMaterial())
    assert r["sigma_a"] == pytest.approx(SIGMA_A_M05, rel=1e-8)       # melanin 0.5, redness 0, nothing added
    assert r["tint_sigma_a"] == [0.0, 0.0, 0.0] and r["coat"] == 0.0
    assert not r["vary_melanin"] and r["melanin_randomize"] == 0.0 and r["roughness_randomize"] == 0.0
    g = hb.material_gpu(HairMaterial())
    assert g["model"][1] == 0 and np.all(g["lookdev"] == 0) and np.all(g["tint_sigma_a"] == 0)


def test_melanin_sigma_a_published_values():
    """The record's sigma_a for a melanin material against values computed by hand from the convention
    (the formula is written out here, independently of hairlook.prepare.materials)."""
    for mel, red, want in [(0.5, 0.0, SIGMA_A_M05), (0.3, 0.4, SIGMA_A_M03_R04)]:
        got = material_record(HairMaterial(melanin=mel, melanin_redness=red))["sigma_a"]
        assert got == pytest.approx(want, rel=1e-8)
        amount = -math.log(1.0 - mel)
        np.testing.assert_allclose(got, amount * ((1 - red) * EU + red * PHEO), rtol=1e-12)
    assert material_record(HairMaterial(melanin=0.0))["sigma_a"] == [0.0, 0.0, 0.0]


def test_melanin_sigma_a_properties():
    """More melanin absorbs strictly more in every channel; redness (pheomelanin) lowers the red channel's
    absorption relative to blue; a white tint adds exactly nothing."""
    levels = [0.0, 0.05, 0.2, 0.4, 0.6, 0.8, 0.95, 0.999]
    for red in (0.0, 0.3, 0.7, 1.0):
        sa = np.array([_sigma_a(material_record(HairMaterial(melanin=m, melanin_redness=red))) for m in levels])
        assert np.all(np.diff(sa, axis=0) > 0), (red, sa)
        assert np.all(sa[1:, 0] < sa[1:, 1]) and np.all(sa[1:, 1] < sa[1:, 2])   # absorbs blue most
    for m in (0.2, 0.5, 0.9):
        sa = np.array([_sigma_a(material_record(HairMaterial(melanin=m, melanin_redness=r)))
                       for r in (0.0, 0.25, 0.5, 0.75, 1.0)])
        assert np.all(np.diff(sa[:, 0] / sa[:, 2]) < 0), (m, sa)
        assert np.all(np.diff(sa[:, 0]) < 0) and np.all(np.diff(sa[:, 2]) > 0)
    for kw in ({"melanin": 0.37, "melanin_redness": 0.6}, {"absorption": (0.1, 0.2, 0.3)},
               {"color": (0.6, 0.4, 0.2)}):
        plain = material_record(HairMaterial(**kw))
        white = material_record(HairMaterial(tint=(1.0, 1.0, 1.0), **kw))
        assert white["tint_sigma_a"] == [0.0, 0.0, 0.0] and white["sigma_a"] == plain["sigma_a"]
    assert material_record(HairMaterial(absorption=(0.1, 0.2, 0.3)))["sigma_a"] == [0.1, 0.2, 0.3]


def test_record_lookdev_fields():
    r = material_record(HairMaterial(melanin=0.3, melanin_redness=0.4, tip_melanin=0.8, melanin_randomize=0.5,
                                     roughness_randomize=0.25, tint=(1.0, 0.5, 0.25), coat=0.7,
                                     azimuthal_roughness=0.4))
    assert r["vary_melanin"] and r["melanin"] == [0.3, 0.8, 0.4]
    assert r["tint_sigma_a"] == pytest.approx(TINT_SA_04, rel=1e-7) and r["tint_sigma_a"][0] == 0.0
    # the colour fit inverted: a fibre of that sigma_a has multiple-scattering colour exp(-sqrt(sigma_a) D)
    np.testing.assert_allclose(np.exp(-np.sqrt(r["tint_sigma_a"]) * _d(0.4)), [1.0, 0.5, 0.25], rtol=1e-12)
    assert r["sigma_a"] == pytest.approx(np.add(SIGMA_A_M03_R04, TINT_SA_04), rel=1e-7)
    assert r["coat"] == 0.7 and r["roughness_randomize"] == 0.25
    # absorption / color replace melanin: no melanin variation, the tint still adds its absorption
    a = material_record(HairMaterial(absorption=(0.1, 0.2, 0.3), tip_melanin=0.9, melanin_randomize=0.5,
                                     tint=(0.5, 1.0, 1.0)))
    assert not a["vary_melanin"] and a["melanin_randomize"] == 0.0
    # tint (0.5, 1, 1) at beta_n = 0.3 (default): (ln 0.5 / D(0.3))^2, D(0.3) = 5.88841475
    assert a["sigma_a"] == pytest.approx([0.1 + 0.0138565189, 0.2, 0.3], rel=1e-7)
    # a tint of 0 is clamped (finite absorption)
    z = material_record(HairMaterial(tint=(0.0, 1.0, 1.0)))
    assert math.isfinite(z["tint_sigma_a"][0]) and z["tint_sigma_a"][0] > 1.0


def test_strand_random_mirror_is_uniform_and_seeded():
    s = np.arange(20000)
    x = lookdev.strand_random(s, 0, 0)
    assert np.all((x >= 0) & (x < 1)) and abs(x.mean() - 0.5) < 0.01 and abs(x.var() - 1 / 12) < 0.003
    hist = np.histogram(x, bins=10, range=(0, 1))[0]
    assert hist.min() > 1800
    assert abs(np.corrcoef(x, lookdev.strand_random(s, 0, 1))[0, 1]) < 0.03      # channels independent
    assert abs(np.corrcoef(x, lookdev.strand_random(s, 1, 0))[0, 1]) < 0.03      # grooms independent
    assert abs(np.corrcoef(x[:-1], x[1:])[0, 1]) < 0.03                           # neighbours independent
    np.testing.assert_array_equal(x, lookdev.strand_random(s, 0, 0))


# ---------------------------------------------------------------------------------------------------- probe


def _params_queries(strands, vs, groom: int, material_index: int = 0) -> np.ndarray:
    n = len(strands)
    wo = np.tile([0.3, 0.5, math.sqrt(1 - 0.34)], (n, 1))
    q = hb.BsdfProbe.eval_queries(wo, -wo, np.zeros(n), material_index)
    q["wi"][:, 3] = vs
    q["mode"][:, 2] = groom + 1
    q["mode"][:, 3] = strands
    return q


@pytest.mark.gpu
def test_probe_params_at_matches_python_mirror(probe):
    """hair_params_at (GLSL) = hairlook.lookdev.strand_params: the albedo the probe reports,
    exp(-sqrt(sigma_a) D(beta_n)), depends on the per-strand sigma_a and beta_n."""
    mats = [HairMaterial(melanin=0.3, melanin_redness=0.3, tip_melanin=0.85, melanin_randomize=0.6,
                         roughness_randomize=0.5, tint=(1.0, 0.7, 0.5)),
            HairMaterial(melanin=0.6, melanin_randomize=0.0, roughness_randomize=0.0),
            HairMaterial(absorption=(0.2, 0.3, 0.5), melanin_randomize=0.8, tip_melanin=0.9,
                         roughness_randomize=0.4)]
    recs = [material_record(m) for m in mats]
    rng = np.random.Generator(np.random.PCG64(11))
    n = 512
    strands = rng.integers(0, 100000, n)
    vs = rng.random(n)
    qs = [_params_queries(strands, vs, groom, k) for k in range(len(mats)) for groom in (0, 3)]
    r = probe.run(np.concatenate(qs), [hb.material_gpu(m) for m in mats])
    pos = 0
    alb = {}
    for k, rec in enumerate(recs):
        for groom in (0, 3):
            got = r["albedo"][pos:pos + n, :3].astype(np.float64)
            pos += n
            sp = lookdev.strand_params(rec, strands, groom, vs)
            want = np.exp(-np.sqrt(sp.sigma_a) * np.array([_d(b) for b in sp.beta_n])[:, None])
            np.testing.assert_allclose(got, want, rtol=2e-4, atol=1e-6, err_msg=f"material {k}, groom {groom}")
            alb[k, groom] = got
    assert np.std(alb[0, 0][:, 0]) > 0.02                      # varies per strand and along it
    assert np.ptp(alb[1, 0], axis=0).max() == 0.0               # no randomize, no tip: one value for all
    assert not np.allclose(alb[0, 0], alb[0, 3])                # grooms get different jitter
    # absorption material: sigma_a is fixed, only beta_n varies
    sp = lookdev.strand_params(recs[2], strands, 0, vs)
    assert np.all(sp.sigma_a == recs[2]["sigma_a"]) and np.ptp(sp.beta_n) > 0.1


@pytest.mark.gpu
def test_probe_tip_gradient_and_darkening(probe):
    m = HairMaterial(melanin=0.1, tip_melanin=0.9, melanin_redness=0.2)
    vs = np.linspace(0, 1, 11)
    r = probe.run(_params_queries(np.full(11, 7), vs, 0), m)
    a = r["albedo"][:, :3].astype(np.float64)
    assert np.all(np.diff(a, axis=0) < 0), a                     # darker towards the tip in every channel
    plain = probe.run(_params_queries(np.full(2, 7), [0.0, 1.0], 0), HairMaterial(melanin=0.1, melanin_redness=0.2))
    np.testing.assert_allclose(a[0], plain["albedo"][0, :3], rtol=1e-5)   # root = the root melanin


# ---------------------------------------------------------------------------------------------------- renders
def _lookdev_job(material: dict, **render) -> dict:
    job = build_job(scene={"grooms": [{"source": GROOM,
                                       "material": {"model": "far_field", **material}}],
                           "meshes": []},
                    render={"width": 64, "height": 64, "spp": 4, "max_bounces": 2, "seed": 1, **render})
    job["scene"]["grooms"][0]["material"] = {"model": "far_field", **material}
    return job


def _render(tmp_path: Path, name: str, job: dict) -> dict:
    d = tmp_path / name
    d.mkdir(parents=True, exist_ok=True)
    p = d / "job.json"
    p.write_text(json.dumps(job))
    res = render_job(p, d / "out")
    ch, _ = read_exr(res["exr"])
    return ch


def _lum(ch: dict, prefix: str = "") -> np.ndarray:
    return 0.2126 * ch[prefix + "R"] + 0.7152 * ch[prefix + "G"] + 0.0722 * ch[prefix + "B"]


@pytest.mark.gpu
def test_render_reproducible_and_strands_vary(tmp_path):
    """Same job -> identical EXR channels; per-strand albedo variance > 0 with randomize, = 0 without.

    The albedo AOV is a coverage-weighted average over the samples' first hits, so the strand statistics use
    1 spp renders and the pixels whose one sample saw hair (A = 1): their albedo is one hit's value exactly."""
    mat = {"melanin": 0.4, "melanin_randomize": 0.7, "roughness_randomize": 0.5}
    a = _render(tmp_path, "a", _lookdev_job(mat))
    b = _render(tmp_path, "b", _lookdev_job(mat))
    assert set(a) == set(b)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    rand = _render(tmp_path, "rand1", _lookdev_job(mat, spp=1))
    flat = _render(tmp_path, "flat1", _lookdev_job({"melanin": 0.4}, spp=1))

    def strand_variance(ch):
        pid = ch["hair.primitive_id"]
        hit = (pid >= 0) & (ch["A"] == 1.0)
        assert hit.sum() > 100
        strand = (pid[hit] // SEGMENTS).astype(np.int64)
        alb = _lum(ch, "albedo.")[hit].astype(np.float64)
        ids, inv = np.unique(strand, return_inverse=True)
        means = np.bincount(inv, alb) / np.bincount(inv)
        return float(np.var(means)), len(ids)

    var_rand, n_rand = strand_variance(rand)
    var_flat, _ = strand_variance(flat)
    assert n_rand > 40
    assert var_rand > 1e-4, var_rand
    assert var_flat == 0.0, var_flat


@pytest.mark.gpu
def test_render_higher_melanin_is_darker(tmp_path):
    means = []
    for m in (0.1, 0.4, 0.8):
        ch = _render(tmp_path, f"m{m}", _lookdev_job({"melanin": m}))
        hit = ch["hair.primitive_id"] >= 0
        means.append(float(_lum(ch)[hit].mean()))
    assert means[0] > means[1] > means[2], means


@pytest.mark.gpu
def test_render_tip_melanin_gradient(tmp_path):
    """tip_melanin > melanin: albedo falls from root to tip, and the beauty relative to a uniform-melanin render
    (same seed, same geometry) is lower near the tip than near the root."""
    grad = _render(tmp_path, "grad", _lookdev_job({"melanin": 0.1, "tip_melanin": 0.7}))
    flat = _render(tmp_path, "flat", _lookdev_job({"melanin": 0.1}))
    pid = grad["hair.primitive_id"]
    np.testing.assert_array_equal(pid, flat["hair.primitive_id"])
    hit = (pid >= 0) & (grad["A"] == 1.0)                       # fully covered (the AOV is coverage-weighted)
    k = (pid[hit].astype(np.int64) % SEGMENTS)
    assert np.all(np.bincount(k, minlength=SEGMENTS) >= 5)
    alb = _lum(grad, "albedo.")[hit]
    per_k = np.array([alb[k == i].mean() for i in range(SEGMENTS)])
    assert np.all(np.diff(per_k) < 0), per_k
    ratio = _lum(grad)[hit] / np.maximum(_lum(flat)[hit], 1e-6)
    root, tip = np.median(ratio[k <= 1]), np.median(ratio[k >= SEGMENTS - 2])
    assert root > 0.6 and tip < 0.5 * root, (root, tip)


# ---------------------------------------------------------------------------------------------------- artifacts
ARTIFACT_JOB = {
    "scene": {
        "grooms": [{"source": "builtin:wavy?strands=3000&segments=12&seed=3",
                    "material": {"model": "far_field", "melanin": 0.25, "melanin_redness": 0.3,
                                 "melanin_randomize": 0.3, "roughness_randomize": 0.2}}],
        "meshes": [{"source": "builtin:sphere", "radius": 1.0, "albedo": [0.18, 0.18, 0.18]}],
        "camera": {"position": [0.0, -4.5, 0.6], "look_at": [0.0, 0.0, 0.2]},
        "lights": [{"type": "directional", "direction_to_light": [1.0, -1.0, 2.0], "irradiance": 3.0}],
        "environment": {"type": "uniform", "radiance": [0.3, 0.3, 0.3]},
    },
    "geometry": {"mode": "lss_emulated"},
    "render": {"width": 128, "height": 128, "spp": 16, "max_bounces": 6, "max_opaque_bounces": 1, "seed": 1},
}


@pytest.mark.slow
@pytest.mark.gpu
def test_artifacts_models_side_by_side_and_bounce_series():
    """tests/artifacts/lookdev/: models.png (chiang | far_field, same groom), bounces/contact_sheet.png
    (both models x max_bounces 0, 1, 2, 4, 8, 16) and lookdev/contact_sheet.png (randomize x tip melanin)."""
    from hairlook.tools.wedge import run_wedge

    root = ARTIFACTS / "lookdev"
    if root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True)
    job = root / "groom_job.json"
    job.write_text(json.dumps(ARTIFACT_JOB, indent=1))

    models = run_wedge(job, ["render.spp=64", "material.model=chiang,far_field"], root / "models", quiet=True)
    shutil.copy(models["contact_sheet"], root / "models.png")
    lum = [float(_lum(read_exr(Path(r["exr"]))[0]).mean()) for r in models["renders"]]
    assert abs(lum[0] / lum[1] - 1.0) < 0.15, lum     # the two models agree on average brightness

    bounces = run_wedge(job, ["material.model=chiang,far_field", "render.max_bounces=0,1,2,4,8,16"],
                        root / "bounces", quiet=True)
    assert bounces["grid"] == {"rows": 2, "cols": 6}
    for row in range(2):
        lums = [float(_lum(read_exr(Path(r["exr"]))[0]).mean()) for r in bounces["renders"][6 * row:6 * row + 6]]
        assert all(b > a for a, b in zip(lums[:4], lums[1:5], strict=True)), lums   # multiple scattering adds
        assert lums[5] >= 0.97 * lums[4]

    look = run_wedge(job, ["material.coat=0,0.8", "material.melanin_randomize=0,0.8",
                           "material.tip_melanin=null,0.85"], root / "lookdev", quiet=True)
    assert look["grid"] == {"rows": 4, "cols": 2}
    (root / "README.txt").write_text(
        "models.png: same groom, chiang vs far_field (64 spp, max_bounces 6)\n"
        "bounces/contact_sheet.png: rows chiang / far_field, columns max_bounces 0, 1, 2, 4, 8, 16\n"
        "lookdev/contact_sheet.png: coat x melanin_randomize rows, tip_melanin columns\n")
