"""Opaque meshes: the builtin UV sphere, Wavefront OBJ files and USD Mesh prims (usd.py)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hairlook.errors import AssetError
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


def read_obj(path: str | Path) -> Mesh:
    """Read v / vn / f from an OBJ file. Polygons become triangle fans; v, v/vt, v//vn and v/vt/vn corners and
    negative (relative) indices are accepted. Normals are used when every corner has one, otherwise
    area-weighted vertex normals are computed."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise AssetError(f"{path}: cannot read OBJ file: {e.strerror or e}") from None
    verts: list[list[float]] = []
    norms: list[list[float]] = []
    cv: list[int] = []
    cn: list[int] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        tag = parts[0]
        try:
            if tag == "v":
                verts.append([float(x) for x in parts[1:4]])
                if len(verts[-1]) != 3:
                    raise ValueError("vertex needs 3 coordinates")
            elif tag == "vn":
                norms.append([float(x) for x in parts[1:4]])
                if len(norms[-1]) != 3:
                    raise ValueError("normal needs 3 components")
            elif tag == "f":
                corners = []
                for c in parts[1:]:
                    fields = c.split("/")
                    vi = int(fields[0])
                    vi = vi - 1 if vi > 0 else len(verts) + vi
                    ni = -1
                    if len(fields) >= 3 and fields[2]:
                        ni = int(fields[2])
                        ni = ni - 1 if ni > 0 else len(norms) + ni
                        if not 0 <= ni < len(norms):
                            raise ValueError(f"normal index {fields[2]} out of range")
                    if not 0 <= vi < len(verts):
                        raise ValueError(f"vertex index {fields[0]} out of range")
                    corners.append((vi, ni))
                if len(corners) < 3:
                    raise ValueError("face needs at least 3 vertices")
                for k in range(1, len(corners) - 1):
                    for vi, ni in (corners[0], corners[k], corners[k + 1]):
                        cv.append(vi)
                        cn.append(ni)
        except ValueError as e:
            raise AssetError(f"{path}:{lineno}: {e}: {line.strip()!r}") from None
    if not cv:
        raise AssetError(f"{path}: OBJ file has no faces")
    v = np.asarray(verts, np.float64)
    if not np.all(np.isfinite(v)):
        raise AssetError(f"{path}: OBJ file has non-finite vertex coordinates")
    cv_a = np.asarray(cv, np.int64)
    cn_a = np.asarray(cn, np.int64)
    if np.all(cn_a >= 0):
        # Split vertices by (position, normal) pairs so each GPU vertex has one normal.
        key = cv_a * max(len(norms), 1) + cn_a
        uniq, inv = np.unique(key, return_inverse=True)
        pos = v[uniq // max(len(norms), 1)]
        nrm = np.asarray(norms, np.float64)[uniq % max(len(norms), 1)]
        ln = np.linalg.norm(nrm, axis=1, keepdims=True)
        idx = inv.reshape(-1, 3).astype(np.uint32)
        good = ln[:, 0] > 1e-30
        nrm = np.where(good[:, None], nrm / np.maximum(ln, 1e-30), 0.0)
        if not np.all(good):
            computed = vertex_normals(pos, idx)
            nrm[~good] = computed[~good]
        return Mesh(pos.astype(np.float32), nrm.astype(np.float32), idx)
    idx = cv_a.reshape(-1, 3).astype(np.uint32)
    return Mesh(v.astype(np.float32), vertex_normals(v, idx), idx)


def load_mesh(source: str, base_dir: str | Path = ".", radius: float = 1.0, center=(0.0, 0.0, 0.0)) -> Mesh:
    """Mesh for a job source: the builtin sphere (radius, center), or an OBJ / USD Mesh file translated by
    ``center``."""
    try:
        src = parse_mesh_source(source)
    except ValueError as e:
        raise AssetError(f"{source}: {e}") from None
    if src.kind == "builtin":
        return uv_sphere(radius, center)
    path = Path(src.name)
    if not path.is_absolute():
        path = Path(base_dir) / path
    if src.format == "usd":
        from hairlook.assets.usd import read_usd_mesh

        m = read_usd_mesh(path, **src.params)
    else:
        m = read_obj(path)
    m.positions = (m.positions + np.asarray(center, np.float32)).astype(np.float32)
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
