"""Builtin procedural grooms and groom loading from job sources.

``builtin:straight|wavy|curly?strands=2000&segments=16&length=1.2&radius=0.004&seed=1&head_radius=1.0&
tip_radius_scale=0.3`` generates strands on the upper cap (z > 0.2 * head_radius) of a spherical head
centred at the origin. Everything is vectorised over strands and points (numpy only).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hairlook.assets.access import AccessPolicy, resolve_asset_path
from hairlook.assets.groom_types import Groom, check_groom
from hairlook.assets.numeric import quiet_numpy
from hairlook.errors import AssetError
from hairlook.schema.limits import Budget, budget_or_default
from hairlook.schema.sources import parse_groom_source

__all__ = ["Groom", "builtin_groom", "load_groom"]

_GRAVITY = 4.0       # how strongly strands bend towards -z at the tip (relative to the root direction)
_LENGTH_JITTER = 0.15
_CAP_Z = 0.2         # roots have z > _CAP_Z * head_radius
_PUSH_OUT = 1.02     # points that fall inside the head are pushed out to this multiple of its radius
_CHUNK_POINTS = 1 << 18   # points generated per batch of strands (bounds the float64 temporaries to ~25 MB)


@quiet_numpy
def builtin_groom(style: str, strands: int = 2000, segments: int = 16, length: float = 1.2,
                  radius: float = 0.004, seed: int = 1, head_radius: float = 1.0,
                  tip_radius_scale: float = 0.3, *, budget: Budget | None = None, name: str | None = None) -> Groom:
    """Deterministic procedural groom (numpy Generator(PCG64(seed))).

    strands x (segments + 1) points are checked against the budget's max_points before anything is allocated;
    the strands are generated in batches, so the memory is the result (16 bytes per point) plus a bounded
    working set."""
    if style not in ("straight", "wavy", "curly"):
        raise AssetError(f"builtin:{style}: unknown builtin groom (allowed: straight, wavy, curly)")
    S, K = int(strands), int(segments)
    name = name or f"builtin:{style}?strands={S}&segments={K}"
    if S < 1 or K < 1:
        raise AssetError(f"{name}: strands and segments must be at least 1 (got {S} strands, {K} segments)")
    budget = budget_or_default(budget)
    budget.check_points(S * (K + 1), name, budget.max_points, what="point",
                        hint=f"{S} strands x ({K} segments + 1); use fewer strands or segments, or raise "
                             "HAIRLOOK_MAX_POINTS")
    R = float(head_radius)
    rng = np.random.Generator(np.random.PCG64(int(seed)))

    # Area-uniform roots on the cap: z uniform in [0.2R, R] (Archimedes), azimuth uniform.
    cz = rng.uniform(_CAP_Z, 1.0, S)
    phi = rng.uniform(0.0, 2.0 * np.pi, S)
    sz = np.sqrt(np.maximum(0.0, 1.0 - cz * cz))
    length_s = length * (1.0 + _LENGTH_JITTER * rng.uniform(-1.0, 1.0, S))       # [S]
    phase = rng.uniform(0.0, 2.0 * np.pi, S)
    freq_jitter = rng.uniform(0.85, 1.15, S)

    pts = np.empty((S, K + 1, 3), np.float32)
    step = max(1, _CHUNK_POINTS // (K + 1))
    for a in range(0, S, step):
        b = min(S, a + step)
        _strand_points(style, K, R, radius, cz[a:b], phi[a:b], sz[a:b], length_s[a:b], phase[a:b],
                       freq_jitter[a:b], pts[a:b])

    s = np.linspace(0.0, 1.0, K + 1)
    rad = radius * (1.0 - (1.0 - tip_radius_scale) * s)                           # linear taper
    points = pts.reshape(-1, 3)
    radii = np.broadcast_to(rad, (S, K + 1)).reshape(-1).astype(np.float32)
    offsets = np.arange(S + 1, dtype=np.int64) * (K + 1)
    groom = check_groom(Groom(points, radii, offsets), name)
    budget.charge_points(groom.num_points)
    return groom


def _strand_points(style: str, K: int, R: float, radius: float, cz, phi, sz, length_s, phase, freq_jitter,
                   out: np.ndarray) -> None:
    """Points of a batch of strands (per-strand random values given) into out [S, K+1, 3] float32."""
    S = cz.shape[0]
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
    out[..., 0] = hx * H + hy * Off
    out[..., 1] = hy * H - hx * Off
    out[..., 2] = Z


def _source_where(source: str, field: str | None) -> str:
    return f"{field} = {source!r}" if field else source


def load_groom(source: str, base_dir: str | Path = ".", *, policy: AccessPolicy | None = None,
               budget: Budget | None = None, field: str | None = None) -> Groom:
    """Load the groom named by a job source string (``builtin:...``, ``file:PATH.hair`` or ``file:PATH.usd*``).

    A file path resolves against ``base_dir`` (the job's folder) through the access policy (``policy``; None:
    any path: the entry points pass the policy of their settings). Counts and sizes are checked against ``budget``
    (None: the defaults of ``Budget()``) before anything is allocated. ``field`` (e.g.
    'scene.grooms.0.source') is named in errors. Every groom is checked (check_groom): >= 1 strand, >= 2 points
    per strand, finite points and radii."""
    budget = budget_or_default(budget)
    try:
        src = parse_groom_source(source)
    except ValueError as e:
        raise AssetError(f"{_source_where(source, field)}: {e}") from None
    if src.kind == "builtin":
        return builtin_groom(src.name, **src.params, budget=budget, name=_source_where(source, field))
    path = resolve_asset_path(src.name, base_dir, policy, field=field or "groom source",
                              max_bytes=budget.max_asset_bytes, what="groom file")
    if src.format == "usd":
        from hairlook.assets.usd import read_usd_curves

        return read_usd_curves(path, **src.params, budget=budget, policy=policy)
    from hairlook.assets.hairfile import read_hair

    groom = check_groom(read_hair(path, max_points=src.params["max_points"], budget=budget,
                                  policy=policy).to_groom(), str(path))
    budget.charge_points(groom.num_points)
    return groom
