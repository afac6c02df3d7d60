"""Image error against a reference and the speed-accuracy front: what ``hairlook trade`` and ``hairlook bench
peer`` measure, and what a trade table's Pareto flags are (hairlook.quality.budget).

* ``rel_mse``: mean over pixels and RGB of (x - ref)^2 / (ref^2 + REL_EPS);
* ``flip_error``: mean HDR-FLIP (the flip-evaluator package; NaN without it);
* ``bias_noise``: (bias2, noise) in rel_mse units from K >= 2 renders with different seeds: noise = the
  per-pixel sample variance across seeds in the same weighting, bias2 = max(0, rel_mse(mean) - noise / K);
* ``pareto_flags``: the frontier of (time, error), lower is better in both.
"""

from __future__ import annotations

import math

import numpy as np

REL_EPS = 1e-2  # rel_mse denominator offset: (x - ref)^2 / (ref^2 + REL_EPS)


def rel_mse(x: np.ndarray, ref: np.ndarray) -> float:
    return float(np.mean((x - ref) ** 2 / (ref * ref + REL_EPS)))


def flip_error(x: np.ndarray, ref: np.ndarray) -> float:
    """Mean HDR-FLIP (flip-evaluator); NaN when the package is missing."""
    try:
        import flip_evaluator as flip
    except ImportError:
        return float("nan")
    _, mean, _ = flip.evaluate(np.ascontiguousarray(np.maximum(ref, 0), np.float32),
                               np.ascontiguousarray(np.maximum(x, 0), np.float32), "HDR",
                               applyMagma=False)
    return float(mean)


def bias_noise(images: list[np.ndarray], ref: np.ndarray) -> tuple[float | None, float | None]:
    """(bias2, noise) in rel_mse units from K >= 2 renders with different seeds; (None, None) for K = 1."""
    k = len(images)
    if k < 2:
        return None, None
    stack = np.stack(images)
    w = 1.0 / (ref * ref + REL_EPS)
    noise = float(np.mean(w * stack.var(axis=0, ddof=1)))
    bias2 = max(0.0, rel_mse(stack.mean(axis=0), ref) - noise / k)
    return bias2, noise


def pareto_flags(times: list[float], errors: list[float]) -> list[bool]:
    """True where no other point is <= in both and < in one (finite values only)."""
    n = len(times)
    flags = []
    for i in range(n):
        ti, ei = times[i], errors[i]
        if not (math.isfinite(ti) and math.isfinite(ei)):
            flags.append(False)
            continue
        dominated = any(j != i and times[j] <= ti and errors[j] <= ei and (times[j] < ti or errors[j] < ei)
                        for j in range(n) if math.isfinite(times[j]) and math.isfinite(errors[j]))
        flags.append(not dominated)
    return flags


__all__ = ["REL_EPS", "bias_noise", "flip_error", "pareto_flags", "rel_mse"]
