"""Python mirror of the per-strand lookdev parameters of ``shaders/hair_material.glsl`` (``hair_params_at``).

Used by tests (the probe runs the GLSL; this predicts it) and by tools that want to know a strand's melanin or
roughness without rendering. Vectorised over strands with numpy uint32 arithmetic (wraps like GLSL ``uint``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hairlook.prepare.materials import EUMELANIN_SIGMA_A, PHEOMELANIN_SIGMA_A

CHANNEL_MELANIN = 0
CHANNEL_ROUGHNESS = 1


def _u32(x) -> np.ndarray:
    return np.asarray(x, np.uint64).astype(np.uint32)


def pcg_hash(v) -> np.ndarray:
    """sampling.glsl pcg_hash on uint32 arrays."""
    with np.errstate(over="ignore"):
        v = _u32(v)
        state = v * np.uint32(747796405) + np.uint32(2891336453)
        word = ((state >> ((state >> np.uint32(28)) + np.uint32(4))) ^ state) * np.uint32(277803737)
        return (word >> np.uint32(22)) ^ word


def strand_random(strand, groom: int, channel: int) -> np.ndarray:
    """hair_strand_random(strand, groom, channel): uniform in [0, 1) (float64 of the same 24-bit value)."""
    with np.errstate(over="ignore"):
        h = pcg_hash(np.uint32(groom) * np.uint32(0x9E3779B9) + np.uint32(0x632BE5AB))
        h = pcg_hash(h ^ _u32(strand))
        h = pcg_hash(h ^ (np.uint32(channel) * np.uint32(0x85EBCA6B) + np.uint32(0x27D4EB2F)))
    return (h >> np.uint32(8)).astype(np.float64) / 16777216.0


def sigma_a_from_melanin_scaled(c, redness: float, scale) -> np.ndarray:
    """[..., 3] absorption of concentration c (array) with the pigment amount scaled by ``scale``."""
    m = -np.log(np.maximum(1.0 - np.asarray(c, np.float64), 1e-4)) * np.asarray(scale, np.float64)
    eu, pheo = m * (1.0 - redness), m * redness
    return eu[..., None] * np.asarray(EUMELANIN_SIGMA_A) + pheo[..., None] * np.asarray(PHEOMELANIN_SIGMA_A)


@dataclass
class StrandParams:
    sigma_a: np.ndarray   # [N, 3]
    beta_m: np.ndarray    # [N]
    beta_n: np.ndarray    # [N]


def strand_params(record: dict, strand, groom: int = 0, v=0.0) -> StrandParams:
    """Per-strand parameters for a prepared material record (hairlook.prepare.materials.material_record) at strand
    parameter v, as hair_params_at computes them."""
    strand = np.atleast_1d(np.asarray(strand))
    n = strand.shape[0]
    v = np.broadcast_to(np.clip(np.asarray(v, np.float64), 0.0, 1.0), (n,))
    sigma = np.broadcast_to(np.asarray(record["sigma_a"], np.float64), (n, 3)).copy()
    if record.get("vary_melanin"):
        root, tip, red = record["melanin"]
        c = root + (tip - root) * v
        scale = np.maximum(1.0 + record["melanin_randomize"] * (2.0 * strand_random(strand, groom,
                                                                                     CHANNEL_MELANIN) - 1.0), 0.0)
        sigma = sigma_a_from_melanin_scaled(c, red, scale) + np.asarray(record["tint_sigma_a"], np.float64)
    bm = np.full(n, float(record["beta_m"]))
    bn = np.full(n, float(record["beta_n"]))
    r = float(record.get("roughness_randomize", 0.0))
    if r > 0.0:
        f = 1.0 + r * (2.0 * strand_random(strand, groom, CHANNEL_ROUGHNESS) - 1.0)
        bm = np.clip(bm * f, 0.01, 1.0)
        bn = np.clip(bn * f, 0.01, 1.0)
    return StrandParams(sigma, bm, bn)
