"""In-memory groom representation."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Groom:
    """Strands as a flat point list.

    points: float32[N, 3]; radius: float32[N]; strand_offsets: int64[S+1] -- strand i owns
    points[strand_offsets[i]:strand_offsets[i+1]], root first, at least 2 points each.
    """

    points: np.ndarray
    radius: np.ndarray
    strand_offsets: np.ndarray

    @property
    def num_strands(self) -> int:
        return int(self.strand_offsets.shape[0] - 1)

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def num_segments(self) -> int:
        return self.num_points - self.num_strands

    def points_per_strand(self) -> np.ndarray:
        return np.diff(self.strand_offsets)

    def transformed(self, translate=(0.0, 0.0, 0.0), scale: float = 1.0, name: str = "groom") -> Groom:
        """Scaled, then translated copy. A result float32 cannot hold raises AssetError naming ``name``."""
        from hairlook.assets.numeric import to_float32

        # float64 arithmetic: a large translation cancelling against the render origin stays exact
        with np.errstate(all="ignore"):
            pts = self.points.astype(np.float64) * float(scale) + np.asarray(translate, np.float64)
            rad = (self.radius * np.float32(scale)).astype(np.float32)
        where = f"{name} (scale {float(scale):g}, translate {[float(t) for t in translate]})"
        if not np.isfinite(rad).all():   # names the radius float32 cannot hold
            to_float32(self.radius.astype(np.float64) * float(scale), where, "transformed radius")
        return Groom(to_float32(pts, where, "transformed point"), rad, self.strand_offsets.copy())


def check_groom(groom: Groom, name: str, max_points: int | None = None) -> Groom:
    """Raise AssetError (naming the asset) unless the groom is usable: >= 1 strand, >= 2 points per strand,
    finite points, finite non-negative radii, consistent offsets, at most ``max_points`` points. Vectorised."""
    from hairlook.errors import AssetError

    off = np.asarray(groom.strand_offsets)
    if off.ndim != 1 or off.shape[0] < 2:
        raise AssetError(f"{name}: groom has zero strands")
    n = groom.points.shape[0]
    if max_points is not None and n > max_points:
        raise AssetError(f"{name}: absurd point count {n} (limit {max_points}; raise it with ?max_points=N)")
    if off[0] != 0 or off[-1] != n or groom.radius.shape[0] != n or groom.points.ndim != 2 \
            or groom.points.shape[1] != 3:
        raise AssetError(f"{name}: inconsistent groom arrays ({n} points, {groom.radius.shape[0]} radii, "
                         f"offsets ending at {int(off[-1])})")
    counts = np.diff(off)
    if np.any(counts < 2):
        bad = int(np.flatnonzero(counts < 2)[0])
        raise AssetError(f"{name}: strand {bad} has {int(counts[bad])} point(s); every strand needs at least 2")
    if not np.isfinite(groom.points).all():
        finite = np.isfinite(groom.points).all(axis=1)
        bad = int(np.flatnonzero(~finite)[0])
        raise AssetError(f"{name}: point {bad} is not finite (NaN/Inf): {groom.points[bad].tolist()}")
    r = groom.radius
    okr = np.isfinite(r) & (r >= 0)
    if not okr.all():
        bad = int(np.flatnonzero(~okr)[0])
        raise AssetError(f"{name}: radius of point {bad} is negative or not finite ({float(r[bad])})")
    return groom
