"""Level of detail for grooms (numpy): camera projection of bounds, the per-frame segment budget, thickness
compensation, vertex skipping and hidden-strand culling. See README "LOD".

* Strands are in a deterministic random order per asset (prepare.strand_order), so any prefix of whole
  strands is a uniform sample; every LOD decision below only chooses the prefix length.
* requested strands = ceil(strand_fraction * visible) capped by max_strands (visible = not culled as hidden);
  off-screen grooms (bounds outside the view frustum) request ceil(requested / offscreen_strand_divisor).
* segment_budget: live segments of all grooms together. Each groom's weight is its projected screen area
  (fraction of the image covered by its projected bounding box, clipped to the image) or, off screen, the area
  its bounding sphere would cover at its distance (pi rho^2 / (d^2 * image area at unit depth)) divided by the
  divisor -- so off-screen grooms get a distance-based share. The budget is split in proportion to weight;
  grooms that need less than their share get what they need and the rest is split again among the others
  (water filling). A groom keeps the longest prefix whose segments fit its grant, at least one strand.
* thickness compensation: radius_scale = visible / kept (capped by max_radius_scale). Under the usual random
  fibre model the covered fraction of a region is 1 - exp(-sum(width * length) / area); keeping a fraction f of
  the strands and scaling widths by 1/f keeps the sum and therefore the coverage.
* vertex skip (off by default): a groom whose bounding box is at least vertex_skip_distance from the camera
  keeps every other vertex of each strand (root and tip always kept); only in degenerate_mode 'rebuild'.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hairlook.assets.groom_types import Groom


@dataclass
class View:
    position: np.ndarray
    forward: np.ndarray
    right: np.ndarray      # unit
    up: np.ndarray         # unit
    half_w: float          # tan of the half horizontal field of view
    half_h: float

    @classmethod
    def from_record(cls, cam: dict) -> View:
        r, u = np.asarray(cam["right"], np.float64), np.asarray(cam["up"], np.float64)
        hw, hh = float(np.linalg.norm(r)), float(np.linalg.norm(u))
        return cls(np.asarray(cam["position"], np.float64), np.asarray(cam["forward"], np.float64), r / hw,
                   u / hh, hw, hh)


def box_corners(lo, hi) -> np.ndarray:
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    sel = np.array([[(i >> k) & 1 for k in range(3)] for i in range(8)], bool)
    return np.where(sel, hi, lo)


def in_frustum(view: View, lo, hi, near: float = 1e-6) -> bool:
    """False only when the whole box is outside one plane of the (infinite) view frustum."""
    d = box_corners(lo, hi) - view.position
    z = d @ view.forward
    x, y = d @ view.right, d @ view.up
    planes = [z - near, view.half_w * z - x, view.half_w * z + x, view.half_h * z - y, view.half_h * z + y]
    return not any(np.all(p < 0) for p in planes)


def projected_area(view: View, lo, hi, near: float = 1e-6) -> float:
    """Fraction of the image covered by the projected bounding box (clipped to the image); 1 when the box
    straddles the camera plane inside the frustum; 0 outside the frustum."""
    if not in_frustum(view, lo, hi, near):
        return 0.0
    d = box_corners(lo, hi) - view.position
    z = d @ view.forward
    if np.any(z <= near):
        return 1.0
    x = (d @ view.right) / (z * view.half_w)
    y = (d @ view.up) / (z * view.half_h)
    w = max(0.0, min(1.0, x.max()) - max(-1.0, x.min()))
    h = max(0.0, min(1.0, y.max()) - max(-1.0, y.min()))
    return float(w * h / 4.0)


def box_distance(point, lo, hi) -> float:
    p = np.asarray(point, np.float64)
    q = np.clip(p, np.asarray(lo, np.float64), np.asarray(hi, np.float64))
    return float(np.linalg.norm(p - q))


def virtual_area(view: View, lo, hi) -> float:
    """Image fraction the bounding sphere of the box would cover if it were in view at its distance."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    rho = 0.5 * float(np.linalg.norm(hi - lo))
    dist = max(float(np.linalg.norm(0.5 * (lo + hi) - view.position)), rho, 1e-30)
    return float(min(1.0, math.pi * rho * rho / (dist * dist * 4.0 * view.half_w * view.half_h)))


def split_budget(budget: int, demands: list[int], weights: list[float]) -> list[int]:
    """Water-filling split of ``budget`` segments: proportional to weight, no groom above its demand."""
    n = len(demands)
    grant = [0] * n
    active = [i for i in range(n) if demands[i] > 0]
    left = float(budget)
    while active:
        wsum = sum(weights[i] for i in active)
        share = {i: left * (weights[i] / wsum if wsum > 0 else 1.0 / len(active)) for i in active}
        sated = [i for i in active if demands[i] <= share[i]]
        if not sated:
            for i in active:
                grant[i] = int(math.floor(share[i]))
            break
        for i in sated:
            grant[i] = demands[i]
            left -= demands[i]
        active = [i for i in active if i not in sated]
    return grant


def hidden_strands(groom: Groom, spheres: list[tuple[np.ndarray, float]]) -> np.ndarray:
    """bool[S]: strands whose every point (grown by its radius) lies inside one of the balls (centre, radius)."""
    s = groom.num_strands
    hidden = np.zeros(s, bool)
    if not spheres or s == 0:
        return hidden
    off = groom.strand_offsets
    p = groom.points.astype(np.float64)
    for c, r in spheres:
        inside = (np.linalg.norm(p - np.asarray(c, np.float64), axis=1) + groom.radius) <= r
        # a strand is inside when all its points are: count per strand via reduceat
        hidden |= np.add.reduceat(inside.astype(np.int64), off[:-1]) == np.diff(off)
    return hidden


def vertex_skip_indices(strand_offsets: np.ndarray) -> np.ndarray:
    """Point indices kept by vertex skip: every other vertex of each strand plus its tip."""
    off = np.asarray(strand_offsets, np.int64)
    counts = np.diff(off)
    local = np.arange(off[-1], dtype=np.int64) - np.repeat(off[:-1], counts)
    keep = (local % 2 == 0) | (local == np.repeat(counts - 1, counts))
    return np.flatnonzero(keep)


def skipped_segment_counts(seg_counts: np.ndarray) -> np.ndarray:
    """Segments per strand after vertex skip: ceil(k / 2)."""
    return (np.asarray(seg_counts, np.int64) + 1) // 2
