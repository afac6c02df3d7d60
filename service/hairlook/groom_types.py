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

    def transformed(self, translate=(0.0, 0.0, 0.0), scale: float = 1.0) -> Groom:
        pts = self.points.astype(np.float32) * np.float32(scale) + np.asarray(translate, np.float32)
        return Groom(pts.astype(np.float32), (self.radius * np.float32(scale)).astype(np.float32),
                     self.strand_offsets.copy())
