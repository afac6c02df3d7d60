"""The job's lights (a union on 'type': directional, sphere, rect), render.light_sampling and the lookdev rig
(scene.rig, expanded into rect lights by the scene's validation): errors name the field, the value and what is
allowed; the rig's expansion is idempotent, follows rig.rotation_deg and gives the key its irradiance."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from hairlook.schema.job import JobError, RectLight, SphereLight, validate_job


def _err(data) -> str:
    with pytest.raises(JobError) as ei:
        validate_job(data)
    return str(ei.value)


def _lights(*lights, **scene) -> dict:
    return {"scene": {"lights": list(lights), **scene}}


def _dump(job) -> dict:
    return job.model_dump(mode="json")


# ------------------------------------------------------------------------------------------------ the union
def test_type_left_out_is_directional_and_unknown_types_are_named():
    job = validate_job(_lights({"irradiance": 2.0}))
    assert job.scene.lights[0].type == "directional" and job.scene.lights[0].irradiance == 2.0
    msg = _err(_lights({"type": "spot"}))
    assert "scene.lights.0.type:" in msg and "'sphere'" in msg and "'rect'" in msg and '(got "spot")' in msg
    msg = _err(_lights({"type": 3}))
    assert "scene.lights.0.type:" in msg and "(got 3)" in msg
    # a field of another type is unknown here
    msg = _err(_lights({"type": "directional", "radius": 1.0}))
    assert "scene.lights.0.radius" in msg and "unknown field" in msg
    msg = _err(_lights({"type": "sphere", "size": [1, 1]}))
    assert "scene.lights.0.size" in msg and "unknown field" in msg


@pytest.mark.parametrize("light, path, value, allowed", [
    ({"type": "sphere", "radius": -0.1}, "scene.lights.0.radius", "-0.1", "[0.0, 1000000.0]"),
    ({"type": "sphere", "radius": 2e6}, "scene.lights.0.radius", "2000000.0", "[0.0, 1000000.0]"),
    ({"type": "sphere", "power": -1}, "scene.lights.0.power", "-1", "[0.0, 1000000000000.0]"),
    ({"type": "sphere", "power": [1, 2, -3]}, "scene.lights.0.power.2", "-3", "[0.0, 1000000000000.0]"),
    ({"type": "sphere", "radiance": -2}, "scene.lights.0.radiance", "-2", "[0.0, 1000000000000.0]"),
    ({"type": "sphere", "position": [0, 0, 2e6]}, "scene.lights.0.position.2", "2000000.0",
     "[-1000000.0, 1000000.0]"),
    ({"type": "rect", "size": [0, 1]}, "scene.lights.0.size.0", "0", "(0.0, 1000000.0]"),
    ({"type": "rect", "size": [1, 1e7]}, "scene.lights.0.size.1", "10000000.0", "(0.0, 1000000.0]"),
    ({"type": "rect", "power": 1e13}, "scene.lights.0.power", "10000000000000.0", "[0.0, 1000000000000.0]"),
    ({"type": "directional", "angular_radius_deg": 50}, "scene.lights.0.angular_radius_deg", "50",
     "[0.0, 45.0]"),
])
def test_light_ranges_name_the_field_value_and_range(light, path, value, allowed):
    msg = _err(_lights(light))
    assert f"{path}:" in msg and f"(got {value})" in msg and allowed in msg, msg


@pytest.mark.parametrize("light, path, words", [
    ({"type": "sphere", "power": 10, "radiance": 1}, "scene.lights.0.radiance", "mutually exclusive"),
    ({"type": "sphere", "radius": 0, "radiance": 1}, "scene.lights.0.radiance", "radius > 0"),
    ({"type": "rect", "power": 10, "radiance": [1, 1, 1]}, "scene.lights.0.radiance", "mutually exclusive"),
    ({"type": "rect", "direction": [0, 0, 0]}, "scene.lights.0.direction", "non-zero"),
    ({"type": "rect", "direction": [0, 1, 0], "look_at": [0, 0, 0]}, "scene.lights.0.look_at",
     "mutually exclusive"),
    ({"type": "rect", "position": [1, 1, 1], "look_at": [1, 1, 1]}, "scene.lights.0.look_at", "differ"),
    ({"type": "rect", "position": [0, 0, 0.2]}, "scene.lights.0.look_at", "scene.camera.look_at"),
    ({"type": "rect", "direction": [0, 0, -1]}, "scene.lights.0.up", "parallel"),
    ({"type": "rect", "position": [0, 0, 5], "look_at": [0, 0, 1]}, "scene.lights.0.up", "parallel"),
    ({"type": "rect", "direction": [1, 0, 0], "up": [0, 0, 0]}, "scene.lights.0.up", "non-zero"),
    ({"type": "rect", "two_sided": 1}, "scene.lights.0.two_sided", "boolean"),
    ({"type": "sphere", "name": ""}, "scene.lights.0.name", "at least 1"),
    ({"type": "rect", "name": "n" * 65}, "scene.lights.0.name", "at most 64"),
    ({"type": "directional", "rig": "back"}, "scene.lights.0.rig", "'key', 'fill' or 'rim'"),
])
def test_light_rules_name_the_field(light, path, words):
    msg = _err(_lights(light))
    assert f"{path}:" in msg and words in msg, msg


def test_sphere_and_rect_defaults():
    job = validate_job(_lights({"type": "sphere"}, {"type": "sphere", "radius": 0},
                               {"type": "sphere", "radiance": [1, 2, 3]}, {"type": "rect"}))
    s, p, r, rect = job.scene.lights
    assert isinstance(s, SphereLight) and s.power == 100.0 and s.radiance is None and s.radius == 0.1
    assert p.radius == 0.0 and p.power == 100.0
    assert r.power is None and r.radiance == (1.0, 2.0, 3.0)
    # a rect given neither direction nor look_at aims at the camera's target, written into the validated job
    assert isinstance(rect, RectLight) and rect.look_at == job.scene.camera.look_at and rect.direction is None
    assert rect.power == 100.0 and rect.size == (1.0, 1.0) and rect.two_sided is False and rect.up == (0, 0, 1)
    assert validate_job(_dump(job)) == job
    cam = {"position": [0, -5, 1], "look_at": [0, 0, 1], "up": [0, 0, 1]}
    aimed = validate_job(_lights({"type": "rect", "position": [3, 0, 1]}, camera=cam)).scene.lights[0]
    assert aimed.look_at == (0, 0, 1) and np.allclose(aimed.facing(), [-1, 0, 0])
    assert validate_job(_lights({"type": "rect", "direction": [0, 2, 0]})).scene.lights[0].look_at is None


def test_render_light_sampling():
    assert validate_job({}).render.light_sampling == "mis"
    for mode in ("mis", "bsdf", "light"):
        assert validate_job({"render": {"light_sampling": mode}}).render.light_sampling == mode
    msg = _err({"render": {"light_sampling": "nee"}})
    assert "render.light_sampling:" in msg and "'mis', 'bsdf' or 'light'" in msg and '(got "nee")' in msg


def test_at_most_16_lights():
    validate_job(_lights(*[{"type": "sphere"}] * 16))
    msg = _err(_lights(*[{"type": "sphere"}] * 17))
    assert "scene.lights:" in msg and "16" in msg


# ------------------------------------------------------------------------------------------------ the rig
CAM = {"position": [0.0, -4.0, 0.2], "look_at": [0.0, 0.0, 0.2], "up": [0.0, 0.0, 1.0]}


def _rig(rig=None, **scene) -> dict:
    return {"scene": {"camera": copy.deepcopy(CAM), "rig": {} if rig is None else rig, **scene}}


def _by_role(job) -> dict:
    return {light.rig: light for light in job.scene.lights if light.rig}


def _irradiance_at(light, point, n=400) -> float:
    """E at ``point`` on a surface facing the rect, integrated numerically over its area (L = P / (pi w h), the
    Cycles convention measured in tests/prepare/test_cycles_light_units.py)."""
    c, s = np.array(light.position), np.array(point)
    f = s - c
    d = np.linalg.norm(f)
    nrm = f / d
    up = np.array(light.up)
    v = up - (up @ nrm) * nrm
    v /= np.linalg.norm(v)
    u = np.cross(v, nrm)
    w, h = light.size
    radiance = light.power / (math.pi * w * h)
    a = ((np.arange(n) + 0.5) / n - 0.5)
    pts = c + a[:, None, None] * w * u + a[None, :, None] * h * v
    r = s - pts
    dist = np.linalg.norm(r, axis=-1)
    cos_l = (r @ nrm) / dist      # at the light, its normal nrm
    cos_r = cos_l                 # at the receiver, which faces the light: its normal is -nrm
    return float(radiance * (cos_l * cos_r / dist ** 2).sum() * (w / n) * (h / n))


def test_studio_rig_places_key_fill_rim_from_the_camera():
    job = validate_job(_rig())
    lights = job.scene.lights
    # no default directional light beside a rig; key, fill, rim in that order, named and tagged
    assert [(lt.type, lt.rig, lt.name) for lt in lights] == [("rect", "key", "rig key"), ("rect", "fill", "rig fill"),
                                                            ("rect", "rim", "rig rim")]
    s, d = np.array(CAM["look_at"]), 4.0
    roles = _by_role(job)
    for role, (az, el) in {"key": (45, 30), "fill": (-60, 10), "rim": (180, 35)}.items():
        lt = roles[role]
        p = np.array(lt.position) - s
        assert np.linalg.norm(p) == pytest.approx(d)
        assert math.degrees(math.asin(p[2] / d)) == pytest.approx(el)
        # azimuth from the camera's side (-y), right-handed about +z: +45 is towards +x, the camera's right
        got = math.degrees(math.atan2(p[0], -p[1]))
        assert math.remainder(got - az, 360.0) == pytest.approx(0.0, abs=1e-6)
        assert lt.look_at == tuple(CAM["look_at"]) and lt.up == (0, 0, 1)
    assert roles["key"].size == pytest.approx((0.5 * d, 0.5 * d))
    assert roles["key"].position[0] > 0   # camera right
    w, h = roles["rim"].size
    assert w < h and w < roles["key"].size[0]   # a narrow strip
    assert roles["fill"].size[0] * roles["fill"].size[1] > roles["key"].size[0] * roles["key"].size[1]


def test_rig_powers_give_the_key_3_w_per_m2_and_the_ratios():
    job = validate_job(_rig({"strength": 2.0, "fill_ratio": 0.5, "rim_ratio": 1.25}))
    roles = _by_role(job)
    s = CAM["look_at"]
    assert _irradiance_at(roles["key"], s) == pytest.approx(6.0, rel=1e-3)
    assert _irradiance_at(roles["fill"], s) == pytest.approx(3.0, rel=1e-3)
    assert _irradiance_at(roles["rim"], s) == pytest.approx(7.5, rel=1e-3)
    # P = pi w h E / F, F the on-axis factor: the key, 2 m x 2 m at 4 m (x = y = 0.25), numbers from the formula
    f = 2 * 2 * (0.25 / math.sqrt(1.0625)) * math.atan(0.25 / math.sqrt(1.0625))
    assert roles["key"].power == pytest.approx(math.pi * 2 * 2 * 6.0 / f, rel=1e-12)
    assert roles["key"].power == pytest.approx(326.630002, rel=1e-6)


def test_rig_expansion_is_idempotent_and_drops_stale_rig_lights():
    for doc in (_rig(), _rig({"preset": "studio", "rim": False, "rotation_deg": 30}),
                _rig(lights=[{"type": "sphere", "name": "practical"}]),
                _rig({"preset": "hdri"}, environment={"type": "latlong", "file": "sky.hdr"})):
        once = validate_job(doc)
        assert validate_job(_dump(once)) == once
        assert validate_job(_dump(validate_job(_dump(once)))) == once
    # rig lights in a document are the rig's: dropped and made again (edited ones too)
    once = validate_job(_rig(lights=[{"type": "sphere"}]))
    doc = _dump(once)
    doc["scene"]["lights"][1]["power"] = 1.0
    doc["scene"]["lights"].insert(0, doc["scene"]["lights"].pop(2))     # order does not matter
    assert validate_job(doc) == once
    # without scene.rig, a light tagged with a role is dropped as well
    doc = _dump(once)
    doc["scene"]["rig"] = None
    assert [lt.type for lt in validate_job(doc).scene.lights] == ["sphere"]
    # the job's own lights come first and stay as given
    assert [lt.rig for lt in once.scene.lights] == [None, "key", "fill", "rim"]


def test_rig_rotation_moves_the_lights_about_camera_up():
    base = validate_job(_rig())
    turned = validate_job(_rig({"rotation_deg": 90}))
    s = np.array(CAM["look_at"])
    for a, b in zip(base.scene.lights, turned.scene.lights, strict=True):
        pa, pb = np.array(a.position) - s, np.array(b.position) - s
        expect = np.array([-pa[1], pa[0], pa[2]])   # +90 deg about +z
        assert np.allclose(pb, expect, atol=1e-7)
        assert a.power == pytest.approx(b.power) and a.size == b.size
    # a whole turn is the same rig
    full = validate_job(_rig({"rotation_deg": 360}))
    for a, b in zip(base.scene.lights, full.scene.lights, strict=True):
        assert np.allclose(a.position, b.position, atol=1e-7)


def test_rig_follows_a_tilted_camera_up():
    cam = {"position": [0.0, 0.2, -4.0], "look_at": [0.0, 0.2, 0.0], "up": [0.0, 1.0, 0.0]}
    job = validate_job({"scene": {"camera": cam, "rig": {"rim": False}}})
    key = _by_role(job)["key"]
    p = np.array(key.position) - np.array(cam["look_at"])
    assert math.degrees(math.asin(p[1] / 4.0)) == pytest.approx(30.0)   # elevation along +y, the camera's up
    assert key.up == (0.0, 1.0, 0.0)


def test_hdri_rig_needs_a_latlong_map_and_adds_only_the_rim():
    msg = _err(_rig({"preset": "hdri"}))
    assert "scene.rig:" in msg and "latlong" in msg and "'uniform'" in msg
    env = {"type": "latlong", "file": "sky.hdr"}
    job = validate_job(_rig({"preset": "hdri"}, environment=env))
    assert [lt.rig for lt in job.scene.lights] == ["rim"]
    assert validate_job(_rig({"preset": "hdri", "rim": False}, environment=env)).scene.lights == []
    assert [lt.rig for lt in validate_job(_rig({"fill_ratio": 0, "rim_ratio": 0})).scene.lights] == ["key"]


@pytest.mark.parametrize("rig, path, value, allowed", [
    ({"strength": 0}, "scene.rig.strength", "0", "(0.0, 1000.0]"),
    ({"strength": 1e4}, "scene.rig.strength", "10000.0", "(0.0, 1000.0]"),
    ({"rotation_deg": -400}, "scene.rig.rotation_deg", "-400", "[-360.0, 360.0]"),
    ({"fill_ratio": -0.1}, "scene.rig.fill_ratio", "-0.1", "[0.0, 10.0]"),
    ({"rim_ratio": 11}, "scene.rig.rim_ratio", "11", "[0.0, 10.0]"),
])
def test_rig_ranges(rig, path, value, allowed):
    msg = _err(_rig(rig))
    assert f"{path}:" in msg and f"(got {value})" in msg and allowed in msg, msg


def test_rig_fields_are_checked():
    msg = _err(_rig({"preset": "three_point"}))
    assert "scene.rig.preset:" in msg and "'studio' or 'hdri'" in msg
    msg = _err(_rig({"rim": "yes"}))
    assert "scene.rig.rim:" in msg
    msg = _err(_rig({"colour": 1}))
    assert "scene.rig.colour" in msg and "unknown field" in msg


def test_rig_beyond_16_lights_is_refused_with_the_counts():
    validate_job(_rig(lights=[{"type": "sphere"}] * 13))
    msg = _err(_rig(lights=[{"type": "sphere"}] * 14))
    assert "scene.rig:" in msg and "adds 3 light(s) to the 14" in msg and "17 in all" in msg and "16" in msg
    # without the rim it fits
    validate_job(_rig({"rim": False}, lights=[{"type": "sphere"}] * 14))


def test_rig_light_that_cannot_be_placed_is_an_error():
    far = {"position": [0.0, -9.0e5, 0.0], "look_at": [0.0, 9.0e5, 0.0], "up": [0.0, 0.0, 1.0]}
    msg = _err({"scene": {"camera": far, "rig": {}}})
    assert "scene.rig:" in msg and "cannot be placed" in msg and "position" in msg
