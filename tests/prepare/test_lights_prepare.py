"""scene.json's lights (version 3): every record has the same fields in render space, and the job's Blender Cycles
units become radiometric ones by the formulas measured against Cycles (tests/prepare/test_cycles_light_units.py):
sphere L = P / (4 pi^2 r^2), point I = P / (4 pi), rect L = P / (pi w h). The expected numbers are written out
here from those formulas."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hairlook.prepare import prepare
from hairlook.schema.scene import SCENE_VERSION, PreparedScene

FIELDS = {"type", "direction", "cos_angle", "irradiance", "radiance", "position", "radius", "axis_u", "axis_v",
          "two_sided"}
CENTER = [10.0, 20.0, 3.0]   # the mesh: render space's origin


def _scene(write_job, tmp_path, lights, **extra) -> dict:
    scene = {"meshes": [{"source": "builtin:sphere", "center": CENTER}], "grooms": [],
             "camera": {"position": [10.0, 14.0, 4.0], "look_at": CENTER, "up": [0.0, 0.0, 1.0]},
             **({} if lights is None else {"lights": lights}), **extra.pop("scene", {})}
    job = {"scene": scene, **extra}
    data = json.loads(prepare(write_job(job), tmp_path / "p").read_text())
    PreparedScene.model_validate(data)
    assert data["version"] == SCENE_VERSION == 3 and data["origin"] == CENTER
    for rec in data["lights"]:
        assert set(rec) == FIELDS
    return data


def test_sphere_and_point_lights(write_job, tmp_path):
    d = _scene(write_job, tmp_path, [
        {"type": "sphere", "position": [11.0, 20.0, 5.0], "radius": 0.5, "power": 100.0},
        {"type": "sphere", "position": [10.0, 18.0, 3.0], "radius": 0.0, "power": [100.0, 50.0, 0.0]},
        {"type": "sphere", "position": [10.0, 20.0, 9.0], "radius": 2.0, "radiance": [1.0, 2.0, 3.0]},
        {"type": "sphere", "radius": 0.25}])
    s, p, r, default = d["lights"]
    # 100 / (4 pi^2 0.25) = 10.1321183642...
    assert s["radiance"] == pytest.approx([10.132118364233778] * 3, rel=1e-12)
    assert s["irradiance"] == [0, 0, 0] and s["radius"] == 0.5 and s["type"] == "sphere"
    assert s["position"] == [1.0, 0.0, 2.0]                            # world minus origin
    assert s["direction"] == [0, 0, 1] and s["cos_angle"] == 1.0 and s["axis_u"] == s["axis_v"] == [0, 0, 0]
    assert s["two_sided"] is False
    # radius 0: intensity 100 / (4 pi) = 7.9577471545... W/sr
    assert p["irradiance"] == pytest.approx([7.957747154594767, 3.9788735772973833, 0.0], rel=1e-12)
    assert p["radiance"] == [0, 0, 0] and p["radius"] == 0.0 and p["position"] == [0.0, -2.0, 0.0]
    assert r["radiance"] == [1.0, 2.0, 3.0] and r["radius"] == 2.0
    # the default power, 100 W, at r = 0.25: 100 / (4 pi^2 0.0625) = 40.528473456...
    assert default["radiance"] == pytest.approx([40.52847345693511] * 3, rel=1e-12)
    assert default["position"] == pytest.approx([2.0 - 10.0, -2.0 - 20.0, 2.0 - 3.0])


def test_rect_lights(write_job, tmp_path):
    d = _scene(write_job, tmp_path, [
        # at -y of the origin, looking at it (+y), 2 m wide, 0.5 m high, 100 W, two-sided
        {"type": "rect", "position": [10.0, 17.0, 3.0], "look_at": CENTER, "size": [2.0, 0.5], "power": 100.0,
         "two_sided": True},
        {"type": "rect", "position": [10.0, 20.0, 8.0], "direction": [0.0, 0.0, -3.0], "up": [0.0, 1.0, 0.0],
         "size": [1.0, 4.0], "radiance": 2.5},
        {"type": "rect", "position": [13.0, 20.0, 3.0], "power": [30.0, 20.0, 10.0]}])
    a, b, c = d["lights"]
    assert a["type"] == "rect" and a["position"] == [0.0, -3.0, 0.0] and a["two_sided"] is True
    assert a["direction"] == pytest.approx([0.0, 1.0, 0.0])
    # width across up, height along it: u = cross(v, n) = z x y = -x, so that cross(axis_u, axis_v) = n
    assert a["axis_u"] == pytest.approx([-1.0, 0.0, 0.0]) and a["axis_v"] == pytest.approx([0.0, 0.0, 0.25])
    assert np.allclose(np.cross(a["axis_u"], a["axis_v"]) / np.linalg.norm(np.cross(a["axis_u"], a["axis_v"])),
                       a["direction"])
    # 100 / (pi 2 0.5) = 31.830988618...
    assert a["radiance"] == pytest.approx([31.830988618379067] * 3, rel=1e-12)
    assert a["irradiance"] == [0, 0, 0] and a["radius"] == 0.0 and a["cos_angle"] == 1.0
    assert b["direction"] == pytest.approx([0.0, 0.0, -1.0]) and b["radiance"] == [2.5, 2.5, 2.5]
    assert b["axis_v"] == pytest.approx([0.0, 2.0, 0.0]) and b["axis_u"] == pytest.approx([-0.5, 0.0, 0.0])
    assert np.cross(b["axis_u"], b["axis_v"]) == pytest.approx([0.0, 0.0, -1.0])
    # no direction or look_at: aims at the camera's look_at (the origin here): facing -x; 1 x 1 m, P / pi
    assert c["direction"] == pytest.approx([-1.0, 0.0, 0.0])
    assert c["radiance"] == pytest.approx([30 / math.pi, 20 / math.pi, 10 / math.pi], rel=1e-12)


def test_directional_and_render_light_sampling(write_job, tmp_path):
    d = _scene(write_job, tmp_path, [{"direction_to_light": [0.0, 0.0, 2.0], "irradiance": [1.0, 2.0, 3.0],
                                      "angular_radius_deg": 1.0}],
               render={"light_sampling": "bsdf"})
    (lt,) = d["lights"]
    assert lt == {"type": "directional", "direction": [0.0, 0.0, 1.0], "cos_angle": math.cos(math.radians(1.0)),
                  "irradiance": [1.0, 2.0, 3.0], "radiance": [0, 0, 0], "position": [0, 0, 0], "radius": 0.0,
                  "axis_u": [0, 0, 0], "axis_v": [0, 0, 0], "two_sided": False}
    assert d["render"]["light_sampling"] == "bsdf"


def test_rig_lights_reach_the_scene_in_render_space(write_job, tmp_path):
    d = _scene(write_job, tmp_path, None, scene={"rig": {"preset": "studio", "rotation_deg": 15.0}})
    job = d["job"]
    assert [lt["rig"] for lt in job["scene"]["lights"]] == ["key", "fill", "rim"]
    assert len(d["lights"]) == 3 and all(lt["type"] == "rect" for lt in d["lights"])
    dist = math.dist([10.0, 14.0, 4.0], CENTER)
    for rec, lt in zip(d["lights"], job["scene"]["lights"], strict=True):
        assert np.linalg.norm(rec["position"]) == pytest.approx(dist)          # the subject is the origin
        assert rec["position"] == pytest.approx(np.array(lt["position"]) - CENTER)
        assert rec["direction"] == pytest.approx(-np.array(rec["position"]) / dist)
        w, h = lt["size"]
        assert rec["radiance"] == pytest.approx([lt["power"] / (math.pi * w * h)] * 3, rel=1e-12)


def test_lights_out_of_a_job_change_no_geometry_key(write_job, tmp_path):
    a = _scene(write_job, tmp_path, [{"type": "sphere"}])
    b = _scene(write_job, tmp_path, [{"type": "rect", "two_sided": True}], scene={"rig": {}})
    assert a["geometry_key"] == b["geometry_key"]
