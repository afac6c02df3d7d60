"""Strand-root skinning: binding to the nearest mesh triangle and the CPU reference of the GPU pass.

Binding record per strand (16 bytes, the seed's ``hairRootSkinningInfo_t``), uint32 each:
  x  idxTriangle      index of the nearest triangle of the parent mesh (to the strand's first vertex)
  y  barycentrics     GLSL packUnorm2x16(b0, b1) (b0 low 16 bits): weights of the triangle's vertices 0 and 1
                      of the closest point; b2 = 1 - b0 - b1 is rebuilt (quantisation 1/65535)
  z  triangleNormal   GLSL packSnorm2x16(oct_encode(N)) of the REST triangle's unit normal
  w  triangleTangent  GLSL packSnorm2x16(oct_encode(T)) of the REST triangle's unit tangent
Triangle frame: T = normalize(v1 - v0), N = normalize((v1 - v0) x (v2 - v0)), B = N x T.

Deformation (``skin_strands_reference``, what the GPU pass does): with F = [T B N] (columns),
  F_rest  from the record (decoded; T made orthogonal to N),
  F_def   from the DEFORMED triangle, passed through the same octahedral encode/decode and orthogonalisation,
  r_rest / r_def the barycentric point on the rest / deformed triangle,
  x' = r_def + F_def F_rest^T (x - r_rest) for every vertex x of the strand (radius unchanged).
Quantising F_def like F_rest makes the rest pose reproduce the input exactly (F_def == F_rest bit for bit).

Octahedral precision: a unit vector round-trips within 6.6e-5 rad: the snorm16 error per component is at most
0.5/32767 = 1.53e-5, which moves the point on the octahedron |x|+|y|+|z| = 1 by at most sqrt(6) * 1.53e-5,
and normalising a point at least 1/sqrt(3) from the origin magnifies that by at most sqrt(3).
"""

from __future__ import annotations

import numpy as np

from hairlook.errors import AssetError

OCT_BOUND_RAD = 6.6e-5
BARY_BOUND = 0.5 / 65535.0


# ------------------------------------------------------------------------------------------------ packing
def _sign_not_zero(v: np.ndarray) -> np.ndarray:
    return np.where(v >= 0.0, 1.0, -1.0)


def oct_encode(n: np.ndarray) -> np.ndarray:
    """uint32 per unit vector: packSnorm2x16 of its octahedral coordinates."""
    n = np.asarray(n, np.float64).reshape(-1, 3)
    p = n[:, :2] / np.maximum(np.abs(n).sum(axis=1, keepdims=True), 1e-30)
    lower = n[:, 2] < 0
    folded = (1.0 - np.abs(p[:, ::-1])) * _sign_not_zero(p)
    p = np.where(lower[:, None], folded, p)
    return pack_snorm2x16(p)


def oct_decode(u: np.ndarray) -> np.ndarray:
    e = unpack_snorm2x16(u)
    n = np.stack([e[:, 0], e[:, 1], 1.0 - np.abs(e[:, 0]) - np.abs(e[:, 1])], axis=1)
    t = np.maximum(-n[:, 2], 0.0)
    n[:, 0] += np.where(n[:, 0] >= 0.0, -t, t)
    n[:, 1] += np.where(n[:, 1] >= 0.0, -t, t)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def pack_snorm2x16(v: np.ndarray) -> np.ndarray:
    q = np.round(np.clip(v, -1.0, 1.0) * 32767.0).astype(np.int64) & 0xFFFF
    return (q[:, 0] | (q[:, 1] << 16)).astype(np.uint32)


def unpack_snorm2x16(u: np.ndarray) -> np.ndarray:
    u = np.asarray(u, np.uint32).reshape(-1).astype(np.int64)
    lo, hi = (u & 0xFFFF), (u >> 16) & 0xFFFF
    s = np.stack([lo, hi], axis=1)
    s = np.where(s >= 0x8000, s - 0x10000, s).astype(np.float64)
    return np.maximum(s / 32767.0, -1.0)


def pack_barycentrics(b: np.ndarray) -> np.ndarray:
    """uint32 per point: packUnorm2x16(b0, b1)."""
    b = np.asarray(b, np.float64).reshape(-1, 3)
    q = np.round(np.clip(b[:, :2], 0.0, 1.0) * 65535.0).astype(np.int64)
    return (q[:, 0] | (q[:, 1] << 16)).astype(np.uint32)


def unpack_barycentrics(u: np.ndarray) -> np.ndarray:
    u = np.asarray(u, np.uint32).reshape(-1).astype(np.int64)
    x, y = (u & 0xFFFF) / 65535.0, ((u >> 16) & 0xFFFF) / 65535.0
    return np.stack([x, y, 1.0 - x - y], axis=1)


# ------------------------------------------------------------------------------------------------ geometry
def triangle_frames(positions: np.ndarray, indices: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, T) unit normal and tangent of the given triangles (float64 [n, 3] each)."""
    p = positions.astype(np.float64)
    i = indices.astype(np.int64)[tri]
    e1, e2 = p[i[:, 1]] - p[i[:, 0]], p[i[:, 2]] - p[i[:, 0]]
    n = np.cross(e1, e2)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    t = e1 / np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-300)
    return n, t


def closest_points_on_triangles(p, a, b, c) -> tuple[np.ndarray, np.ndarray]:
    """Closest point of each triangle (a, b, c) to p (all [n, 3] float64) and its barycentrics [n, 3]
    (Ericson, Real-Time Collision Detection 5.1.5, vectorised over the seven Voronoi regions)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    n = p.shape[0]
    bary = np.empty((n, 3))
    done = np.zeros(n, bool)

    def put(mask, w0, w1, w2):
        m = mask & ~done
        bary[m, 0], bary[m, 1], bary[m, 2] = w0[m] if np.ndim(w0) else w0, w1[m] if np.ndim(w1) else w1, \
            w2[m] if np.ndim(w2) else w2
        done[m] = True

    with np.errstate(divide="ignore", invalid="ignore"):
        put((d1 <= 0) & (d2 <= 0), 1.0, 0.0, 0.0)                                       # vertex a
        put((d3 >= 0) & (d4 <= d3), 0.0, 1.0, 0.0)                                      # vertex b
        v = d1 / (d1 - d3)
        put((vc <= 0) & (d1 >= 0) & (d3 <= 0), 1 - v, v, 0.0)                           # edge ab
        put((d6 >= 0) & (d5 <= d6), 0.0, 0.0, 1.0)                                      # vertex c
        w = d2 / (d2 - d6)
        put((vb <= 0) & (d2 >= 0) & (d6 <= 0), 1 - w, 0.0, w)                           # edge ac
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        put((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), 0.0, 1 - w, w)             # edge bc
        denom = va + vb + vc
        v, w = vb / denom, vc / denom
        put(np.ones(n, bool), 1 - v - w, v, w)                                          # face
    bary = np.nan_to_num(bary, nan=1.0 / 3.0)
    q = bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c
    return q, bary


def nearest_triangles(points: np.ndarray, positions: np.ndarray, indices: np.ndarray,
                      chunk: int = 8192) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact nearest triangle of every point: (triangle index int64[n], barycentrics [n, 3], distance [n]).

    Candidates are the k nearest triangle centroids (scipy cKDTree); a point's answer is certain once its best
    exact distance d satisfies d <= (k-th centroid distance) - (largest centroid-to-vertex distance), because
    no other triangle can then be closer. Uncertain points retry with 4k candidates, up to all triangles."""
    from scipy.spatial import cKDTree

    p = positions.astype(np.float64)
    idx = indices.astype(np.int64)
    e = np.cross(p[idx[:, 1]] - p[idx[:, 0]], p[idx[:, 2]] - p[idx[:, 0]])
    valid = np.flatnonzero(np.linalg.norm(e, axis=1) > 1e-20)
    if valid.size == 0:
        raise AssetError("skinning: the mesh has no triangle of non-zero area")
    tri = idx[valid]
    v0, v1, v2 = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
    cen = (v0 + v1 + v2) / 3.0
    r_max = float(np.sqrt(np.max(np.stack([((v - cen) ** 2).sum(axis=1) for v in (v0, v1, v2)]))))
    tree = cKDTree(cen)
    q = np.asarray(points, np.float64).reshape(-1, 3)
    n = q.shape[0]
    best_t = np.zeros(n, np.int64)
    best_b = np.zeros((n, 3))
    best_d = np.full(n, np.inf)
    todo = np.arange(n)
    k = min(8, valid.size)
    while todo.size:
        still = []
        for s in range(0, todo.size, chunk):
            ids = todo[s:s + chunk]
            dist_c, cand = tree.query(q[ids], k=k)
            dist_c, cand = dist_c.reshape(ids.size, k), cand.reshape(ids.size, k)
            flat = cand.reshape(-1)
            pp = np.repeat(q[ids], k, axis=0)
            cp, bary = closest_points_on_triangles(pp, v0[flat], v1[flat], v2[flat])
            d = np.linalg.norm(pp - cp, axis=1).reshape(ids.size, k)
            j = np.argmin(d, axis=1)
            rows = np.arange(ids.size)
            best_d[ids] = d[rows, j]
            best_t[ids] = cand[rows, j]
            best_b[ids] = bary.reshape(ids.size, k, 3)[rows, j]
            if k < valid.size:
                unsure = best_d[ids] > dist_c[:, -1] - r_max
                still.append(ids[unsure])
        todo = np.concatenate(still) if still else np.zeros(0, np.int64)
        k = min(4 * k, valid.size)
    return valid[best_t], best_b, best_d


def bind_strands(roots: np.ndarray, positions: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Skin records uint32[S, 4] for strand roots (the first vertex of each strand)."""
    tri, bary, _ = nearest_triangles(roots, positions, indices)
    n, t = triangle_frames(positions, indices, tri)
    out = np.empty((tri.shape[0], 4), np.uint32)
    out[:, 0] = tri.astype(np.uint32)
    out[:, 1] = pack_barycentrics(bary)
    out[:, 2] = oct_encode(n)
    out[:, 3] = oct_encode(t)
    return out


def _frame(n: np.ndarray, t: np.ndarray) -> np.ndarray:
    """[n, 3, 3] matrices with columns (T, B, N); T is made orthogonal to N."""
    t = t - np.einsum("ij,ij->i", t, n)[:, None] * n
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)
    b = np.cross(n, t)
    return np.stack([t, b, n], axis=2)


def skin_strands_reference(rest_vertices: np.ndarray, strand_offsets: np.ndarray, skin: np.ndarray,
                           rest_mesh, deformed_mesh) -> np.ndarray:
    """Deformed strand vertices (same shape as ``rest_vertices``: [N, 3] or [N, 4] with radius in w, kept).

    rest_mesh / deformed_mesh: objects with ``positions`` [V, 3] and ``indices`` [T, 3] (same topology)."""
    rv = np.asarray(rest_vertices)
    off = np.asarray(strand_offsets, np.int64)
    skin = np.asarray(skin, np.uint32).reshape(-1, 4)
    counts = np.diff(off)
    tri = skin[:, 0].astype(np.int64)
    bary = unpack_barycentrics(skin[:, 1])
    f_rest = _frame(oct_decode(skin[:, 2]), oct_decode(skin[:, 3]))
    n_def, t_def = triangle_frames(deformed_mesh.positions, deformed_mesh.indices, tri)
    f_def = _frame(oct_decode(oct_encode(n_def)), oct_decode(oct_encode(t_def)))
    ri = np.asarray(rest_mesh.indices, np.int64)[tri]
    di = np.asarray(deformed_mesh.indices, np.int64)[tri]
    rp, dp = rest_mesh.positions.astype(np.float64), deformed_mesh.positions.astype(np.float64)
    r_rest = np.einsum("sk,skc->sc", bary, rp[ri])
    r_def = np.einsum("sk,skc->sc", bary, dp[di])
    m = np.einsum("sij,skj->sik", f_def, f_rest)                                   # F_def F_rest^T
    strand = np.repeat(np.arange(counts.shape[0]), counts)
    x = rv[:, :3].astype(np.float64) - r_rest[strand]
    y = np.einsum("nij,nj->ni", m[strand], x) + r_def[strand]
    out = rv.astype(np.float32, copy=True)
    out[:, :3] = y.astype(np.float32)
    return out
