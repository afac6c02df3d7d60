"""Builtin procedural grooms and groom loading from job sources.

``builtin:straight|wavy|curly?strands=2000&segments=16&length=1.2&radius=0.004&seed=1&head_radius=1.0&
tip_radius_scale=0.3`` generates strands on the upper cap (z > 0.2 * head_radius) of a spherical head
centred at the origin. Everything is vectorised over strands and points (numpy only).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hairlook.assets.groom_types import Groom, check_groom
from hairlook.errors import AssetError
from hairlook.schema.sources import parse_groom_source

__all__ = ["Groom", "builtin_groom", "load_groom"]

_GRAVITY = 4.0       # how strongly strands bend towards -z at the tip (relative to the root direction)
_LENGTH_JITTER = 0.15
_CAP_Z = 0.2         # roots have z > _CAP_Z * head_radius
_PUSH_OUT = 1.02     # points that fall inside the head are pushed out to this multiple of its radius


def builtin_groom(style: str, strands: int = 2000, segments: int = 16, length: float = 1.2,
                  radius: float = 0.004, seed: int = 1, head_radius: float = 1.0,
                  tip_radius_scale: float = 0.3) -> Groom:
    """Deterministic procedural groom (numpy Generator(PCG64(seed)))."""
    if style not in ("straight", "wavy", "curly"):
        raise AssetError(f"builtin:{style}: unknown builtin groom (allowed: straight, wavy, curly)")
    S, K = int(strands), int(segments)
    R = float(head_radius)
    rng = np.random.Generator(np.random.PCG64(int(seed)))

    # Area-uniform roots on the cap: z uniform in [0.2R, R] (Archimedes), azimuth uniform.
    cz = rng.uniform(_CAP_Z, 1.0, S)
    phi = rng.uniform(0.0, 2.0 * np.pi, S)
    sz = np.sqrt(np.maximum(0.0, 1.0 - cz * cz))
    length_s = length * (1.0 + _LENGTH_JITTER * rng.uniform(-1.0, 1.0, S))       # [S]
    phase = rng.uniform(0.0, 2.0 * np.pi, S)
    freq_jitter = rng.uniform(0.85, 1.15, S)

    # Each strand lies in the vertical plane through its root normal n = (sz*h, cz), h = (cos phi, sin phi):
    # work in that plane's coordinates (H along h, Z along +z) plus an offset Off along the horizontal
    # side vector perpendicular to the plane. All arrays are [S, K+1] (no per-point Python loops).
    s = np.linspace(0.0, 1.0, K + 1)                                              # [K+1]
    s_mid = 0.5 * (s[:-1] + s[1:])                                                # [K]
    # Direction of each segment: the root normal bent towards -z, more strongly along the strand.
    dh = np.broadcast_to(sz[:, None], (S, K))
    dz = cz[:, None] - _GRAVITY * s_mid[None, :]
    inv = (length_s / K)[:, None] / np.sqrt(dh * dh + dz * dz)
    H = np.empty((S, K + 1))
    Z = np.empty((S, K + 1))
    r_root = R + radius                                                           # just outside the scalp
    H[:, 0] = sz * r_root
    Z[:, 0] = cz * r_root
    np.cumsum(dh * inv, axis=1, out=H[:, 1:])
    np.cumsum(dz * inv, axis=1, out=Z[:, 1:])
    H[:, 1:] += H[:, :1]
    Z[:, 1:] += Z[:, :1]
    Off = np.zeros((S, K + 1))

    if style != "straight":
        # Unit tangent of the base curve at each point, in plane coordinates; (-tz, th) is the in-plane normal.
        th = np.broadcast_to(sz[:, None], (S, K + 1))
        tz = cz[:, None] - _GRAVITY * s[None, :]
        tl = np.sqrt(th * th + tz * tz)
        ramp = np.minimum(1.0, s * 5.0)[None, :]                                  # roots stay put
        if style == "wavy":
            amp = 0.04 * length_s[:, None] * ramp
            ang = 2.0 * np.pi * 3.0 * freq_jitter[:, None] * s[None, :] + phase[:, None]
            Off = amp * np.sin(ang)
        else:  # curly: helix around the base curve
            amp = 0.035 * length_s[:, None] * ramp
            ang = 2.0 * np.pi * 8.0 * freq_jitter[:, None] * s[None, :] + phase[:, None]
            Off = amp * np.cos(ang)
            w = amp * np.sin(ang) / tl
            H = H - tz * w
            Z = Z + th * w

    # Keep strands outside the head: points inside are pushed out radially to 1.02 * head radius.
    r = np.sqrt(H * H + Z * Z + Off * Off)
    k = np.where(r < R, R * _PUSH_OUT / np.maximum(r, 1e-30), 1.0)
    H *= k
    Z *= k
    Off *= k

    hx, hy = np.cos(phi)[:, None], np.sin(phi)[:, None]                          # side = (hy, -hx, 0)
    pts = np.empty((S, K + 1, 3), np.float32)
    pts[..., 0] = hx * H + hy * Off
    pts[..., 1] = hy * H - hx * Off
    pts[..., 2] = Z

    rad = radius * (1.0 - (1.0 - tip_radius_scale) * s)                           # linear taper
    points = pts.reshape(-1, 3)
    radii = np.broadcast_to(rad, (S, K + 1)).reshape(-1).astype(np.float32)
    offsets = np.arange(S + 1, dtype=np.int64) * (K + 1)
    return Groom(points, radii, offsets)


def load_groom(source: str, base_dir: str | Path = ".") -> Groom:
    """Load the groom named by a job source string (``builtin:...``, ``file:PATH.hair`` or ``file:PATH.usd*``).

    Every groom is checked (check_groom): >= 1 strand, >= 2 points per strand, finite points and radii."""
    try:
        src = parse_groom_source(source)
    except ValueError as e:
        raise AssetError(f"{source}: {e}") from None
    if src.kind == "builtin":
        return builtin_groom(src.name, **src.params)
    path = Path(src.name)
    if not path.is_absolute():
        path = Path(base_dir) / path
    if src.format == "usd":
        from hairlook.assets.usd import read_usd_curves

        return read_usd_curves(path, **src.params)
    from hairlook.assets.hairfile import read_hair

    return check_groom(read_hair(path, max_points=int(src.params["max_points"])).to_groom(), str(path))
