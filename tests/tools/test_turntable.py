"""Turntable orbit math (hairlook.batches.turntable): frame angles, the camera orbiting its target with distance and
height kept, a light's direction (or a sphere / rect light's position and facing) turned, the environment map and
the lookdev rig turned, frame 0 the base job, and specs refused naming the field."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from hairlook.batches.turntable import (
    TurntableError,
    TurntableSpec,
    check_job,
    frame_job,
    iter_frames,
    orbit_point,
    parse_spec,
    rotate,
)
from hairlook.schema.job import validate_job
from support import build_job


def _cam(job: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    c = job["scene"]["camera"]
    return np.array(c["position"]), np.array(c["look_at"]), np.array(c["up"])


def test_rotate_is_right_handed_and_keeps_length():
    assert rotate((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), 90.0) == pytest.approx((0.0, 1.0, 0.0), abs=1e-12)
    assert rotate((1.0, 0.0, 0.0), (0.0, 0.0, 2.0), -90.0) == pytest.approx((0.0, -1.0, 0.0), abs=1e-12)
    assert rotate((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), 90.0) == pytest.approx((1.0, 0.0, 0.0), abs=1e-12)
    v = (0.3, -1.7, 2.2)
    for deg in (0.0, 17.0, 180.0, 359.0):
        r = rotate(v, (1.0, 2.0, -0.5), deg)
        assert np.linalg.norm(r) == pytest.approx(np.linalg.norm(v), rel=1e-12)
    assert rotate(v, (0.0, 0.0, 1.0), 0.0) == v
    assert orbit_point((2.0, 1.0, 5.0), (1.0, 1.0, 5.0), (0.0, 0.0, 1.0), 180.0) == pytest.approx(
        (0.0, 1.0, 5.0), abs=1e-12)


def test_frame_zero_is_the_base_job_and_frame_k_is_at_k_degrees_over_n():
    base = build_job()
    spec = parse_spec({"frames": 8, "orbit": "camera"})
    assert frame_job(base, spec, 0) == base
    frames = list(iter_frames(base, spec))
    assert [a for _, a, _ in frames] == [k * 45.0 for k in range(8)]
    assert base == build_job()     # the base is not modified
    p0, target, up = _cam(base)
    axis = up / np.linalg.norm(up)
    r0 = p0 - target
    for k, angle, job in frames:
        p, t, u = _cam(job)
        assert np.array_equal(t, target) and np.allclose(u, up)
        r = p - target
        assert np.linalg.norm(r) == pytest.approx(np.linalg.norm(r0), rel=1e-9)     # distance kept
        assert r @ axis == pytest.approx(r0 @ axis, abs=1e-9)                      # height kept
        # the angle between the horizontal parts, signed about the axis
        h0, h = r0 - (r0 @ axis) * axis, r - (r @ axis) * axis
        got = math.degrees(math.atan2(np.cross(h0, h) @ axis, h0 @ h)) % 360.0
        assert got == pytest.approx(angle, abs=1e-7) or (k == 0 and got == pytest.approx(360.0))
        validate_job(job)
        # nothing else changed
        rest, rest_base = copy.deepcopy(job), copy.deepcopy(base)
        rest["scene"].pop("camera")
        rest_base["scene"].pop("camera")
        assert rest == rest_base


def test_partial_turn_negative_degrees_and_world_axis():
    base = build_job()
    spec = parse_spec({"frames": 4, "degrees": -90, "axis": "y"})
    assert [spec.angle(k) for k in range(4)] == [0.0, -22.5, -45.0, -67.5]
    p0, target, up0 = _cam(base)
    _, _, job = list(iter_frames(base, spec))[2]
    p, t, up = _cam(job)
    expect = np.array(rotate(tuple(p0 - target), (0.0, 1.0, 0.0), -45.0)) + target
    assert np.allclose(p, expect, atol=1e-9) and np.array_equal(t, target)
    assert np.allclose(up, rotate(tuple(up0), (0.0, 1.0, 0.0), -45.0), atol=1e-9)   # the camera turns rigidly
    assert p[1] == pytest.approx(p0[1])          # about y: the y coordinate is the height
    validate_job(job)


def test_up_axis_follows_the_camera_up_vector():
    base = build_job(scene={"camera": {"position": [0.0, 0.5, 4.0], "look_at": [0.0, 0.5, 0.0],
                                       "up": [0.0, 1.0, 0.0]}})
    job = frame_job(base, parse_spec({"frames": 4}), 1)
    p, _, up = _cam(job)
    assert np.allclose(p, [4.0, 0.5, 0.0], atol=1e-9) and np.allclose(up, [0.0, 1.0, 0.0])


def test_a_camera_left_to_defaults_is_written_out_and_turned():
    base = build_job()
    del base["scene"]["camera"]
    job = frame_job(base, parse_spec({"frames": 2}), 1)
    d = validate_job(build_job()).scene.camera     # build_job's camera is the schema default
    p, t, _ = _cam(job)
    assert np.allclose(t, d.look_at)
    assert np.allclose(p - t, -(np.array(d.position) - np.array(d.look_at)) * [1, 1, -1], atol=1e-9)
    validate_job(job)


def test_light_orbit_turns_only_the_chosen_light():
    lights = [{"type": "directional", "direction_to_light": [1.0, -1.0, 2.0], "irradiance": 3.0},
              {"type": "directional", "direction_to_light": [0.0, 0.0, 1.0], "irradiance": 1.0}]
    base = build_job(scene={"lights": lights})
    spec = parse_spec({"frames": 4, "orbit": "light", "light": 0})
    check_job(spec, validate_job(base))
    job = frame_job(base, spec, 1)
    assert job["scene"]["camera"] == base["scene"]["camera"]
    assert job["scene"]["lights"][1] == lights[1]
    assert job["scene"]["lights"][0]["direction_to_light"] == pytest.approx([1.0, 1.0, 2.0], abs=1e-12)
    assert job["scene"]["lights"][0]["irradiance"] == 3.0
    assert frame_job(base, spec, 0) == base
    d = np.array(frame_job(base, spec, 3)["scene"]["lights"][0]["direction_to_light"])
    assert np.linalg.norm(d) == pytest.approx(math.sqrt(6.0)) and d[2] == pytest.approx(2.0)


def test_light_orbit_of_default_lights():
    base = build_job()
    del base["scene"]["lights"]
    spec = parse_spec({"frames": 2, "orbit": "light"})
    assert spec.light == 0
    job = frame_job(base, spec, 1)
    assert job["scene"]["lights"][0]["direction_to_light"] == pytest.approx([-1.0, 1.0, 2.0], abs=1e-12)
    validate_job(job)


@pytest.mark.parametrize(("raw", "field", "words"), [
    ({"frames": 0}, "turntable.frames", "2..360"),
    ({"frames": 1}, "turntable.frames", "2..360"),
    ({"frames": 100000}, "turntable.frames", "2..360"),
    ({"frames": 2.0}, "turntable.frames", "integer"),
    ({"frames": True}, "turntable.frames", "integer"),
    ({}, "turntable.frames", "required"),
    ({"frames": 4, "orbit": "sideways"}, "turntable.orbit", "camera | light"),
    ({"frames": 4, "degrees": 0}, "turntable.degrees", "non-zero"),
    ({"frames": 4, "degrees": "360"}, "turntable.degrees", "number"),
    ({"frames": 4, "degrees": 1e9}, "turntable.degrees", "3600"),
    ({"frames": 4, "axis": "w"}, "turntable.axis", "up | x | y | z"),
    ({"frames": 4, "light": 0}, "turntable.light", "orbit 'light'"),
    ({"frames": 4, "orbit": "light", "light": -1}, "turntable.light", ">= 0"),
    ({"frames": 4, "fps": 0}, "turntable.fps", "1..50"),
    ({"frames": 4, "speed": 2}, "turntable", "speed"),
    ([4], "turntable", "object"),
])
def test_bad_specs_name_the_field_the_value_and_what_is_allowed(raw, field, words):
    with pytest.raises(TurntableError) as e:
        parse_spec(raw)
    assert str(e.value).startswith(field + ":") and words in str(e.value), str(e.value)
    if isinstance(raw, dict) and field != "turntable" and field.split(".")[1] in raw:
        assert repr(raw[field.split(".")[1]]) in str(e.value)


def test_frames_are_bounded_by_max_combinations_and_the_light_by_the_job():
    with pytest.raises(TurntableError, match=r"turntable\.frames: got 9; allowed: an integer 2\.\.8 .*"
                                             r"max_wedge_combinations"):
        parse_spec({"frames": 9}, max_frames=8)
    assert parse_spec({"frames": 8}, max_frames=8).frames == 8
    assert parse_spec({"frames": 360}, max_frames=10_000).frames == 360
    with pytest.raises(TurntableError, match="turntable.frames"):
        parse_spec({"frames": 2}, max_frames=1)
    spec = parse_spec({"frames": 4, "orbit": "light", "light": 1})
    with pytest.raises(TurntableError, match=r"turntable\.light: got 1; allowed: 0\.\.0 \(the job has 1 light"):
        check_job(spec, validate_job(build_job()))
    with pytest.raises(TurntableError, match="no lights"):
        check_job(spec, validate_job(build_job(scene={"lights": []})))
    check_job(parse_spec({"frames": 4}), validate_job(build_job(scene={"lights": []})))


def test_spec_defaults_round_trip():
    spec = parse_spec({"frames": 12})
    assert spec == TurntableSpec(frames=12, orbit="camera", degrees=360.0, axis="up", light=None, fps=24)
    assert parse_spec(spec.to_json()) == spec
    with pytest.raises(TurntableError, match="frame 12"):
        frame_job(build_job(), spec, 12)


# ------------------------------------------------------------------------------------------------ environment, rig
LATLONG = {"type": "latlong", "file": "sky.hdr", "rotation_deg": 300.0}


def test_environment_orbit_turns_the_map_and_wraps():
    base = build_job(scene={"environment": dict(LATLONG)})
    spec = parse_spec({"frames": 4, "orbit": "environment"})
    check_job(spec, validate_job(base))
    got = [frame_job(base, spec, k)["scene"]["environment"]["rotation_deg"] for k in range(4)]
    assert got == [300.0, 30.0, 120.0, 210.0]          # 390 and 480 and 570 wrapped into [-360, 360]
    job = frame_job(base, spec, 1)
    assert job["scene"]["camera"] == base["scene"]["camera"] and job["scene"]["lights"] == base["scene"]["lights"]
    validate_job(job)
    base["scene"]["environment"]["rotation_deg"] = -300.0
    neg = parse_spec({"frames": 4, "orbit": "environment", "degrees": -360, "axis": "z"})
    assert frame_job(base, neg, 1)["scene"]["environment"]["rotation_deg"] == -30.0     # -390 wrapped
    whole = parse_spec({"frames": 2, "orbit": "environment", "degrees": -720})
    assert frame_job(base, whole, 1) == base   # a whole number of turns is the base itself
    # the map left at its default rotation (0)
    base["scene"]["environment"].pop("rotation_deg")
    assert frame_job(base, spec, 1)["scene"]["environment"]["rotation_deg"] == 90.0


def test_rig_orbit_turns_the_rig_and_validation_moves_its_lights():
    base = build_job(scene={"rig": {"preset": "studio", "rotation_deg": 10.0}})
    del base["scene"]["lights"]
    spec = parse_spec({"frames": 4, "orbit": "rig"})
    check_job(spec, validate_job(base))
    jobs = [validate_job(frame_job(base, spec, k)) for k in range(4)]
    assert [j.scene.rig.rotation_deg for j in jobs] == [10.0, 100.0, 190.0, 280.0]
    target = np.array(jobs[0].scene.camera.look_at)
    k0 = np.array(jobs[0].scene.lights[0].position) - target
    k1 = np.array(jobs[1].scene.lights[0].position) - target
    assert jobs[0].scene.lights[0].rig == "key"
    assert np.allclose(k1, rotate(tuple(k0), (0.0, 0.0, 1.0), 90.0), atol=1e-7)
    assert jobs[1].scene.camera == jobs[0].scene.camera


def test_environment_and_rig_orbits_are_checked_against_the_job():
    with pytest.raises(TurntableError, match=r"turntable\.orbit: got 'environment'; .*'uniform'.*latlong"):
        check_job(parse_spec({"frames": 4, "orbit": "environment"}), validate_job(build_job()))
    with pytest.raises(TurntableError, match=r"turntable\.orbit: got 'rig'; the job has no scene\.rig"):
        check_job(parse_spec({"frames": 4, "orbit": "rig"}), validate_job(build_job()))


@pytest.mark.parametrize(("raw", "words"), [
    ({"frames": 4, "orbit": "environment", "axis": "x"}, "allowed with orbit 'environment': up | z"),
    ({"frames": 4, "orbit": "rig", "axis": "z"}, "allowed with orbit 'rig': up"),
])
def test_environment_and_rig_orbits_turn_about_their_own_axis(raw, words):
    with pytest.raises(TurntableError) as e:
        parse_spec(raw)
    assert str(e.value).startswith("turntable.axis:") and words in str(e.value) and repr(raw["axis"]) in str(e.value)
    with pytest.raises(TurntableError, match=r"turntable\.light: .*only with orbit 'light' \(orbit is 'rig'\)"):
        parse_spec({"frames": 4, "orbit": "rig", "light": 0})


def test_light_orbit_turns_sphere_and_rect_lights_about_the_target():
    lights = [{"type": "sphere", "position": [1.0, 0.0, 0.2], "radius": 0.2},
              {"type": "rect", "position": [0.0, -2.0, 1.0], "direction": [0.0, 1.0, 0.0]},
              {"type": "rect", "position": [0.0, -2.0, 1.0], "look_at": [1.0, 0.0, 0.2], "up": [0.0, 0.1, 1.0]},
              {"type": "rect", "position": [2.0, 0.0, 0.2]}]
    base = build_job(scene={"lights": lights})
    target = base["scene"]["camera"]["look_at"]
    assert target == [0.0, 0.0, 0.2]
    for i in range(4):
        spec = parse_spec({"frames": 4, "orbit": "light", "light": i})
        check_job(spec, validate_job(base))
        job = frame_job(base, spec, 1)
        assert [lt for j, lt in enumerate(job["scene"]["lights"]) if j != i] == \
            [lt for j, lt in enumerate(lights) if j != i]
        validate_job(job)
    turn = lambda i: frame_job(base, parse_spec({"frames": 4, "orbit": "light", "light": i}), 1)["scene"]["lights"][i]  # noqa: E731
    assert turn(0)["position"] == pytest.approx([0.0, 1.0, 0.2], abs=1e-12)
    assert turn(0)["radius"] == 0.2
    rect = turn(1)
    assert rect["position"] == pytest.approx([2.0, 0.0, 1.0], abs=1e-12)
    assert rect["direction"] == pytest.approx([-1.0, 0.0, 0.0], abs=1e-12) and rect["up"] == [0.0, 0.0, 1.0]
    aimed = turn(2)
    assert aimed["look_at"] == pytest.approx([0.0, 1.0, 0.2], abs=1e-12)
    assert aimed["up"] == pytest.approx([-0.1, 0.0, 1.0], abs=1e-12) and "direction" not in aimed
    # aiming at the target by default: only the position turns, the facing follows on validation
    default = turn(3)
    assert default["position"] == pytest.approx([0.0, 2.0, 0.2], abs=1e-12) and "look_at" not in default


def test_light_orbit_refuses_the_rigs_lights_and_counts_the_jobs_own():
    base = build_job(scene={"rig": {}, "lights": [{"type": "sphere"}]})
    job = validate_job(base)
    assert [lt.rig for lt in job.scene.lights] == [None, "key", "fill", "rim"]
    with pytest.raises(TurntableError, match=r"turntable\.light: got 1; that is the rig's key light .*orbit 'rig'"
                                             r".*own: 0\.\.0"):
        check_job(parse_spec({"frames": 4, "orbit": "light", "light": 1}), job)
    spec = parse_spec({"frames": 4, "orbit": "light", "light": 0})
    check_job(spec, job)
    # a validated document (rig lights listed, here first) still turns the job's own light
    doc = job.model_dump(mode="json")
    doc["scene"]["lights"].append(doc["scene"]["lights"].pop(0))
    frame = frame_job(doc, spec, 1)
    assert frame["scene"]["lights"][3]["position"] != doc["scene"]["lights"][3]["position"]
    assert frame["scene"]["lights"][:3] == doc["scene"]["lights"][:3]
