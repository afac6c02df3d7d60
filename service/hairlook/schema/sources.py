"""Parsing of asset source strings used in jobs.

Grooms:
  ``builtin:NAME?key=value&...``        NAME in straight|wavy|curly (see GROOM_PARAMS)
  ``file:PATH.hair[?max_points=N]``     Cem Yuksel .hair
  ``file:PATH.usd|.usda|.usdc|.usdz[?prim=/Root/Hair&tolerance=T&max_subdiv=K&width=W&max_points=N]``
                                        USD BasisCurves (see USD_GROOM_PARAMS)
Meshes:
  ``builtin:sphere``, ``file:PATH.obj``, ``file:PATH.usd*[?prim=/Root/Head&max_points=N]`` (USD Mesh)

The query of a file source starts at the LAST '?' of the string. Keys may appear once; unknown keys, bad
numbers and out-of-range values are rejected with the allowed range. ``max_points`` is None unless the source
names it: the loader then takes the budget's limit (``hairlook.schema.limits.Budget``, HAIRLOOK_MAX_POINTS). A
builtin groom's strands x (segments + 1) points must not exceed MAX_POINTS_CAP here, and the budget's max_points
when it is generated. This module has no numpy dependency so the job schema can validate sources cheaply.
"""

from __future__ import annotations

import copy
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hairlook.config import DEFAULT_MAX_POINTS, MAX_POINTS_CAP

ASSET_PREFIX = "asset:"   # a service upload (POST /v1/assets): the service rewrites it to a file: source
BUILTIN_GROOMS = ("straight", "wavy", "curly")
BUILTIN_MESHES = ("sphere",)
USD_EXTS = (".usd", ".usda", ".usdc", ".usdz")
HAIR_EXTS = (".hair",)
MESH_EXTS = (".obj",) + USD_EXTS

# Upper bound of the configurable 'max_points' limit (points of one asset); the default limit is 10 M
# (hairlook.config; a deployment sets its own in HAIRLOOK_MAX_POINTS / HAIRLOOK_MAX_POINTS_CAP).
__all__ = ["DEFAULT_MAX_POINTS", "MAX_POINTS_CAP", "Source", "parse_groom_source", "parse_mesh_source"]

# key -> (type, default, lower bound, lower inclusive, upper bound or None)
ParamSpec = tuple[type, object, float, bool, "float | None"]
GROOM_PARAMS: dict[str, ParamSpec] = {
    "strands": (int, 2000, 1, True, 5_000_000),
    "segments": (int, 16, 1, True, 512),
    "length": (float, 1.2, 0.0, False, 1.0e6),
    "radius": (float, 0.004, 0.0, False, 1.0e3),
    "seed": (int, 1, 0, True, 2**63 - 1),
    "head_radius": (float, 1.0, 0.0, False, 1.0e6),
    "tip_radius_scale": (float, 0.3, 0.0, True, 1.0),
}
HAIR_FILE_PARAMS: dict[str, ParamSpec] = {
    "max_points": (int, None, 1, True, MAX_POINTS_CAP),   # None: the budget's limit (default 10 M)
}
USD_GROOM_PARAMS: dict[str, ParamSpec] = {
    "prim": (str, None, 0, True, None),             # absolute prim path of one BasisCurves prim
    # Maximum distance (stage units, after the prim's transform) between a cubic curve and its polyline;
    # None = 1e-3 x the diagonal of the curves' control-point bounds.
    "tolerance": (float, None, 0.0, False, 1.0e6),
    "max_subdiv": (int, 64, 1, True, 4096),         # upper bound of polyline segments per cubic span
    "width": (float, 0.01, 0.0, False, 1.0e6),      # diameter used when the prim authors no widths
    "max_points": (int, None, 1, True, MAX_POINTS_CAP),
}
OBJ_PARAMS: dict[str, ParamSpec] = {}
USD_MESH_PARAMS: dict[str, ParamSpec] = {
    "prim": (str, None, 0, True, None),
    "max_points": (int, None, 1, True, MAX_POINTS_CAP),
}


def _range_text(lo: float, lo_incl: bool, hi: float | None) -> str:
    left = "[" if lo_incl else "("
    right = f"{hi}]" if hi is not None else "inf)"
    return f"{left}{lo}, {right}"


@dataclass(frozen=True)
class Source:
    kind: str  # "builtin" or "file"
    name: str  # builtin name, or the file path as written (without the query)
    params: dict[str, float | int | str | None] = field(default_factory=dict)
    format: str = ""  # "builtin", "hair", "usd" or "obj"


def _parse_query(query: str, specs: dict[str, ParamSpec], what: str) -> dict[str, float | int | str | None]:
    params: dict[str, float | int | str | None] = {k: v[1] for k, v in specs.items()}  # type: ignore[misc]
    if not query:
        return params
    if not specs:
        raise ValueError(f"{what} takes no parameters (got {query!r})")
    seen: set[str] = set()
    for item in query.split("&"):
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise ValueError(f"{what} parameter {item!r} is not of the form key=value")
        if key not in specs:
            raise ValueError(f"unknown {what} parameter {key!r}; allowed: {', '.join(specs)}")
        if key in seen:
            raise ValueError(f"{what} parameter {key!r} given twice")
        seen.add(key)
        typ, _, lo, lo_incl, hi = specs[key]
        if typ is str:
            if key == "prim" and not (value.startswith("/") and len(value) > 1 and "//" not in value):
                raise ValueError(f"{what} parameter prim={value!r} must be an absolute prim path such as "
                                 "'/Root/Hair'")
            params[key] = value
            continue
        if len(value) > 64:
            raise ValueError(f"{what} parameter {key}: a value of {len(value)} characters is not a valid "
                             f"{'integer' if typ is int else 'number'} in {_range_text(lo, lo_incl, hi)}")
        try:
            num: float | int = int(value) if typ is int else float(value)
        except ValueError:
            raise ValueError(f"{what} parameter {key}={value!r} is not a valid "
                             f"{'integer' if typ is int else 'number'}") from None
        ok = (num >= lo if lo_incl else num > lo) and (hi is None or num <= hi)
        if typ is float and not (num == num and abs(num) != float("inf")):
            ok = False
        if not ok:
            raise ValueError(f"{what} parameter {key}={value} out of range; allowed {_range_text(lo, lo_incl, hi)}")
        params[key] = num
    return params


def _split_file(text: str) -> tuple[str, str]:
    path = text[len("file:"):]
    path, _, query = path.rpartition("?") if "?" in path else (path, "", "")
    if not path:
        raise ValueError("file source needs a path, e.g. 'file:grooms/head.hair'")
    return path, query


def split_file_source(text: str) -> str:
    """The path of a ``file:PATH[?query]`` source."""
    return _split_file(text)[0]


def parse_groom_source(text: str) -> Source:
    """Parse and validate a groom source string; raises ValueError with a clear message."""
    if text.startswith("file:"):
        path, query = _split_file(text)
        low = path.lower()
        if low.endswith(HAIR_EXTS):
            return Source("file", path, _parse_query(query, HAIR_FILE_PARAMS, "hair file"), "hair")
        if low.endswith(USD_EXTS):
            return Source("file", path, _parse_query(query, USD_GROOM_PARAMS, "USD curves"), "usd")
        raise ValueError(f"groom file must be a Cem Yuksel '.hair' file or a USD file "
                         f"({', '.join(USD_EXTS)}) holding BasisCurves (got path {path!r})")
    if not text.startswith("builtin:"):
        raise ValueError("groom source must start with 'builtin:' or 'file:' "
                         "(e.g. 'builtin:wavy?strands=2000', 'file:head.hair' or 'file:groom.usda?prim=/Root/Hair')")
    rest = text[len("builtin:"):]
    name, _, query = rest.partition("?")
    if name not in BUILTIN_GROOMS:
        raise ValueError(f"unknown builtin groom {name!r}; allowed: {', '.join(BUILTIN_GROOMS)}")
    params = _parse_query(query, GROOM_PARAMS, "builtin groom")
    points = builtin_points(params)
    if points > MAX_POINTS_CAP:
        raise ValueError(f"builtin groom of {params['strands']} strands x {params['segments']} segments has {points} "
                         f"points (strands x (segments + 1)); at most {MAX_POINTS_CAP} allowed")
    return Source("builtin", name, params, "builtin")


def builtin_points(params: dict) -> int:
    """Points of a builtin groom: strands x (segments + 1)."""
    return int(params["strands"]) * (int(params["segments"]) + 1)


def parse_mesh_source(text: str) -> Source:
    if text.startswith("file:"):
        path, query = _split_file(text)
        low = path.lower()
        if low.endswith(".obj"):
            return Source("file", path, _parse_query(query, OBJ_PARAMS, "OBJ mesh"), "obj")
        if low.endswith(USD_EXTS):
            return Source("file", path, _parse_query(query, USD_MESH_PARAMS, "USD mesh"), "usd")
        raise ValueError(f"mesh file must be a Wavefront '.obj' file or a USD file ({', '.join(USD_EXTS)}) "
                         f"holding a Mesh (got path {path!r})")
    if text.startswith("builtin:"):
        name = text[len("builtin:"):]
        if name not in BUILTIN_MESHES:
            raise ValueError(f"unknown builtin mesh {name!r}; allowed: {', '.join(BUILTIN_MESHES)} "
                             "(size it with 'radius' and 'center')")
        return Source("builtin", name, {}, "builtin")
    raise ValueError("mesh source must be 'builtin:sphere', 'file:PATH.obj' or 'file:PATH.usda?prim=/Root/Head'")


# ------------------------------------------------------------------------------------------------ uploads
_ASSET_FILE = re.compile(r"([0-9a-f]{64})(\.[A-Za-z0-9]{1,8})?")


def uploads_named(document: Any, assets_root: Path) -> tuple[Any, list[dict[str, Any]]]:
    """The stored document with its uploaded assets (``file:ID.ext``, what the service made of ``asset:ID``, or
    ``file:<assets_root>/ID.ext`` as it made them before) named ``asset:ID`` again, and those assets: what a
    distributed worker fetches, and what a client is shown (the service's data folder is never)."""
    if not isinstance(document, dict) or not isinstance(document.get("scene"), dict):
        return document, []
    scene = document["scene"]
    if not any(isinstance(item, dict) and isinstance(item.get("source"), str) and item["source"].startswith("file:")
               for key in ("grooms", "meshes") if isinstance(scene.get(key), list) for item in scene[key]):
        return document, []   # no file source, no upload: nothing to copy
    out = copy.deepcopy(document)
    assets: dict[str, dict[str, Any]] = {}
    roots = tuple(dict.fromkeys(f"{root}/" for root in (assets_root, Path(assets_root).resolve())))
    for key in ("grooms", "meshes"):
        for item in out["scene"].get(key) or []:
            src = item.get("source") if isinstance(item, dict) else None
            if not (isinstance(src, str) and src.startswith("file:")):
                continue
            path, sep, query = src[len("file:"):].partition("?")
            name = next((path[len(r):] for r in roots if path.startswith(r)), path)
            m = _ASSET_FILE.fullmatch(name)
            if m is None:
                continue
            item["source"] = f"{ASSET_PREFIX}{m.group(1)}{sep}{query}"
            assets[m.group(1)] = {"id": m.group(1), "file": name, "url": f"/v1/assets/{m.group(1)}/content"}
    return out, list(assets.values())
