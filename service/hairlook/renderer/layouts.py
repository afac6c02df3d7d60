"""The byte layouts of the host_device.h records that Python writes or reads raw (the BSDF probe's materials,
queries and results), as numpy dtypes built from ``hairpt layouts --json``: the compiler's offsets and sizes of
the structs themselves, so that shaders/host_device.h stays the one place that defines them."""

from __future__ import annotations

import functools
import json
from typing import Any

import numpy as np

from hairlook.renderer.process import run_hairpt

LAYOUTS_VERSION = 1


@functools.lru_cache(maxsize=8)
def _layouts(exe: str | None) -> dict[str, Any]:
    run = run_hairpt(["layouts", "--json"], exe=exe, capture_stdout=True)
    doc = json.loads(run.stdout)
    if doc.get("version") != LAYOUTS_VERSION:
        raise RuntimeError(f"hairpt layouts version {doc.get('version')!r}; this hairlook reads {LAYOUTS_VERSION}")
    return doc


def struct_dtype(name: str, exe: str | None = None) -> np.dtype:
    """The little-endian numpy dtype of host_device.h's ``name`` (field names, offsets and size as compiled)."""
    doc = _layouts(exe)
    if name not in doc["structs"]:
        raise KeyError(f"hairpt layouts has no struct {name!r} (has {sorted(doc['structs'])})")
    s = doc["structs"][name]
    fields = s["fields"]
    at = 0  # every member once, in order, without gaps (host_device.h's records are packed vec4s and scalars)
    for f in fields:
        if f["offset"] != at:
            raise RuntimeError(f"hairpt layouts: {name}.{f['name']} at offset {f['offset']}, expected {at}")
        at += 4 * f["count"]
    if at != s["size"]:
        raise RuntimeError(f"hairpt layouts: the members of {name} cover {at} of its {s['size']} bytes")
    return np.dtype({"names": [f["name"] for f in fields],
                     "formats": [(f"<{f['type']}", (f["count"],)) if f["count"] > 1 else f"<{f['type']}"
                                 for f in fields],
                     "offsets": [f["offset"] for f in fields], "itemsize": s["size"]})


def constant(name: str, exe: str | None = None) -> int:
    """A host_device.h constant (HL_CONST) that hairpt layouts exports."""
    doc = _layouts(exe)
    if name not in doc["constants"]:
        raise KeyError(f"hairpt layouts has no constant {name!r} (has {sorted(doc['constants'])})")
    return int(doc["constants"][name])
