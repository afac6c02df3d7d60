"""Reader and writer of Cem Yuksel's ``.hair`` format (little-endian).

Header (128 bytes): b"HAIR"; u32 strands; u32 total points; u32 flags (1 segments array, 2 points,
4 thickness, 8 transparency, 16 colors); u32 default segments; f32 default thickness; f32 default
transparency; f32[3] default color; char[88] info. Then, if flagged, in this order: u16 segments[strands];
f32 points[3*points]; f32 thickness[points]; f32 transparency[points]; f32 colors[3*points].
A strand has segments+1 points. Thickness is a diameter (radius = thickness / 2).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hairlook.assets.access import AccessPolicy, resolve_asset_path
from hairlook.assets.groom_types import Groom
from hairlook.assets.numeric import quiet_numpy, to_float32
from hairlook.errors import AssetError
from hairlook.schema.limits import Budget, InputRefused, budget_or_default, open_regular, read_at_most
from hairlook.schema.sources import DEFAULT_MAX_POINTS

HAIR_MAGIC = b"HAIR"
HEADER_SIZE = 128
FLAG_SEGMENTS = 1
FLAG_POINTS = 2
FLAG_THICKNESS = 4
FLAG_TRANSPARENCY = 8
FLAG_COLORS = 16

_HEADER = struct.Struct("<4sIIIIff3f88s")
assert _HEADER.size == HEADER_SIZE


@dataclass
class HairFile:
    """Contents of a .hair file; optional arrays are None when absent (the defaults apply)."""

    points: np.ndarray                  # float32[N,3]
    segments: np.ndarray                # uint16[S] (filled from the default when the array is absent)
    thickness: np.ndarray | None        # float32[N] diameters
    transparency: np.ndarray | None     # float32[N]
    colors: np.ndarray | None           # float32[N,3]
    default_segments: int = 0
    default_thickness: float = 1.0
    default_transparency: float = 0.0
    default_color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    info: str = ""
    flags: int = 0

    @property
    def strand_offsets(self) -> np.ndarray:
        out = np.zeros(self.segments.shape[0] + 1, np.int64)
        np.cumsum(self.segments.astype(np.int64) + 1, out=out[1:])
        return out

    def radius(self) -> np.ndarray:
        if self.thickness is not None:
            return (self.thickness * 0.5).astype(np.float32)
        return np.full(self.points.shape[0], self.default_thickness * 0.5, np.float32)

    def to_groom(self) -> Groom:
        return Groom(self.points.astype(np.float32), self.radius(), self.strand_offsets)


def read_hair(path: str | Path, max_points: int | None = None, *, budget: Budget | None = None,
              policy: AccessPolicy | None = None) -> HairFile:
    """Read a .hair file, raising AssetError (naming the file and the problem) for malformed input.

    The path goes through the access policy (``policy``; regular files only). Only the 128-byte header is read
    before it is checked: magic first, then the counts against ``max_points`` (None: the budget's limit), the
    header defaults, and the size the header implies against the file's size and the budget's max_asset_bytes. The
    body is then read into buffers of exactly that size, so a file that is not a .hair file, an oversized file or
    one whose header lies is refused without reading it (and /dev/zero or a FIFO is never opened for reading)."""
    budget = budget_or_default(budget)
    name = str(path)
    limit = budget.point_limit(max_points, name)
    real = resolve_asset_path(path, None, policy, what="hair file")
    try:
        f, size = open_regular(real, None, nofollow=True)
    except InputRefused as e:
        raise AssetError(f"{name}: cannot read hair file: {e}") from None
    with f:
        try:
            head = read_at_most(f, HEADER_SIZE)
            hdr = _check_header(head, name, limit, size, budget)
            body = bytearray(hdr.expected - HEADER_SIZE)
            got = f.readinto(body) if body else 0
            while got < len(body):
                n = f.readinto(memoryview(body)[got:])
                if not n:
                    break
                got += n
            extra = f.read(1)
        except OSError as e:
            raise AssetError(f"{name}: cannot read hair file: {e.strerror or e}") from None
    if got < len(body) or extra:
        raise AssetError(f"{name}: the file changed while it was read (its size no longer matches the header)")
    return _parse_body(hdr, body, name)


@dataclass(frozen=True)
class _Header:
    n_strands: int
    n_points: int
    flags: int
    d_seg: int
    d_thick: float
    d_transp: float
    color: tuple[float, float, float]
    info: bytes
    expected: int       # file size the header implies


_SIZES = ((FLAG_SEGMENTS, "segments", 2, "<u2"), (FLAG_POINTS, "points", 12, "<f4"),
          (FLAG_THICKNESS, "thickness", 4, "<f4"), (FLAG_TRANSPARENCY, "transparency", 4, "<f4"),
          (FLAG_COLORS, "colors", 12, "<f4"))


def _check_header(head: bytes, name: str, max_points: int, nbytes: int, budget: Budget | None = None) -> _Header:
    """Check a header (and the file size ``nbytes``) before any array is allocated; raises AssetError."""

    def fail(msg: str) -> AssetError:
        return AssetError(f"{name}: {msg}")

    if len(head) < 4 or head[:4] != HAIR_MAGIC:
        raise fail(f"not a .hair file: bad magic {bytes(head[:4])!r} (expected b'HAIR')")
    if len(head) < HEADER_SIZE:
        raise fail(f"truncated file: {nbytes} bytes, the header alone needs {HEADER_SIZE}")
    _, n_strands, n_points, flags, d_seg, d_thick, d_transp, c0, c1, c2, info = _HEADER.unpack_from(head)
    if n_strands == 0:
        raise fail("file has zero strands")
    if n_points > max_points:
        raise fail(f"absurd point count {n_points} (limit {max_points}); raise the limit with ?max_points=N")
    if n_strands > max_points:
        raise fail(f"absurd strand count {n_strands} (limit {max_points}); raise the limit with ?max_points=N")
    if not flags & FLAG_POINTS:
        raise fail("points array missing (flag 2 not set); a hair file without points cannot be rendered")
    expected = HEADER_SIZE + sum((n_strands if key == "segments" else n_points) * per
                                 for f, key, per, _ in _SIZES if flags & f)
    if nbytes < expected:
        raise fail(f"truncated file: {nbytes} bytes but the header ({n_strands} strands, {n_points} points, "
                   f"flags {flags}) requires {expected}")
    if nbytes > expected:
        raise fail(f"file size {nbytes} bytes disagrees with the header ({n_strands} strands, "
                   f"{n_points} points, flags {flags}) which requires {expected} bytes")
    if budget is not None:
        budget.check_bytes(expected, name, "file size")
        budget.check_points(n_points, name, max_points)
    if n_points < 2 * n_strands:
        raise fail(f"{n_strands} strands need at least {2 * n_strands} points (2 per strand) but the header "
                   f"declares {n_points}")
    if not flags & FLAG_SEGMENTS:
        if not 1 <= d_seg <= 0xFFFF:
            raise fail(f"default segments {d_seg} out of range; without a segments array every strand has the "
                       "header's default segment count, allowed [1, 65535]")
        total = n_strands * (d_seg + 1)
        if total != n_points:
            raise fail(f"sum of segments+1 over strands ({total}, from the default segments {d_seg} x {n_strands} "
                       f"strands) != total points {n_points}")
    return _Header(n_strands, n_points, flags, d_seg, d_thick, d_transp, (c0, c1, c2), info, expected)


def parse_hair(data: bytes, name: str = "<hair>", max_points: int = DEFAULT_MAX_POINTS,
               file_size: int | None = None) -> HairFile:
    """Parse the bytes of a .hair file (``file_size`` overrides len(data) for the size checks)."""
    hdr = _check_header(data[:HEADER_SIZE], name, max_points, len(data) if file_size is None else file_size)
    if len(data) < hdr.expected:
        raise AssetError(f"{name}: truncated data: {len(data)} bytes given, the header requires {hdr.expected}")
    return _parse_body(hdr, memoryview(data)[HEADER_SIZE:hdr.expected], name)


@quiet_numpy
def _parse_body(hdr: _Header, body, name: str) -> HairFile:
    def fail(msg: str) -> AssetError:
        return AssetError(f"{name}: {msg}")

    arrays: dict[str, np.ndarray] = {}
    off = 0
    for f, key, per, dt in _SIZES:
        if hdr.flags & f:
            n = hdr.n_strands if key == "segments" else hdr.n_points
            arrays[key] = np.frombuffer(body, dtype=dt, count=n * per // np.dtype(dt).itemsize, offset=off)
            off += n * per

    if "segments" in arrays:
        segments = arrays["segments"].astype(np.uint16)
    else:
        segments = np.full(hdr.n_strands, hdr.d_seg, np.uint16)
    if np.any(segments == 0):
        bad = int(np.flatnonzero(segments == 0)[0])
        raise fail(f"strand {bad} has 0 segments (every strand needs at least 1 segment / 2 points)")
    total = int(segments.astype(np.int64).sum()) + hdr.n_strands
    if total != hdr.n_points:
        src = "segments array" if "segments" in arrays else f"default segments {hdr.d_seg} x {hdr.n_strands} strands"
        raise fail(f"sum of segments+1 over strands ({total}, from the {src}) != total points {hdr.n_points}")

    points = to_float32(arrays["points"].reshape(-1, 3), name, "point")
    thickness = arrays.get("thickness")
    if thickness is not None:
        thickness = thickness.astype(np.float32)
        if not np.all(np.isfinite(thickness)) or np.any(thickness < 0):
            bad = int(np.flatnonzero(~(np.isfinite(thickness) & (thickness >= 0)))[0])
            raise fail(f"thickness array contains negative or non-finite values (point {bad}: "
                       f"{float(thickness[bad])})")
    elif not (np.isfinite(hdr.d_thick) and hdr.d_thick >= 0):
        raise fail(f"default thickness {hdr.d_thick} is negative or non-finite")
    transparency = arrays.get("transparency")
    colors = arrays.get("colors")
    c0, c1, c2 = hdr.color
    return HairFile(
        points=points, segments=segments, thickness=thickness,
        transparency=None if transparency is None else transparency.astype(np.float32),
        colors=None if colors is None else colors.reshape(-1, 3).astype(np.float32),
        default_segments=int(hdr.d_seg), default_thickness=float(hdr.d_thick),
        default_transparency=float(hdr.d_transp), default_color=(float(c0), float(c1), float(c2)),
        info=hdr.info.split(b"\0", 1)[0].decode("utf-8", "replace"), flags=int(hdr.flags))


def write_hair(path: str | Path, points: np.ndarray, segments: np.ndarray | None = None, *,
               strand_count: int | None = None, default_segments: int = 0,
               thickness: np.ndarray | None = None, transparency: np.ndarray | None = None,
               colors: np.ndarray | None = None, default_thickness: float = 1.0,
               default_transparency: float = 0.0, default_color=(1.0, 1.0, 1.0), info: str = "") -> None:
    """Write a .hair file (used for tests and fixtures).

    Give ``segments`` (per-strand segment counts) to write the segments array, or ``strand_count`` and
    ``default_segments`` for files where every strand has the same number of segments.
    """
    pts = np.ascontiguousarray(points, dtype="<f4").reshape(-1, 3)
    flags = FLAG_POINTS
    if segments is not None:
        seg = np.ascontiguousarray(segments, dtype="<u2")
        n_strands = seg.shape[0]
        flags |= FLAG_SEGMENTS
    else:
        if strand_count is None:
            raise ValueError("write_hair needs segments or strand_count")
        seg = None
        n_strands = int(strand_count)
    body = []
    if seg is not None:
        body.append(seg.tobytes())
    body.append(pts.tobytes())
    for flag, arr, comp in ((FLAG_THICKNESS, thickness, 1), (FLAG_TRANSPARENCY, transparency, 1),
                            (FLAG_COLORS, colors, 3)):
        if arr is not None:
            a = np.ascontiguousarray(arr, dtype="<f4").reshape(-1)
            if a.shape[0] != comp * pts.shape[0]:
                raise ValueError(f"array for flag {flag} has {a.shape[0]} values, expected {comp * pts.shape[0]}")
            flags |= flag
            body.append(a.tobytes())
    info_b = info.encode("utf-8")[:87].ljust(88, b"\0")
    header = _HEADER.pack(HAIR_MAGIC, n_strands, pts.shape[0], flags, int(default_segments),
                          float(default_thickness), float(default_transparency), *map(float, default_color), info_b)
    Path(path).write_bytes(header + b"".join(body))


def write_groom(path: str | Path, groom: Groom, with_segments: bool = True, with_thickness: bool = True,
                info: str = "hairlook") -> None:
    """Write a Groom as .hair (thickness = 2 * radius)."""
    seg = np.diff(groom.strand_offsets) - 1
    kw = {}
    if with_segments:
        kw["segments"] = seg
    else:
        if not np.all(seg == seg[0]):
            raise ValueError("write_groom without a segments array needs equal segment counts")
        kw["strand_count"] = groom.num_strands
        kw["default_segments"] = int(seg[0])
    if with_thickness:
        kw["thickness"] = groom.radius * 2.0
    else:
        kw["default_thickness"] = float(groom.radius[0] * 2.0)
    write_hair(path, groom.points, info=info, **kw)
