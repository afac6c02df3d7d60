"""hairlook: float64 reference for the emulated linear-swept-sphere (round cone) intersection.

Independent of shaders/round_cone.glsl: the segment is put in its own frame (axis = +z from sphere 0), the
lateral surface is written as an explicit truncated cone rho(z) = rho_a + m (z - z_a) between the two
tangency circles, each end sphere contributes its outer cap (z <= z_a or z >= z_b), and the hit is the nearest
FRONT-FACING crossing (ray direction . outward normal < 0) with tmin < t < tmax. For a convex solid that is
the entry point, so rays starting inside report nothing, as hardware LSS does.

Tangency circles: the sphere of centre z_c = s L and radius r(s) = r0 + s (r1 - r0) touches the hull on the
circle z = s L - r(s) k, rho = r(s) sqrt(1 - k^2), k = (r1 - r0) / L. Hence u = s = (z + r0 k) / (L (1 - k^2))
on the lateral surface, 0 on the cap of sphere 0, 1 on the cap of sphere 1.
"""

import numpy as np


def _frame(axis):
    """Orthonormal (e1, e2, e3) with e3 = axis."""
    e3 = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(e3[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(helper, e3)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(e3, e1)
    return np.stack([e1, e2, e3])  # rows: world -> local


def _quadratic_roots(a, b, c):
    """Real roots of a t^2 + b t + c = 0 (float64, stable form); handles a == 0."""
    if a == 0.0:
        return [] if b == 0.0 else [-c / b]
    disc = b * b - 4.0 * a * c
    if disc < 0.0:
        return []
    q = -0.5 * (b + np.copysign(np.sqrt(disc), b))
    if q == 0.0:
        return [0.0]
    return [q / a, c / q]


def _sphere_crossings(o, d, centre, r):
    """(t, outward normal) of the line o + t d with a sphere."""
    if r <= 0.0:
        return []
    oc = o - centre
    out = []
    for t in _quadratic_roots(d @ d, 2.0 * (oc @ d), oc @ oc - r * r):
        x = o + t * d
        out.append((t, (x - centre) / r, x))
    return out


def intersect_scalar(ro, rd, tmin, tmax, p0, r0, p1, r1):
    """One ray: returns (hit, t, u); t in units of rd."""
    ro = np.asarray(ro, float)
    rd = np.asarray(rd, float)
    p0 = np.asarray(p0, float)
    p1 = np.asarray(p1, float)
    r0 = max(float(r0), 0.0)
    r1 = max(float(r1), 0.0)
    if r0 <= 0.0 and r1 <= 0.0 or not (rd @ rd > 0.0):
        return False, 0.0, 0.0

    axis = p1 - p0
    L = float(np.linalg.norm(axis))
    cands = []  # (t, u, outward normal)
    if L == 0.0 or abs(r1 - r0) >= L:
        # One sphere contains the other (or zero length): the larger sphere.
        big0 = r0 >= r1
        for t, n, _ in _sphere_crossings(ro, rd, p0 if big0 else p1, r0 if big0 else r1):
            cands.append((t, 0.0 if big0 else 1.0, n))
    else:
        R = _frame(axis)
        o_f = R @ (ro - p0)
        D = R @ rd
        k = (r1 - r0) / L
        ck = np.sqrt(1.0 - k * k)
        z_a, z_b = -r0 * k, L - r1 * k
        rho_a, rho_b = r0 * ck, r1 * ck
        m = (rho_b - rho_a) / (z_b - z_a)
        # x^2 + y^2 = (rho_a + m (z - z_a))^2 along o_f + t D
        e = rho_a + m * (o_f[2] - z_a)
        a = D[0] ** 2 + D[1] ** 2 - (m * D[2]) ** 2
        b = 2.0 * (o_f[0] * D[0] + o_f[1] * D[1] - m * D[2] * e)
        c = o_f[0] ** 2 + o_f[1] ** 2 - e * e
        for t in _quadratic_roots(a, b, c):
            X = o_f + t * D
            if z_a <= X[2] <= z_b:
                rho = rho_a + m * (X[2] - z_a)
                n_loc = np.array([X[0], X[1], -m * rho])
                nn = np.linalg.norm(n_loc)
                if nn == 0.0:
                    continue
                u = (X[2] + r0 * k) / (L * (1.0 - k * k))
                cands.append((t, min(max(u, 0.0), 1.0), R.T @ (n_loc / nn)))
        for t, n, x in _sphere_crossings(ro, rd, p0, r0):
            if (R @ (x - p0))[2] <= z_a:
                cands.append((t, 0.0, n))
        for t, n, x in _sphere_crossings(ro, rd, p1, r1):
            if (R @ (x - p0))[2] >= z_b:
                cands.append((t, 1.0, n))

    best = None
    for t, u, n in cands:
        if tmin < t < tmax and rd @ n < 0.0 and (best is None or t < best[0]):
            best = (t, u)
    if best is None:
        return False, 0.0, 0.0
    return True, float(best[0]), float(best[1])


def intersect(ro, rd, tmin, tmax, p0, r0, p1, r1):
    """Vectorised over rays (broadcasting): ro, rd, p0, p1 are (..., 3); tmin, tmax, r0, r1 are (...).

    Returns (hit bool array, t, u); t = u = 0 where there is no hit.
    """
    ro, rd, p0, p1 = (np.asarray(x, float) for x in (ro, rd, p0, p1))
    tmin, tmax, r0, r1 = (np.asarray(x, float) for x in (tmin, tmax, r0, r1))
    shape = np.broadcast_shapes(ro.shape[:-1], rd.shape[:-1], p0.shape[:-1], p1.shape[:-1],
                                tmin.shape, tmax.shape, r0.shape, r1.shape)
    ro, rd, p0, p1 = (np.broadcast_to(x, shape + (3,)).reshape(-1, 3) for x in (ro, rd, p0, p1))
    tmin, tmax, r0, r1 = (np.broadcast_to(x, shape).reshape(-1) for x in (tmin, tmax, r0, r1))
    n = ro.shape[0]
    hit = np.zeros(n, bool)
    t = np.zeros(n)
    u = np.zeros(n)
    for i in range(n):
        hit[i], t[i], u[i] = intersect_scalar(ro[i], rd[i], tmin[i], tmax[i], p0[i], r0[i], p1[i], r1[i])
    return hit.reshape(shape), t.reshape(shape), u.reshape(shape)


def normal(hit_point, p0, p1, u):
    """Outward unit normal: away from the centre of the swept sphere c(u) touching the hit."""
    c = (1.0 - u) * np.asarray(p0, float) + u * np.asarray(p1, float)
    v = np.asarray(hit_point, float) - c
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def signed_distance(x, p0, r0, p1, r1, iters=200):
    """Distance from x to the round cone (negative inside) by minimising |x - c(s)| - r(s) over s in [0, 1]
    (a convex function of s): an independent check of inside/outside and of u."""
    x, p0, p1 = (np.asarray(v, float) for v in (x, p0, p1))
    def f(s):
        return np.linalg.norm(x - (p0 + s * (p1 - p0))) - (r0 + s * (r1 - r0))
    lo, hi = 0.0, 1.0
    for _ in range(iters):
        a, b = lo + (hi - lo) / 3.0, hi - (hi - lo) / 3.0
        if f(a) <= f(b):
            hi = b
        else:
            lo = a
    s = 0.5 * (lo + hi)
    return f(s), s


if __name__ == "__main__":
    # Cylinder along x, radius 0.1: a ray down -z through the middle hits the top at t = 0.9, u = 0.5.
    ok, t, u = intersect_scalar([0.5, 0, 1], [0, 0, -1], 0.0, 10.0, [0, 0, 0], 0.1, [1, 0, 0], 0.1)
    assert ok and abs(t - 0.9) < 1e-12 and abs(u - 0.5) < 1e-12, (ok, t, u)
    # Non-unit direction: t scales with 1 / |rd|.
    ok, t, u = intersect_scalar([0.5, 0, 1], [0, 0, -2], 0.0, 10.0, [0, 0, 0], 0.1, [1, 0, 0], 0.1)
    assert ok and abs(t - 0.45) < 1e-12
    # Origin inside: no hit.
    assert not intersect_scalar([0.5, 0, 0], [0, 0, 1], 0.0, 10.0, [0, 0, 0], 0.1, [1, 0, 0], 0.1)[0]
    # End cap: a ray along -x hits sphere 1 at x = 1.1 with u = 1.
    ok, t, u = intersect_scalar([3, 0, 0], [-1, 0, 0], 0.0, 10.0, [0, 0, 0], 0.1, [1, 0, 0], 0.1)
    assert ok and abs(t - 1.9) < 1e-12 and u == 1.0
    # Contained sphere: only the big sphere.
    ok, t, u = intersect_scalar([0, 0, 2], [0, 0, -1], 0.0, 10.0, [0, 0, 0], 1.0, [0.2, 0, 0], 0.1)
    assert ok and abs(t - 1.0) < 1e-12 and u == 0.0
    # Tapered cone, random rays: the hit lies on the surface (sdf ~ 0) and u matches the touching sphere.
    rng = np.random.default_rng(1)
    p0, r0, p1, r1 = np.array([0.0, 0, 0]), 0.3, np.array([1.0, 0.2, 0]), 0.1
    n_hits = 0
    for _ in range(300):
        ro = rng.normal(size=3) * 2.0
        rd = (rng.uniform(-0.3, 1.3) * (p1 - p0) + p0 + rng.normal(size=3) * 0.2) - ro
        ok, t, u = intersect_scalar(ro, rd, 0.0, 1e30, p0, r0, p1, r1)
        if ok:
            n_hits += 1
            d, s = signed_distance(ro + t * rd, p0, r0, p1, r1)
            assert abs(d) < 1e-9 and abs(s - u) < 1e-6, (d, s, u)
            assert signed_distance(ro, p0, r0, p1, r1)[0] > 0.0
    assert n_hits > 100
    hit, t, u = intersect(np.zeros((4, 3)) + [0.5, 0, 1], [0, 0, -1], 0.0, 10.0, [0, 0, 0], 0.1, [1, 0, 0], 0.1)
    assert hit.all() and np.allclose(t, 0.9)
    print("round_cone_ref: self-check passed")
