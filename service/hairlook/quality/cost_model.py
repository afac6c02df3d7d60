"""A render-time model per device class: what a job will take, from its document alone, fitted on the trade
runs and the finished jobs of that device class. Pure (no store, no renderer): the caller hands in samples
(a job document with its metrics and timings, or a trade row) and gets a fitted :class:`CostModel`.

The form (times in ms; each coefficient is ``exp`` of a fitted parameter, so it stays positive)::

    total = speed * ( fixed                                   per job: scene set-up, read-back set-up
                    + cold                                    a hairpt process of its own (start, device,
                                                              pipelines); 0 on a warm renderer (hairpt serve)
                    + seg * N * (1 - cached) * dots_build^dots  upload and BLAS build per live segment N;
                                                              nothing when the warm renderer had it cached
                    + P * (px + aovs * (aov + aov_hair * h * n^b_seg))   per pixel: read-back, AOV passes
                    + dn * P * denoise                        OIDN per pixel
                    + P * S_eff * L * ( smp_bg   * (1 - h - m)       per pixel-sample, by what the camera
                                      + smp_mesh * m * o^b_opaque    ray meets: the environment, a mesh,
                                      + smp_hair * h * b^b_bounce * n^b_seg * k^b_lod * F ) )   or hair

    h, m   the frame's hair and mesh coverage (:func:`frame_coverage`, estimated from the document)
    n      = N / 32 000; k = N / the grooms' segments before LOD (at least 1/8): fewer, thicker strands
           (LOD with thickness compensation) cover the same pixels and trace faster
    o      = (1 + opaque bounces) / 3;  b = (1 + B_eff) / 7 with
    B_eff  = min(B, r) + keep * max(0, B - r): hair bounces with Russian roulette from bounce r
    F      = exp(dots * [mode == dots] + far_field * share of far-field grooms)
    L      = exp(lights * (sphere and rect lights) + latlong * [lat-long map])
    S_eff  = spp, or under adaptive sampling min_spp + (spp - min_spp) * sigmoid(adapt + adapt_thr *
             log(threshold / 0.01))
    speed  one factor for the device (prior 1 on lavapipe): what a trade table alone can set

Fitted by non-linear least squares (``scipy.optimize.least_squares``, soft-L1 loss, so a render slowed by a
busy machine pulls little) on ``log(predicted / actual)``, each sample weighted by its recency, with a prior
on every parameter (a Gaussian in the parameter's own units: log-coefficients, exponents): the prior holds
what few samples cannot tell apart (one trade scene has one size and one groom, so it fixes the per-sample
cost and the knobs' factors but not per-pixel against per-segment cost), and many samples override it.
The priors (:data:`PRIORS`) are lavapipe's, from design runs of ``hairlook bench budget``; for other device
classes the time coefficients' priors are wide (WIDE_SIGMA: a GPU is 100x faster per sample, not per job),
so the device's own trade table and jobs set them.

Samples: :meth:`Sample.from_job` (a finished job: its document, metrics.json and the store's timings; actual =
``timings_ms.total`` + the denoiser, as the job's budget shows it; N = ``counts.segments``) and
:meth:`Sample.from_trade_row` (a trade row: the trade scene with the row's knobs, its ``time_ms``, always a
process of its own). Predictions take the document only: N is estimated from the groom sources (builtin:
strands x segments; a file source: the segment count a finished job of the same source reported) and the LOD
(strand_fraction, max_strands, segment_budget); ``auto`` geometry resolves to the mode the device's jobs ran.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np

from hairlook.schema.job import Job, JobError, validate_job
from hairlook.schema.sources import parse_groom_source

REF_SEGMENTS = 32000.0        # the shape's reference point: 32 k segments, 6 hair bounces, 2 opaque bounces
REF_BOUNCES = 6
REF_OPAQUE = 2
VISIBILITY_AOVS = frozenset({"N", "Z", "hair.primitive_id", "hair.model_id"})
SHADING_AOVS = frozenset({"albedo", "specular_albedo", "roughness"})
NOISE = 0.2                   # the log-time spread of one render on a shared machine: the residuals' unit
HALF_LIFE = 200               # samples: a job this many newer counts twice
MAX_SAMPLES = 1000


@dataclass(frozen=True)
class Param:
    name: str
    prior: float
    sigma: float
    unit: str                 # "log_ms", "log_ms_per_segment", ... or "exponent" / "log_factor" / "logit"
    doc: str


# Priors: lavapipe (llvmpipe, 2 cores), the fit of three design runs of `hairlook bench budget` (job sets of seeds
# 18 and 19: 144 jobs and 88 trade rows, docs/PERFORMANCE.md 2026-12-24), rounded; the reported measurement is
# a fourth run on a job set of its own (seed 20). sigma 1.0 on a log coefficient: a factor 2.7 either way.
PRIORS: tuple[Param, ...] = (
    Param("speed", 0.0, 1.0, "log_factor", "the device's speed against the priors: one factor on every time"),
    Param("fixed", math.log(8.0), 1.0, "log_ms", "per job: scene set-up, read-back set-up"),
    Param("cold", math.log(430.0), 1.0, "log_ms", "a hairpt process of its own: start, device, pipelines"),
    Param("seg", math.log(2.2e-4), 1.0, "log_ms_per_segment", "upload and BLAS build per live segment"),
    Param("dots_build", math.log(6.4), 0.7, "log_factor", "DOTS build cost against emulated LSS (4 triangles)"),
    Param("px", math.log(8.5e-5), 1.0, "log_ms_per_pixel", "per pixel: read-back"),
    Param("aov", math.log(6.3e-5), 1.0, "log_ms_per_pixel", "AOV primary passes (visibility, shading) per pixel"),
    Param("aov_hair", math.log(2.0e-4), 1.0, "log_ms_per_pixel", "AOV primary passes per pixel that sees hair "
          "(32 k segments)"),
    Param("dn", math.log(5.5e-4), 1.0, "log_ms_per_pixel", "OIDN denoiser per pixel"),
    Param("smp_bg", math.log(5.0e-4), 1.0, "log_ms_per_pixel_sample", "a sample that sees the environment"),
    Param("smp_mesh", math.log(2.6e-3), 1.0, "log_ms_per_pixel_sample", "a sample that sees a mesh (2 opaque "
          "bounces)"),
    Param("smp_hair", math.log(4.1e-2), 1.0, "log_ms_per_pixel_sample", "a sample that sees hair, at the "
          "reference (6 hair bounces, 32 k segments, emulated LSS, Chiang)"),
    Param("b_bounce", 0.73, 0.4, "exponent", "of (1 + effective hair bounces) / 7"),
    Param("keep", -1.6, 1.0, "logit", "share of the bounces after roulette_start a path still makes"),
    Param("b_opaque", 0.49, 0.4, "exponent", "of (1 + opaque bounces) / 3"),
    Param("b_seg", 0.06, 0.2, "exponent", "of live segments / 32 000 (traversal depth)"),
    Param("b_lod", 0.43, 0.4, "exponent", "of the share of segments LOD kept (fewer, thicker strands trace "
          "faster at the same coverage)"),
    Param("dots", 0.01, 0.4, "log_factor", "DOTS trace cost against emulated LSS"),
    Param("far_field", 0.08, 0.4, "log_factor", "far-field BSDF against Chiang (share of grooms)"),
    Param("lights", 0.03, 0.3, "log_factor", "per sphere or rect light (hit tests, MIS)"),
    Param("latlong", 0.2, 0.5, "log_factor", "a lat-long environment map (importance sampling)"),
    Param("adapt", 3.6, 1.5, "logit", "adaptive sampling: share of the samples above min_spp a pixel still "
          "takes at noise threshold 0.01"),
    Param("adapt_thr", -2.0, 0.7, "exponent", "of the noise threshold / 0.01 in that share's logit"),
)
NAMES = tuple(p.name for p in PRIORS)
_IDX = {n: i for i, n in enumerate(NAMES)}
TIME_PARAMS = frozenset({"fixed", "cold", "seg", "px", "aov", "aov_hair", "dn", "smp_bg", "smp_mesh", "smp_hair"})
LAVAPIPE_LIKE = frozenset({"lavapipe", "swiftshader", "unknown"})
WIDE_SIGMA = 4.0              # the speed's prior on a device class unlike lavapipe (a GPU: 100x per sample)
SHAPE_SIGMA = 2.0             # and its time coefficients' (how per-job, per-segment, per-sample costs compare)


def priors_for(device_class: str | None) -> tuple[np.ndarray, np.ndarray]:
    """(prior mean, sigma) per parameter; off CPU rasterisers the speed gets WIDE_SIGMA and the time
    coefficients SHAPE_SIGMA."""
    mu = np.array([p.prior for p in PRIORS])
    sd = np.array([p.sigma for p in PRIORS])
    if device_class is not None and device_class not in LAVAPIPE_LIKE:
        sd[_IDX["speed"]] = WIDE_SIGMA
        for n in TIME_PARAMS:
            sd[_IDX[n]] = max(sd[_IDX[n]], SHAPE_SIGMA)
    return mu, sd


# ------------------------------------------------------------------------------------------------ features
@dataclass(frozen=True)
class SegmentEstimate:
    segments: float
    known: bool               # every groom's count came from its source or an earlier job (not a guess)
    full: float = 0.0         # the grooms' segments before LOD


def _job(document: Mapping[str, Any] | Job) -> Job:
    return document if isinstance(document, Job) else validate_job(dict(document))


def estimate_segments(document: Mapping[str, Any] | Job, sources: Mapping[str, float] | None = None,
                      default: float = REF_SEGMENTS) -> SegmentEstimate:
    """Live segments after LOD, from the document: each groom's segments (``sources``: source -> segments
    before LOD, as finished jobs reported them; else a builtin's strands x segments; else ``default``)
    times its strand fraction, capped by max_strands, the total capped by lod.segment_budget."""
    job = _job(document)
    total, full, known = 0.0, 0.0, True
    for g in job.scene.grooms:
        n = (sources or {}).get(g.source)
        strands = None
        try:
            src = parse_groom_source(g.source)
        except ValueError:
            src = None
        if src is not None and src.kind == "builtin":
            strands = int(src.params["strands"])
            if n is None:
                n = float(strands * int(src.params["segments"]))
        if n is None:
            n, known = float(default), False
        frac = g.lod.strand_fraction if g.lod and g.lod.strand_fraction is not None else job.lod.strand_fraction
        cap = g.lod.max_strands if g.lod and g.lod.max_strands is not None else job.lod.max_strands
        kept = float(n) * float(frac)
        if cap is not None and strands:
            kept = min(kept, float(n) * cap / strands)
        total += max(1.0, math.ceil(kept))
        full += float(n)
    if job.lod.segment_budget is not None:
        total = min(total, float(job.lod.segment_budget))
    return SegmentEstimate(total, known, max(full, total))


MIN_LOD_KEPT = 1.0 / 8.0      # below lod.max_radius_scale's default the coverage falls instead
COVERAGE_GRID = 64            # cells across the frame for the coverage estimate
COVERAGE_STRANDS = 1000       # strands of a builtin groom generated for it (a uniform sample: same extent)
COVERAGE_SEGMENTS = 24        # at most this many segments per strand for it
COVERAGE_BLUR = 1.0           # cells: the density's Gaussian blur
DEFAULT_HAIR_COVERAGE = 0.4   # a groom whose geometry cannot be read at submission (a file)
DEFAULT_MESH_COVERAGE = 0.2   # a file mesh


@lru_cache(maxsize=64)
def _builtin_sample(style: str, params: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(points float64[n, 3], radius[n], strand_offsets, strands of the real groom) of a builtin groom
    generated with at most COVERAGE_STRANDS strands (the same root distribution and strand shape)."""
    from hairlook.assets.grooms import builtin_groom

    kw = dict(params)
    strands = int(kw.pop("strands"))
    kw["segments"] = min(int(kw["segments"]), COVERAGE_SEGMENTS)
    g = builtin_groom(style, strands=min(strands, COVERAGE_STRANDS), **kw)
    return g.points.astype(np.float64), g.radius.astype(np.float64), np.asarray(g.strand_offsets), strands


def _spheres(job: Job) -> list[tuple[np.ndarray, float]]:
    return [(np.asarray(m.center, np.float64), float(m.radius)) for m in job.scene.meshes
            if m.source.startswith("builtin:sphere") and m.animation is None]


def _first_sphere_hit(origin: np.ndarray, dirs: np.ndarray, spheres) -> np.ndarray:
    """Distance along unit ``dirs`` to the nearest sphere (inf where none is hit)."""
    t = np.full(dirs.shape[0], np.inf)
    for c, r in spheres:
        oc = origin - c
        b = dirs @ oc
        disc = b * b - (oc @ oc - r * r)
        hit = disc >= 0
        sq = np.sqrt(np.where(hit, disc, 0.0))
        t0, t1 = -b - sq, -b + sq
        tn = np.where(t0 > 1e-9, t0, np.where(t1 > 1e-9, t1, np.inf))
        t = np.minimum(t, np.where(hit, tn, np.inf))
    return t


def _blur(a: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian blur (edges clamped): spreads each sampled strand over the neighbourhood its real
    neighbours fill, so that few sampled strands do not leave gaps 1 - exp(-x) would count as bare."""
    r = max(1, int(math.ceil(3 * sigma)))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    for axis in (0, 1):
        pad = [(0, 0), (0, 0)]
        pad[axis] = (r, r)
        b = np.pad(a, pad, mode="edge")
        a = np.apply_along_axis(lambda v: np.convolve(v, k, mode="valid"), axis, b)
    return a


def frame_coverage(job: Job, segments: float | None = None) -> tuple[float, float, bool]:
    """(hair, mesh, known): the expected share of the frame's pixels whose camera ray first meets hair, and a
    mesh, estimated at submission from the document. Builtin grooms are generated with COVERAGE_STRANDS
    strands, projected through the job's camera onto a COVERAGE_GRID grid and their projected area (width x
    length) scaled to the real strand count (after LOD, with thickness compensation as prepare applies it);
    a cell's hair coverage is 1 - exp(-area / cell area) (random fibres), hair behind a builtin sphere is
    not counted, and the sphere covers the cells it is hit in, less the hair in front. A file groom or mesh
    (not read here) counts DEFAULT_HAIR_COVERAGE / DEFAULT_MESH_COVERAGE; ``known`` is then False."""
    from hairlook.prepare.pipeline import camera_record

    cam = camera_record(job)
    pos = np.asarray(cam["position"], np.float64)
    fwd = np.asarray(cam["forward"], np.float64)
    right, up = np.asarray(cam["right"], np.float64), np.asarray(cam["up"], np.float64)
    half_w, half_h = float(np.linalg.norm(right)), float(np.linalg.norm(up))
    rx, uy = right / half_w, up / half_h
    gx = COVERAGE_GRID
    gy = max(1, int(round(gx * half_h / half_w)))
    spheres = _spheres(job)
    known = all(m.source.startswith("builtin:sphere") for m in job.scene.meshes)
    density = np.zeros((gy, gx))
    extra_hair = 0.0
    est_total = segments
    lod = job.lod
    for g in job.scene.grooms:
        try:
            src = parse_groom_source(g.source)
        except ValueError:
            src = None
        if src is None or src.kind != "builtin":
            extra_hair = max(extra_hair, DEFAULT_HAIR_COVERAGE)
            known = False
            continue
        pts, rad, off, strands = _builtin_sample(src.name, tuple(sorted(src.params.items())))
        tr = g.transform
        pts = pts * float(tr.scale) + np.asarray(tr.translate, np.float64)
        rad = rad * float(tr.scale)
        # the strands kept after LOD and the radius scale compensating for the dropped ones
        frac = g.lod.strand_fraction if g.lod and g.lod.strand_fraction is not None else lod.strand_fraction
        kept = float(frac)
        if est_total is not None and len(job.scene.grooms) == 1:
            kept = min(kept, est_total / max(1.0, strands * float(src.params["segments"])))
        kept = max(kept, 1.0 / strands)
        scale = min(1.0 / kept, float(lod.max_radius_scale)) if lod.thickness_compensation else 1.0
        weight = strands * kept * scale / (off.shape[0] - 1)
        # segments: midpoints, projected length x width
        first = np.ones(pts.shape[0], bool)
        first[off[:-1]] = False                       # a segment ends at every point but a strand's root
        b_idx = np.flatnonzero(first)
        a, b = pts[b_idx - 1], pts[b_idx]
        r = 0.5 * (rad[b_idx - 1] + rad[b_idx])
        mid = 0.5 * (a + b)
        d = mid - pos
        z = d @ fwd
        ok = z > 1e-6
        if spheres:
            dist = np.linalg.norm(d, axis=1)
            t = _first_sphere_hit(pos, d / np.maximum(dist, 1e-30)[:, None], spheres)
            ok &= t >= dist - 2.0 * r
        a, b, r, z, d = a[ok], b[ok], r[ok], z[ok], d[ok]
        # image-plane coordinates in units of the half width (x in [-1, 1], y in [-h/w, h/w])
        x = (d @ rx) / (z * half_w)
        y = (d @ uy) / (z * half_w)
        da = a - pos
        db = b - pos
        za = np.maximum(da @ fwd, 1e-6)
        zb = np.maximum(db @ fwd, 1e-6)
        length = np.hypot((db @ rx) / zb - (da @ rx) / za, (db @ uy) / zb - (da @ uy) / za) / half_w
        width = 2.0 * r / (z * half_w)
        area = length * width * weight
        ix = np.floor((x + 1.0) * 0.5 * gx).astype(np.int64)
        iy = np.floor((y / (half_h / half_w) + 1.0) * 0.5 * gy).astype(np.int64)
        inside = (ix >= 0) & (ix < gx) & (iy >= 0) & (iy < gy)
        np.add.at(density, (iy[inside], ix[inside]), area[inside])
    cell = (2.0 / gx) * (2.0 * (half_h / half_w) / gy)
    if COVERAGE_BLUR > 0:
        density = _blur(density, COVERAGE_BLUR)
    hair = 1.0 - np.exp(-density / cell)
    mesh = np.zeros_like(hair)
    if spheres:
        u = (np.arange(gx) + 0.5) / gx * 2.0 - 1.0
        v = (np.arange(gy) + 0.5) / gy * 2.0 - 1.0
        uu, vv = np.meshgrid(u, v)
        dirs = fwd[None, :] + uu.reshape(-1, 1) * right[None, :] + vv.reshape(-1, 1) * up[None, :]
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        mesh = np.isfinite(_first_sphere_hit(pos, dirs, spheres)).reshape(gy, gx).astype(float)
    h = float(np.mean(hair))
    h = 1.0 - (1.0 - h) * (1.0 - extra_hair)
    m = float(np.mean(mesh * (1.0 - hair)))
    if len(spheres) < len(job.scene.meshes):
        m = max(m, DEFAULT_MESH_COVERAGE * (1.0 - h))
    return h, m, known


def features(job: Job, segments: float, mode: str, *, cold: bool = False, cached: bool = False,
             coverage: tuple[float, float, bool] | None = None, full: float | None = None) -> dict:
    """The model's inputs of one job (validated) with its live segment count, resolved geometry mode and the
    grooms' segments before LOD (``full``; default: estimated; ``coverage``: :func:`frame_coverage`,
    computed when not given)."""
    r = job.render
    grooms = job.scene.grooms
    lights = job.scene.lights
    aovs = set(r.aovs)
    b, rs = int(r.max_bounces), r.roulette_start
    hair_on = bool(grooms) and mode != "off"
    if coverage is None:
        coverage = frame_coverage(job, segments) if hair_on or job.scene.meshes else (0.0, 0.0, True)
    hair_cov, mesh_cov = coverage[0], coverage[1]
    if not hair_on:
        hair_cov = 0.0
    if full is None:
        full = estimate_segments(job).full
    kept = min(1.0, max(MIN_LOD_KEPT, float(segments) / full)) if full and full > 0 else 1.0
    return {
        "pixels": float(r.width * r.height), "spp": float(r.spp), "segments": float(max(segments, 0.0)),
        "bounces": float(b), "roulette_start": None if rs is None else float(rs),
        "bounces_sure": float(b if rs is None else min(b, rs)),
        "bounces_after_roulette": float(0 if rs is None else max(0, b - rs)),
        "opaque_bounces": float(r.max_opaque_bounces), "mode": mode, "dots": float(mode == "dots"),
        "far_field": (sum(g.material.model == "far_field" for g in grooms) / len(grooms)) if grooms else 0.0,
        "lights": float(sum(getattr(li, "type", "") in ("sphere", "rect") for li in lights)),
        "latlong": float(job.scene.environment.type == "latlong"),
        "hair_coverage": float(hair_cov), "mesh_coverage": float(mesh_cov), "lod_kept": kept,
        "aovs": float(bool(aovs & (VISIBILITY_AOVS | SHADING_AOVS))),
        "denoise": float(bool(r.denoise)), "cold": float(cold), "cached": float(cached),
        **_adaptive(r),
    }


def _adaptive(r) -> dict[str, float]:
    a = getattr(r, "adaptive", None)
    thr = float(getattr(a, "noise_threshold", 0.0) or 0.0) if a is not None else 0.0
    if thr <= 0.0:   # off, or threshold 0: every pixel takes every sample
        return {"adaptive": 0.0, "adaptive_min_spp": float(r.spp), "adaptive_log_threshold": 0.0}
    return {"adaptive": 1.0, "adaptive_min_spp": float(min(int(a.min_spp), int(r.spp))),
            "adaptive_log_threshold": math.log(max(thr, 1e-5) / 0.01)}


def _number(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) else None


def actual_ms(timings: Mapping[str, Any] | None, metrics: Mapping[str, Any] | None = None) -> float | None:
    """hairpt's timings_ms.total plus the denoiser: what a job's budget compares with its prediction."""
    t = (timings or {}).get("timings_ms") or (metrics or {}).get("timings_ms") or {}
    total = _number(t.get("total"))
    if total is None:
        return None
    dn = _number(((timings or {}).get("seconds") or {}).get("denoise")) or 0.0
    return total + 1e3 * dn


def was_cold(metrics: Mapping[str, Any]) -> bool:
    """Whether a render had a hairpt process of its own (no warm renderer): a one-shot render has no scene
    cache (cache.scenes.budget_bytes 0 or no cache block) and creates its pipelines."""
    scenes = ((metrics.get("cache") or {}).get("scenes") or {})
    if "budget_bytes" in scenes:
        return not scenes.get("budget_bytes")
    t = metrics.get("timings_ms") or {}
    return (_number(t.get("pipeline_create")) or 0.0) > 50.0


@dataclass(frozen=True)
class Sample:
    features: Mapping[str, Any]
    actual_ms: float
    kind: str = "job"                         # "job" or "trade"
    ident: str | None = None                  # the job id, or "trade/<setting>"
    sources: Mapping[str, float] = field(default_factory=dict)   # groom source -> segments before LOD
    requested_mode: str | None = None         # the document's geometry.mode
    submit_features: Mapping[str, Any] | None = None   # as a prediction at submission sees the job

    @classmethod
    def from_job(cls, document: Mapping[str, Any], metrics: Mapping[str, Any] | None,
                 timings: Mapping[str, Any] | None = None, ident: str | None = None) -> Sample | None:
        """A finished job as a sample; None when it cannot be one (no time, a reused result, an invalid
        document)."""
        metrics = metrics or {}
        t = actual_ms(timings, metrics)
        if t is None or t <= 0 or (timings or {}).get("reused_from"):
            return None
        try:
            job = _job(document)
        except (JobError, ValueError, TypeError):
            return None
        counts = metrics.get("counts") or {}
        seg = _number(counts.get("segments"))
        if seg is None:
            seg = estimate_segments(job).segments
        mode = metrics.get("geometry_mode") or job.geometry.mode
        if mode == "auto":
            mode = "lss_emulated"
        cached = bool(((metrics.get("cache") or {}).get("geometry") or {}).get("hit"))
        sources = {}
        for g in metrics.get("grooms") or []:
            n = _number(g.get("segments_in")) if isinstance(g, dict) else None
            if n is not None and isinstance(g.get("source"), str):
                sources[g["source"]] = n
        estimate = estimate_segments(job)
        est = estimate.segments
        full = _number(counts.get("segments_in")) or estimate.full
        cov = frame_coverage(job, est)
        cold = was_cold(metrics)
        f = features(job, seg, str(mode), cold=cold, cached=cached, coverage=cov, full=full)
        at_submit = features(job, est, str(mode), cold=cold, coverage=cov, full=estimate.full)
        traced = _number(counts.get("samples_traced"))
        if getattr(job.render, "target_error", None) is not None and traced and f["pixels"] > 0:
            # a quality target ends the frame when it is met: the samples it took, not the cap, were the work
            # (where it stops is not this model's to predict; budgets and targets are never combined)
            for d in (f, at_submit):
                d.update(spp=traced / f["pixels"], adaptive=0.0, adaptive_min_spp=traced / f["pixels"])
        return cls(f, t, "job", ident, sources, job.geometry.mode, at_submit)

    @classmethod
    def from_trade_row(cls, document: Mapping[str, Any], time_ms: float, ident: str | None = None) -> Sample:
        """A trade row: the trade scene with the row's knobs applied, rendered by a process of its own."""
        job = _job(document)
        mode = job.geometry.mode if job.geometry.mode != "auto" else "lss_emulated"
        return cls(features(job, estimate_segments(job).segments, mode, cold=True), float(time_ms), "trade",
                   ident, {}, job.geometry.mode)


# ------------------------------------------------------------------------------------------------ the model
_COLUMNS = ("pixels", "spp", "segments", "bounces_sure", "bounces_after_roulette", "opaque_bounces", "dots",
            "far_field", "lights", "latlong", "hair_coverage", "mesh_coverage", "lod_kept", "aovs", "denoise",
            "cold",
            "cached", "adaptive", "adaptive_min_spp", "adaptive_log_threshold")


def _columns(fs: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    return {k: np.array([float(f[k]) for f in fs]) for k in _COLUMNS}


def _parts(theta: np.ndarray, c: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    p = {n: theta[i] for i, n in enumerate(NAMES)}
    keep = 1.0 / (1.0 + math.exp(-float(np.clip(p["keep"], -30, 30))))
    b_eff = c["bounces_sure"] + keep * c["bounces_after_roulette"]
    seg_rel = np.maximum(c["segments"], 1.0) / REF_SEGMENTS
    log_hair = (p["b_bounce"] * np.log((1.0 + b_eff) / (1.0 + REF_BOUNCES)) + p["b_seg"] * np.log(seg_rel)
                + p["b_lod"] * np.log(c["lod_kept"])
                + p["dots"] * c["dots"] + p["far_field"] * c["far_field"])
    log_mesh = p["b_opaque"] * np.log((1.0 + c["opaque_bounces"]) / (1.0 + REF_OPAQUE))
    log_all = p["lights"] * c["lights"] + p["latlong"] * c["latlong"]
    speed = math.exp(float(np.clip(p["speed"], -30, 30)))
    e = np.exp
    hair, mesh = c["hair_coverage"], c["mesh_coverage"]
    share = 1.0 / (1.0 + np.exp(-np.clip(p["adapt"] + p["adapt_thr"] * c["adaptive_log_threshold"], -30, 30)))
    lo = np.minimum(c["adaptive_min_spp"], c["spp"])
    spp = np.where(c["adaptive"] > 0, lo + (c["spp"] - lo) * share, c["spp"])
    per_sample = e(np.clip(log_all, -30, 30)) * (
        e(p["smp_bg"]) * np.maximum(0.0, 1.0 - hair - mesh)
        + e(p["smp_mesh"] + np.clip(log_mesh, -30, 30)) * mesh
        + e(p["smp_hair"] + np.clip(log_hair, -30, 30)) * hair)
    parts = {
        "fixed": np.full_like(c["pixels"], e(p["fixed"])),
        "cold": c["cold"] * e(p["cold"]),
        "build": c["segments"] * (1.0 - c["cached"]) * e(p["seg"] + p["dots_build"] * c["dots"]),
        "pixels": c["pixels"] * (e(p["px"]) + c["aovs"] * (e(p["aov"]) + e(p["aov_hair"]) * hair
                                                          * seg_rel ** p["b_seg"])),
        "denoise": c["pixels"] * c["denoise"] * e(p["dn"]),
        "samples": c["pixels"] * spp * per_sample,
    }
    return {k: v * speed for k, v in parts.items()}


def _total(theta: np.ndarray, c: Mapping[str, np.ndarray]) -> np.ndarray:
    return sum(_parts(theta, c).values())


@dataclass(frozen=True)
class Prediction:
    total_ms: float
    parts: Mapping[str, float]                # fixed, cold, build, pixels, denoise, samples (ms)
    features: Mapping[str, Any]
    segments_known: bool

    def to_json(self) -> dict[str, Any]:
        return {"total_ms": self.total_ms, "parts_ms": dict(self.parts),
                "segments": self.features["segments"], "segments_known": self.segments_known}


@dataclass
class CostModel:
    device_class: str | None
    theta: np.ndarray
    jobs: int = 0                             # job samples fitted
    trade_rows: int = 0                       # trade samples fitted
    cold: bool = False                        # predictions include a process start (one-shot workers)
    auto_mode: str = "lss_emulated"           # what geometry.mode auto became on this device's jobs
    sources: dict[str, float] = field(default_factory=dict)
    newest: str | None = None                 # the newest job sample's id
    fit_error: Mapping[str, float] = field(default_factory=dict)   # in-sample median / p90 |pred/actual - 1|

    @property
    def params(self) -> dict[str, float]:
        return {n: float(self.theta[i]) for i, n in enumerate(NAMES)}

    def predict(self, document: Mapping[str, Any] | Job, *, segments: float | None = None,
                cold: bool | None = None) -> Prediction:
        """The time of ``document`` on this device class (ms): hairpt's total plus the denoiser."""
        job = _job(document)
        est = estimate_segments(job, self.sources) if segments is None else SegmentEstimate(float(segments), True)
        mode = job.geometry.mode if job.geometry.mode != "auto" else self.auto_mode
        f = features(job, est.segments, mode, cold=self.cold if cold is None else cold,
                     full=est.full if segments is None else None)
        parts = {k: float(v[0]) for k, v in _parts(self.theta, _columns([f])).items()}
        return Prediction(sum(parts.values()), parts, f, est.known)

    def predict_features(self, fs: Sequence[Mapping[str, Any]]) -> np.ndarray:
        return _total(self.theta, _columns(fs))

    def explain(self) -> dict[str, Any]:
        """The coefficients in their own units (ms, microseconds per segment, per pixel, per pixel-sample;
        exponents, factors), for a page or a report."""
        p = self.params
        e = math.exp
        k = e(p["speed"])
        return {
            "fixed_ms": k * e(p["fixed"]), "cold_start_ms": k * e(p["cold"]),
            "build_us_per_segment": 1e3 * k * e(p["seg"]), "dots_build_factor": e(p["dots_build"]),
            "pixel_us": 1e3 * k * e(p["px"]), "aov_pixel_us": 1e3 * k * e(p["aov"]),
            "aov_hair_pixel_us": 1e3 * k * e(p["aov_hair"]), "denoise_us_per_pixel": 1e3 * k * e(p["dn"]),
            "sample_us_environment": 1e3 * k * e(p["smp_bg"]), "sample_us_mesh": 1e3 * k * e(p["smp_mesh"]),
            "sample_us_hair": 1e3 * k * e(p["smp_hair"]), "bounce_exponent": p["b_bounce"],
            "speed_factor": k,
            "roulette_keep": 1.0 / (1.0 + e(-p["keep"])), "opaque_exponent": p["b_opaque"],
            "segment_exponent": p["b_seg"], "lod_exponent": p["b_lod"], "dots_trace_factor": e(p["dots"]),
            "far_field_factor": e(p["far_field"]), "light_factor": e(p["lights"]),
            "latlong_factor": e(p["latlong"]),
            "adaptive_share_at_0.01": 1.0 / (1.0 + e(-p["adapt"])), "adaptive_threshold_exponent": p["adapt_thr"],
        }

    def to_json(self) -> dict[str, Any]:
        return {"device_class": self.device_class, "jobs": self.jobs, "trade_rows": self.trade_rows,
                "cold": self.cold, "auto_mode": self.auto_mode, "newest_job": self.newest,
                "params": self.params, "coefficients": self.explain(), "fit_error": dict(self.fit_error)}


def quantile(values: Iterable[float], q: float) -> float:
    v = sorted(values)
    if not v:
        return float("nan")
    return float(np.quantile(np.asarray(v, float), q))


def fit(samples: Sequence[Sample], device_class: str | None = None, *, newest_first: bool = False,
        x0: np.ndarray | None = None, cold_default: bool = False) -> CostModel:
    """The model fitted to ``samples`` (oldest first unless ``newest_first``; at most MAX_SAMPLES of the
    newest jobs are used), with :func:`priors_for` the device class, starting from ``x0`` (default: the
    priors). Works with no samples at all (the priors). Its predictions include a process start when most of
    the device's last 10 jobs had one; with no job, when ``cold_default`` (default False: the service's
    workers keep a warm renderer unless HAIRLOOK_WARM_RENDERER is false)."""
    from scipy.optimize import least_squares

    samples = [s for s in samples if s is not None and s.actual_ms > 0]
    if newest_first:
        samples = samples[::-1]
    jobs = [s for s in samples if s.kind == "job"][-MAX_SAMPLES:]
    trade = [s for s in samples if s.kind != "job"]
    use = trade + jobs
    mu, sd = priors_for(device_class)
    cold = (sum(s.features["cold"] for s in jobs[-10:]) * 2 > len(jobs[-10:])) if jobs else bool(cold_default)
    modes = [s.features["mode"] for s in jobs if s.requested_mode == "auto"]
    auto_mode = max(set(modes), key=modes.count) if modes else "lss_emulated"
    sources: dict[str, float] = {}
    for s in jobs:
        sources.update(s.sources)
    model = CostModel(device_class, mu.copy(), len(jobs), len(trade), cold, auto_mode, sources,
                      next((s.ident for s in reversed(jobs) if s.ident), None))
    if not use:
        return model
    c = _columns([s.features for s in use])
    y = np.log(np.array([s.actual_ms for s in use]))
    # recency: the newest job weighs 1, one HALF_LIFE older 1/2; trade rows weigh as the newest job
    age = np.array([0.0] * len(trade) + [float(len(jobs) - 1 - i) for i in range(len(jobs))])
    w = np.sqrt(0.5 ** (age / HALF_LIFE))

    def residuals(theta):
        pred = np.log(np.maximum(_total(theta, c), 1e-9))
        return np.concatenate([w * (pred - y) / NOISE, (theta - mu) / sd])

    # soft-L1 on the data residuals only would need a custom loss; the prior rows are small, so one loss
    # for all is close enough and keeps scipy's solver
    start = mu.copy() if x0 is None else np.asarray(x0, float).copy()
    res = least_squares(residuals, start, loss="soft_l1", f_scale=1.0, method="trf", max_nfev=2000,
                        x_scale=np.maximum(sd, 0.1))
    model.theta = res.x
    pred = _total(res.x, c)
    errs = np.abs(pred / np.exp(y) - 1.0)
    model.fit_error = {"median": float(np.median(errs)), "p90": float(np.quantile(errs, 0.9))}
    return model


def leave_one_out(samples: Sequence[Sample], last: int, device_class: str | None = None,
                  x0: np.ndarray | None = None, window: int = 200) -> list[tuple[Sample, float]]:
    """(sample, its time predicted by a model fitted without it, as at submission: estimated segments) for
    the ``last`` job samples (``samples`` oldest first): the held-out error a dashboard shows. Each refit
    uses the trade rows and the newest ``window`` jobs; ``x0``: a starting point for each refit (the model
    fitted on all of them converges in a few steps from there)."""
    jobs = [s for s in samples if s.kind == "job"][-window:]
    samples = [s for s in samples if s.kind != "job"] + jobs
    idx = [i for i, s in enumerate(samples) if s.kind == "job"][-last:]
    out = []
    for i in idx:
        m = fit(samples[:i] + samples[i + 1:], device_class, x0=x0)
        f = dict(samples[i].submit_features or samples[i].features)
        f["cold"] = float(m.cold)
        out.append((samples[i], float(m.predict_features([f])[0])))
    return out


__all__ = ["CostModel", "PRIORS", "Param", "Prediction", "Sample", "SegmentEstimate", "actual_ms",
           "estimate_segments", "features", "fit", "leave_one_out", "priors_for", "quantile", "was_cold"]
