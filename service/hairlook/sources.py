"""Parsing of asset source strings used in jobs.

Grooms:  ``builtin:NAME?key=value&...`` (NAME in straight|wavy|curly) or ``file:PATH.hair``
Meshes:  ``builtin:sphere`` or ``file:PATH.obj``

This module has no numpy dependency so the job schema can validate sources cheaply.
"""

from __future__ import annotations

from dataclasses import dataclass, field

BUILTIN_GROOMS = ("straight", "wavy", "curly")
BUILTIN_MESHES = ("sphere",)

# key -> (type, default, lower bound, lower inclusive, upper bound or None, description)
GROOM_PARAMS: dict[str, tuple[type, float, float, bool, float | None]] = {
    "strands": (int, 2000, 1, True, 5_000_000),
    "segments": (int, 16, 1, True, 512),
    "length": (float, 1.2, 0.0, False, 1.0e6),
    "radius": (float, 0.004, 0.0, False, 1.0e3),
    "seed": (int, 1, 0, True, 2**63 - 1),
    "head_radius": (float, 1.0, 0.0, False, 1.0e6),
    "tip_radius_scale": (float, 0.3, 0.0, True, 1.0),
}


def _range_text(lo: float, lo_incl: bool, hi: float | None) -> str:
    left = "[" if lo_incl else "("
    right = f"{hi}]" if hi is not None else "inf)"
    return f"{left}{lo}, {right}"


@dataclass(frozen=True)
class Source:
    kind: str  # "builtin" or "file"
    name: str  # builtin name, or the file path as written
    params: dict[str, float | int] = field(default_factory=dict)


def parse_groom_source(text: str) -> Source:
    """Parse and validate a groom source string; raises ValueError with a clear message."""
    if text.startswith("file:"):
        path = text[len("file:"):]
        if not path:
            raise ValueError("file source needs a path, e.g. 'file:grooms/head.hair'")
        if not path.lower().endswith(".hair"):
            raise ValueError(f"groom file must be a Cem Yuksel '.hair' file (got path {path!r})")
        return Source("file", path)
    if not text.startswith("builtin:"):
        raise ValueError("groom source must start with 'builtin:' or 'file:' "
                         "(e.g. 'builtin:wavy?strands=2000' or 'file:head.hair')")
    rest = text[len("builtin:"):]
    name, _, query = rest.partition("?")
    if name not in BUILTIN_GROOMS:
        raise ValueError(f"unknown builtin groom {name!r}; allowed: {', '.join(BUILTIN_GROOMS)}")
    params: dict[str, float | int] = {k: v[1] for k, v in GROOM_PARAMS.items()}
    seen: set[str] = set()
    if query:
        for item in query.split("&"):
            key, eq, value = item.partition("=")
            if not eq or not key:
                raise ValueError(f"builtin parameter {item!r} is not of the form key=value")
            if key not in GROOM_PARAMS:
                raise ValueError(f"unknown builtin groom parameter {key!r}; allowed: {', '.join(GROOM_PARAMS)}")
            if key in seen:
                raise ValueError(f"builtin groom parameter {key!r} given twice")
            seen.add(key)
            typ, _, lo, lo_incl, hi = GROOM_PARAMS[key]
            try:
                num: float | int = int(value) if typ is int else float(value)
            except ValueError:
                raise ValueError(f"builtin groom parameter {key}={value!r} is not a valid "
                                 f"{'integer' if typ is int else 'number'}") from None
            ok = (num >= lo if lo_incl else num > lo) and (hi is None or num <= hi)
            if typ is float and not (num == num and abs(num) != float("inf")):
                ok = False
            if not ok:
                raise ValueError(f"builtin groom parameter {key}={value} out of range; allowed "
                                 f"{_range_text(lo, lo_incl, hi)}")
            params[key] = num
    return Source("builtin", name, params)


def parse_mesh_source(text: str) -> Source:
    if text.startswith("file:"):
        path = text[len("file:"):]
        if not path.lower().endswith(".obj"):
            raise ValueError(f"mesh file must be a Wavefront '.obj' file (got path {path!r})")
        return Source("file", path)
    if text.startswith("builtin:"):
        name = text[len("builtin:"):]
        if name not in BUILTIN_MESHES:
            raise ValueError(f"unknown builtin mesh {name!r}; allowed: {', '.join(BUILTIN_MESHES)} "
                             "(size it with 'radius' and 'center')")
        return Source("builtin", name)
    raise ValueError("mesh source must be 'builtin:sphere' or 'file:PATH.obj'")
