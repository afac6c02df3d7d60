"""The shipped round-cone (emulated LSS) intersection, run on the real Vulkan device through `hairpt probe-lss`
(the compute shader lss_probe.comp includes the very round_cone.glsl that round_cone.rint uses), compared with
the independent float64 reference in tests/reference/round_cone_ref.py.

Error model used for every tolerance below (float32 on the device, float64 reference):
  * The reference is evaluated on the float32-ROUNDED inputs, so input quantisation is not an error source; what
    remains is float32 arithmetic inside the shader.
  * The shader first moves the ray origin next to the segment (o = ro + t_shift dir) and then works with
    w0 = o - p0. Both steps are additions of float32 coordinates, so the absolute position error of everything
    downstream is a few ulps of the largest coordinate involved:
        E = eps32 * (|ro| + |ro - mid| + max(|p0|, |p1|) + L + rmax)
    (eps32 = 2^-23 ~ 1.19e-7; each term is one magnitude that is rounded once or twice). The quadratic is then
    solved in coordinates relative to the segment, which adds errors of order eps32 * (L + rmax) -- already in E.
  * A ray whose closest approach to the solid is within ~2 E of the surface ("grazing") can legitimately flip
    between hit and miss; the chord of a ray that penetrates by delta is 2 sqrt(2 r delta), so t is ill
    conditioned there (dt ~ E sqrt(r / delta)). Such rays are identified from the reference geometry (distance
    of closest approach relative to the radius) and only they may disagree.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from support import REPO_ROOT, run_hairpt

_spec = importlib.util.spec_from_file_location("round_cone_ref", REPO_ROOT / "tests" / "reference" / "round_cone_ref.py")
ref = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ref)

EPS32 = float(np.finfo(np.float32).eps)
N_RAYS = 3000


# ---------------------------------------------------------------------------------------------- probe plumbing
def probe(tmp_path: Path, ro, rd, tmin, tmax, p0, r0, p1, r1, end_caps: str = "chained") -> dict:
    """Run the shipped GLSL intersection on the Vulkan device. Inputs broadcast like ref.intersect; `end_caps`
    is geometry.end_caps ("none": open cones).

    Returns float64 arrays of the float32 inputs actually used (ro, rd, p0, p1, r0, r1, tmin, tmax) and the
    device results (hit bool, t, u, n[...,3])."""
    ro, rd, p0, p1 = (np.asarray(x, np.float64) for x in (ro, rd, p0, p1))
    n = np.broadcast_shapes(ro.shape[:-1], rd.shape[:-1], p0.shape[:-1], p1.shape[:-1],
                            np.shape(tmin), np.shape(tmax), np.shape(r0), np.shape(r1))
    rays = np.zeros(n + (16,), np.float32)
    rays[..., 0:3] = ro
    rays[..., 3] = tmin
    rays[..., 4:7] = rd
    rays[..., 7] = tmax
    rays[..., 8:11] = p0
    rays[..., 11] = r0
    rays[..., 12:15] = p1
    rays[..., 15] = r1
    rays = rays.reshape(-1, 16)
    fin, fout = tmp_path / "rays.bin", tmp_path / "hits.bin"
    rays.tofile(fin)
    run_hairpt("probe-lss", fin, fout, "--end-caps", end_caps, check=True)
    hits = np.fromfile(fout, np.float32)
    assert hits.size == rays.shape[0] * 8, "probe-lss must write one 32-byte ProbeHit per ray"
    hits = hits.reshape(-1, 8).astype(np.float64)
    r = rays.astype(np.float64)  # the float32-rounded inputs, in float64
    hit_flag = hits[:, 2]
    assert set(np.unique(hit_flag)) <= {0.0, 1.0}, "ProbeHit.result.z must be exactly 1 or 0"
    return {"ro": r[:, 0:3], "tmin": r[:, 3], "rd": r[:, 4:7], "tmax": r[:, 7], "p0": r[:, 8:11], "r0": r[:, 11],
            "p1": r[:, 12:15], "r1": r[:, 15], "hit": hit_flag == 1.0, "t": hits[:, 0], "u": hits[:, 1],
            "n": hits[:, 4:7], "w": hits[:, 3], "nw": hits[:, 7]}


def _ternary_min(f, n: int, iters: int = 90):
    """Minimum over s in [0, 1] of n functions convex in s (vectorised: f maps s[n] -> values[n])."""
    lo, hi = np.zeros(n), np.ones(n)
    for _ in range(iters):  # (2/3)^90 ~ 1e-16 of the interval
        a = lo + (hi - lo) / 3.0
        b = hi - (hi - lo) / 3.0
        left = f(a) <= f(b)
        hi = np.where(left, b, hi)
        lo = np.where(left, lo, a)
    return f(0.5 * (lo + hi))


def closest_approach(d: dict) -> np.ndarray:
    """Signed distance of closest approach of each HALF-line ro + t rd (t >= 0) to its round cone (negative =
    the ray enters the solid, by that depth). The distance from the half-line to the sphere c(s), r(s) is
    convex in s (distance of an affinely moving point to a convex set, minus an affine radius), so a ternary
    search over s in [0, 1] finds the minimum over the whole swept family."""
    ro, rd, p0, p1, r0, r1 = d["ro"], d["rd"], d["p0"], d["p1"], d["r0"], d["r1"]
    rd2 = np.einsum("ij,ij->i", rd, rd)

    def f(s):
        c = p0 + s[:, None] * (p1 - p0)
        tc = np.maximum(np.einsum("ij,ij->i", c - ro, rd) / rd2, 0.0)
        x = ro + tc[:, None] * rd
        return np.linalg.norm(x - c, axis=1) - (r0 + s * (r1 - r0))

    return _ternary_min(f, r0.shape[0])


def signed_distance(x: np.ndarray, d: dict) -> np.ndarray:
    """Vectorised signed distance of points x to the round cones (min over s of |x - c(s)| - r(s))."""
    p0, p1, r0, r1 = d["p0"], d["p1"], d["r0"], d["r1"]

    def f(s):
        return np.linalg.norm(x - (p0 + s[:, None] * (p1 - p0)), axis=1) - (r0 + s * (r1 - r0))

    return _ternary_min(f, r0.shape[0])


def error_scale(d: dict) -> np.ndarray:
    """E of the module docstring: a few-ulp float32 position error budget per ray (absolute, world units)."""
    mid = 0.5 * (d["p0"] + d["p1"])
    L = np.linalg.norm(d["p1"] - d["p0"], axis=1)
    rmax = np.maximum(d["r0"], d["r1"])
    pmax = np.maximum(np.abs(d["p0"]).max(axis=1), np.abs(d["p1"]).max(axis=1))
    return EPS32 * (np.linalg.norm(d["ro"], axis=1) + np.linalg.norm(d["ro"] - mid, axis=1) + pmax + L + rmax)


def compare_with_reference(d: dict, *, max_grazing_fraction: float = 0.005, min_hits: int = 1,
                           min_misses: int = 0, label: str = "") -> dict:
    """All the checks of one case. Returns the reference arrays for case-specific extra checks."""
    hit_r, t_r, u_r = ref.intersect(d["ro"], d["rd"], d["tmin"], d["tmax"], d["p0"], d["r0"], d["p1"], d["r1"])
    n = hit_r.size
    E = error_scale(d)
    rmax = np.maximum(d["r0"], d["r1"])
    rd_len = np.linalg.norm(d["rd"], axis=1)
    margin = closest_approach(d)  # < 0: the ray goes into the solid by -margin

    # Device outputs are clean: finite, and exactly zero where there is no hit.
    for k in ("t", "u", "n", "w", "nw"):
        assert np.isfinite(d[k]).all(), f"{label}: non-finite ProbeHit.{k}"
    miss = ~d["hit"]
    assert (d["t"][miss] == 0).all() and (d["u"][miss] == 0).all() and (d["n"][miss] == 0).all(), \
        f"{label}: a miss must leave t = u = normal = 0"

    # 1. Hit / no-hit. A ray is "grazing" when its closest approach is within 2 E of the surface (E already
    #    counts one rounding of every large magnitude; the factor 2 covers the quadratic's discriminant
    #    cancellation -- observed disagreements on lavapipe sit below 0.1 E), plus 1e-6 rmax for the shader's
    #    deliberate seam overlap (tol = 1e-6 L + 1e-4 rmax along the axis lets a cone root slightly past its
    #    tangency circle count; the extended cone leaves the sphere only to second order, ~tol^2 / r ~ 1e-8 r).
    #    Rays whose reference entry lies within 16 E of tmin or tmax are ambiguous in the same way.
    grazing = np.abs(margin) <= 2.0 * E + 1e-6 * rmax
    t_world = t_r * rd_len
    near_bounds = hit_r & ((np.abs(t_world - d["tmin"] * rd_len) <= 16 * E) |
                           (np.abs(t_world - d["tmax"] * rd_len) <= 16 * E))
    ambiguous = grazing | near_bounds
    disagree = hit_r != d["hit"]
    bad = disagree & ~ambiguous
    assert not bad.any(), (
        f"{label}: {bad.sum()} of {n} clearly non-grazing rays disagree with the reference on hit/no-hit; first: "
        f"ray {np.flatnonzero(bad)[0]} ref hit={hit_r[bad][0]} t={t_r[bad][0]:.9g} device hit={d['hit'][bad][0]} "
        f"closest approach/rmax={(margin / rmax)[bad][0]:.3g}")
    assert disagree.sum() <= max(2, max_grazing_fraction * n), (
        f"{label}: {disagree.sum()} of {n} grazing rays disagree on hit/no-hit (allowed {max_grazing_fraction:.1%})")
    assert hit_r.sum() >= min_hits, f"{label}: the case must exercise hits ({hit_r.sum()} of {n})"
    assert (~hit_r).sum() >= min_misses, f"{label}: the case must exercise misses ({(~hit_r).sum()} of {n})"

    both = hit_r & d["hit"]
    # 2. The device hit point lies on the surface: |sdf(x_device)| is well conditioned even for grazing rays
    #    (the error is the position error E plus the t error along a direction that is nearly tangent, which
    #    changes sdf only to second order). 8 E: E of the inputs plus the round-off of t (observed <= 2 E);
    #    2e-5 rmax for the seam overlap, where a cone root slightly past its tangency circle is accepted.
    x_dev = d["ro"] + d["t"][:, None] * d["rd"]
    sdf_dev = signed_distance(x_dev, d)
    tol_sdf = 8.0 * E + 2e-5 * rmax
    off = both & (np.abs(sdf_dev) > tol_sdf)
    assert not off.any(), (f"{label}: {off.sum()} device hit points are off the surface; worst |sdf|/rmax = "
                           f"{np.max(np.abs(sdf_dev[off]) / rmax[off]):.3g}")

    # 3. t, in world units (t * |rd|). For rays that penetrate by delta >= 5% of the radius the entry is well
    #    conditioned: dt <= E sqrt(r / (2 delta)) ~ 3 E; allow 16 E (float32 sqrt/division, origin shift;
    #    observed <= 3.2 E). Relative to the segment scale (L + rmax) this is ~1e-5 for unit-sized segments.
    deep = both & (margin <= -0.05 * rmax)
    dt = np.abs(d["t"] - t_r) * rd_len
    tol_t = 16.0 * E
    bad_t = deep & (dt > tol_t)
    assert not bad_t.any(), (f"{label}: t differs for {bad_t.sum()} deep hits; worst dt/E = "
                             f"{np.max(dt[bad_t] / E[bad_t]):.3g}, dt/(L+r) = {np.max(dt[bad_t]):.3g}")

    # 4. u. On the lateral surface u = s(x) = ((x - p0) . d + r0 dr) / (|d|^2 - dr^2), so du = |dx| / (L g)
    #    with g = 1 - (dr/L)^2; on the caps u is exactly 0 or 1. dx <= dt + E <= 17 E, so 32 E / (L g).
    L = np.linalg.norm(d["p1"] - d["p0"], axis=1)
    dr = d["r1"] - d["r0"]
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(L > 0, 1.0 - (dr / np.where(L > 0, L, 1.0)) ** 2, 0.0)
        tol_u = np.where((L > 0) & (g > 0), 32.0 * E / np.maximum(L * g, 1e-300), np.inf) + 1e-6
    assert ((d["u"] >= 0) & (d["u"] <= 1)).all(), f"{label}: u outside [0, 1]"
    bad_u = deep & (np.abs(d["u"] - u_r) > tol_u)
    assert not bad_u.any(), (f"{label}: u differs for {bad_u.sum()} deep hits; worst |du| = "
                             f"{np.max(np.abs(d['u'] - u_r)[bad_u]):.3g}")

    # 5. Normals, against ref.normal at the reference hit point. n = (x - c(u)) / r(u): dn <= (dx + L du) / r(u)
    #    <= 2 tol_t / r(u) with tol_t the hit-point budget (16 E), plus float32 rounding of the normalised
    #    vector (a few eps32; 1e-5 allowed, ~3e-6 observed).
    #    Where r(u) is tiny (zero-radius ends) the direction is ill-conditioned and is only required to be
    #    unit length and outward (checked below).
    x_ref = d["ro"] + t_r[:, None] * d["rd"]
    n_ref = np.zeros_like(x_ref)
    if both.any():
        n_ref[both] = ref.normal(x_ref[both], d["p0"][both], d["p1"][both], u_r[both][:, None])
    r_u = d["r0"] + u_r * dr
    with np.errstate(divide="ignore", invalid="ignore"):
        tol_n = 2.0 * tol_t / r_u + 1e-5
    check_n = deep & (tol_n < 0.05)
    dn = np.linalg.norm(d["n"] - n_ref, axis=1)
    bad_n = check_n & (dn > tol_n)
    assert not bad_n.any(), (f"{label}: normal differs for {bad_n.sum()} hits; worst |dn| = {np.max(dn[bad_n]):.3g} "
                             f"(tol {tol_n[bad_n][np.argmax(dn[bad_n])]:.3g})")
    nlen = np.linalg.norm(d["n"][d["hit"]], axis=1)
    assert np.allclose(nlen, 1.0, atol=1e-5), f"{label}: device normals must be unit length"
    # Entry points face the ray: the outward normal opposes the direction (strictly for deep hits).
    cos = np.einsum("ij,ij->i", d["n"], d["rd"]) / rd_len
    assert (cos[deep] < 0).all(), f"{label}: a deep entry point has a normal facing away from the ray"
    assert (cos[d["hit"]] <= 1e-3).all(), f"{label}: a reported hit is an exit point (normal along the ray)"
    if os.environ.get("HAIRLOOK_PROBE_STATS"):
        print(f"\n[{label}] n={n} ref hits={hit_r.sum()} grazing={grazing.sum()} disagree={disagree.sum()} "
              f"max dt/E(deep)={np.max(dt[deep] / E[deep], initial=0):.3g} "
              f"max |sdf|/E={np.max(np.abs(sdf_dev[both]) / E[both], initial=0):.3g} "
              f"max |du|/tol={np.max((np.abs(d['u'] - u_r) / tol_u)[deep], initial=0):.3g} "
              f"max dn/tol={np.max((dn / tol_n)[check_n], initial=0):.3g} "
              f"disagree margin/E={np.round(margin[disagree] / E[disagree], 2)[:8]}")
    return {"hit": hit_r, "t": t_r, "u": u_r, "margin": margin, "E": E, "deep": deep}


# ---------------------------------------------------------------------------------------------- ray sets
def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _random_dirs(rng, n):
    return _unit(rng.normal(size=(n, 3)))


def rays_at_segments(rng, p0, r0, p1, r1, dist=(1.5, 4.0), spread=1.4, s_range=(-0.25, 1.25), scale_rd=False):
    """Rays from outside (at dist x segment size from the aim point), aimed at c(s) + an offset of up to
    spread x r(s) perpendicular-ish to the ray: a mix of clear hits, clear misses and grazing rays."""
    n = p0.shape[0]
    s = rng.uniform(*s_range, n)
    sc = np.clip(s, 0.0, 1.0)
    c = p0 + s[:, None] * (p1 - p0)
    r_s = r0 + sc * (r1 - r0)
    size = np.linalg.norm(p1 - p0, axis=1) + 2 * np.maximum(r0, r1)
    aim = c + _random_dirs(rng, n) * (rng.uniform(0, spread, n) * np.maximum(r_s, 0.3 * np.maximum(r0, r1)))[:, None]
    ro = aim + _random_dirs(rng, n) * (rng.uniform(*dist, n) * size)[:, None]
    rd = aim - ro
    if scale_rd:
        rd *= (10.0 ** rng.uniform(-2, 2, n))[:, None]  # t is in units of rd: non-unit directions
    else:
        rd = _unit(rd)
    return ro, rd


def random_segments(rng, n, *, radii="tapered", length=(0.2, 2.0)):
    p0 = rng.uniform(-1, 1, (n, 3))
    L = rng.uniform(*length, n)
    p1 = p0 + _random_dirs(rng, n) * L[:, None]
    if radii == "tapered":
        r0 = rng.uniform(0.02, 0.3, n)
        r1 = rng.uniform(0.02, 0.3, n)
    elif radii == "equal":
        r0 = rng.uniform(0.02, 0.3, n)
        r1 = r0.copy()
    elif radii == "zero_end":
        r0 = rng.uniform(0.05, 0.3, n)
        r1 = np.zeros(n)
        swap = rng.uniform(size=n) < 0.5  # the zero-radius end on either side
        r0, r1 = np.where(swap, r1, r0), np.where(swap, r0, r1)
    else:
        raise ValueError(radii)
    # Keep clear of the containment switch (|dr| >= L, and the shader's g <= 1e-6 threshold).
    big = np.abs(r1 - r0) > 0.8 * L
    r1 = np.where(big, r0 + np.sign(r1 - r0) * 0.8 * L, r1)
    return p0, np.maximum(r0, 0), p1, np.maximum(r1, 0)


# ---------------------------------------------------------------------------------------------- cases
@pytest.mark.parametrize("radii", ["tapered", "equal", "zero_end"])
def test_random_rays_random_segments(tmp_path, radii):
    rng = np.random.default_rng({"tapered": 11, "equal": 12, "zero_end": 13}[radii])
    p0, r0, p1, r1 = random_segments(rng, N_RAYS, radii=radii)
    ro, rd = rays_at_segments(rng, p0, r0, p1, r1)
    d = probe(tmp_path, ro, rd, 0.0, 1e30, p0, r0, p1, r1)
    res = compare_with_reference(d, min_hits=N_RAYS // 4, min_misses=N_RAYS // 10, label=radii)
    # The set must exercise both caps and the lateral surface.
    u = res["u"][res["hit"]]
    assert (u == 0).sum() > 20 and (u == 1).sum() > 20 and ((u > 0.05) & (u < 0.95)).sum() > 200


def test_non_unit_directions_t_in_units_of_rd(tmp_path):
    rng = np.random.default_rng(21)
    p0, r0, p1, r1 = random_segments(rng, N_RAYS)
    ro, rd = rays_at_segments(rng, p0, r0, p1, r1, scale_rd=True)
    d = probe(tmp_path, ro, rd, 0.0, 1e30, p0, r0, p1, r1)
    compare_with_reference(d, min_hits=N_RAYS // 4, label="non-unit rd")


def test_tmin_tmax_window(tmp_path):
    """Hits are reported only for tmin < t < tmax (t in units of rd)."""
    rng = np.random.default_rng(22)
    p0, r0, p1, r1 = random_segments(rng, N_RAYS)
    ro, rd = rays_at_segments(rng, p0, r0, p1, r1, scale_rd=True)
    hit_full, t_full, _ = ref.intersect(ro.astype(np.float32), rd.astype(np.float32), 0.0, 1e30,
                                        p0.astype(np.float32), r0.astype(np.float32), p1.astype(np.float32),
                                        r1.astype(np.float32))
    # windows around the entry: some contain it, some end before it, some start after it
    t_guess = np.where(hit_full, t_full, rng.uniform(0.5, 5.0, N_RAYS) / np.linalg.norm(rd, axis=1))
    tmin = t_guess * rng.uniform(0.0, 1.3, N_RAYS)
    tmax = tmin + t_guess * rng.uniform(0.05, 1.0, N_RAYS)
    d = probe(tmp_path, ro, rd, tmin, tmax, p0, r0, p1, r1)
    res = compare_with_reference(d, min_hits=N_RAYS // 8, label="tmin/tmax")
    # the window really removed hits that exist for [0, inf)
    assert (hit_full & ~res["hit"]).sum() > N_RAYS // 10


def test_zero_length_segment_is_the_larger_sphere(tmp_path):
    rng = np.random.default_rng(31)
    p0 = rng.uniform(-1, 1, (N_RAYS, 3))
    p1 = p0.copy()
    r0 = rng.uniform(0.05, 0.5, N_RAYS)
    r1 = np.where(rng.uniform(size=N_RAYS) < 0.3, r0, rng.uniform(0.05, 0.5, N_RAYS))
    ro, rd = rays_at_segments(rng, p0, np.maximum(r0, r1), p1, np.maximum(r0, r1), spread=1.6)
    d = probe(tmp_path, ro, rd, 0.0, 1e30, p0, r0, p1, r1)
    res = compare_with_reference(d, min_hits=N_RAYS // 4, min_misses=N_RAYS // 10, label="zero length")
    # u names the sphere that was hit: 0 when sphere 0 is the larger (ties -> 0), else 1
    h = res["hit"] & d["hit"]
    expect_u = np.where(d["r0"] >= d["r1"], 0.0, 1.0)
    assert (d["u"][h] == expect_u[h]).all()


def test_one_sphere_contains_the_other(tmp_path):
    rng = np.random.default_rng(32)
    p0 = rng.uniform(-1, 1, (N_RAYS, 3))
    big = rng.uniform(0.2, 0.6, N_RAYS)
    small = big * rng.uniform(0.0, 0.5, N_RAYS)
    L = (big - small) * rng.uniform(0.0, 0.9, N_RAYS)  # |r1 - r0| > L: sphere 1 strictly inside
    p1 = p0 + _random_dirs(rng, N_RAYS) * L[:, None]
    swap = rng.uniform(size=N_RAYS) < 0.5
    r0, r1 = np.where(swap, small, big), np.where(swap, big, small)
    ro, rd = rays_at_segments(rng, p0, r0, p1, r1)
    d = probe(tmp_path, ro, rd, 0.0, 1e30, p0, r0, p1, r1)
    res = compare_with_reference(d, min_hits=N_RAYS // 4, label="contained")
    h = res["hit"] & d["hit"]
    assert (d["u"][h] == np.where(d["r0"] >= d["r1"], 0.0, 1.0)[h]).all()


def test_rays_parallel_to_the_axis(tmp_path):
    """Rays along +-axis (exactly, in float32), at lateral offsets up to 1.3 rmax, starting beyond an end cap:
    inside the radius they must hit the facing end cap (u = 0 or 1), outside they must miss."""
    rng = np.random.default_rng(41)
    n = N_RAYS
    p0, r0, p1, r1 = random_segments(rng, n, radii=["tapered", "equal"][0])
    equal = rng.uniform(size=n) < 0.4
    r1 = np.where(equal, r0, r1)
    # axis-aligned segments too, where the float32 direction is exactly the axis
    aligned = rng.uniform(size=n) < 0.3
    ax = rng.integers(0, 3, n)
    L = np.linalg.norm(p1 - p0, axis=1)
    e = np.eye(3)[ax] * L[:, None]
    p1 = np.where(aligned[:, None], p0 + e, p1).astype(np.float32).astype(np.float64)
    axis = _unit(p1 - p0)
    forward = rng.uniform(size=n) < 0.5  # travelling p0 -> p1 (enters through cap 0) or back
    rd = np.where(forward[:, None], axis, -axis)
    side = _unit(np.cross(axis, _random_dirs(rng, n)))
    rmax = np.maximum(r0, r1)
    lateral = rng.uniform(0.0, 1.3, n) * rmax
    start = np.where(forward[:, None], p0 - axis * (rmax + 0.5)[:, None], p1 + axis * (rmax + 0.5)[:, None])
    ro = start + side * lateral[:, None]
    d = probe(tmp_path, ro, rd, 0.0, 1e30, p0, r0, p1, r1)
    res = compare_with_reference(d, min_hits=n // 3, min_misses=n // 10, label="parallel")
    # A ray at lateral offset < min(r0, r1) enters through the cap of the end it comes from.
    h = res["hit"] & d["hit"] & ~(np.abs(res["margin"]) < 1e-3 * rmax)
    inner = h & (lateral < 0.95 * np.minimum(r0, r1))
    assert inner.sum() > n // 10
    assert (d["u"][inner & forward] == 0.0).all() and (d["u"][inner & ~forward] == 1.0).all()


def test_origins_inside_report_no_hit(tmp_path):
    """Like hardware LSS, the reported hit is where the ray ENTERS the solid: from inside there is none."""
    rng = np.random.default_rng(51)
    n = N_RAYS
    kinds = ["tapered", "equal", "zero_end"]
    segs = [random_segments(rng, n, radii=k) for k in kinds]
    pick = rng.integers(0, 3, n)
    p0, r0, p1, r1 = (np.choose(pick[:, None] if a.ndim == 2 else pick, [s[i] for s in segs])
                      for i, a in enumerate(segs[0]))
    # a point inside: on the axis at s, moved out by at most 70% of r(s) (strictly inside, by >= 30% of r(s))
    s = rng.uniform(0.05, 0.95, n)
    r_s = r0 + s * (r1 - r0)
    ro = p0 + s[:, None] * (p1 - p0) + _random_dirs(rng, n) * (rng.uniform(0, 0.7, n) * r_s)[:, None]
    rd = _random_dirs(rng, n) * (10.0 ** rng.uniform(-1, 1, n))[:, None]
    d = probe(tmp_path, ro, rd, 0.0, 1e30, p0, r0, p1, r1)
    sdf = signed_distance(d["ro"], d)
    assert (sdf < -0.2 * r_s).all()  # the set is what it claims
    assert not d["hit"].any(), f"{d['hit'].sum()} rays starting inside the round cone reported a hit"
    hit_r, _, _ = ref.intersect(d["ro"], d["rd"], d["tmin"], d["tmax"], d["p0"], d["r0"], d["p1"], d["r1"])
    assert not hit_r.any()


def test_thin_hair_far_from_origin(tmp_path):
    """Human-hair scale (radius 3e-5, segment length ~0.05) at |p| ~ 10, seen from ~3 units away: float32
    positions there have ulp ~1e-6 (3% of the radius), which is exactly where naive formulations (world-space
    quadratic with coefficients ~|p|^2) lose the hair completely. The tolerance logic is unchanged: E from the
    module docstring is ~3e-6 here, so 'grazing' means within ~1/5 radius of the silhouette -- most rays still
    classify strictly, and hits must be found, placed on the surface and carry the right u."""
    rng = np.random.default_rng(61)
    n = N_RAYS
    centre = _unit(rng.normal(size=(n, 3))) * 10.0
    L = rng.uniform(0.02, 0.08, n)
    p0 = centre + _random_dirs(rng, n) * (0.5 * L)[:, None]
    p1 = 2 * centre - p0
    r0 = np.full(n, 3e-5)
    r1 = np.where(rng.uniform(size=n) < 0.5, 3e-5, 2e-5)
    s = rng.uniform(-0.1, 1.1, n)
    c = p0 + s[:, None] * (p1 - p0)
    axis = _unit(p1 - p0)
    view = _unit(np.cross(axis, _random_dirs(rng, n)))  # look roughly across the fibre
    view = _unit(view + 0.5 * rng.normal(size=(n, 3)) * np.array([1, 1, 1]) * 0.3)
    ro = c - view * rng.uniform(2.0, 4.0, n)[:, None]
    side = _unit(np.cross(view, axis))
    aim = c + side * (rng.uniform(-1.5, 1.5, n) * 3e-5)[:, None]
    rd = _unit(aim - ro)
    d = probe(tmp_path, ro, rd, 0.0, 1e30, p0, r0, p1, r1)
    res = compare_with_reference(d, min_hits=n // 3, min_misses=n // 10, max_grazing_fraction=0.01,
                                 label="thin far hair")
    # Most rays that clearly go through the fibre (>= 25% of the radius deep) must be found.
    deep = res["margin"] < -0.25 * 3e-5
    assert deep.sum() > n // 4 and d["hit"][deep].all()
    # Normals: here dn ~ dx / r ~ 3e-7 / 3e-5 = 1% (the generic bound in compare_with_reference is too loose
    # to be checked at this radius), so require 0.1 -- a wrong u or a normal from the wrong piece is ~1.
    h = deep & d["hit"]
    x_ref = d["ro"][h] + res["t"][h][:, None] * d["rd"][h]
    n_ref = ref.normal(x_ref, d["p0"][h], d["p1"][h], res["u"][h][:, None])
    assert np.linalg.norm(d["n"][h] - n_ref, axis=1).max() < 0.1


def test_grazing_rays_at_the_silhouette(tmp_path):
    """Rays aimed at the silhouette, at relative offsets 1e-7 .. 1e-2 of the radius on both sides: whatever
    flips must be within the grazing band (2 E of the surface), everything else must classify exactly."""
    rng = np.random.default_rng(71)
    n = N_RAYS
    p0, r0, p1, r1 = random_segments(rng, n, radii="equal")
    taper = rng.uniform(size=n) < 0.5
    r1 = np.where(taper, r0 * rng.uniform(0.3, 0.9, n), r1)
    axis = _unit(p1 - p0)
    s = rng.uniform(0.1, 0.9, n)
    c = p0 + s[:, None] * (p1 - p0)
    view = _unit(np.cross(axis, _random_dirs(rng, n)))  # perpendicular to the axis
    side = _unit(np.cross(view, axis))
    # on a cone seen perpendicular to its axis the silhouette is at r(s) / sqrt(1 - k^2) from the axis
    L = np.linalg.norm(p1 - p0, axis=1)
    k = (r1 - r0) / L
    r_sil = (r0 + s * (r1 - r0)) / np.sqrt(1.0 - k * k)
    rel = np.where(rng.uniform(size=n) < 0.5, -1.0, 1.0) * 10.0 ** rng.uniform(-7, -2, n)
    aim = c + side * (r_sil * (1.0 + rel))[:, None]
    ro = aim - view * rng.uniform(2.0, 5.0, n)[:, None]
    d = probe(tmp_path, ro, _unit(aim - ro), 0.0, 1e30, p0, r0, p1, r1)
    res = compare_with_reference(d, min_hits=n // 5, min_misses=n // 5, max_grazing_fraction=0.25,
                                 label="silhouette")
    # the set is mostly decidable: offsets above ~1e-5 r are far outside the float32 band
    assert (np.abs(res["margin"]) > 2 * res["E"]).mean() > 0.5


def test_probe_handles_degenerate_inputs(tmp_path):
    """Zero radii, zero direction and NaN-free output for nonsense input: never a hit, never NaN."""
    ro = np.array([[0.5, 0, 1], [0.5, 0, 1], [0.5, 0, 1], [0.5, 0, 1]], float)
    rd = np.array([[0, 0, -1], [0, 0, 0], [0, 0, -1], [0, 0, -1]], float)
    p0 = np.zeros((4, 3))
    p1 = np.array([[1, 0, 0]] * 4, float)
    r0 = np.array([0.0, 0.1, -0.1, 0.1])
    r1 = np.array([0.0, 0.1, -0.2, 0.1])
    tmax = np.array([10.0, 10.0, 10.0, 0.5])  # last: the hit at t = 0.9 is beyond tmax
    d = probe(tmp_path, ro, rd, 0.0, tmax, p0, r0, p1, r1)
    assert not d["hit"].any()
    assert np.isfinite(np.concatenate([d["t"], d["u"], d["n"].ravel()])).all()
    # and the reference's own self-check case, exactly
    d = probe(tmp_path, [[0.5, 0, 1]], [[0, 0, -1]], 0.0, 10.0, [[0, 0, 0]], 0.1, [[1, 0, 0]], 0.1)
    assert d["hit"][0] and abs(d["t"][0] - 0.9) < 1e-6 and abs(d["u"][0] - 0.5) < 1e-6
    assert np.allclose(d["n"][0], [0, 0, 1], atol=1e-6)


# ------------------------------------------------------------------------------------------------ properties
@settings(max_examples=6, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(scale=st.floats(1e-4, 1e2), offset=st.sampled_from([0.0, 1.0, 100.0, 1e4]),
       taper=st.floats(0.0, 1.0), aspect=st.floats(0.05, 1000.0), seed=st.integers(0, 2**31))
def test_property_round_cone_matches_reference(tmp_path, hairpt_path, scale, offset, taper, aspect, seed):
    """Random round cones (radius `scale`, length aspect x radius, taper r1 = r0 (1 - taper), placed `offset`
    from the origin) hit by rays from outside: the shipped intersection agrees with the float64 reference
    within the float32 error model of this module.

    taper reaches 1 (a zero-radius end): hypothesis once found hits off the surface there (scale=1, offset=0,
    taper=1, aspect=40, seed=3) because the seam tolerance let cone roots past the apex, on the quadric's mirror
    nappe; round_cone.glsl now rejects roots whose swept radius is negative."""
    rng = np.random.default_rng(seed)
    n = 256
    r0 = np.full(n, scale)
    r1 = r0 * (1.0 - taper)
    L = min(aspect * scale, 1e4)
    p0 = offset * _unit(rng.normal(size=(1, 3))) + rng.uniform(-scale, scale, (n, 3))
    p1 = p0 + _random_dirs(rng, n) * L
    # keep clear of the one-sphere-contains-the-other switch (|dr| close to L), tested elsewhere
    r1 = np.where(np.abs(r1 - r0) > 0.8 * L, r0 - 0.8 * L, r1)
    ro, rd = rays_at_segments(rng, p0, r0, p1, np.maximum(r1, 0.0))
    d = probe(tmp_path, ro, rd, 0.0, 1e30, p0, r0, p1, np.maximum(r1, 0.0))
    compare_with_reference(d, min_hits=1, max_grazing_fraction=0.05, label="hypothesis")


# ------------------------------------------------------------------------------------------------ end caps
# geometry.end_caps (the native API's VkRayTracingLssPrimitiveEndCapsModeNV, emulated alike): "chained" keeps each
# segment's round cone whole (the union over a strand is the native CHAINED shape, where each vertex's sphere is
# owned by one segment), "none" is the open cone between the two tangency circles (native NONE): a ray whose entry
# into the hull lies on an end sphere misses, and so does every ray at a hull that is a single sphere.
def reference_open_cone(d: dict) -> dict:
    """The float64 reference for end_caps "none", from the capped reference: the entry point is kept only where
    it lies on the lateral surface, i.e. between the tangency planes z_a = -r0 k and z_b = L - r1 k along the
    axis (k = (r1 - r0) / L; tests/reference/round_cone_ref.py's frame). `seam`: entries within the shader's seam
    overlap of a tangency plane (either piece may be reported there), to be treated as ambiguous."""
    hit_c, t_c, u_c = ref.intersect(d["ro"], d["rd"], d["tmin"], d["tmax"], d["p0"], d["r0"], d["p1"], d["r1"])
    axis = d["p1"] - d["p0"]
    L = np.linalg.norm(axis, axis=1)
    dr = d["r1"] - d["r0"]
    rmax = np.maximum(d["r0"], d["r1"])
    one_sphere = (L == 0) | (np.abs(dr) >= L)
    with np.errstate(divide="ignore", invalid="ignore"):
        n = axis / np.where(L > 0, L, 1.0)[:, None]
        k = np.where(L > 0, dr / np.where(L > 0, L, 1.0), 0.0)
    x = d["ro"] + t_c[:, None] * d["rd"]
    z = np.einsum("ij,ij->i", x - d["p0"], n)
    z_a, z_b = -d["r0"] * k, L - d["r1"] * k
    lateral = (z >= z_a) & (z <= z_b) & ~one_sphere
    band = 1e-6 * L + 2e-4 * rmax + 64.0 * error_scale(d)
    seam = hit_c & ~one_sphere & ((np.abs(z - z_a) <= band) | (np.abs(z - z_b) <= band))
    hit = hit_c & lateral
    return {"hit": hit, "t": np.where(hit, t_c, 0.0), "u": np.where(hit, u_c, 0.0), "seam": seam,
            "capped_hit": hit_c, "cap_entry": hit_c & ~lateral}


def compare_open_cone(d: dict, capped: dict, label: str, min_cap_entries: int = 50) -> dict:
    """end_caps "none" on the device against reference_open_cone, and against the capped run of the same rays:
    an open-cone hit is the capped hit itself (same t, u, normal, bit for bit: the same roots, only cap entries
    are dropped), and no ray that misses the capped solid hits the open cone."""
    r = reference_open_cone(d)
    margin = closest_approach(d)
    E = error_scale(d)
    rmax = np.maximum(d["r0"], d["r1"])
    grazing = np.abs(margin) <= 2.0 * E + 1e-6 * rmax
    rd_len = np.linalg.norm(d["rd"], axis=1)
    t_world = r["t"] * rd_len
    near_bounds = r["capped_hit"] & ((np.abs(t_world - d["tmin"] * rd_len) <= 16 * E) |
                                     (np.abs(t_world - d["tmax"] * rd_len) <= 16 * E))
    ambiguous = grazing | near_bounds | r["seam"]
    bad = (r["hit"] != d["hit"]) & ~ambiguous
    assert not bad.any(), (f"{label}: {bad.sum()} of {bad.size} rays disagree with the open-cone reference; first: "
                           f"ray {np.flatnonzero(bad)[0]} ref hit={r['hit'][bad][0]} device hit={d['hit'][bad][0]} "
                           f"cap entry={r['cap_entry'][bad][0]}")
    assert r["cap_entry"].sum() >= min_cap_entries, f"{label}: the set must aim at the caps"
    assert not d["hit"][r["cap_entry"] & ~ambiguous].any(), f"{label}: a ray entering through a missing cap hit"
    # a subset of the capped run, with identical values
    assert not (d["hit"] & ~capped["hit"]).any(), f"{label}: the open cone hit where the capped solid is missed"
    both = d["hit"]
    for key in ("t", "u", "n", "w"):
        assert np.array_equal(d[key][both], capped[key][both]), f"{label}: open-cone {key} differs from capped"
    miss = ~d["hit"]
    assert (d["t"][miss] == 0).all() and (d["u"][miss] == 0).all() and (d["n"][miss] == 0).all()
    return r


@pytest.mark.parametrize("radii", ["tapered", "equal", "zero_end"])
def test_end_caps_none_rays_at_caps_and_bodies(tmp_path, radii):
    """Rays aimed along and beyond the segment (s in [-0.6, 1.6]: many enter through a cap): with end caps the
    round cone as before; without, only lateral entries, each the capped hit itself."""
    rng = np.random.default_rng({"tapered": 81, "equal": 82, "zero_end": 83}[radii])
    p0, r0, p1, r1 = random_segments(rng, N_RAYS, radii=radii)
    ro, rd = rays_at_segments(rng, p0, r0, p1, r1, s_range=(-0.6, 1.6))
    capped = probe(tmp_path, ro, rd, 0.0, 1e30, p0, r0, p1, r1, end_caps="chained")
    res = compare_with_reference(capped, min_hits=N_RAYS // 4, label=f"chained {radii}")
    u = res["u"][res["hit"]]
    assert (u == 0).sum() > 50 and (u == 1).sum() > 50  # the set aims at both caps
    d = probe(tmp_path, ro, rd, 0.0, 1e30, p0, r0, p1, r1, end_caps="none")
    r = compare_open_cone(d, capped, f"none {radii}")
    assert r["hit"].sum() > N_RAYS // 8


def test_end_caps_none_parallel_rays_and_single_spheres(tmp_path):
    """Rays along the axis inside the smaller radius enter through a cap: without caps they miss; a hull that is
    one sphere (zero length, one sphere inside the other) has no open surface: every ray misses."""
    rng = np.random.default_rng(84)
    n = N_RAYS
    p0, r0, p1, r1 = random_segments(rng, n)
    axis = _unit(p1 - p0)
    forward = rng.uniform(size=n) < 0.5
    rd = np.where(forward[:, None], axis, -axis)
    side = _unit(np.cross(axis, _random_dirs(rng, n)))
    rmax = np.maximum(r0, r1)
    lateral = rng.uniform(0.0, 1.3, n) * rmax
    start = np.where(forward[:, None], p0 - axis * (rmax + 0.5)[:, None], p1 + axis * (rmax + 0.5)[:, None])
    ro = start + side * lateral[:, None]
    capped = probe(tmp_path, ro, rd, 0.0, 1e30, p0, r0, p1, r1, end_caps="chained")
    compare_with_reference(capped, min_hits=n // 3, label="parallel chained")
    d = probe(tmp_path, ro, rd, 0.0, 1e30, p0, r0, p1, r1, end_caps="none")
    compare_open_cone(d, capped, "parallel none")
    # inside both tangency circles (radius r sqrt(1 - k^2), k = dr / L): the entry is on the facing cap
    k = (r1 - r0) / np.linalg.norm(p1 - p0, axis=1)
    inner = lateral < 0.95 * np.minimum(r0, r1) * np.sqrt(1.0 - k * k)
    assert inner.sum() > n // 10 and capped["hit"][inner].all() and not d["hit"][inner].any()

    # zero-length segments and contained spheres: hits with caps, none without
    p0 = rng.uniform(-1, 1, (n, 3))
    big = rng.uniform(0.2, 0.6, n)
    L = np.where(rng.uniform(size=n) < 0.5, 0.0, big * rng.uniform(0.0, 0.4, n))
    p1 = p0 + _random_dirs(rng, n) * L[:, None]
    r0, r1 = big, big * rng.uniform(0.0, 0.5, n)
    ro, rd = rays_at_segments(rng, p0, r0, p1, r1)
    capped = probe(tmp_path, ro, rd, 0.0, 1e30, p0, r0, p1, r1, end_caps="chained")
    compare_with_reference(capped, min_hits=n // 4, label="one sphere chained")
    d = probe(tmp_path, ro, rd, 0.0, 1e30, p0, r0, p1, r1, end_caps="none")
    assert not d["hit"].any(), f"{d['hit'].sum()} hits on single-sphere hulls without end caps"


def _strand_hits(d: dict, n: int, k: int):
    """Nearest hit over the k segments of each of n strands (probe rows are segment-major: row j * n + i)."""
    t = np.where(d["hit"], d["t"], np.inf).reshape(k, n)
    j = np.argmin(t, axis=0)
    return np.isfinite(t.min(axis=0)), t.min(axis=0), j


@pytest.mark.parametrize("end_caps", ["chained", "none"])
def test_joints_of_a_bent_strand(tmp_path, end_caps):
    """Two segments meeting at a vertex at 20..70 degrees, rays aimed at the joint sphere from all sides (within
    0.8 of its radius of the vertex: well inside the strand). Each segment agrees with its own reference in the
    mode's shape; the strand (nearest over both segments) then is: chained -- every such ray hits (the joint is
    closed by the vertex's sphere; with one owner in native CHAINED the union is the same), and the hit is the
    reference's nearest over both capped segments; none -- the open cones leave a wedge on the outer side of the
    bend that rays go through (native NONE: "chain boundaries have no influence"), so some rays miss there."""
    rng = np.random.default_rng(91 if end_caps == "chained" else 92)
    n = 1500
    joint = rng.uniform(-1, 1, (n, 3))
    a_dir = _random_dirs(rng, n)
    perp = _unit(np.cross(a_dir, _random_dirs(rng, n)))
    bend = np.radians(rng.uniform(20, 70, n))
    b_dir = np.cos(bend)[:, None] * a_dir + np.sin(bend)[:, None] * perp
    la, lb = rng.uniform(0.4, 1.0, n), rng.uniform(0.4, 1.0, n)
    r_j = rng.uniform(0.03, 0.1, n)
    ra = r_j * rng.uniform(1.0, 1.3, n)   # a root-to-tip taper across the joint
    rb = r_j * rng.uniform(0.7, 1.0, n)
    q0, q1, q2 = joint - a_dir * la[:, None], joint, joint + b_dir * lb[:, None]
    aim = joint + _random_dirs(rng, n) * (rng.uniform(0.0, 0.8, n) * r_j)[:, None]
    # from outside, biased towards the outer side of the bend (where open cones leave their gap)
    outer = _unit(a_dir - b_dir)
    ro = aim + _unit(_random_dirs(rng, n) + 1.5 * outer) * rng.uniform(1.5, 3.0, n)[:, None]
    rd = _unit(aim - ro)
    # rows: segment a for every strand, then segment b
    P0, P1 = np.concatenate([q0, q1]), np.concatenate([q1, q2])
    R0, R1 = np.concatenate([ra, r_j]), np.concatenate([r_j, rb])
    RO, RD = np.concatenate([ro, ro]), np.concatenate([rd, rd])
    capped = probe(tmp_path, RO, RD, 0.0, 1e30, P0, R0, P1, R1, end_caps="chained")
    res = compare_with_reference(capped, min_hits=n // 2, label="joint chained", max_grazing_fraction=0.01)
    hit_s, t_s, _ = _strand_hits(capped, n, 2)
    if end_caps == "chained":
        assert hit_s.all(), f"{(~hit_s).sum()} of {n} rays through the joint sphere miss the chained strand"
        t_ref = np.where(res["hit"], res["t"], np.inf).reshape(2, n).min(axis=0)
        E = error_scale(capped).reshape(2, n).max(axis=0)
        assert np.all(np.abs(t_s - t_ref) <= 16 * E + 1e-6), "strand hit differs from the reference's nearest"
        return
    d = probe(tmp_path, RO, RD, 0.0, 1e30, P0, R0, P1, R1, end_caps="none")
    r = compare_open_cone(d, capped, "joint none", min_cap_entries=n // 4)
    hit_o, _, _ = _strand_hits(d, n, 2)
    ref_hit = r["hit"].reshape(2, n).any(axis=0)
    amb = r["seam"].reshape(2, n).any(axis=0)
    assert np.array_equal(hit_o[~amb], ref_hit[~amb])
    gap = ~hit_o & ~amb
    assert gap.sum() > 10, "open cones at a bend must leave the native NONE gap"
    assert hit_o.sum() > n // 4


def test_u_from_the_hit_point_matches_the_intersection(tmp_path):
    """hair.rchit recomputes u of a native LSS hit from the hit point and the two spheres (round_cone_u_at;
    ProbeHit.result.w runs it on the probe's own hit point): it must agree with the u the intersection reports,
    within the u error model of compare_with_reference (32 E / (L g)), on the body and exactly 0 / 1 on the caps
    away from the seams. Emulated hits keep the intersection's own u (images unchanged)."""
    rng = np.random.default_rng(93)
    p0, r0, p1, r1 = random_segments(rng, N_RAYS)
    ro, rd = rays_at_segments(rng, p0, r0, p1, r1, s_range=(-0.4, 1.4), scale_rd=True)
    d = probe(tmp_path, ro, rd, 0.0, 1e30, p0, r0, p1, r1)
    res = compare_with_reference(d, min_hits=N_RAYS // 4, label="u from geometry")
    h = d["hit"]
    L = np.linalg.norm(d["p1"] - d["p0"], axis=1)
    g = 1.0 - ((d["r1"] - d["r0"]) / L) ** 2
    tol = 32.0 * res["E"] / (L * g) + 1e-6
    assert ((d["w"][h] >= 0) & (d["w"][h] <= 1)).all()
    du = np.abs(d["w"] - d["u"])
    assert np.all(du[h] <= tol[h]), f"worst |u_geom - u| / tol = {np.max(du[h] / tol[h]):.3g}"
    op = reference_open_cone(d)
    cap = h & op["cap_entry"] & ~op["seam"]
    assert cap.sum() > 50 and np.array_equal(d["w"][cap], d["u"][cap])
    # and against the reference's u, for deep hits (the same bound)
    deep = res["deep"] & h
    assert np.all(np.abs(d["w"] - res["u"])[deep] <= tol[deep])
