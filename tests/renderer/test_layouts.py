"""``hairpt layouts --json``: the raw records Python writes and reads come from host_device.h as compiled.

The BSDF probe builds its numpy dtypes from it (hairlook.renderer.layouts), so a member added to, moved in or
removed from HairMaterialGpu, BsdfProbeIn or BsdfProbeOut reaches Python without a second definition."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from hairlook.renderer.layouts import constant, struct_dtype
from hairlook.tools import bsdf_probe
from support import require_hairpt_binary

HEADER = Path(__file__).resolve().parents[2] / "shaders" / "host_device.h"


# What each header member type occupies: (numpy base type, components); every member is 4-byte aligned and the
# records are packed (host_device.h: vec4/uvec4 members or 4-byte scalars), so an offset is the sum of the sizes
# before it.
_HEADER_TYPES = {"vec4": ("<f4", 4), "uvec4": ("<u4", 4), "float": ("<f4", 1), "uint": ("<u4", 1)}


def _header_members(struct: str) -> list[tuple[str, int, str, int]]:
    """(name, offset, base type, count) of each member of `struct` in host_device.h, in order: the header's own
    text, parsed independently of hairpt and of hairlook.renderer.layouts."""
    text = HEADER.read_text()
    body = re.search(r"struct " + struct + r" \{(.*?)\n\};", text, re.S).group(1)
    out, at = [], 0
    for typ, name in re.findall(r"^\s*(vec4|uvec4|uint|float)\s+(\w+);", body, re.M):
        base, count = _HEADER_TYPES[typ]
        out.append((name, at, base, count))
        at += 4 * count
    return out


def _dtype_members(dt: np.dtype) -> list[tuple[str, int, str, int]]:
    out = []
    for name in dt.names:
        sub, offset = dt.fields[name][:2]
        count = int(np.prod(sub.shape)) if sub.shape else 1
        out.append((name, offset, sub.base.str, count))
    return out


def _compiled_members(doc: dict, struct: str) -> list[tuple[str, int, str, int]]:
    """The same from the compiler's report (`hairpt layouts --json`, read raw)."""
    return [(f["name"], f["offset"], "<" + f["type"], f["count"]) for f in doc["structs"][struct]["fields"]]


@pytest.fixture(scope="module")
def compiled() -> dict:
    exe = require_hairpt_binary()
    return json.loads(subprocess.run([exe, "layouts", "--json"], capture_output=True, text=True, check=True).stdout)


@pytest.mark.parametrize("struct,size", [("HairMaterialGpu", 112), ("BsdfProbeIn", 64), ("BsdfProbeOut", 64)])
def test_layouts_match_the_header(struct, size, compiled):
    header = _header_members(struct)
    assert sum(4 * count for *_, count in header) == size == compiled["structs"][struct]["size"]
    assert _compiled_members(compiled, struct) == header
    dt = struct_dtype(struct)
    assert dt.itemsize == size and _dtype_members(dt) == header


def test_probe_uses_the_compiled_layouts():
    # the probe's records, against the header's own offsets and sizes (not against the function that built them)
    for dt, struct in ((bsdf_probe.MATERIAL_DTYPE, "HairMaterialGpu"), (bsdf_probe.QUERY_DTYPE, "BsdfProbeIn"),
                       (bsdf_probe.RESULT_DTYPE, "BsdfProbeOut")):
        header = _header_members(struct)
        assert _dtype_members(dt) == header, struct
        assert dt.itemsize == sum(4 * count for *_, count in header), struct
    text = HEADER.read_text()
    for name, value in bsdf_probe.MODELS.items():
        const = {"chiang": "HAIR_MODEL_CHIANG", "far_field": "HAIR_MODEL_FAR_FIELD"}[name]
        assert re.search(rf"HL_CONST {const}\s*=\s*{value}u;", text), (const, value)
        assert constant(const) == value
    assert bsdf_probe.HAIR_FLAG_VARY_MELANIN == 1
    m = bsdf_probe.material_gpu({"model": "far_field", "melanin": 0.4})
    assert m.dtype == bsdf_probe.MATERIAL_DTYPE and m["model"][0] == bsdf_probe.MODELS["far_field"]


def test_layouts_command_contract(compiled):
    exe = require_hairpt_binary()
    doc = compiled
    assert doc["version"] == 1 and {"HairMaterialGpu", "BsdfProbeIn", "BsdfProbeOut"} <= set(doc["structs"])
    bad = subprocess.run([exe, "layouts"], capture_output=True, text=True)
    assert bad.returncode != 0 and "usage: hairpt layouts --json" in bad.stderr
