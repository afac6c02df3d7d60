"""Physics of the shipped hair BSDF (shaders/bsdf_hair.glsl) through the compute probe (hairpt probe-bsdf).

Every number here comes from the GLSL code hair.rchit runs, evaluated on the Vulkan device (lavapipe in CI).
All sample sequences are deterministic (numpy PCG64 with fixed seeds)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.stats import chi2 as chi2_dist

from hairlook.prepare.materials import sigma_a_from_color, sigma_a_from_melanin
from hairlook.tools import bsdf_probe as hb

pytestmark = pytest.mark.gpu

MODELS = ("chiang", "far_field")
BETAS = hb.FURNACE_BETAS




@pytest.fixture(scope="module")
def furnace(probe):
    """Furnace tables per model, computed once for the module (both tilts, the full beta grid)."""
    cache: dict[str, dict] = {}

    def get(model: str) -> dict:
        if model not in cache:
            cache[model] = hb.furnace_table(model, probe=probe, tilts_deg=(0.0, 2.0), seed=7)
        return cache[model]

    return get


def rng_for(*key: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(list(key)))


def mat(model: str, sigma=(0.0, 0.0, 0.0), bm=0.3, bn=0.3, tilt_deg=0.0, eta=1.55, coat=0.0) -> np.ndarray:
    return hb.material_gpu_raw(sigma, bm, bn, math.radians(tilt_deg), eta, (1, 1, 1), model, coat=coat)


# ---------------------------------------------------------------------------------------------------- plumbing
def test01_material_conversion_is_prepare_code():
    m = hb.material_gpu({"model": "far_field", "melanin": 0.6, "melanin_redness": 0.3,
                         "longitudinal_roughness": 0.25, "azimuthal_roughness": 0.4, "cuticle_tilt_deg": 3.0,
                         "ior": 1.6, "r_mult": 0.5, "tt_mult": 2.0, "trt_mult": 1.5})
    np.testing.assert_allclose(m["sigma_a"][:3], sigma_a_from_melanin(0.6, 0.3), rtol=1e-6)
    np.testing.assert_allclose(m["rough"], [0.25, 0.4, math.radians(3.0), 1.6], rtol=1e-6)
    np.testing.assert_allclose(m["lobe_mult"][:3], [0.5, 2.0, 1.5])
    assert m["model"][0] == hb.MODELS["far_field"]
    c = hb.material_gpu({"model": "chiang", "color": [0.6, 0.4, 0.2], "azimuthal_roughness": 0.5})
    np.testing.assert_allclose(c["sigma_a"][:3], sigma_a_from_color([0.6, 0.4, 0.2], 0.5), rtol=1e-6)
    a = hb.material_gpu({"absorption": [0.1, 0.2, 0.3]})
    np.testing.assert_allclose(a["sigma_a"][:3], [0.1, 0.2, 0.3], rtol=1e-6)
    assert a["model"][0] == hb.MODELS["far_field"]  # the schema default


def test02_probe_echo_and_chunked_dispatch(probe):
    """More queries than one dispatch chunk (16384 groups x 64): every result lands at its own index."""
    n = 16384 * 64 + 12345
    rng = rng_for(2)
    wi = hb.uniform_sphere(rng.random(n), rng.random(n))
    wo = hb.uniform_sphere(rng.random(n), rng.random(n))
    q = probe.eval_queries(wo, wi, rng.uniform(-1, 1, n))
    r = probe.run(q, [mat("chiang"), mat("far_field", bm=0.5)])  # two material records, all use record 0
    np.testing.assert_array_equal(r["wi_valid"][:, :3], q["wi"][:, :3])
    assert np.all(r["wi_valid"][:, 3] == 1.0)
    assert np.all(np.isfinite(r["f_pdf"])) and np.all(r["f_pdf"] >= 0)
    # material selection through mode.y: record 1 (far field) differs from record 0 (Chiang)
    q1 = q[:1000].copy()
    q1["mode"][:, 1] = 1
    r1 = probe.run(q1, [mat("chiang"), mat("far_field", bm=0.5)])
    r1b = probe.run(probe.eval_queries(wo[:1000], wi[:1000], q["wo_h"][:1000, 3]), mat("far_field", bm=0.5))
    np.testing.assert_array_equal(r1["f_pdf"], r1b["f_pdf"])


# ---------------------------------------------------------------------------------------------------- furnace
@pytest.mark.parametrize("model", MODELS)
def test03_white_furnace(furnace, model):
    """sigma_a = 0: the integral of f |cos theta_i| over the sphere, estimated with uniform-sphere directions
    (independent of the sampler), is 1 for every beta_m, beta_n, tilt."""
    table = furnace(model)
    assert len(table["rows"]) == 2 * len(BETAS) ** 2
    bad_u = [r for r in table["rows"] if not 0.95 <= r["uniform"] <= 1.05]
    assert not bad_u, f"uniform-sphere furnace out of [0.95, 1.05]: {bad_u}"


@pytest.mark.parametrize("model", MODELS)
def test04_sampling_weight_is_one_at_zero_absorption_identity(probe, model):
    """sigma_a = 0: every sample's f |cos| / pdf is 1 (within 1%), for a spread of materials and (wo, h).

    This is an identity by construction: the sampler picks lobe p in proportion to A_p and its pdf is the same
    mixture sum_p (A_p / sum A) M_p N_p (over the Gauss-Legendre h nodes for far_field), so f |cos| / pdf reduces
    to sum_p A_p, which the attenuation terms make exactly 1 when nothing is absorbed. It is a regression guard
    for that bookkeeping (and for the share of valid samples), not evidence of energy conservation: the
    uniform-sphere furnace (test03) is that."""
    rng = rng_for(4, MODELS.index(model))
    mats, qs = [], []
    for k, (bm, bn, tilt, eta, coat) in enumerate([
            (0.1, 0.1, 0.0, 1.55, 0.0), (0.3, 0.7, 2.0, 1.55, 0.0), (0.9, 0.2, -3.0, 1.3, 0.0),
            (0.5, 0.5, 5.0, 2.0, 0.0), (0.05, 0.9, 2.0, 1.55, 0.0), (1.0, 1.0, 0.0, 1.1, 0.0),
            # coat (R-lobe roughness beta_m (1 - coat)), including the floor at 0.01 and coat = 1
            (0.3, 0.3, 2.0, 1.55, 0.5), (0.6, 0.4, 3.0, 1.55, 0.9), (0.3, 0.5, 0.0, 1.55, 1.0)]):
        mats.append(mat(model, bm=bm, bn=bn, tilt_deg=tilt, eta=eta, coat=coat))
        q = hb.sample_queries_random(rng, 200, 100)[0]
        q["mode"][:, 1] = k
        qs.append(q)
    s = probe.decode_sample(probe.run(np.concatenate(qs), mats))
    assert s.valid.mean() > 0.999
    w = s.weight[s.valid]
    assert np.all(np.abs(w - 1.0) <= 0.01), f"weights in [{w.min()}, {w.max()}]"


@pytest.mark.parametrize("model", MODELS)
def test05_sampled_vs_uniform_consistency(probe, model):
    """sigma_a = 0.25: importance-sampled and uniform estimates of the integral of f |cos| g agree (5%)."""
    def g(w):  # smooth, positive test integrand
        return 1.0 + 0.4 * w[:, 0] + 0.3 * w[:, 1] * w[:, 2] + 0.2 * w[:, 2] ** 2 - 0.25 * w[:, 1]

    rng = rng_for(5, MODELS.index(model))
    n_wo, nx, nphi, ns = 8, 96, 192, 16384
    configs = [(0.3, 0.3, 2.0, 0.0), (0.5, 0.7, 0.0, 0.0), (0.2, 0.5, 3.0, 0.0), (0.5, 0.3, 2.0, 0.7)]
    mats, qs, meta = [], [], []
    for k, (bm, bn, tilt, coat) in enumerate(configs):
        mats.append(mat(model, sigma=(0.25, 0.25, 0.25), bm=bm, bn=bn, tilt_deg=tilt, coat=coat))
        wo, h = hb.random_wo_h(rng, n_wo)
        for j in range(n_wo):
            wi = hb.stratified_sphere(rng, nx, nphi)
            qu = probe.eval_queries(np.broadcast_to(wo[j], wi.shape), wi, np.full(wi.shape[0], h[j]), k)
            qsmp = probe.sample_queries(wo[j], h[j], rng.random((ns, 4)), k)
            qs += [qu, qsmp]
            meta.append((k, j, qu.shape[0], qsmp.shape[0]))
    res = probe.run(np.concatenate(qs), mats)
    pos = 0
    worst = 0.0
    for k, j, nu, nsm in meta:
        e = probe.decode_eval(res[pos:pos + nu])
        wi_u = res["wi_valid"][pos:pos + nu, :3].astype(np.float64)
        s = probe.decode_sample(res[pos + nu:pos + nu + nsm])
        pos += nu + nsm
        uni = 4.0 * np.pi * np.mean(e.fcos * g(wi_u)[:, None], axis=0)
        smp = np.mean(s.weight * g(s.wi)[:, None], axis=0)
        rel = np.abs(smp / uni - 1.0)
        worst = max(worst, float(rel.max()))
        assert np.all(rel <= 0.05), f"config {configs[k]}, wo #{j}: sampled {smp} vs uniform {uni}"
    assert worst <= 0.05


# ---------------------------------------------------------------------------------------------------- chi-square
GL4_X = np.array([-0.8611363115940526, -0.3399810435848563, 0.3399810435848563, 0.8611363115940526])
GL4_W = np.array([0.3478548451374536, 0.6521451548625464, 0.6521451548625464, 0.3478548451374536])

# (model, beta_m, beta_n, tilt_deg, sigma_a, sin(theta_o), phi_o, h, bins in x, bins in phi, quadrature order
#  [, coat])
CHI2_FAST = [
    ("chiang", 0.3, 0.3, 2.0, (0.25, 0.25, 0.25), 0.5, 0.4, 0.3, 40, 80, 4),
    ("chiang", 0.6, 0.8, 0.0, (0.1, 0.5, 1.5), -0.85, -2.0, -0.85, 40, 80, 4),
    ("far_field", 0.3, 0.3, 2.0, (0.25, 0.25, 0.25), 0.5, 0.4, 0.0, 40, 80, 4),
    ("far_field", 0.6, 0.8, 0.0, (0.1, 0.5, 1.5), -0.85, -2.0, 0.0, 40, 80, 4),
    ("chiang", 0.4, 0.3, 2.0, (0.25, 0.25, 0.25), 0.3, 0.7, 0.2, 40, 80, 4, 0.6),
    ("far_field", 0.4, 0.3, 2.0, (0.25, 0.25, 0.25), 0.3, 0.7, 0.0, 40, 80, 4, 0.6),
]
CHI2_SLOW = [
    ("chiang", 0.15, 0.15, 3.0, (0.0, 0.0, 0.0), 0.2, 1.0, 0.6, 100, 200, 4),
    ("chiang", 0.3, 0.3, 2.0, (0.5, 0.5, 0.5), 0.995, 0.0, 0.97, 60, 120, 4),
    ("far_field", 0.15, 0.15, 3.0, (0.0, 0.0, 0.0), 0.2, 1.0, 0.0, 100, 200, 4),
    ("far_field", 0.3, 0.3, 2.0, (0.5, 0.5, 0.5), 0.995, 0.0, 0.0, 60, 120, 4),
]
CHI2_RUNS = len(CHI2_FAST) + len(CHI2_SLOW)
CHI2_ALPHA = 1.0 - (1.0 - 0.01) ** (1.0 / CHI2_RUNS)   # Sidak correction for all chi-square runs
CHI2_SAMPLES = 1_000_000


def run_chi2(probe, case, seed: int):
    model, bm, bn, tilt, sigma, sin_o, phi_o, h, nbx, nbp, order, *rest = case
    m = mat(model, sigma=sigma, bm=bm, bn=bn, tilt_deg=tilt, coat=rest[0] if rest else 0.0)
    wo = hb.direction(sin_o, phi_o)
    rng = rng_for(6, seed)
    # expected counts: hair_pdf integrated over each (x = sin theta, phi) bin by Gauss-Legendre (d omega = dx dphi)
    xs = np.linspace(-1.0, 1.0, nbx + 1)
    ps = np.linspace(-np.pi, np.pi, nbp + 1)
    gx, gw = np.polynomial.legendre.leggauss(order)
    qx = (0.5 * (xs[:-1, None] + xs[1:, None]) + 0.5 * (xs[1:, None] - xs[:-1, None]) * gx[None, :]).reshape(-1)
    qp = (0.5 * (ps[:-1, None] + ps[1:, None]) + 0.5 * (ps[1:, None] - ps[:-1, None]) * gx[None, :]).reshape(-1)
    wx = (0.5 * (xs[1:, None] - xs[:-1, None]) * gw[None, :]).reshape(-1)
    wp = (0.5 * (ps[1:, None] - ps[:-1, None]) * gw[None, :]).reshape(-1)
    X, P = np.meshgrid(qx, qp, indexing="ij")
    wi_q = hb.direction(X.reshape(-1), P.reshape(-1))
    qe = probe.eval_queries(np.broadcast_to(wo, wi_q.shape), wi_q, np.full(wi_q.shape[0], h))
    qs = probe.sample_queries(wo, h, rng.random((CHI2_SAMPLES, 4)))
    res = probe.run(np.concatenate([qe, qs]), m)
    pdf = res["f_pdf"][: qe.shape[0], 3].astype(np.float64).reshape(nbx * order, nbp * order)
    integ = (pdf * wx[:, None] * wp[None, :]).reshape(nbx, order, nbp, order).sum(axis=(1, 3))
    s = probe.decode_sample(res[qe.shape[0]:])
    return integ, s, xs, ps


def chi2_check(probe, case, seed):
    integ, s, xs, ps = run_chi2(probe, case, seed)
    n = CHI2_SAMPLES
    total = integ.sum()
    assert abs(total - 1.0) < 2e-3, f"hair_pdf integrates to {total}"
    assert s.valid.mean() > 0.9999
    x = np.clip(s.wi[s.valid, 0], -1.0, 1.0)
    phi = np.arctan2(s.wi[s.valid, 2], s.wi[s.valid, 1])
    obs, _, _ = np.histogram2d(x, phi, bins=[xs, ps])
    obs = obs.reshape(-1)
    exp = integ.reshape(-1) * n
    # pdf re-evaluated at the sampled direction equals the pdf hair_sample returned
    np.testing.assert_allclose(s.pdf[s.valid], s.pdf_eval[s.valid], rtol=1e-5, atol=0)
    assert np.all(s.pdf[s.valid] > 0)
    zero = exp <= 0
    assert obs[zero].sum() == 0, "samples in bins where the pdf is 0"
    order = np.argsort(exp)
    obs, exp = obs[order], exp[order]
    small = exp < 5.0
    # merge every bin whose expectation is below 5 into one pooled bin (kept only if it then reaches 5)
    pooled_e, pooled_o = exp[small].sum(), obs[small].sum()
    e = list(exp[~small])
    o = list(obs[~small])
    if pooled_e >= 5.0:
        e.append(pooled_e)
        o.append(pooled_o)
    e, o = np.asarray(e), np.asarray(o)
    e = e * (o.sum() / e.sum())  # the counts are compared as a distribution over the kept cells
    chi2 = float(np.sum((o - e) ** 2 / e))
    dof = e.shape[0] - 1
    p = float(chi2_dist.sf(chi2, dof))
    assert p >= CHI2_ALPHA, f"{case}: chi2 = {chi2:.1f} with {dof} dof, p = {p:.3g} < {CHI2_ALPHA:.3g}"
    return chi2, dof, p


@pytest.mark.parametrize("k", range(len(CHI2_FAST)),
                         ids=[f"{c[0]}-{c[1]}-{c[2]}" + (f"-coat{c[11]}" if len(c) > 11 else "") for c in CHI2_FAST])
def test07_chi2_sampling_matches_pdf(probe, k):
    chi2_check(probe, CHI2_FAST[k], k)


@pytest.mark.slow
@pytest.mark.parametrize("k", range(len(CHI2_SLOW)), ids=[f"{c[0]}-{c[1]}-{c[2]}" for c in CHI2_SLOW])
def test08_chi2_sampling_matches_pdf_hard(probe, k):
    chi2_check(probe, CHI2_SLOW[k], 100 + k)


# ---------------------------------------------------------------------------------------------------- edges
@pytest.mark.parametrize("model", MODELS)
def test09_edges_finite_nonnegative(probe, model):
    """h = +-1, grazing wo (theta_o -> +-90 deg and wi along the fibre), beta 0.01 and 1, melanin -> 1,
    ior 1.0 and 2.0: eval, pdf, sampled weight are finite and non-negative, never NaN."""
    mats = []
    for bm in (0.01, 1.0):
        for bn in (0.01, 1.0):
            mats.append(mat(model, bm=bm, bn=bn, tilt_deg=2.0))
    mats.append(hb.material_gpu({"model": model, "melanin": 0.9999, "melanin_redness": 0.5}))
    mats.append(hb.material_gpu({"model": model, "melanin": 0.3, "ior": 1.0}))
    mats.append(hb.material_gpu({"model": model, "melanin": 0.3, "ior": 2.0}))
    mats.append(hb.material_gpu({"model": model, "melanin": 0.0, "ior": 1.0, "longitudinal_roughness": 0.01,
                                 "azimuthal_roughness": 0.01, "cuticle_tilt_deg": 10.0}))
    rng = rng_for(9, MODELS.index(model))
    wos = [hb.direction(s, p) for s in (1.0, -1.0, 0.99999, -0.9999, 0.0, 0.5, 1e-7) for p in (0.0, 1.3, -np.pi)]
    wos += [np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), np.array([0.0, -1.0, 0.0])]
    hs = [-1.0, 1.0, 0.0, 0.999999, -0.5]
    wis = np.concatenate([hb.uniform_sphere(rng.random(64), rng.random(64)),
                          [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, 0, -1]]])
    qs = []
    for k in range(len(mats)):
        for wo in wos:
            for h in hs:
                qe = probe.eval_queries(np.broadcast_to(wo, wis.shape), wis, np.full(wis.shape[0], h), k)
                u = rng.random((64, 4))
                u[:4] = [[0, 0, 0, 0], [0.99999994, 0.99999994, 0.99999994, 0.99999994], [0.5, 0, 1e-9, 0.5],
                         [1e-7, 0.99999994, 0.25, 0.0]]
                qs += [qe, probe.sample_queries(wo, h, u, k)]
    q = np.concatenate(qs)
    r = probe.run(q, mats)
    for name in ("f_pdf", "weight_pdf", "albedo"):
        v = r[name]
        assert np.all(np.isfinite(v)), f"{name}: non-finite values"
        assert np.all(v >= 0), f"{name}: negative values (min {v.min()})"
    sample = q["mode"][:, 0] == hb.MODE_SAMPLE
    assert np.all(np.isfinite(r["wi_valid"][sample]))
    norms = np.linalg.norm(r["wi_valid"][sample, :3], axis=1)
    assert np.all(np.abs(norms - 1.0) < 1e-3)
    assert r["wi_valid"][sample, 3].mean() > 0.99


# ---------------------------------------------------------------------------------------------------- absorption
def sampled_albedo(probe, model, materials, seed, n_wo=256, per_wo=128):
    """Mean sampled weight per channel (the importance-sampled furnace albedo) for each material, with common
    random numbers across the materials."""
    rng = rng_for(10, seed)
    base = hb.sample_queries_random(rng, n_wo, per_wo)[0]
    qs = []
    for k in range(len(materials)):
        q = base.copy()
        q["mode"][:, 1] = k
        qs.append(q)
    s = probe.decode_sample(probe.run(np.concatenate(qs), materials))
    return s.weight.reshape(len(materials), -1, 3).mean(axis=1)


@pytest.mark.parametrize("model", MODELS)
def test10_melanin_darkens_monotonically(probe, model):
    levels = [0.0, 0.1, 0.25, 0.4, 0.55, 0.7, 0.85, 0.95]
    mats = [hb.material_gpu({"model": model, "melanin": m, "melanin_redness": 0.2}) for m in levels]
    alb = sampled_albedo(probe, model, mats, 1)
    assert np.all(np.diff(alb, axis=0) < 0), f"albedo per melanin level:\n{alb}"
    # eumelanin-dominated: absorbs blue most, so r > g > b
    assert np.all(alb[1:, 0] > alb[1:, 1]) and np.all(alb[1:, 1] > alb[1:, 2])


@pytest.mark.parametrize("model", MODELS)
def test11_color_sets_absorption_trend(probe, model):
    colors = [(0.3, 0.3, 0.3), (0.45, 0.3, 0.3), (0.6, 0.3, 0.3), (0.75, 0.3, 0.3), (0.6, 0.45, 0.2)]
    mats = [hb.material_gpu({"model": model, "color": list(c), "azimuthal_roughness": 0.4}) for c in colors]
    alb = sampled_albedo(probe, model, mats, 2)
    red = alb[:4, 0]
    assert np.all(np.diff(red) > 0), f"red albedo must grow with the requested red: {red}"
    redness = alb[:4, 0] / alb[:4, 2]
    assert np.all(np.diff(redness) > 0)
    assert np.allclose(alb[:4, 1], alb[0, 1], rtol=0.03)  # untouched channels stay put
    assert np.all(np.abs(alb[0] - alb[0].mean()) < 0.01 * alb[0].mean())  # grey in, grey out
    c = alb[4]
    assert c[0] > c[1] > c[2]  # channel order of the requested colour


# ---------------------------------------------------------------------------------------------------- cli
def test12_cli_furnace_json(capsys):
    from hairlook.cli import main

    assert main(["bsdf", "furnace", "--model", "far_field", "--json", "--samples", "4096"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["model"] == "far_field"
    assert len(data["rows"]) == 50
    assert set(data["rows"][0]) == {"beta_m", "beta_n", "tilt_deg", "uniform", "sampled", "weight_min",
                                    "weight_max"}
    assert {r["tilt_deg"] for r in data["rows"]} == {0.0, 2.0}


# ---------------------------------------------------------------------------------------------------- coat
@pytest.mark.parametrize("model", MODELS)
def test13_coat_furnace_and_energy(probe, model):
    """coat > 0 at sigma_a = 0: still a white furnace (uniform-sphere estimate); with absorption the sampled albedo
    is <= 1 and does not change with coat (coat moves the R lobe's energy, never adds any); coat = 0 is
    bit-identical to no coat field at all."""
    rng = rng_for(13, MODELS.index(model))
    base = hb.sample_queries_random(rng, 128, 128)[0]
    uq = hb.uniform_queries(rng, 4, 64, 128)[0]
    configs = [(0.3, 0.3, 0.0, 0.0), (0.3, 0.3, 0.0, 0.5), (0.3, 0.3, 0.0, 1.0), (0.7, 0.5, 0.0, 0.8),
               (0.3, 0.3, 0.6, 0.0), (0.3, 0.3, 0.6, 0.9)]
    mats, qs = [], []
    for k, (bm, bn, sig, coat) in enumerate(configs):
        mats.append(mat(model, sigma=(sig, 0.5 * sig, 2.0 * sig), bm=bm, bn=bn, tilt_deg=2.0, coat=coat))
        for q0 in (base, uq):
            q = q0.copy()
            q["mode"][:, 1] = k
            qs.append(q)
    r = probe.run(np.concatenate(qs), mats)
    pos, sampled, uniform = 0, [], []
    for _ in configs:
        s = probe.decode_sample(r[pos:pos + base.shape[0]])
        pos += base.shape[0]
        e = probe.decode_eval(r[pos:pos + uq.shape[0]])
        pos += uq.shape[0]
        sampled.append(s.weight.mean(axis=0))
        uniform.append(4.0 * np.pi * e.fcos.mean(axis=0))
    sampled, uniform = np.asarray(sampled), np.asarray(uniform)
    for k in range(4):   # sigma_a = 0
        assert np.all(np.abs(uniform[k] - 1.0) < 0.05), (configs[k], uniform[k])
    assert np.all(sampled[4:] <= 1.0) and np.all(uniform[4:] <= 1.02)
    np.testing.assert_allclose(sampled[5], sampled[4], rtol=0.01)   # same lobe energies with and without coat
    # coat = 0 is the coat-free code path exactly
    q = base[:2000]
    a = probe.run(q, mat(model, bm=0.4, bn=0.3, tilt_deg=2.0, coat=0.0))
    b = probe.run(q, hb.material_gpu_raw((0, 0, 0), 0.4, 0.3, math.radians(2.0), 1.55, (1, 1, 1), model))
    np.testing.assert_array_equal(a["f_pdf"], b["f_pdf"])


def test14_coat_sharpens_the_primary_highlight(probe):
    """The R lobe's peak (specular direction, mirror of theta_o about the tilted normal) gets higher with coat
    while the TT / TRT lobes (far from the peak in phi) stay the same."""
    wo = hb.direction(0.3, 0.0)
    # R peak near theta_i = -theta_o (tilt 0), phi near the reflection of h = 0 (phi_i - phi_o = 0)
    wi_peak = hb.direction(-0.3, 0.0)
    wi_tt = hb.direction(-0.3, np.pi)
    f = []
    for coat in (0.0, 0.5, 0.8):
        e = probe.eval(mat("chiang", bm=0.3, bn=0.3, coat=coat), np.stack([wo, wo]), np.stack([wi_peak, wi_tt]),
                       np.array([0.0, 0.0]))
        f.append(e.f[:, 0])
    f = np.asarray(f)
    assert f[1, 0] > 1.5 * f[0, 0] and f[2, 0] > 1.5 * f[1, 0], f[:, 0]
    np.testing.assert_allclose(f[:, 1], f[0, 1], rtol=0.02)
