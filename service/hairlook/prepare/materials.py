"""Hair material records for the renderer: melanin, colour and tint to sigma_a, and the per-groom record that
prepare writes into scene.json (the GPU's HairMaterialGpu is filled from it by hairpt)."""

from __future__ import annotations

import math
from typing import Any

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


TINT_MIN = 1e-3   # tint components are clamped to this before the colour fit (0 would be infinite absorption)


def sigma_a_from_tint(tint, beta_n: float) -> list[float]:
    """Absorption a dye of colour ``tint`` adds (Chiang's colour fit; white adds exactly 0)."""
    return sigma_a_from_color([max(float(c), TINT_MIN) for c in tint], beta_n)


def material_record(mat) -> dict[str, Any]:
    """The prepared-scene material (scene.json; renderer_cpp/src/scene.cpp reads it into HairMaterialGpu).

    ``sigma_a`` is the strand-independent absorption (melanin / absorption / color, plus the tint's). With
    ``vary_melanin`` (a melanin-based material with melanin_randomize > 0 or tip_melanin) the shader recomputes
    sigma_a per hit from ``melanin`` = [root, tip, redness] and adds ``tint_sigma_a`` (hair_material.glsl)."""
    beta_n = float(mat.azimuthal_roughness)
    tint_sa = sigma_a_from_tint(mat.tint, beta_n)
    melanin_based = mat.absorption is None and mat.color is None
    if mat.absorption is not None:
        base = [float(x) for x in mat.absorption]
    elif mat.color is not None:
        base = sigma_a_from_color(mat.color, beta_n)
    else:
        base = sigma_a_from_melanin(mat.melanin, mat.melanin_redness)
    tip = float(mat.tip_melanin) if mat.tip_melanin is not None else float(mat.melanin)
    vary = melanin_based and (mat.melanin_randomize > 0.0 or mat.tip_melanin is not None)
    return {"model": mat.model, "sigma_a": [b + t for b, t in zip(base, tint_sa, strict=True)],
            "beta_m": float(mat.longitudinal_roughness), "beta_n": beta_n,
            "alpha_rad": math.radians(mat.cuticle_tilt_deg),
            "eta": float(mat.ior), "lobe_mult": [float(mat.r_mult), float(mat.tt_mult), float(mat.trt_mult)],
            "vary_melanin": bool(vary), "melanin": [float(mat.melanin), tip, float(mat.melanin_redness)],
            "tint_sigma_a": tint_sa, "melanin_randomize": float(mat.melanin_randomize) if melanin_based else 0.0,
            "roughness_randomize": float(mat.roughness_randomize), "coat": float(mat.coat)}
