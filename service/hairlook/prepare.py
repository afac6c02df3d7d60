"""Turn a job into a prepared scene: ``scene.json`` plus raw little-endian arrays the C++ renderer uploads.

Per groom:
* strands are put in a deterministic random order (a permutation seeded from the asset's content), so any
  prefix is a uniform sample; LOD keeps the first ceil(strand_fraction * S) strands (at most max_strands);
* segments are sorted by the 3-D Morton code (21 bits per axis) of their midpoints within the groom
  bounds, which gives the BVH builder spatially coherent primitive order.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from .errors import AssetError
from .grooms import Groom, load_groom
from .job import Job, load_job
from .meshes import load_mesh
from .sources import parse_groom_source

FORMAT = "hairlook-prepared"
VERSION = 1
MORTON_BITS = 21
TARGET_BATCHES = 16

# Melanin absorption per unit concentration (Cycles / RTXCR normalised convention).
EUMELANIN_SIGMA_A = (0.506, 0.841, 1.653)
PHEOMELANIN_SIGMA_A = (0.343, 0.733, 1.924)


# ------------------------------------------------------------------------------------------------ materials
def sigma_a_from_melanin(melanin: float, redness: float) -> list[float]:
    m = -math.log(max(1.0 - melanin, 1e-4))
    eu, pheo = m * (1.0 - redness), m * redness
    return [eu * a + pheo * b for a, b in zip(EUMELANIN_SIGMA_A, PHEOMELANIN_SIGMA_A, strict=True)]


def sigma_a_from_color(color, beta_n: float) -> list[float]:
    """Chiang et al. 2016, eq. 9: absorption that produces roughly the given multiple-scattering colour."""
    b = beta_n
    d = 5.969 - 0.215 * b + 2.532 * b**2 - 10.73 * b**3 + 5.574 * b**4 + 0.245 * b**5
    return [(math.log(c) / d) ** 2 for c in color]


def material_record(mat) -> dict[str, Any]:
    if mat.absorption is not None:
        sigma = [float(x) for x in mat.absorption]
    elif mat.color is not None:
        sigma = sigma_a_from_color(mat.color, mat.azimuthal_roughness)
    else:
        sigma = sigma_a_from_melanin(mat.melanin, mat.melanin_redness)
    return {"model": mat.model, "sigma_a": sigma, "beta_m": float(mat.longitudinal_roughness),
            "beta_n": float(mat.azimuthal_roughness), "alpha_rad": math.radians(mat.cuticle_tilt_deg),
            "eta": float(mat.ior), "lobe_mult": [float(mat.r_mult), float(mat.tt_mult), float(mat.trt_mult)]}


# ------------------------------------------------------------------------------------------------ strands
def asset_seed(groom: Groom) -> int:
    """Seed of the strand permutation, derived from the asset content (same asset -> same order)."""
    h = hashlib.blake2b(digest_size=8)
    h.update(np.ascontiguousarray(groom.strand_offsets, "<i8").tobytes())
    h.update(np.ascontiguousarray(groom.points, "<f4").tobytes())
    return int.from_bytes(h.digest(), "little")


def strand_order(groom: Groom) -> np.ndarray:
    """Deterministic random permutation of the strands (int64[S])."""
    rng = np.random.Generator(np.random.PCG64(asset_seed(groom)))
    return rng.permutation(groom.num_strands).astype(np.int64)


def lod_strand_count(total: int, strand_fraction: float, max_strands: int | None) -> int:
    n = math.ceil(strand_fraction * total - 1e-9)
    if max_strands is not None:
        n = min(n, max_strands)
    return max(1, min(total, n)) if total > 0 else 0


def select_strands(groom: Groom, strands: np.ndarray) -> tuple[Groom, np.ndarray]:
    """Groom made of the given strands (in that order) and, per new point, its index in the input groom."""
    off = groom.strand_offsets
    counts = (off[1:] - off[:-1])[strands]
    new_off = np.zeros(strands.shape[0] + 1, np.int64)
    np.cumsum(counts, out=new_off[1:])
    src = np.repeat(off[:-1][strands] - new_off[:-1], counts) + np.arange(new_off[-1], dtype=np.int64)
    return Groom(groom.points[src], groom.radius[src], new_off), src


def strand_tangents(groom: Groom) -> np.ndarray:
    """float32[N,4]: unit tangent (central differences inside a strand, one-sided at the ends), w = parameter."""
    off = groom.strand_offsets
    n = groom.num_points
    first, last = off[:-1], off[1:] - 1
    p = groom.points.astype(np.float64)
    t = np.empty((n, 3))
    t[1:-1] = p[2:] - p[:-2]
    t[first] = p[first + 1] - p[first]
    t[last] = p[last] - p[last - 1]
    ln = np.sqrt(np.einsum("ij,ij->i", t, t))
    bad = ln <= 1e-30
    out = np.empty((n, 4), np.float32)
    out[:, :3] = t / np.where(bad, 1.0, ln)[:, None]
    if bad.any():
        out[bad, :3] = (0.0, 0.0, 1.0)
    counts = off[1:] - off[:-1]
    out[:, 3] = (np.arange(n, dtype=np.int64) - np.repeat(first, counts)) / np.repeat(
        np.maximum(counts - 1, 1), counts).astype(np.float64)
    return out


def _spread_bits_21(x: np.ndarray) -> np.ndarray:
    """Insert two zero bits between each of the low 21 bits of x (uint64)."""
    x = x.astype(np.uint64) & np.uint64(0x1FFFFF)
    x = (x | (x << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    x = (x | (x << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    x = (x | (x << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    x = (x | (x << np.uint64(2))) & np.uint64(0x1249249249249249)
    return x


def morton_codes(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """63-bit Morton codes (21 bits per axis) of points p[M,3] within the box [lo, hi]."""
    scale = float((1 << MORTON_BITS) - 1)
    ext = np.maximum(np.asarray(hi, np.float64) - np.asarray(lo, np.float64), 1e-30)
    q = np.clip((p.astype(np.float64) - lo) / ext, 0.0, 1.0) * scale
    q = q.astype(np.uint64)
    return (_spread_bits_21(q[:, 0]) << np.uint64(2)) | (_spread_bits_21(q[:, 1]) << np.uint64(1)) | \
        _spread_bits_21(q[:, 2])


def groom_segments(groom: Groom) -> tuple[np.ndarray, np.ndarray]:
    """First vertex and strand index of every segment, in strand order."""
    off = groom.strand_offsets
    seg_counts = off[1:] - off[:-1] - 1
    strand = np.repeat(np.arange(groom.num_strands, dtype=np.int64), seg_counts)
    seg_off = np.zeros(groom.num_strands + 1, np.int64)
    np.cumsum(seg_counts, out=seg_off[1:])
    # first vertex of segment k of strand s = off[s] + k = k_global + s
    first = np.arange(seg_off[-1], dtype=np.int64) + strand
    return first, strand


def prepare_groom(groom: Groom, strand_fraction: float = 1.0, max_strands: int | None = None) -> dict[str, Any]:
    """LOD selection, tangents and Morton-ordered segment table of one (already transformed) groom."""
    s0 = groom.num_strands
    order = strand_order(groom)
    keep = order[:lod_strand_count(s0, strand_fraction, max_strands)]
    sub, src = select_strands(groom, keep)
    first, strand = groom_segments(sub)
    orig_first = src[first]
    orig_strand = keep[strand]
    orig_segment = orig_first - orig_strand

    p = sub.points
    r = sub.radius
    lo = (p - r[:, None]).min(axis=0).astype(np.float64)
    hi = (p + r[:, None]).max(axis=0).astype(np.float64)
    mid = 0.5 * (p[first].astype(np.float64) + p[first + 1])
    codes = morton_codes(mid, lo, hi)
    perm = np.argsort(codes, kind="stable")

    segs = np.zeros((first.shape[0], 4), np.uint32)
    segs[:, 0] = first[perm]
    segs[:, 1] = strand[perm]
    segs[:, 3] = orig_segment[perm]
    verts = np.concatenate([p, r[:, None]], axis=1).astype(np.float32)
    return {
        "groom": sub, "vertices": verts, "tangents": strand_tangents(sub), "segments": segs,
        "bounds": [lo.tolist(), hi.tolist()], "max_radius": float(r.max()) if r.size else 0.0,
        "strands_in": s0, "segments_in": groom.num_segments, "kept_strands": keep,
    }


# ------------------------------------------------------------------------------------------------ scene
def _write(path: Path, arr: np.ndarray, dtype: str) -> None:
    np.ascontiguousarray(arr, dtype=dtype).tofile(path)


def camera_record(job: Job) -> dict[str, Any]:
    cam = job.scene.camera
    pos = np.asarray(cam.position, np.float64)
    fwd = np.asarray(cam.look_at, np.float64) - pos
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.asarray(cam.up, np.float64))
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    half = cam.sensor_width_mm / (2.0 * cam.focal_length_mm)
    aspect = job.render.height / job.render.width
    return {"position": pos.tolist(), "forward": fwd.tolist(), "right": (right * half).tolist(),
            "up": (up * half * aspect).tolist()}


def resolve_spp_per_batch(spp: int, spp_per_batch: int | None) -> int:
    if spp_per_batch is None:
        spp_per_batch = math.ceil(spp / TARGET_BATCHES)
    return max(1, min(spp_per_batch, spp, 1024))


def _abs(base: Path, p: str) -> Path:
    q = Path(p)
    return (q if q.is_absolute() else base / q).resolve()


def prepare_job(job: Job, job_path: str | Path, out_dir: str | Path) -> Path:
    """Write ``out_dir/scene.json`` and the binary arrays for an already validated job."""
    job_path = Path(job_path).resolve()
    base = job_path.parent
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    grooms = []
    for gi, g in enumerate(job.scene.grooms):
        src = parse_groom_source(g.source)
        groom = load_groom(g.source, base)
        if g.transform.scale != 1.0 or any(g.transform.translate):
            groom = groom.transformed(g.transform.translate, g.transform.scale)
        pg = prepare_groom(groom, job.lod.strand_fraction, job.lod.max_strands)
        if pg["vertices"].shape[0] >= 2**32 or pg["segments"].shape[0] >= 2**32:
            raise AssetError(f"{g.source}: too many vertices for 32-bit indices")
        names = {k: f"groom{gi}_{k}.{ext}" for k, ext in (("vertices", "f32"), ("tangents", "f32"),
                                                           ("segments", "u32"))}
        _write(out / names["vertices"], pg["vertices"], "<f4")
        _write(out / names["tangents"], pg["tangents"], "<f4")
        _write(out / names["segments"], pg["segments"], "<u4")
        grooms.append({
            "name": g.name or (f"groom{gi}" if src.kind == "builtin" else Path(src.name).stem),
            "source": g.source,
            "strands_in": pg["strands_in"], "strands": pg["groom"].num_strands,
            "segments_in": pg["segments_in"], "segments": int(pg["segments"].shape[0]),
            "vertices": int(pg["vertices"].shape[0]),
            "vertices_file": names["vertices"], "tangents_file": names["tangents"],
            "segments_file": names["segments"],
            "bounds": pg["bounds"], "max_radius": pg["max_radius"],
            "material": material_record(g.material),
        })

    meshes = []
    for mi, m in enumerate(job.scene.meshes):
        mesh = load_mesh(m.source, base, m.radius, m.center)
        v = mesh.num_vertices
        pos4 = np.concatenate([mesh.positions, np.ones((v, 1), np.float32)], axis=1)
        nrm4 = np.concatenate([mesh.normals, np.zeros((v, 1), np.float32)], axis=1)
        names = {"positions_file": f"mesh{mi}_positions.f32", "normals_file": f"mesh{mi}_normals.f32",
                 "indices_file": f"mesh{mi}_indices.u32"}
        _write(out / names["positions_file"], pos4, "<f4")
        _write(out / names["normals_file"], nrm4, "<f4")
        _write(out / names["indices_file"], mesh.indices, "<u4")
        meshes.append({
            "name": m.name or (f"mesh{mi}" if m.source.startswith("builtin:") else Path(m.source[5:]).stem),
            "vertices": v, "triangles": mesh.num_triangles, **names,
            "albedo": [float(a) for a in m.albedo],
            "bounds": [mesh.positions.min(axis=0).astype(float).tolist(),
                       mesh.positions.max(axis=0).astype(float).tolist()],
        })

    lights = []
    for light in job.scene.lights:
        d = np.asarray(light.direction_to_light, np.float64)
        irr = light.irradiance
        irr3 = [float(irr)] * 3 if isinstance(irr, int | float) else [float(x) for x in irr]
        lights.append({"direction": (d / np.linalg.norm(d)).tolist(),
                       "cos_angle": math.cos(math.radians(light.angular_radius_deg)), "irradiance": irr3})

    env = job.scene.environment
    env_file = None
    if env.type == "latlong" and env.file:
        p = _abs(base, env.file)
        if not p.is_file():
            raise AssetError(f"{p}: environment map not found (scene.environment.file = {env.file!r})")
        env_file = str(p)

    r = job.render
    scene = {
        "format": FORMAT, "version": VERSION,
        "job": job.model_dump(mode="json"),
        "job_path": str(job_path),
        "grooms": grooms,
        "meshes": meshes,
        "camera": camera_record(job),
        "lights": lights,
        "environment": {"type": env.type, "radiance": [float(x) for x in env.radiance], "file": env_file,
                        "rotation_rad": math.radians(env.rotation_deg)},
        "render": {"width": r.width, "height": r.height, "spp": r.spp,
                   "spp_per_batch": resolve_spp_per_batch(r.spp, r.spp_per_batch),
                   "max_bounces": r.max_bounces, "max_opaque_bounces": r.max_opaque_bounces, "seed": r.seed,
                   "aovs": list(r.aovs), "clamp": r.clamp},
        "geometry": {"mode": job.geometry.mode, "smooth_tangents": job.geometry.smooth_tangents},
    }
    path = out / "scene.json"
    tmp = out / "scene.json.tmp"
    tmp.write_text(json.dumps(scene, indent=1) + "\n", encoding="utf-8")
    tmp.replace(path)
    return path


def prepare(job_path: str | Path, out_dir: str | Path) -> Path:
    """Validate the job file and write the prepared scene; returns the path of scene.json.

    Raises JobError for an invalid job and AssetError for unusable assets."""
    job = load_job(job_path)
    return prepare_job(job, job_path, out_dir)
