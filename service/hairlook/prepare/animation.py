"""Mesh deformation from ``scene.meshes[].animation`` at ``render.time`` (numpy, vectorised).

keyframes: each key has translate, rotate_deg (XYZ Euler degrees, R = Rz @ Ry @ Rx, x applied first) and
scale (uniform or per axis) about the pivot: p' = pivot + translate + R (S (p - pivot)). Between keys every
component (angles included) is interpolated linearly, so rotate_deg z 0 -> 360 is one full turn; before the first
and after the last key the end key holds. Normals: n' = normalize(R S^-1 n).

bend: a vertex at s = (p - pivot) . d (d = unit direction) is rotated about the axis through the pivot by
angle_deg * clamp(s / s_max, 0, 1), s_max = max s over the rest mesh; its normal is rotated by the same rotation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hairlook.assets.meshes import Mesh


def euler_matrix(rotate_deg) -> np.ndarray:
    """Rotation matrix [3, 3] for XYZ Euler degrees: R = Rz @ Ry @ Rx (x applied first, each about the fixed
    world axis, right-handed: +90 about z maps x to y)."""
    from scipy.spatial.transform import Rotation  # here, not at import: scipy.spatial costs 0.3-0.7 s to load

    # scipy's lower-case "xyz" is extrinsic: rotations about the fixed x, y, z axes in that order = Rz Ry Rx
    return Rotation.from_euler("xyz", [float(a) for a in rotate_deg], degrees=True).as_matrix()


def axis_angle_matrices(axis, angles_rad: np.ndarray) -> np.ndarray:
    """Rotation matrices [n, 3, 3] about one axis (normalised here), right-handed, one per angle."""
    from scipy.spatial.transform import Rotation

    k = np.asarray(axis, np.float64)
    k = k / np.linalg.norm(k)
    angles = np.asarray(angles_rad, np.float64).reshape(-1)
    return Rotation.from_rotvec(angles[:, None] * k[None, :]).as_matrix().reshape(-1, 3, 3)


@dataclass
class RigidKey:
    translate: np.ndarray   # [3]
    rotation: np.ndarray    # [3, 3]
    scale: np.ndarray       # [3]


def keyframe_at(keys, time: float) -> RigidKey:
    """Interpolated key (job Keyframe models, strictly increasing times)."""
    times = np.array([k.time for k in keys], np.float64)

    def comp(k):
        sc = k.scale if isinstance(k.scale, tuple | list) else (k.scale,) * 3
        return np.array([*k.translate, *k.rotate_deg, *sc], np.float64)

    vals = np.stack([comp(k) for k in keys])
    if time <= times[0]:
        v = vals[0]
    elif time >= times[-1]:
        v = vals[-1]
    else:
        j = int(np.searchsorted(times, time, side="right")) - 1
        a = (time - times[j]) / (times[j + 1] - times[j])
        v = (1 - a) * vals[j] + a * vals[j + 1]
    return RigidKey(v[0:3], euler_matrix(v[3:6]), v[6:9])


def deform_mesh(mesh: Mesh, animation, pivot, time: float, origin=(0.0, 0.0, 0.0)) -> Mesh:
    """The mesh deformed by a job MeshAnimation at ``time`` (same topology). Mesh positions and the default
    ``pivot`` are in render space (world minus ``origin``); an explicit ``animation.pivot`` is a world position."""
    pivot = (np.asarray(animation.pivot, np.float64) - np.asarray(origin, np.float64)) \
        if animation.pivot is not None else np.asarray(pivot, np.float64)
    p = mesh.positions.astype(np.float64) - pivot
    n = mesh.normals.astype(np.float64)
    if animation.keyframes is not None:
        k = keyframe_at(animation.keyframes, time)
        pos = (p * k.scale) @ k.rotation.T + pivot + k.translate
        nn = (n / k.scale) @ k.rotation.T
    else:
        b = animation.bend
        d = np.asarray(b.direction, np.float64)
        d /= np.linalg.norm(d)
        s = p @ d
        s_max = float(s.max()) if s.size else 0.0
        t = np.clip(s / s_max, 0.0, 1.0) if s_max > 0 else np.zeros_like(s)
        rot = axis_angle_matrices(b.axis, math.radians(b.angle_deg) * t)
        pos = np.einsum("nij,nj->ni", rot, p) + pivot
        nn = np.einsum("nij,nj->ni", rot, n)
    ln = np.linalg.norm(nn, axis=1, keepdims=True)
    nn = np.where(ln > 1e-30, nn / np.maximum(ln, 1e-30), np.array([0.0, 0.0, 1.0]))
    return Mesh(pos.astype(np.float32), nn.astype(np.float32), mesh.indices)
