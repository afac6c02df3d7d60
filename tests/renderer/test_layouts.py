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


def _header_members(struct: str) -> list[str]:
    """Member names of `struct` in host_device.h, in order (the header's own text, parsed independently)."""
    text = HEADER.read_text()
    body = re.search(r"struct " + struct + r" \{(.*?)\n\};", text, re.S).group(1)
    return re.findall(r"^\s*(?:vec4|uvec4|uint|float)\s+(\w+);", body, re.M)


@pytest.mark.parametrize("struct,size", [("HairMaterialGpu", 112), ("BsdfProbeIn", 64), ("BsdfProbeOut", 64)])
def test_layouts_match_the_header(struct, size):
    dt = struct_dtype(struct)
    assert dt.itemsize == size
    assert list(dt.names) == _header_members(struct)
    assert all(dt.fields[n][0].base == np.dtype("<f4") or dt.fields[n][0].base == np.dtype("<u4") for n in dt.names)


def test_probe_uses_the_compiled_layouts():
    assert bsdf_probe.MATERIAL_DTYPE == struct_dtype("HairMaterialGpu")
    assert bsdf_probe.QUERY_DTYPE == struct_dtype("BsdfProbeIn")
    text = HEADER.read_text()
    for name, value in bsdf_probe.MODELS.items():
        const = {"chiang": "HAIR_MODEL_CHIANG", "far_field": "HAIR_MODEL_FAR_FIELD"}[name]
        assert re.search(rf"HL_CONST {const}\s*=\s*{value}u;", text), (const, value)
        assert constant(const) == value
    assert bsdf_probe.HAIR_FLAG_VARY_MELANIN == 1
    m = bsdf_probe.material_gpu({"model": "far_field", "melanin": 0.4})
    assert m.dtype == bsdf_probe.MATERIAL_DTYPE and m["model"][0] == bsdf_probe.MODELS["far_field"]


def test_layouts_command_contract():
    exe = require_hairpt_binary()
    out = subprocess.run([exe, "layouts", "--json"], capture_output=True, text=True, check=True).stdout
    doc = json.loads(out)
    assert doc["version"] == 1 and {"HairMaterialGpu", "BsdfProbeIn", "BsdfProbeOut"} <= set(doc["structs"])
    bad = subprocess.run([exe, "layouts"], capture_output=True, text=True)
    assert bad.returncode != 0 and "usage: hairpt layouts --json" in bad.stderr
