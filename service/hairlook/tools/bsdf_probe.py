"""Hair BSDF probe: run the shipped GLSL hair BSDF (shaders/bsdf_hair.glsl) through ``hairpt probe-bsdf``.

The probe evaluates ``hair_eval`` / ``hair_pdf`` for given directions (mode 0) or runs ``hair_sample`` (mode 1) on
arrays of queries, in the BSDF's local frame (x = fibre tangent; sin theta = w.x, phi = atan2(w.z, w.y)).

* :func:`material_gpu` turns a job-schema material (dict or :class:`hairlook.schema.job.HairMaterial`) into the 112-byte
  ``HairMaterialGpu`` record, through the same conversion :mod:`hairlook.prepare.materials` gives for renders;
* :class:`BsdfProbe` builds query arrays, runs hairpt and returns numpy arrays;
* :func:`furnace_table` estimates the white-furnace integral of f |cos theta_i| over the sphere at sigma_a = 0
  with uniform (stratified) sphere sampling and with the BSDF's own importance sampling.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hairlook.prepare.materials import material_record
from hairlook.renderer import RenderFailed, find_hairpt, run_hairpt
from hairlook.renderer.layouts import constant, struct_dtype
from hairlook.renderer.locate import not_found_message
from hairlook.schema.job import HairMaterial

MODE_EVAL, MODE_SAMPLE = 0, 1
FURNACE_BETAS = (0.1, 0.3, 0.5, 0.7, 0.9)


# The raw records (HairMaterialGpu, BsdfProbeIn, BsdfProbeOut) and the model constants come from host_device.h
# through ``hairpt layouts --json`` (hairlook.renderer.layouts), loaded on first use: MATERIAL_DTYPE,
# QUERY_DTYPE, RESULT_DTYPE, MODELS and HAIR_FLAG_VARY_MELANIN are module attributes built then.
def material_dtype() -> np.dtype:
    return struct_dtype("HairMaterialGpu")


def query_dtype() -> np.dtype:
    return struct_dtype("BsdfProbeIn")


def result_dtype() -> np.dtype:
    return struct_dtype("BsdfProbeOut")


def models() -> dict[str, int]:
    """HairMaterialGpu.model.x of each schema model name (HAIR_MODEL_*)."""
    return {"chiang": constant("HAIR_MODEL_CHIANG"), "far_field": constant("HAIR_MODEL_FAR_FIELD")}


_LAZY = {"MATERIAL_DTYPE": material_dtype, "QUERY_DTYPE": query_dtype, "RESULT_DTYPE": result_dtype,
         "MODELS": models, "HAIR_FLAG_VARY_MELANIN": lambda: constant("HAIR_FLAG_VARY_MELANIN")}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return _LAZY[name]()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class ProbeError(RuntimeError):
    """hairpt is missing or the probe run failed."""


# ------------------------------------------------------------------------------------------------ materials
def _model_index(model: str | int) -> int:
    if isinstance(model, str):
        known = models()
        if model not in known:
            raise ValueError(f"unknown hair model {model!r} (expected one of {sorted(known)})")
        return known[model]
    return int(model)


def material_gpu_raw(sigma_a=(0.0, 0.0, 0.0), beta_m: float = 0.3, beta_n: float = 0.3, alpha_rad: float = 0.0,
                     eta: float = 1.55, lobe_mult=(1.0, 1.0, 1.0), model: str | int = "chiang", *,
                     coat: float = 0.0, vary_melanin: bool = False, melanin=(0.0, 0.0, 0.0),
                     tint_sigma_a=(0.0, 0.0, 0.0), melanin_randomize: float = 0.0,
                     roughness_randomize: float = 0.0) -> np.ndarray:
    """HairMaterialGpu record (structured array of shape ()) from already converted parameters.

    ``melanin`` = (root concentration, tip concentration, redness) is read only with ``vary_melanin``."""
    m = np.zeros((), material_dtype())
    sa = np.broadcast_to(np.asarray(sigma_a, np.float64), (3,))
    m["sigma_a"][:3] = sa
    m["rough"] = (beta_m, beta_n, alpha_rad, eta)
    m["lobe_mult"][:3] = np.broadcast_to(np.asarray(lobe_mult, np.float64), (3,))
    m["model"][0] = _model_index(model)
    m["model"][1] = constant("HAIR_FLAG_VARY_MELANIN") if vary_melanin else 0
    m["melanin"][:3] = melanin
    m["tint_sigma_a"][:3] = tint_sigma_a
    m["lookdev"][:3] = (coat, melanin_randomize, roughness_randomize)
    return m


def material_record_from(material: Mapping[str, Any] | HairMaterial) -> dict[str, Any]:
    """The prepared-scene material record (hairlook.prepare.materials.material_record) of a job-schema material."""
    mat = material if isinstance(material, HairMaterial) else HairMaterial.model_validate(dict(material))
    return material_record(mat)


def material_gpu(material: Mapping[str, Any] | HairMaterial) -> np.ndarray:
    """HairMaterialGpu record of a job-schema material (melanin / absorption / color, roughnesses, tilt, ...)."""
    r = material_record_from(material)
    return material_gpu_raw(r["sigma_a"], r["beta_m"], r["beta_n"], r["alpha_rad"], r["eta"], r["lobe_mult"],
                            r["model"], coat=r["coat"], vary_melanin=r["vary_melanin"], melanin=r["melanin"],
                            tint_sigma_a=r["tint_sigma_a"], melanin_randomize=r["melanin_randomize"],
                            roughness_randomize=r["roughness_randomize"])


def as_material_records(material) -> np.ndarray:
    """1-D MATERIAL_DTYPE array from a job-schema material, one record, an array of records or a list of them."""
    if isinstance(material, np.ndarray) and material.dtype == material_dtype():
        return np.ascontiguousarray(material).reshape(-1)
    if isinstance(material, list | tuple):
        return np.concatenate([as_material_records(m) for m in material])
    return material_gpu(material).reshape(-1)


# ------------------------------------------------------------------------------------------------ geometry
def uniform_sphere(u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """Uniform directions on the unit sphere from two uniforms: x = 1 - 2 u1 (the fibre axis), phi = 2 pi u2."""
    x = 1.0 - 2.0 * np.asarray(u1, np.float64)
    r = np.sqrt(np.maximum(0.0, 1.0 - x * x))
    phi = 2.0 * np.pi * np.asarray(u2, np.float64)
    return np.stack([x, r * np.cos(phi), r * np.sin(phi)], axis=-1)


def direction(sin_theta, phi) -> np.ndarray:
    """Local-frame direction from sin(theta) (= x) and the azimuth phi (atan2(z, y))."""
    s = np.asarray(sin_theta, np.float64)
    c = np.sqrt(np.maximum(0.0, 1.0 - s * s))
    phi = np.asarray(phi, np.float64)
    return np.stack(np.broadcast_arrays(s, c * np.cos(phi), c * np.sin(phi)), axis=-1)


def cos_theta(w: np.ndarray) -> np.ndarray:
    """|cos theta| of local-frame directions, as the shader computes it: sqrt(1 - x^2)."""
    x = np.asarray(w, np.float64)[..., 0]
    return np.sqrt(np.maximum(0.0, 1.0 - x * x))


# ------------------------------------------------------------------------------------------------ probe
@dataclass
class EvalResult:
    f: np.ndarray        # [N,3] f(wo, wi) (no cosine)
    pdf: np.ndarray      # [N] hair_pdf(wo, wi)
    fcos: np.ndarray     # [N,3] f |cos theta_i|
    albedo: np.ndarray   # [N,4] hair_albedo_approx rgb, specular albedo


@dataclass
class SampleResult:
    wi: np.ndarray       # [N,3] sampled direction
    valid: np.ndarray    # [N] bool, hair_sample returned true
    weight: np.ndarray   # [N,3] f |cos| / pdf as hair_sample returned it (0 where invalid)
    pdf: np.ndarray      # [N] pdf hair_sample returned
    pdf_eval: np.ndarray  # [N] hair_pdf(wo, wi) re-evaluated at the sampled wi
    f: np.ndarray        # [N,3] hair_eval(wo, wi) at the sampled wi


class BsdfProbe:
    """Runs ``hairpt probe-bsdf`` on query arrays. One hairpt process per call (so batch queries)."""

    def __init__(self, hairpt: str | None = None, device: int | None = None, workdir: str | Path | None = None):
        self.hairpt = hairpt or find_hairpt()
        if not self.hairpt:
            raise ProbeError(not_found_message())
        self.device = device
        self.workdir = Path(workdir) if workdir is not None else None
        self.calls = 0
        self.queries_run = 0

    # -- raw ------------------------------------------------------------------------------------------
    def run(self, queries: np.ndarray, material) -> np.ndarray:
        """Run raw QUERY_DTYPE records; returns RESULT_DTYPE records.

        ``material``: a job-schema material (dict / HairMaterial), one MATERIAL_DTYPE record, or an array of
        records (query i then uses record ``queries["mode"][i, 1]``)."""
        q = np.ascontiguousarray(queries, query_dtype()).reshape(-1)
        mats = as_material_records(material)
        if q.shape[0] == 0:
            return np.zeros(0, result_dtype())
        if int(q["mode"][:, 1].max()) >= mats.shape[0]:
            raise ValueError("a query names a material record past the end of the material array")
        with tempfile.TemporaryDirectory(prefix="hairlook-bsdf-", dir=self.workdir) as tmp:
            qp, mp, rp = Path(tmp, "queries.bin"), Path(tmp, "material.bin"), Path(tmp, "results.bin")
            q.tofile(qp)
            mats.tofile(mp)
            try:
                run_hairpt(["probe-bsdf", str(qp), str(mp), str(rp)], exe=self.hairpt, device=self.device)
            except RenderFailed as e:
                raise ProbeError(f"hairpt probe-bsdf failed ({e.kind}): {e}") from e
            out = np.fromfile(rp, result_dtype())
        if out.shape[0] != q.shape[0]:
            raise ProbeError(f"probe returned {out.shape[0]} results for {q.shape[0]} queries")
        self.calls += 1
        self.queries_run += q.shape[0]
        return out

    @staticmethod
    def eval_queries(wo, wi, h, material_index: int = 0) -> np.ndarray:
        wo, wi, h = np.broadcast_arrays(np.asarray(wo, np.float64), np.asarray(wi, np.float64),
                                        np.asarray(h, np.float64)[..., None])
        n = int(np.prod(wo.shape[:-1]))
        q = np.zeros(n, query_dtype())
        q["wo_h"][:, :3] = wo.reshape(n, 3)
        q["wo_h"][:, 3] = h[..., 0].reshape(n)
        q["wi"][:, :3] = wi.reshape(n, 3)
        q["mode"][:, 0] = MODE_EVAL
        q["mode"][:, 1] = material_index
        return q

    @staticmethod
    def sample_queries(wo, h, u, material_index: int = 0) -> np.ndarray:
        wo, u = np.asarray(wo, np.float64), np.asarray(u, np.float64)
        h = np.asarray(h, np.float64)
        n = u.reshape(-1, 4).shape[0]
        q = np.zeros(n, query_dtype())
        q["wo_h"][:, :3] = np.broadcast_to(wo, (n, 3))
        q["wo_h"][:, 3] = np.broadcast_to(h, (n,))
        q["u"] = u.reshape(n, 4)
        q["mode"][:, 0] = MODE_SAMPLE
        q["mode"][:, 1] = material_index
        return q

    # -- decoded ---------------------------------------------------------------------------------------
    @staticmethod
    def decode_eval(r: np.ndarray) -> EvalResult:
        f = r["f_pdf"][:, :3].astype(np.float64)
        wi = r["wi_valid"][:, :3].astype(np.float64)
        return EvalResult(f=f, pdf=r["f_pdf"][:, 3].astype(np.float64), fcos=f * cos_theta(wi)[:, None],
                          albedo=r["albedo"].astype(np.float64))

    @staticmethod
    def decode_sample(r: np.ndarray) -> SampleResult:
        valid = r["wi_valid"][:, 3] > 0.5
        return SampleResult(wi=r["wi_valid"][:, :3].astype(np.float64), valid=valid,
                            weight=np.where(valid[:, None], r["weight_pdf"][:, :3], 0.0).astype(np.float64),
                            pdf=r["f_pdf"][:, 3].astype(np.float64), pdf_eval=r["weight_pdf"][:, 3].astype(np.float64),
                            f=r["f_pdf"][:, :3].astype(np.float64))

    def eval(self, material, wo, wi, h) -> EvalResult:
        """f, pdf and f |cos theta_i| for broadcastable wo [...,3], wi [...,3], h [...] (flattened)."""
        return self.decode_eval(self.run(self.eval_queries(wo, wi, h), material))

    def sample(self, material, wo, h, u) -> SampleResult:
        """hair_sample for wo [3] or [N,3], h scalar or [N], u [N,4]."""
        return self.decode_sample(self.run(self.sample_queries(wo, h, u), material))


# ------------------------------------------------------------------------------------------------ estimators
def random_wo_h(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n uniformly random outgoing directions and offsets h uniform in [-1, 1]."""
    u = rng.random((n, 2))
    return uniform_sphere(u[:, 0], u[:, 1]), rng.uniform(-1.0, 1.0, n)


def stratified_sphere(rng: np.random.Generator, nx: int, nphi: int) -> np.ndarray:
    """nx * nphi jittered uniform-sphere directions: one per cell of an equal-area (x, phi) grid; pdf 1/(4 pi)."""
    i = (np.arange(nx)[:, None] + rng.random((nx, nphi))) / nx
    j = (np.arange(nphi)[None, :] + rng.random((nx, nphi))) / nphi
    return uniform_sphere(i.reshape(-1), j.reshape(-1))


def uniform_queries(rng: np.random.Generator, n_wo: int, nx: int, nphi: int):
    """Eval queries for a stratified uniform-sphere estimate: per random (wo, h), nx * nphi jittered wi."""
    wo, h = random_wo_h(rng, n_wo)
    per = nx * nphi
    wi = np.concatenate([stratified_sphere(rng, nx, nphi) for _ in range(n_wo)])
    q = BsdfProbe.eval_queries(np.repeat(wo, per, axis=0), wi, np.repeat(h, per))
    return q, wo, h, wi


def sample_queries_random(rng: np.random.Generator, n_wo: int, per_wo: int):
    """Sample queries: per random (wo, h), per_wo sets of four uniforms."""
    wo, h = random_wo_h(rng, n_wo)
    u = rng.random((n_wo * per_wo, 4))
    return BsdfProbe.sample_queries(np.repeat(wo, per_wo, axis=0), np.repeat(h, per_wo), u), wo, h


@dataclass
class FurnaceSettings:
    n_wo_uniform: int = 4        # random (wo, h) pairs of the uniform estimate
    nx: int = 128                # strata in x = sin(theta) per pair
    nphi: int = 256              # strata in phi per pair
    n_wo_sampled: int = 64       # random (wo, h) pairs of the importance-sampled estimate
    per_wo_sampled: int = 256    # samples per pair


def furnace_table(model: str = "chiang", probe: BsdfProbe | None = None, samples: int | None = None,
                  tilts_deg=(0.0, 2.0), betas=FURNACE_BETAS, eta: float = 1.55, seed: int = 1,
                  settings: FurnaceSettings | None = None) -> dict[str, Any]:
    """White furnace at sigma_a = 0: estimates of the integral of f |cos theta_i| over the sphere (should be 1).

    For each (beta_m, beta_n, tilt): ``uniform`` uses stratified uniform-sphere wi (pdf 1/(4 pi)) at random
    (wo, h); ``sampled`` averages hair_sample's weight f |cos| / pdf (invalid samples count as 0). ``samples``
    sets the number of wi per estimate of each row (split over the pairs). All rows go through one probe run.
    Deterministic: the sequences come from numpy PCG64 seeded with ``seed`` and the row index."""
    probe = probe or BsdfProbe()
    s = settings or FurnaceSettings()
    if samples is not None:      # same number of directions for both estimates, strata twice as fine in phi
        side = max(4, int(math.sqrt(samples / (2 * s.n_wo_uniform))))
        s = FurnaceSettings(s.n_wo_uniform, side, 2 * side, s.n_wo_sampled, max(1, samples // s.n_wo_sampled))
    rows = [(bm, bn, t) for t in tilts_deg for bm in betas for bn in betas]
    mats, qs, spans = [], [], []
    for k, (bm, bn, t) in enumerate(rows):
        rng = np.random.Generator(np.random.PCG64([seed, k]))
        mats.append(material_gpu_raw((0.0, 0.0, 0.0), bm, bn, math.radians(t), eta, (1, 1, 1), model))
        uq = uniform_queries(rng, s.n_wo_uniform, s.nx, s.nphi)[0]
        sq = sample_queries_random(rng, s.n_wo_sampled, s.per_wo_sampled)[0]
        uq["mode"][:, 1] = k
        sq["mode"][:, 1] = k
        qs += [uq, sq]
        spans.append((uq.shape[0], sq.shape[0]))
    res = probe.run(np.concatenate(qs), mats)      # every row in one probe run (material record k per row)
    out_rows = []
    pos = 0
    for (bm, bn, t), (nu, ns) in zip(rows, spans, strict=True):
        ru, rs = res[pos:pos + nu], res[pos + nu:pos + nu + ns]
        pos += nu + ns
        e = probe.decode_eval(ru)
        uniform = float(np.mean(e.fcos.mean(axis=1)) * 4.0 * np.pi)
        w = probe.decode_sample(rs).weight.mean(axis=1)
        out_rows.append({"beta_m": bm, "beta_n": bn, "tilt_deg": t, "uniform": uniform,
                         "sampled": float(np.mean(w)), "weight_min": float(np.min(w)),
                         "weight_max": float(np.max(w))})
    return {"model": model, "rows": out_rows}


def format_furnace_table(table: dict[str, Any]) -> str:
    lines = [f"white furnace (sigma_a = 0), model {table['model']}",
             f"{'beta_m':>6} {'beta_n':>6} {'tilt':>5} {'uniform':>9} {'sampled':>9} {'w_min':>9} {'w_max':>9}"]
    for r in table["rows"]:
        lines.append(f"{r['beta_m']:6.2f} {r['beta_n']:6.2f} {r['tilt_deg']:5.1f} {r['uniform']:9.5f} "
                     f"{r['sampled']:9.5f} {r['weight_min']:9.5f} {r['weight_max']:9.5f}")
    return "\n".join(lines)
