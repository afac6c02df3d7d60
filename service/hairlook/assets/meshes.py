"""Opaque meshes: the builtin UV sphere, Wavefront OBJ files and USD Mesh prims (usd.py)."""

from __future__ import annotations

import io
import math
from array import array
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hairlook.assets.access import AccessPolicy, resolve_asset_path
from hairlook.assets.numeric import FLOAT32_MAX, quiet_numpy, to_float32
from hairlook.errors import AssetError
from hairlook.schema.limits import Budget, InputRefused, budget_or_default, open_regular
from hairlook.schema.sources import parse_mesh_source


@dataclass
class Mesh:
    positions: np.ndarray  # float32[V,3]
    normals: np.ndarray    # float32[V,3], unit
    indices: np.ndarray    # uint32[T,3], counter-clockwise seen from outside

    @property
    def num_vertices(self) -> int:
        return int(self.positions.shape[0])

    @property
    def num_triangles(self) -> int:
        return int(self.indices.shape[0])


def uv_sphere(radius: float = 1.0, center=(0.0, 0.0, 0.0), n_lon: int = 64, n_lat: int = 32) -> Mesh:
    """UV sphere with single pole vertices and smooth (radial) normals."""
    theta = np.linspace(0.0, np.pi, n_lat + 1)[1:-1]                  # ring polar angles (no poles)
    phi = np.linspace(0.0, 2.0 * np.pi, n_lon, endpoint=False)
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    ring = np.stack([st * np.cos(phi)[None, :], st * np.sin(phi)[None, :],
                     np.broadcast_to(ct, (len(theta), n_lon))], axis=-1).reshape(-1, 3)
    n = np.concatenate([[[0.0, 0.0, 1.0]], ring, [[0.0, 0.0, -1.0]]])
    top, bottom = 0, n.shape[0] - 1
    n_rings = n_lat - 1

    def vid(r, j):
        return 1 + r * n_lon + (j % n_lon)

    j = np.arange(n_lon)
    tris = [np.stack([np.full(n_lon, top), vid(0, j), vid(0, j + 1)], axis=1)]
    r = np.arange(n_rings - 1)[:, None]
    a, b, c, d = vid(r, j), vid(r, j + 1), vid(r + 1, j), vid(r + 1, j + 1)
    tris.append(np.stack([a, c, d], axis=-1).reshape(-1, 3))
    tris.append(np.stack([a, d, b], axis=-1).reshape(-1, 3))
    tris.append(np.stack([np.full(n_lon, bottom), vid(n_rings - 1, j + 1), vid(n_rings - 1, j)], axis=1))
    idx = np.concatenate(tris).astype(np.uint32)
    pos = n * radius + np.asarray(center, np.float64)
    return Mesh(pos.astype(np.float32), n.astype(np.float32), idx)


def vertex_normals(positions: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Area-weighted per-vertex normals (unnormalised face cross products summed per vertex)."""
    p = positions.astype(np.float64)
    i = indices.astype(np.int64)
    fn = np.cross(p[i[:, 1]] - p[i[:, 0]], p[i[:, 2]] - p[i[:, 0]])   # |fn| = 2 * area
    acc = np.zeros_like(p)
    for k in range(3):
        np.add.at(acc, i[:, k], fn)
    ln = np.linalg.norm(acc, axis=1, keepdims=True)
    out = np.where(ln > 1e-30, acc / np.maximum(ln, 1e-30), np.array([0.0, 0.0, 1.0]))
    return out.astype(np.float32)


_MAX_OBJ_LINE = 1 << 20       # bytes of one OBJ line (a polygon of ~100 k corners)


@quiet_numpy
def read_obj(path: str | Path, *, budget: Budget | None = None, policy: AccessPolicy | None = None,
             max_points: int | None = None) -> Mesh:
    """Read v / vn / f from an OBJ file. Polygons become triangle fans; v, v/vt, v//vn and v/vt/vn corners and
    negative (relative) indices are accepted. Normals are used when every corner has one, otherwise
    area-weighted vertex normals are computed.

    The path goes through the access policy; the file's size is checked against the budget's max_asset_bytes
    before it is read, and it is read line by line (at most 1 MiB a line) into compact arrays, the vertex and
    normal counts checked against ``max_points`` (None: the budget's limit) and the triangles against twice that as
    they grow. Coordinates must fit float32 (an AssetError names the line otherwise)."""
    budget = budget_or_default(budget)
    name = str(path)
    limit = budget.point_limit(max_points, name)
    real = resolve_asset_path(path, None, policy, max_bytes=budget.max_asset_bytes, what="OBJ file")
    try:
        f, _ = open_regular(real, budget.max_asset_bytes, nofollow=True)
    except InputRefused as e:
        raise AssetError(f"{name}: cannot read OBJ file: {e}") from None
    verts = array("d")
    norms = array("d")
    cv = array("q")
    cn = array("q")
    max_corners = 3 * 2 * limit
    lineno = 0
    with f:
        stream = io.BufferedReader(f, 1 << 16)
        while True:
            try:
                raw = stream.readline(_MAX_OBJ_LINE + 1)
            except OSError as e:
                raise AssetError(f"{name}: cannot read OBJ file: {e.strerror or e}") from None
            if not raw:
                break
            lineno += 1
            if len(raw) > _MAX_OBJ_LINE:
                raise AssetError(f"{name}:{lineno}: line longer than {_MAX_OBJ_LINE} bytes")
            line = raw.decode("utf-8", "replace")
            parts = line.split()
            if not parts or parts[0].startswith("#"):
                continue
            tag = parts[0]
            try:
                if tag == "v" or tag == "vn":
                    xyz = [float(x) for x in parts[1:4]]
                    if len(xyz) != 3:
                        raise ValueError("vertex needs 3 coordinates" if tag == "v" else "normal needs 3 components")
                    big = [x for x in xyz if abs(x) > FLOAT32_MAX and math.isfinite(x)] if tag == "v" else []
                    if big:
                        raise ValueError(f"coordinate {big[0]:g} exceeds the float32 range (|x| <= "
                                         f"{FLOAT32_MAX:.4g})")
                    dest = verts if tag == "v" else norms
                    if len(dest) // 3 >= limit:
                        raise ValueError(f"more than {limit} {'vertices' if tag == 'v' else 'normals'} (the "
                                         "limit, HAIRLOOK_MAX_POINTS)")
                    dest.extend(xyz)
                elif tag == "f":
                    corners = []
                    nv, nn = len(verts) // 3, len(norms) // 3
                    for c in parts[1:]:
                        fields = c.split("/")
                        vi = int(fields[0])
                        vi = vi - 1 if vi > 0 else nv + vi
                        ni = -1
                        if len(fields) >= 3 and fields[2]:
                            ni = int(fields[2])
                            ni = ni - 1 if ni > 0 else nn + ni
                            if not 0 <= ni < nn:
                                raise ValueError(f"normal index {fields[2]} out of range")
                        if not 0 <= vi < nv:
                            raise ValueError(f"vertex index {fields[0]} out of range")
                        corners.append((vi, ni))
                    if len(corners) < 3:
                        raise ValueError("face needs at least 3 vertices")
                    if len(cv) + 3 * (len(corners) - 2) > max_corners:
                        raise ValueError(f"more than {max_corners // 3} triangles (twice the point limit "
                                         f"{limit}, HAIRLOOK_MAX_POINTS)")
                    for k in range(1, len(corners) - 1):
                        for vi, ni in (corners[0], corners[k], corners[k + 1]):
                            cv.append(vi)
                            cn.append(ni)
            except ValueError as e:
                text = line.strip()
                shown = repr(text) if len(text) <= 120 else repr(text[:117] + "...")
                raise AssetError(f"{name}:{lineno}: {e}: {shown}") from None
    if not cv:
        raise AssetError(f"{name}: OBJ file has no faces")
    v = np.frombuffer(verts, np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(v)):
        bad = int(np.flatnonzero(~np.isfinite(v).all(axis=1))[0])
        raise AssetError(f"{name}: OBJ file has non-finite vertex coordinates (vertex {bad + 1}: {v[bad].tolist()})")
    budget.check_points(v.shape[0], name, limit, what="vertex")
    cv_a = np.frombuffer(cv, np.int64)
    cn_a = np.frombuffer(cn, np.int64)
    if np.all(cn_a >= 0):
        # Split vertices by (position, normal) pairs so each GPU vertex has one normal.
        n_norm = max(len(norms) // 3, 1)
        normals = np.frombuffer(norms, np.float64).reshape(-1, 3)
        key = cv_a * n_norm + cn_a
        uniq, inv = np.unique(key, return_inverse=True)
        pos = v[uniq // n_norm]
        nrm = normals[uniq % n_norm]
        ln = np.linalg.norm(nrm, axis=1, keepdims=True)
        idx = inv.reshape(-1, 3).astype(np.uint32)
        good = (ln[:, 0] > 1e-30) & np.isfinite(ln[:, 0])
        nrm = np.where(good[:, None], nrm / np.maximum(ln, 1e-30), 0.0)
        pos32 = to_float32(pos, name, "vertex")
        if not np.all(good):
            computed = vertex_normals(pos, idx)
            nrm[~good] = computed[~good]
        mesh = Mesh(pos32, to_float32(nrm, name, "normal"), idx)
    else:
        idx = cv_a.reshape(-1, 3).astype(np.uint32)
        pos32 = to_float32(v, name, "vertex")
        mesh = Mesh(pos32, vertex_normals(v, idx), idx)
    budget.charge_points(mesh.num_vertices)
    return mesh


@quiet_numpy
def load_mesh(source: str, base_dir: str | Path = ".", radius: float = 1.0, center=(0.0, 0.0, 0.0), *,
              policy: AccessPolicy | None = None, budget: Budget | None = None, field: str | None = None) -> Mesh:
    """Mesh for a job source: the builtin sphere (radius, center), or an OBJ / USD Mesh file translated by
    ``center``. A file path resolves against ``base_dir`` (the job's folder) through the access policy
    (``policy``; None: any path); sizes and counts are checked against ``budget`` (None: the defaults of
    ``Budget()``) before anything is allocated; ``field`` (e.g. 'scene.meshes.0.source') is named in
    errors."""
    budget = budget_or_default(budget)
    where = f"{field} = {source!r}" if field else source
    try:
        src = parse_mesh_source(source)
    except ValueError as e:
        raise AssetError(f"{where}: {e}") from None
    if src.kind == "builtin":
        return uv_sphere(radius, center)
    path = resolve_asset_path(src.name, base_dir, policy, field=field or "mesh source",
                              max_bytes=budget.max_asset_bytes, what="mesh file")
    if src.format == "usd":
        from hairlook.assets.usd import read_usd_mesh

        m = read_usd_mesh(path, **src.params, budget=budget, policy=policy)
    else:
        m = read_obj(path, budget=budget, policy=policy)
    moved = (m.positions + np.asarray(center, np.float32)).astype(np.float32)
    if not np.isfinite(moved).all():   # name the vertex float32 cannot hold
        to_float32(m.positions.astype(np.float64) + np.asarray(center, np.float64), str(path),
                   "vertex (moved by the mesh's center)")
    m.positions = moved
    return m


def inscribed_radius(mesh: Mesh, center) -> float:
    """Radius of the largest ball around ``center`` inside a convex mesh: min distance from the centre to the
    triangles' planes (the builtin UV sphere is convex: every vertex lies on the sphere)."""
    p = mesh.positions.astype(np.float64)
    i = mesh.indices.astype(np.int64)
    fn = np.cross(p[i[:, 1]] - p[i[:, 0]], p[i[:, 2]] - p[i[:, 0]])
    ln = np.linalg.norm(fn, axis=1)
    ok = ln > 1e-30
    d = np.einsum("ij,ij->i", fn[ok] / ln[ok, None], p[i[ok, 0]] - np.asarray(center, np.float64))
    return float(max(d.min(), 0.0)) if d.size else 0.0
