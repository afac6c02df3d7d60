"""The quality knobs of a job: what ``hairlook trade`` sweeps and a time budget sets (hairlook.quality.budget).

* ``mode`` (geometry.mode: dots / lss_emulated / lss), ``bsdf`` (every groom's material.model: far_field /
  chiang), ``bounces`` (render.max_bounces), ``roulette`` (render.roulette_start: Russian roulette from that
  bounce, None = off), ``spp``, ``strand_fraction`` and ``segment_budget`` (LOD), ``smooth_tangents``,
  ``denoise`` (render.denoise) and ``adaptive`` (render.adaptive's noise threshold, None = off);
* :func:`knobs_of` reads them from a job, :func:`apply_knobs` sets them on a copy of a job document;
* :func:`standard_job` is the trade's standard scene, the scene a posted trade table was measured on when its
  meta says "standard scene".
"""

from __future__ import annotations

import copy

from hairlook.schema.job import validate_job

KNOBS = ("mode", "bsdf", "bounces", "roulette", "spp", "strand_fraction", "segment_budget", "smooth_tangents",
         "denoise", "adaptive")
# adaptive: render.adaptive's noise threshold (None: off), with min_spp ADAPTIVE_MIN_SPP (at most spp) and spp the cap
ADAPTIVE_MIN_SPP = 16


def standard_job(quick: bool = False) -> dict:
    """The standard trade scene: a wavy groom on a head sphere under a key light and a uniform sky. The quick
    variant (CI) is 500 strands x 10 segments at 48 x 48; the full one 2000 x 16 at 128 x 128."""
    strands, segs, size = (500, 10, 48) if quick else (2000, 16, 128)
    return {
        "scene": {
            "grooms": [{"source": f"builtin:wavy?strands={strands}&segments={segs}&seed=7",
                        "material": {"model": "chiang", "melanin": 0.35, "longitudinal_roughness": 0.3,
                                     "azimuthal_roughness": 0.3}}],
            "meshes": [{"source": "builtin:sphere", "radius": 1.0, "albedo": [0.18, 0.18, 0.18]}],
            "camera": {"position": [0.0, -4.0, 0.8], "look_at": [0.0, 0.0, 0.45], "up": [0.0, 0.0, 1.0],
                       "focal_length_mm": 50.0, "sensor_width_mm": 36.0},
            "lights": [{"type": "directional", "direction_to_light": [1.0, -1.0, 2.0], "irradiance": 3.0}],
            "environment": {"type": "uniform", "radiance": [0.5, 0.5, 0.5]},
        },
        "geometry": {"mode": "lss_emulated", "smooth_tangents": True},
        "lod": {"strand_fraction": 1.0, "segment_budget": None},
        "render": {"width": size, "height": size, "spp": 16, "max_bounces": 6, "max_opaque_bounces": 2,
                   "seed": 1},
    }


def knobs_of(job: dict) -> dict:
    """The job's own knob values (the sweep's baseline)."""
    j = validate_job(job)
    return {"mode": j.geometry.mode, "bsdf": j.scene.grooms[0].material.model if j.scene.grooms else "chiang",
            "bounces": j.render.max_bounces, "roulette": j.render.roulette_start, "spp": j.render.spp,
            "strand_fraction": j.lod.strand_fraction,
            "segment_budget": j.lod.segment_budget, "smooth_tangents": j.geometry.smooth_tangents,
            "denoise": j.render.denoise,
            "adaptive": j.render.adaptive.noise_threshold if j.render.adaptive else None}


def apply_knobs(job: dict, knobs: dict, seed: int | None = None) -> dict:
    """A copy of the job with the knob values set (bsdf on every groom; LOD knobs on the job's lod and every
    groom's lod override removed so the job-level value applies)."""
    j = copy.deepcopy(job)
    if "mode" in knobs:
        j.setdefault("geometry", {})["mode"] = knobs["mode"]
    if "smooth_tangents" in knobs:
        j.setdefault("geometry", {})["smooth_tangents"] = bool(knobs["smooth_tangents"])
    if "bsdf" in knobs:
        for g in j.get("scene", {}).get("grooms", []):
            g.setdefault("material", {})["model"] = knobs["bsdf"]
    r = j.setdefault("render", {})
    if "bounces" in knobs:
        r["max_bounces"] = int(knobs["bounces"])
    if "roulette" in knobs:  # render.roulette_start; None = off
        r["roulette_start"] = None if knobs["roulette"] is None else int(knobs["roulette"])
    if "spp" in knobs:
        r["spp"] = int(knobs["spp"])
    if "denoise" in knobs:
        r["denoise"] = bool(knobs["denoise"])
    if "adaptive" in knobs:
        t = knobs["adaptive"]
        r["adaptive"] = None if t is None else {"noise_threshold": float(t),
                                                 "min_spp": max(2, min(ADAPTIVE_MIN_SPP, int(r.get("spp", 16))))}
    if seed is not None:
        r["seed"] = int(seed)
    lod = j.setdefault("lod", {})
    for k in ("strand_fraction", "segment_budget"):
        if k in knobs:
            lod[k] = knobs[k]
    if "strand_fraction" in knobs:  # a groom's own strand_fraction would override the knob
        for g in j.get("scene", {}).get("grooms", []):
            if isinstance(g.get("lod"), dict):
                g["lod"].pop("strand_fraction", None)
    return j


__all__ = ["ADAPTIVE_MIN_SPP", "KNOBS", "apply_knobs", "knobs_of", "standard_job"]
