"""hairlook's light units against Blender Cycles itself: tests/prepare/cycles_light_units.py renders tiny scenes
with the peer venv's bpy (created on demand, as `hairlook bench peer` does) and reports the irradiance a diffuse
plane receives from each kind of Blender light; the conversions prepare writes into scene.json
(hairlook.schema.job's point_intensity, sphere_radiance, rect_radiance, rect_irradiance_factor) must give the same
numbers. Measured with bpy 5.0.1 at 256 spp: every ratio within 3e-5 of 1 (docs/JOBS.md lists them)."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import pytest

from hairlook.schema.job import point_intensity, rect_irradiance_factor, rect_radiance, sphere_radiance
from hairlook.tools import peer

SCRIPT = Path(__file__).with_name("cycles_light_units.py")
REL = 2e-3   # the renders' noise is about 1e-5; the conventions differ by 6 % (soft falloff) or 27 % (P / 4A)


@pytest.fixture(scope="module")
def cycles(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("cycles_units")
    py = peer.peer_python()
    r = subprocess.run([str(py), str(SCRIPT), str(out), str(out / "result.json"), "64"], capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    return json.loads((out / "result.json").read_text())


def test_point_and_sphere_lights_match_cycles(cycles):
    h, p = cycles["height"], cycles["power"]
    # radius 0: intensity P / (4 pi), E = I / d^2
    assert cycles["point"][0] == pytest.approx(point_intensity(p) / h ** 2, rel=REL)
    # radius 0.5: a sphere of radiance L = P / (4 pi^2 r^2) gives E = pi L r^2 / d^2 (the same as the point here)
    e_sphere = math.pi * sphere_radiance(p, 0.5) * 0.5 ** 2 / h ** 2
    assert cycles["sphere_r0.5_soft_falloff_false"][0] == pytest.approx(e_sphere, rel=REL)
    # Blender's default soft falloff darkens a receiver near the light: not the physical sphere hairlook renders
    assert cycles["sphere_r0.5_soft_falloff_true"][0] < 0.97 * e_sphere


def test_area_lights_match_cycles_and_are_one_sided(cycles):
    p = cycles["power"]
    for a in cycles["area"]:
        w, h = a["size"]
        assert a["L"] == pytest.approx(rect_radiance(p, w, h), rel=REL), a
        assert a["L"] != pytest.approx(p / (4 * w * h), rel=0.1)     # the P / (4 A) convention is not Cycles'
        assert a["G"] == pytest.approx(rect_irradiance_factor(w, h, cycles["height"]), rel=1e-6)
    assert cycles["area_back"][0] == 0.0
    # an emissive mesh: its Strength is its radiance, the same from either face (what two_sided does)
    assert [q["L"] for q in cycles["emissive_quad"]] == pytest.approx([10.0, 10.0], rel=REL)


def test_sun_and_world_match_cycles(cycles):
    assert cycles["sun_strength3_at_0deg"][0] == pytest.approx(3.0, rel=REL)
    assert cycles["sun_strength3_at_60deg"][0] == pytest.approx(3.0 * 0.5, rel=REL)
    assert cycles["world_strength2_map0.25"]["radiance"] == pytest.approx(2.0 * 0.25, rel=REL)
