"""Turn a job into a prepared scene: ``scene.json`` plus raw little-endian arrays the C++ renderer uploads.

Per groom:
* strands are put in a deterministic random order (a permutation seeded from the asset's content), so any
  prefix is a uniform sample; LOD keeps the first ceil(strand_fraction * S) strands (at most max_strands);
* segments are grouped into units of up to geometry.segments_per_box consecutive segments of one strand (one
  lss_emulated box each) and the units are put in geometry.segment_order: the BVH build input order, which is
  the whole BVH on lavapipe (it splits the input index range in the middle): "sah" (sah_median_order),
  "morton" (3-D Morton code, 21 bits per axis, of the unit's midpoint within the groom bounds), "strand", "random".
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import ValidationError

from hairlook.assets.access import AccessPolicy
from hairlook.assets.envmap import check_environment_map
from hairlook.assets.grooms import Groom, load_groom
from hairlook.assets.meshes import inscribed_radius, load_mesh
from hairlook.errors import AssetError
from hairlook.prepare.animation import deform_mesh
from hairlook.prepare.bvh_order import native_available, order_implementation, sah_median_order
from hairlook.prepare.lod import (
    View,
    box_distance,
    hidden_strands,
    in_frustum,
    projected_area,
    skipped_segment_counts,
    split_budget,
    vertex_skip_indices,
    virtual_area,
)
from hairlook.prepare.materials import material_record
from hairlook.prepare.skinning import bind_strands, skin_strands_reference
from hairlook.schema.job import (
    AnyLight,
    DirectionalLight,
    Job,
    SphereLight,
    load_job,
    point_intensity,
    rect_radiance,
    sphere_radiance,
)
from hairlook.schema.limits import Budget, budget_or_default
from hairlook.schema.scene import SCENE_FORMAT, SCENE_VERSION, PreparedScene, scene_json_text
from hairlook.schema.sources import parse_groom_source

if TYPE_CHECKING:
    from hairlook.prepare.cache import PrepareCache

MORTON_BITS = 21
TARGET_BATCHES = 16
MIN_BATCH_SAMPLES = 1 << 18  # pixel samples per batch at least, unless the job says otherwise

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


SEGMENT_ORDERS = ("auto", "sah", "morton", "strand", "random")
SAH_AUTO_MAX_BOXES = 1_000_000  # auto's SAH limit when the order runs in numpy (no limit natively)


def build_groom(groom: Groom, strands: np.ndarray, live: np.ndarray | None = None, radius_scale: float = 1.0,
                vertex_skip: bool = False, order: str = "morton", segments_per_box: int = 1,
                boxes_per_segment: int = 1) -> dict[str, Any]:
    """Emitted arrays of one (already transformed) groom: the given strands in that order, radii of live strands
    scaled by ``radius_scale`` and of the others (``live`` False) set to 0, optional vertex skip; tangents and
    the segment table in BVH input order.

    The BVH input units are boxes of up to ``segments_per_box`` consecutive segments of one strand (the
    renderer's lss_emulated mode puts each unit in one AABB); the units are put in ``order`` (SEGMENT_ORDERS:
    "morton" by the Morton code of the midpoint of the unit's end vertices, "sah" by sah_median_order, "strand"
    as emitted, "random" a fixed permutation) and the segments of a unit stay consecutive, root first."""
    if order not in SEGMENT_ORDERS:
        raise ValueError(f"segment order {order!r} is not one of {SEGMENT_ORDERS}")
    sub, src = select_strands(groom, strands)
    if vertex_skip:
        k = vertex_skip_indices(sub.strand_offsets)
        new_counts = skipped_segment_counts(np.diff(sub.strand_offsets) - 1) + 1
        off = np.zeros(new_counts.shape[0] + 1, np.int64)
        np.cumsum(new_counts, out=off[1:])
        sub, src = Groom(sub.points[k], sub.radius[k], off), src[k]
    r = sub.radius.astype(np.float32)
    if radius_scale != 1.0:
        r = (r * np.float32(radius_scale)).astype(np.float32)
    if live is not None:
        r = np.where(np.repeat(np.asarray(live, bool), np.diff(sub.strand_offsets)), r, np.float32(0.0))
    sub = Groom(sub.points, r.astype(np.float32), sub.strand_offsets)
    first, strand = groom_segments(sub)
    orig_first = src[first]
    orig_strand = strands[strand]
    orig_segment = orig_first - orig_strand

    p = sub.points
    lo = (p - r[:, None]).min(axis=0).astype(np.float64)
    hi = (p + r[:, None]).max(axis=0).astype(np.float64)
    # units: runs of up to segments_per_box consecutive segments of one strand
    k = max(1, int(segments_per_box))
    local = first - sub.strand_offsets[:-1][strand]
    ustart = np.nonzero(local % k == 0)[0]
    ucount = np.diff(np.append(ustart, first.shape[0]))
    ufirst = first[ustart]                       # first vertex of the unit; its last vertex is ufirst + ucount
    # the order must not depend on the LOD (radii) with zero_radius LOD (live given): points only then
    rr = r if live is None else np.zeros_like(r)
    if order == "auto":  # SAH at every size natively; the numpy order (~13 us a box) only up to SAH_AUTO_MAX_BOXES
        order = "sah" if native_available() or ustart.shape[0] <= SAH_AUTO_MAX_BOXES else "morton"
    box_table = None
    m = max(1, int(boxes_per_segment))
    if m > 1 and k == 1 and order in ("sah", "morton"):
        # Split boxes (lss_emulated): box j of segment s bounds the swept spheres at u = j/m .. (j+1)/m. The boxes
        # are ordered as units of their own, so that a segment's boxes need not share a subtree; the segment
        # table follows their first box, and the box table (one uint per box: segment << 2 | j) maps back.
        blo, bhi = (lo, hi) if live is None else (p.min(axis=0).astype(np.float64), p.max(axis=0).astype(np.float64))
        uperm, box_table = _split_box_order(p.astype(np.float64), rr.astype(np.float64), first, m, order, blo, bhi)
    elif order == "morton":
        mid = 0.5 * (p[ufirst].astype(np.float64) + p[ufirst + ucount])
        if live is None:
            codes = morton_codes(mid, lo, hi)
        else:
            codes = morton_codes(mid, p.min(axis=0).astype(np.float64), p.max(axis=0).astype(np.float64))
        uperm = np.argsort(codes, kind="stable")
    elif order == "sah":
        pv = p.astype(np.float64)
        seg_lo = np.minimum(pv[first] - rr[first, None], pv[first + 1] - rr[first + 1, None])
        seg_hi = np.maximum(pv[first] + rr[first, None], pv[first + 1] + rr[first + 1, None])
        uperm = sah_median_order(np.minimum.reduceat(seg_lo, ustart, axis=0),
                                 np.maximum.reduceat(seg_hi, ustart, axis=0))
    elif order == "random":
        uperm = np.random.Generator(np.random.PCG64(0x5E6)).permutation(ustart.shape[0])
    else:
        uperm = np.arange(ustart.shape[0], dtype=np.int64)
    cnt = ucount[uperm]
    before = np.cumsum(cnt) - cnt
    perm = np.repeat(ustart[uperm] - before, cnt) + np.arange(first.shape[0], dtype=np.int64)

    segs = np.zeros((first.shape[0], 4), np.uint32)
    segs[:, 0] = first[perm]
    segs[:, 1] = strand[perm]
    segs[:, 3] = orig_segment[perm]
    verts = np.concatenate([p, r[:, None]], axis=1).astype(np.float32)
    seg_counts = np.diff(sub.strand_offsets) - 1
    live_segments = int(seg_counts.sum() if live is None else seg_counts[np.asarray(live, bool)].sum())
    return {
        "groom": sub, "vertices": verts, "tangents": strand_tangents(sub), "segments": segs,
        "bounds": [lo.tolist(), hi.tolist()], "max_radius": float(r.max()) if r.size else 0.0,
        "strands_in": groom.num_strands, "segments_in": groom.num_segments, "kept_strands": strands,
        "live_strands": int(strands.shape[0] if live is None else np.count_nonzero(live)),
        "live_segments": live_segments, "segment_order": order, "segments_per_box": k,
        "segment_order_impl": order_implementation() if order == "sah" else None,
        "box_table": box_table,
    }


def _split_box_order(p: np.ndarray, r: np.ndarray, first: np.ndarray, m: int, order: str, lo, hi):
    """(segment order, box table) for m boxes per segment ordered as units: uint32 per box, segment index in the
    returned order << 2 | box index j in [0, m)."""
    n = first.shape[0]
    a, b = p[first], p[first + 1]
    ra, rb = r[first], r[first + 1]
    j = np.arange(m, dtype=np.float64)
    u0 = (j / m)[None, :, None]
    u1 = ((j + 1) / m)[None, :, None]
    c0 = a[:, None, :] + u0 * (b - a)[:, None, :]
    c1 = np.where(u1 >= 1.0, b[:, None, :], a[:, None, :] + u1 * (b - a)[:, None, :])
    r0 = ra[:, None, None] + u0 * (rb - ra)[:, None, None]
    r1 = np.where(u1 >= 1.0, rb[:, None, None], ra[:, None, None] + u1 * (rb - ra)[:, None, None])
    blo = np.minimum(c0 - r0, c1 - r1).reshape(n * m, 3)
    bhi = np.maximum(c0 + r0, c1 + r1).reshape(n * m, 3)
    if order == "sah":
        bperm = sah_median_order(blo, bhi)
    else:
        bperm = np.argsort(morton_codes(0.5 * (blo + bhi), np.asarray(lo), np.asarray(hi)), kind="stable")
    seg_of_box = bperm // m
    first_pos = np.full(n, n * m, np.int64)
    np.minimum.at(first_pos, seg_of_box, np.arange(n * m, dtype=np.int64))
    seg_order = np.argsort(first_pos, kind="stable")       # segments by their first box
    new_index = np.empty(n, np.int64)
    new_index[seg_order] = np.arange(n, dtype=np.int64)
    table = ((new_index[seg_of_box] << 2) | (bperm % m)).astype(np.uint32)
    return seg_order, table


def prepare_groom(groom: Groom, strand_fraction: float = 1.0, max_strands: int | None = None,
                  order: str = "morton", segments_per_box: int = 1) -> dict[str, Any]:
    """LOD prefix (no camera, no budget), tangents and segment table (Morton-ordered segments unless told
    otherwise) of one transformed groom."""
    strands = strand_order(groom)
    keep = strands[:lod_strand_count(groom.num_strands, strand_fraction, max_strands)]
    return build_groom(groom, keep, order=order, segments_per_box=segments_per_box)


# ------------------------------------------------------------------------------------------------ scene
def _write(path: Path, arr: np.ndarray, dtype: str) -> np.ndarray:
    """Write ``arr`` as raw ``dtype`` to a new file at ``path`` (an existing one is unlinked first, never written
    through: it may be a hard link into the prepare cache); returns the array as written."""
    a = np.ascontiguousarray(arr, dtype=dtype)
    try:
        path.unlink(missing_ok=True)
        a.tofile(path)
    except OSError as e:   # a full disk or a file-size limit: say which file and how much
        raise OSError(e.errno, f"cannot write {a.nbytes} bytes to {path}: {e.strerror or e}") from None
    return a


class _GeometryOut:
    """Writes the geometry arrays of a prepared scene into ``out`` and hashes them as written, with the geometry
    fields of their records (the geometry digest, see geometry_key)."""

    def __init__(self, out: Path):
        self.out = out
        self.files: list[str] = []
        self._h = hashlib.sha256(b"hairlook geometry digest\0")   # sha256: the fastest hash here (SHA-NI)

    def _update(self, tag: str, data) -> None:
        t = tag.encode()
        self._h.update(len(t).to_bytes(8, "little") + t)
        self._h.update(len(memoryview(data).cast("B")).to_bytes(8, "little"))
        self._h.update(data)

    def write(self, name: str, tag: str, arr: np.ndarray, dtype: str) -> None:
        a = _write(self.out / name, arr, dtype)
        self.files.append(name)
        self._update(f"{tag} {a.dtype.str} {a.shape}", a.reshape(-1).view(np.uint8))

    def absent(self, tag: str) -> None:
        self._update(f"{tag} absent", b"")

    def fields(self, tag: str, rec: dict[str, Any], names: tuple[str, ...]) -> None:
        self._update(tag, json.dumps({k: rec.get(k) for k in names}, sort_keys=True).encode())

    def digest(self) -> str:
        return self._h.hexdigest()


# Record fields that are geometry (hashed into the geometry key with the arrays); the others are per job (names,
# materials, albedo: PER_JOB_*) or reports (lod, segment_order_impl).
GROOM_GEOMETRY_FIELDS = ("strands_in", "strands", "strands_emitted", "segments_in", "segments", "segments_emitted",
                         "vertices", "bounds", "max_radius", "segment_order", "segments_per_box",
                         "boxes_per_segment", "skin_mesh", "deformed_bounds")
MESH_GEOMETRY_FIELDS = ("vertices", "triangles", "bounds", "animated")
PER_JOB_GROOM_FIELDS = ("name", "source", "material")
PER_JOB_MESH_FIELDS = ("name", "albedo", "time")


@dataclass
class PreparedGeometry:
    """What geometry preparation produced: the array files written into the output folder (``files``), the groom
    and mesh records without their per-job fields (PER_JOB_*_FIELDS) and the digest of the arrays and the
    records' geometry fields. The prepare cache keeps exactly this."""
    grooms: list[dict[str, Any]]
    meshes: list[dict[str, Any]]
    files: list[str]
    digest: str


def geometry_key(digest: str, job: Job) -> str:
    """scene.json's ``geometry_key``: the geometry digest (every array file's bytes and the records' geometry
    fields, GROOM_GEOMETRY_FIELDS / MESH_GEOMETRY_FIELDS) with the meshes' ``time`` and geometry.mode and
    geometry.end_caps. Equal keys mean equal device geometry (buffers and BLAS): hairpt may keep them across
    scenes that differ only in materials, mesh albedo, lights, environment, names and the render block."""
    h = hashlib.sha256(b"hairlook geometry key\0")
    h.update(json.dumps({"digest": digest, "mode": job.geometry.mode, "end_caps": job.geometry.end_caps,
                         "mesh_time": [float(job.render.time)] * len(job.scene.meshes)},
                        sort_keys=True).encode())
    return h.hexdigest()


def groom_job_fields(job: Job, gi: int) -> dict[str, Any]:
    """The per-job fields of groom gi's record (PER_JOB_GROOM_FIELDS)."""
    g = job.scene.grooms[gi]
    src = parse_groom_source(g.source)
    return {"name": g.name or (f"groom{gi}" if src.kind == "builtin" else Path(src.name).stem),
            "source": g.source, "material": material_record(g.material)}


def mesh_job_fields(job: Job, mi: int) -> dict[str, Any]:
    """The per-job fields of mesh mi's record (PER_JOB_MESH_FIELDS)."""
    m = job.scene.meshes[mi]
    return {"name": m.name or _mesh_name(m, mi), "albedo": [float(a) for a in m.albedo],
            "time": float(job.render.time)}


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


def resolve_spp_per_batch(spp: int, spp_per_batch: int | None, pixels: int = 1, adaptive_min_spp: int | None = None) -> int:
    """Samples per path-tracing batch (one submit, one progress event each). Default: about TARGET_BATCHES
    batches, but no batch below MIN_BATCH_SAMPLES pixel samples: every dispatch ends with threads waiting for the
    last tile (on lavapipe, 256^2 at 16 spp: 1-spp batches take 1.04x the time of 4-spp ones, 1.08x that of one
    16-spp batch; 2^18 keeps a few progress steps on small frames). Under render.adaptive the pixels are checked
    after each batch: then batches of at most half of min_spp, so the first check comes at min_spp and the next
    ones every min_spp / 2 samples."""
    if spp_per_batch is None:
        spp_per_batch = max(math.ceil(spp / TARGET_BATCHES), math.ceil(MIN_BATCH_SAMPLES / max(1, pixels)))
        if adaptive_min_spp is not None:
            spp_per_batch = min(spp_per_batch, max(1, adaptive_min_spp // 2))
    return max(1, min(spp_per_batch, spp, 1024))


def _abs(base: Path, p: str) -> Path:
    q = Path(p)
    return (q if q.is_absolute() else base / q).resolve()


def _mesh_name(m, mi: int) -> str:
    if m.source.startswith("builtin:"):
        return f"mesh{mi}"
    return Path(m.source[5:].rpartition("?")[0] if "?" in m.source else m.source[5:]).stem


def prepare_job(job: Job, job_path: str | Path, out_dir: str | Path, *, policy: AccessPolicy | None = None,
                budget: Budget | None = None, cache: PrepareCache | None = None,
                cache_report: dict[str, Any] | None = None) -> Path:
    """Write ``out_dir/scene.json`` and the binary arrays for an already validated job.

    ``policy``: which files the job may read (None: any); ``budget``: points and bytes for the whole job (one per
    job, so every asset counts against the same total; None: the defaults of ``Budget()``). ``cache``: a
    hairlook.prepare.cache.PrepareCache; the geometry arrays then come from it when an earlier job prepared the
    same geometry (hard links, byte-identical to preparing again) and a prepared geometry is stored in it;
    ``cache_report`` (a dict) receives the outcome (hit, key, bytes, ms)."""
    limits = budget_or_default(budget)
    job_path = Path(job_path).resolve()
    base = job_path.parent
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cache is None:
        geo = prepare_geometry(job, base, out, policy=policy, budget=limits)
    else:
        geo, outcome = cache.geometry(job, base, out, policy=policy, budget=limits, build=prepare_geometry)
        if cache_report is not None:
            cache_report.update(outcome)
    return _write_scene(job, job_path, out, geo, policy=policy, budget=limits)


def render_origin(job: Job) -> np.ndarray:
    """Render space's origin in world coordinates: the placement (a groom's transform.translate, a mesh's
    center) nearest the camera, else the camera position. Positions are formed in float64 relative to it before
    anything is rounded to float32, so precision follows the distance from the scene's own objects rather than
    from the world origin: a groom 1e6 units from the origin, seen from nearby, keeps its sub-millimetre strands.
    It does not move with the camera (unless another placement becomes the nearest), so a camera wedge or a camera
    turntable keeps the same geometry arrays wherever LOD keeps the same strands: the same geometry_key, one BLAS."""
    cam = np.asarray(job.scene.camera.position, np.float64)
    places = [np.asarray(g.transform.translate, np.float64) for g in job.scene.grooms]
    places += [np.asarray(m.center, np.float64) for m in job.scene.meshes]
    if not places:
        return cam
    return min(places, key=lambda p: float(np.sum((p - cam) ** 2)))


def prepare_geometry(job: Job, base: Path, out: Path, *, policy: AccessPolicy | None,
                     budget: Budget) -> PreparedGeometry:
    """Load the assets, place them in render space, LOD, order; write the geometry arrays into ``out``. Depends on
    the inputs hairlook.prepare.cache.geometry_inputs lists, and on nothing else of the job."""
    limits = budget
    w = _GeometryOut(out)
    origin = render_origin(job)
    cam = camera_record(job)
    cam["position"] = (np.asarray(cam["position"], np.float64) - origin).tolist()
    view = View.from_record(cam)
    lod = job.lod

    # ---- meshes: rest pose, deformed pose at render.time, cull spheres
    meshes, rest_meshes, deformed_meshes, animated, spheres = [], [], [], [], []
    for mi, m in enumerate(job.scene.meshes):
        center = np.asarray(m.center, np.float64) - origin
        rest = load_mesh(m.source, base, m.radius, center, policy=policy, budget=limits,
                         field=f"scene.meshes.{mi}.source")
        anim = m.animation is not None
        mesh = deform_mesh(rest, m.animation, center, job.render.time, origin) if anim else rest
        rest_meshes.append(rest)
        deformed_meshes.append(mesh)
        animated.append(anim)
        if m.source == "builtin:sphere" and not anim:
            spheres.append((center, inscribed_radius(rest, center)))
        v = mesh.num_vertices
        ones = np.ones((v, 1), np.float32)
        names = {"positions_file": f"mesh{mi}_positions.f32", "normals_file": f"mesh{mi}_normals.f32",
                 "indices_file": f"mesh{mi}_indices.u32", "rest_positions_file": f"mesh{mi}_rest_positions.f32"}
        w.write(names["positions_file"], f"mesh{mi}.positions", np.concatenate([mesh.positions, ones], axis=1),
                "<f4")
        w.write(names["normals_file"], f"mesh{mi}.normals", np.concatenate([mesh.normals, 0 * ones], axis=1), "<f4")
        w.write(names["indices_file"], f"mesh{mi}.indices", mesh.indices, "<u4")
        w.write(names["rest_positions_file"], f"mesh{mi}.rest_positions",
                np.concatenate([rest.positions, ones], axis=1), "<f4")
        mrec = {
            "vertices": v, "triangles": mesh.num_triangles, **names,
            "bounds": [mesh.positions.min(axis=0).astype(float).tolist(),
                       mesh.positions.max(axis=0).astype(float).tolist()],
            "animated": anim,
        }
        w.fields(f"mesh{mi}", mrec, MESH_GEOMETRY_FIELDS)
        meshes.append(mrec)

    # ---- grooms, pass 1: assets, skin binding, culling, camera classification, LOD requests
    plans = []
    for gi, g in enumerate(job.scene.grooms):
        src = parse_groom_source(g.source)
        groom = load_groom(g.source, base, policy=policy, budget=limits, field=f"scene.grooms.{gi}.source")
        order = strand_order(groom)          # from the asset itself: the same LOD prefix wherever it is placed
        translate = np.asarray(g.transform.translate, np.float64) - origin
        if g.transform.scale != 1.0 or translate.any():
            groom = groom.transformed(translate, g.transform.scale, name=f"scene.grooms.{gi}")
        off = groom.strand_offsets
        skin = None
        world = groom
        if g.skin_to is not None:
            rm = rest_meshes[g.skin_to]
            skin = bind_strands(groom.points[off[:-1]], rm.positions, rm.indices)
            if animated[g.skin_to]:
                world = Groom(skin_strands_reference(groom.points, off, skin, rm, deformed_meshes[g.skin_to]),
                              groom.radius, off)
        hidden = hidden_strands(world, spheres) if lod.cull_hidden else np.zeros(groom.num_strands, bool)
        if hidden.all():
            hidden[order[0]] = False          # keep one (invisible) strand rather than an empty groom
        alive_order = order[~hidden[order]]
        n_alive = int(alive_order.shape[0])
        counts = np.diff(off)
        pmask = np.repeat(~hidden, counts)
        wp, wr = world.points[pmask].astype(np.float64), world.radius[pmask].astype(np.float64)
        lo, hi = (wp - wr[:, None]).min(axis=0), (wp + wr[:, None]).max(axis=0)
        on = in_frustum(view, lo, hi)
        area = projected_area(view, lo, hi)
        dist = box_distance(view.position, lo, hi)
        vskip = bool(lod.vertex_skip and dist >= lod.vertex_skip_distance and lod.degenerate_mode == "rebuild")
        segc = counts[alive_order] - 1
        if vskip:
            segc = skipped_segment_counts(segc)
        cum = np.cumsum(segc)
        frac = g.lod.strand_fraction if g.lod and g.lod.strand_fraction is not None else lod.strand_fraction
        mx = g.lod.max_strands if g.lod and g.lod.max_strands is not None else lod.max_strands
        n_req = lod_strand_count(n_alive, frac, mx)
        if not on:
            n_req = max(1, math.ceil(n_req / lod.offscreen_strand_divisor - 1e-9))
        weight = area if on else virtual_area(view, lo, hi) / lod.offscreen_strand_divisor
        plans.append({"gi": gi, "g": g, "src": src, "groom": groom, "skin": skin, "order": order,
                      "hidden": hidden, "alive_order": alive_order, "n_alive": n_alive, "cum": cum,
                      "n_req": n_req, "demand": int(cum[n_req - 1]), "weight": weight, "on": on, "area": area,
                      "dist": dist, "vskip": vskip, "world_bounds": [lo.tolist(), hi.tolist()]})

    # ---- segment budget shared by projected area
    budget = lod.segment_budget
    grants = split_budget(budget, [p["demand"] for p in plans], [p["weight"] for p in plans]) if budget \
        else [p["demand"] for p in plans]

    # ---- grooms, pass 2: emit
    grooms = []
    for p, grant in zip(plans, grants, strict=True):
        gi, g, src, groom = p["gi"], p["g"], p["src"], p["groom"]
        n_keep = min(p["n_req"], max(1, int(np.searchsorted(p["cum"], grant, side="right"))))
        scale = min(lod.max_radius_scale, p["n_alive"] / n_keep) if lod.thickness_compensation else 1.0
        keep = p["alive_order"][:n_keep]
        if lod.degenerate_mode == "rebuild":
            emit, live = keep, None
        else:
            live_set = np.zeros(groom.num_strands, bool)
            live_set[keep] = True
            emit, live = p["order"], live_set[p["order"]]
        pg = build_groom(groom, emit, live, scale, p["vskip"], job.geometry.segment_order,
                         job.geometry.segments_per_box, job.geometry.boxes_per_segment)
        if pg["vertices"].shape[0] >= 2**32 or pg["segments"].shape[0] >= 2**32:
            raise AssetError(f"{g.source}: too many vertices for 32-bit indices")
        names = {k: f"groom{gi}_{k}.{ext}" for k, ext in (("vertices", "f32"), ("tangents", "f32"),
                                                           ("segments", "u32"))}
        w.write(names["vertices"], f"groom{gi}.vertices", pg["vertices"], "<f4")
        w.write(names["tangents"], f"groom{gi}.tangents", pg["tangents"], "<f4")
        w.write(names["segments"], f"groom{gi}.segments", pg["segments"], "<u4")
        if pg["box_table"] is not None:
            names["box_table"] = f"groom{gi}_box_table.u32"
            w.write(names["box_table"], f"groom{gi}.box_table", pg["box_table"], "<u4")
        else:
            w.absent(f"groom{gi}.box_table")
        rec = {
            "strands_in": pg["strands_in"], "strands": pg["live_strands"],
            "strands_emitted": int(emit.shape[0]),
            "segments_in": pg["segments_in"], "segments": pg["live_segments"],
            "segments_emitted": int(pg["segments"].shape[0]),
            "vertices": int(pg["vertices"].shape[0]),
            "vertices_file": names["vertices"], "tangents_file": names["tangents"],
            "segments_file": names["segments"],
            "bounds": pg["bounds"], "max_radius": pg["max_radius"],
            "segment_order": pg["segment_order"], "segments_per_box": pg["segments_per_box"],
            "boxes_per_segment": job.geometry.boxes_per_segment,
            "box_table_file": names.get("box_table"),  # split boxes in their own order (else consecutive)
            "segment_order_impl": pg["segment_order_impl"],
        }
        rec["lod"] = {
            "strand_fraction_applied": n_keep / p["n_alive"], "strands_kept": int(n_keep),
            "strands_requested": int(p["n_req"]), "radius_scale": float(scale),
            "on_screen": bool(p["on"]), "projected_area": float(p["area"]),
            "budget_share": (pg["live_segments"] / budget) if budget else None,
            "budget_limited": bool(n_keep < p["n_req"]),
            "vertex_skip": bool(p["vskip"]), "degenerate_mode": lod.degenerate_mode,
            "strands_culled_hidden": int(np.count_nonzero(p["hidden"])),
            "camera_distance": float(p["dist"]),
        }
        if p["skin"] is not None:
            mi = g.skin_to
            off_local = pg["groom"].strand_offsets
            rec["skin_mesh"] = int(mi)
            rec["skin_file"] = f"groom{gi}_skin.u32"
            rec["strand_offsets_file"] = f"groom{gi}_strand_offsets.u32"
            skin_rows = p["skin"][emit]
            w.write(rec["skin_file"], f"groom{gi}.skin", skin_rows, "<u4")
            w.write(rec["strand_offsets_file"], f"groom{gi}.strand_offsets", off_local, "<u4")
            if animated[mi]:
                rec["deformed_reference_file"] = f"groom{gi}_deformed_reference.f32"
                ref = skin_strands_reference(pg["vertices"], off_local, skin_rows, rest_meshes[mi],
                                             deformed_meshes[mi])
                w.write(rec["deformed_reference_file"], f"groom{gi}.deformed_reference", ref, "<f4")
                rec["deformed_bounds"] = p["world_bounds"]
        w.fields(f"groom{gi}", rec, GROOM_GEOMETRY_FIELDS)
        grooms.append(rec)
    return PreparedGeometry(grooms, meshes, w.files, w.digest())


def _rgb(v: float | tuple[float, float, float]) -> list[float]:
    return [float(v)] * 3 if isinstance(v, int | float) else [float(x) for x in v]


def light_record(light: AnyLight, origin: np.ndarray) -> dict[str, Any]:
    """scene.json's record of one job light (SceneLight), in render space, with Blender Cycles' units converted to
    radiometric ones. Measured with Cycles 5.0 (bpy 5.0.1: a diffuse plane of albedo 0.5 lit from 2 m, 256 spp,
    the pixel compared with E albedo / pi; tests/prepare/cycles_light_units.py, ratios in docs/JOBS.md):

    * directional: irradiance = Strength (W/m^2) at normal incidence (measured 1.000, at 60 deg 1.000 x cos);
    * sphere, radius r > 0: radiance L = P / (4 pi^2 r^2), the flux of a sphere of radiance L being 4 pi^2 r^2 L
      (measured 1.000 with the light's soft falloff off; Blender's default soft falloff gives 0.941 at d = 4 r);
    * sphere, radius 0: intensity I = P / (4 pi) W/sr (measured 1.000);
    * rect w x h: L = P / (pi w h) per emitting face, the flux of a Lambertian face being pi A L (measured 1.000
      for 0.5 x 0.5, 0.8 x 0.3 and 2 x 1 m; P / (4 A), the other candidate, is off by 4 / pi = 1.273). Cycles' area
      light is one-sided (its back measured 0); an emissive mesh emits the same radiance from both faces (measured
      1.000 either way up), which is what two_sided does, with the power counted per face;
    * the environment's radiance multiplies the map, as Background Strength does (measured 1.000).
    """
    zero = [0.0, 0.0, 0.0]
    rec: dict[str, Any] = {"type": light.type, "direction": [0.0, 0.0, 1.0], "cos_angle": 1.0, "irradiance": zero,
                           "radiance": zero, "position": zero, "radius": 0.0, "axis_u": zero, "axis_v": zero,
                           "two_sided": False}
    if isinstance(light, DirectionalLight):
        d = np.asarray(light.direction_to_light, np.float64)
        rec.update(direction=(d / np.linalg.norm(d)).tolist(), irradiance=_rgb(light.irradiance),
                   cos_angle=math.cos(math.radians(light.angular_radius_deg)))
        return rec
    rec["position"] = (np.asarray(light.position, np.float64) - origin).tolist()
    if isinstance(light, SphereLight):
        r = float(light.radius)
        rec["radius"] = r
        if r == 0.0:
            rec["irradiance"] = [point_intensity(p) for p in _rgb(light.power)]
        elif light.radiance is not None:
            rec["radiance"] = _rgb(light.radiance)
        else:
            rec["radiance"] = [sphere_radiance(p, r) for p in _rgb(light.power)]
        return rec
    w, h = (float(x) for x in light.size)
    n = np.asarray(light.facing(), np.float64)
    up = np.asarray(light.up, np.float64)
    v = up - np.dot(up, n) * n
    v /= np.linalg.norm(v)
    u = np.cross(v, n)   # cross(u, v) = n: u across 'up', v along it
    rec.update(direction=n.tolist(), axis_u=(u * (w / 2.0)).tolist(), axis_v=(v * (h / 2.0)).tolist(),
               two_sided=bool(light.two_sided),
               radiance=_rgb(light.radiance) if light.radiance is not None
               else [rect_radiance(p, w, h) for p in _rgb(light.power)])
    return rec


def _write_scene(job: Job, job_path: Path, out: Path, geo: PreparedGeometry, *, policy: AccessPolicy | None,
                 budget: Budget) -> Path:
    """scene.json of ``job`` around its prepared geometry: the per-job record fields, camera, lights,
    environment, render and geometry blocks, geometry_key."""
    limits = budget
    base = job_path.parent
    origin = render_origin(job)
    cam = camera_record(job)
    cam["position"] = (np.asarray(cam["position"], np.float64) - origin).tolist()
    grooms = [{**rec, **groom_job_fields(job, gi)} for gi, rec in enumerate(geo.grooms)]
    meshes = [{**rec, **mesh_job_fields(job, mi)} for mi, rec in enumerate(geo.meshes)]

    lights = [light_record(light, origin) for light in job.scene.lights]

    env = job.scene.environment
    env_file = None
    if env.type == "latlong" and env.file:
        env_file = str(check_environment_map(env.file, base, policy, limits))

    r = job.render
    scene = {
        "format": SCENE_FORMAT, "version": SCENE_VERSION,
        "job": job,
        "job_path": str(job_path),
        "grooms": grooms,
        "meshes": meshes,
        "origin": origin.tolist(),  # world position of render space's origin (positions below are relative)
        "camera": cam,
        "lights": lights,
        "environment": {"type": env.type, "radiance": [float(x) for x in env.radiance], "file": env_file,
                        "rotation_rad": math.radians(env.rotation_deg)},
        "render": {"width": r.width, "height": r.height, "spp": r.spp,
                   "spp_per_batch": resolve_spp_per_batch(
                       r.spp, r.spp_per_batch, r.width * r.height,
                       r.adaptive.min_spp if r.adaptive else (16 if r.target_error else None)),
                   "adaptive": None if r.adaptive is None else {"noise_threshold": r.adaptive.noise_threshold,
                                                                "min_spp": r.adaptive.min_spp},
                   "target_error": r.target_error,
                   "max_bounces": r.max_bounces, "max_opaque_bounces": r.max_opaque_bounces, "seed": r.seed,
                   # a denoised job's normal guide: the sample-averaged first-hit normal (images/denoise.py)
                   "aovs": list(r.aovs) + (["normal_mean"] if r.denoise and "albedo" in r.aovs
                                           and "normal_mean" not in r.aovs else []),
                   "clamp": r.clamp,
                   "roulette_start": -1 if r.roulette_start is None else r.roulette_start,
                   "hair_primary_bounds": r.hair_primary_bounds, "path_loop": r.path_loop,
                   "light_sampling": r.light_sampling},
        "geometry": {"mode": job.geometry.mode, "smooth_tangents": job.geometry.smooth_tangents,
                     "end_caps": job.geometry.end_caps},
        "geometry_key": geometry_key(geo.digest, job),
    }
    try:
        text = scene_json_text(PreparedScene.model_validate(scene))
    except ValidationError as e:
        first = e.errors()[0]
        loc = first["loc"]
        where = ".".join(str(p) for p in loc)
        asset = ""
        if len(loc) >= 2 and loc[0] in ("grooms", "meshes") and isinstance(loc[1], int):
            items = job.scene.grooms if loc[0] == "grooms" else job.scene.meshes
            asset = f"{items[loc[1]].source}: "
        raise AssetError(f"{asset}the prepared scene is unusable at {where} = {first.get('input')!r}: "
                         f"{first['msg']} (float32 cannot hold a value of the asset, or the scene is "
                         f"degenerate; {e.error_count()} error(s); job {job_path})") from None
    path = out / "scene.json"
    tmp = out / "scene.json.tmp"
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
    return path


def prepare(job_path: str | Path, out_dir: str | Path, *, policy: AccessPolicy | None = None,
            budget: Budget | None = None) -> Path:
    """Validate the job file and write the prepared scene; returns the path of scene.json.

    Raises JobError for an invalid job and AssetError for unusable assets."""
    job = load_job(job_path, max_bytes=budget.max_job_bytes if budget is not None else None)
    return prepare_job(job, job_path, out_dir, policy=policy, budget=budget)
