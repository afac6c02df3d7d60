"""The environment's importance sampling, through the shipped shader code (hairpt probe-env, envmap.glsl): the
sampled directions follow the density the sampler reports (a chi-square test over the sphere), the density
integrates to one, the estimator of the map's integral is unbiased, and the distribution holds at the extremes
(a 1 x 1 map, a black map, a map that is all sun, a rotated map)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from hairlook.tools.env_probe import EnvProbe

from .maps import sun_and_sky, sun_dir, write_map

pytestmark = pytest.mark.usefixtures("hairpt_path")


def _uniform_dirs(n: int, seed: int) -> np.ndarray:
    u = np.random.default_rng(seed).random((n, 2))
    z = 1 - 2 * u[:, 0]
    r = np.sqrt(np.maximum(0.0, 1 - z * z))
    return np.stack([r * np.cos(2 * np.pi * u[:, 1]), r * np.sin(2 * np.pi * u[:, 1]), z], 1)


def _bins(d: np.ndarray, nu: int, nv: int, rotation: float = 0.0) -> np.ndarray:
    u = ((np.arctan2(d[:, 1], d[:, 0]) - rotation) / (2 * np.pi)) % 1.0
    v = np.arccos(np.clip(d[:, 2], -1, 1)) / np.pi
    return np.minimum((v * nv).astype(int), nv - 1) * nu + np.minimum((u * nu).astype(int), nu - 1)


def _expected_bin_mass(probe: EnvProbe, nu: int, nv: int, w: int, h: int, rotation: float = 0.0) -> np.ndarray:
    """The density the sampler reports, integrated over each (u, v) bin where no sample was drawn: evaluated at
    every texel's centre, p(u, v) = pdf(dir) 2 pi^2 sin(theta) is constant over the texel's cell, so the sum of
    p du dv over a bin's texels is exact."""
    u = (np.arange(w) + 0.5) / w
    v = (np.arange(h) + 0.5) / h
    V, U = np.meshgrid(v, u, indexing="ij")
    theta, phi = V * np.pi, U * 2 * np.pi + rotation
    d = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1).reshape(-1, 3)
    pdf = probe.evaluate(d, rotation).pdf.reshape(h, w)
    p_uv = pdf * 2 * np.pi**2 * np.sin(theta)
    mass = (p_uv / (w * h)).reshape(nv, h // nv, nu, w // nu).sum(axis=(1, 3))
    return mass.reshape(-1)


@pytest.mark.parametrize("rotation", [0.0, 1.1])
def test_chi_square_of_the_sampling_distribution(tmp_path, rotation):
    probe = EnvProbe(sun_and_sky(tmp_path / "sky.exr"))
    n = 400_000
    res = probe.sample(np.random.default_rng(3).random((n, 2)), rotation)
    assert np.all(res.pdf > 0) and np.allclose(np.linalg.norm(res.dirs, axis=1), 1, atol=1e-5)
    nu, nv = 32, 16
    observed = np.bincount(_bins(res.dirs, nu, nv, rotation), minlength=nu * nv)
    mass = _expected_bin_mass(probe, nu, nv, 512, 256, rotation)
    assert mass.sum() == pytest.approx(1.0, abs=1e-4)
    expected = mass / mass.sum() * n
    # pool the bins expected to hold fewer than 5 samples (the chi-square approximation's rule)
    small = expected < 5
    obs = np.append(observed[~small], observed[small].sum())
    exp = np.append(expected[~small], expected[small].sum())
    if exp[-1] < 5:
        obs, exp = obs[:-1], exp[:-1]
        exp = exp / exp.sum() * obs.sum()
    chi2, p = stats.chisquare(obs, exp)
    assert p > 1e-3, f"chi-square {chi2:.1f} over {len(obs)} bins, p = {p:.2e}"
    # the sun gets the share of samples its energy asks for (most of the map's integral)
    sun_share = np.mean(res.dirs @ _rotate_z(sun_dir(), rotation) > np.cos(np.radians(3.0)))
    assert sun_share > 0.9


def _rotate_z(v: np.ndarray, a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def test_density_integrates_to_one_and_matches_its_samples(tmp_path):
    probe = EnvProbe(sun_and_sky(tmp_path / "sky.exr", sun_radiance=50.0, sun_radius_deg=5.0))
    ev = probe.evaluate(_uniform_dirs(400_000, 5))
    mean = np.mean(ev.pdf * 4 * np.pi)
    err = np.std(ev.pdf * 4 * np.pi) / np.sqrt(len(ev.pdf))
    assert abs(mean - 1.0) < 4 * err + 1e-3, (mean, err)
    s = probe.sample(np.random.default_rng(6).random((100_000, 2)))
    # the density a sample reports is the one evaluated at its direction, but where the device's trigonometry moves
    # a direction across a texel's edge (a small fraction)
    rel = np.abs(s.pdf - s.pdf_eval) / s.pdf
    assert np.mean(rel < 1e-3) > 0.98


def test_importance_estimate_of_the_integral_is_unbiased(tmp_path):
    """E[L / pdf] over sampled directions equals the map's integral, from a dense uniform quadrature of the
    same bilinear lookup (for a smooth map with a broad hot spot, where the uniform estimate is precise)."""
    probe = EnvProbe(sun_and_sky(tmp_path / "sky.exr", w=128, h=64, sun_radiance=40.0, sun_radius_deg=12.0))
    s = probe.sample(np.random.default_rng(7).random((200_000, 2)))
    est = s.radiance.mean(1) / s.pdf
    u = probe.evaluate(_uniform_dirs(800_000, 8))
    ref = u.radiance.mean(1) * 4 * np.pi
    diff = est.mean() - ref.mean()
    sigma = np.hypot(est.std() / np.sqrt(len(est)), ref.std() / np.sqrt(len(ref)))
    assert abs(diff) < 4 * sigma, (est.mean(), ref.mean(), sigma)
    assert est.std() < 0.25 * ref.std()   # and with much less variance than uniform sampling
    assert s.info["integral"] == pytest.approx(ref.mean(), rel=0.02)


def test_one_by_one_map_is_a_uniform_environment(tmp_path):
    """One texel: the distribution is uniform over (u, v), so the density in solid angle is 1 / (2 pi^2 sin theta),
    and the estimate of the integral is 4 pi L within noise."""
    probe = EnvProbe(write_map(tmp_path / "one.exr", np.full((1, 1, 3), 2.0)))
    s = probe.sample(np.random.default_rng(9).random((50_000, 2)))
    assert np.allclose(s.radiance, 2.0)
    sin_t = np.sqrt(np.maximum(0, 1 - s.dirs[:, 2] ** 2))
    away = sin_t > 0.05  # (near the poles a device's sin and cos of the sample are less precise than that)
    assert np.allclose((s.pdf * 2 * np.pi**2 * sin_t)[away], 1.0, rtol=2e-3)
    est = s.radiance.mean(1) / s.pdf
    assert est.mean() == pytest.approx(8 * np.pi, abs=4 * est.std() / np.sqrt(len(est)))
    assert s.info["integral"] == pytest.approx(8 * np.pi, rel=1e-6)


def test_black_map_is_not_sampled(tmp_path):
    probe = EnvProbe(write_map(tmp_path / "black.exr", np.zeros((8, 16, 3))))
    s = probe.sample(np.random.default_rng(10).random((1000, 2)))
    assert s.info["sampled"] is False and s.info["integral"] == 0.0
    assert np.all(s.pdf == 0) and np.all(np.isfinite(s.dirs))


def test_a_map_that_is_all_sun(tmp_path):
    probe = EnvProbe(write_map(tmp_path / "sun.exr", np.full((64, 128, 3), 1e6)))
    s = probe.sample(np.random.default_rng(11).random((100_000, 2)))
    assert np.all(np.isfinite(s.pdf)) and np.all(s.pdf > 0)
    est = s.radiance.mean(1) / s.pdf
    assert est.mean() == pytest.approx(4 * np.pi * 1e6, rel=5e-3)
