"""hairlook bench peer, lookdev lighting: the Blender export of every light type and of the lat-long environment.

Without Blender: the light objects and the world the export writes (types, power, soft falloff, frames, sizes,
the map's Mapping node against Blender's equirectangular convention), the peer scenes and their sky map. With the
peer venv's bpy (created on demand, as `hairlook bench peer` does) and hairpt: a map with one bright spot seen by a
camera aimed where our convention puts it lands in the middle of the frame in both renderers, at three rotations;
Blender's own convention (no Mapping) puts it in the mirrored direction."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hairlook.images.io import read_beauty
from hairlook.prepare.pipeline import light_record, prepare
from hairlook.schema.job import Job
from hairlook.tools import peer

T = np.array([300.0, -40.0, 7.0])   # the whole scene away from the world origin: render space != world


def _export(tmp_path: Path, lights: list[dict], environment: dict | None = None) -> tuple[dict, dict]:
    job = peer.peer_job(strands=20, segments=3, width=16, height=16, spp=1, bounces=1)
    job["scene"]["grooms"][0]["transform"] = {"translate": T.tolist()}
    job["scene"]["meshes"][0]["center"] = T.tolist()
    cam = job["scene"]["camera"]
    cam["position"] = (T + cam["position"]).tolist()
    cam["look_at"] = (T + cam["look_at"]).tolist()
    job["scene"]["lights"] = lights
    if environment is not None:
        job["scene"]["environment"] = environment
    (tmp_path / "job.json").write_text(json.dumps(job))
    scene_json = prepare(tmp_path / "job.json", tmp_path / "prepared")
    scene = json.loads(scene_json.read_text())
    cfg = json.loads(peer.export_prepared(scene_json, tmp_path / "peer", tmp_path / "peer.exr").read_text())
    return scene, cfg


def _columns(m: list[list[float]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    a = np.asarray(m, np.float64)
    assert np.allclose(a[3], [0, 0, 0, 1])
    return a[:3, 0], a[:3, 1], a[:3, 2], a[:3, 3]


def _rigid(m: list[list[float]]) -> None:
    r = np.asarray(m, np.float64)[:3, :3]
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)          # a rotation: Blender's -Z is then the emitting side


def test_sun_point_and_sphere_lights(tmp_path):
    lights = [{"type": "directional", "direction_to_light": [1, -2, 2], "irradiance": [3.0, 2.0, 1.5],
               "angular_radius_deg": 1.5},
              {"type": "sphere", "position": (T + [2, -3, 2.5]).tolist(), "radius": 0.25, "power": 800.0},
              {"type": "sphere", "position": (T + [0, 0, 5]).tolist(), "radius": 0.0, "power": [10, 20, 40]},
              {"type": "sphere", "position": (T + [1, 1, 3]).tolist(), "radius": 0.5, "radiance": 2.0}]
    scene, cfg = _export(tmp_path, lights)
    origin = np.asarray(scene["origin"])
    assert np.abs(origin).max() > 100
    sun, key, point, glow = cfg["lights"]
    assert sun["type"] == "SUN"
    assert sun["data"]["energy"] == pytest.approx(3.0) and sun["data"]["color"] == pytest.approx([1, 2 / 3, 0.5])
    assert sun["data"]["angle"] == pytest.approx(math.radians(3.0))          # Blender's angle is the diameter
    _rigid(sun["matrix_world"])
    np.testing.assert_allclose(_columns(sun["matrix_world"])[2], np.array([1, -2, 2]) / 3, atol=1e-12)
    for lt, job_light in ((key, lights[1]), (point, lights[2]), (glow, lights[3])):
        assert lt["type"] == "POINT"
        assert lt["data"]["use_soft_falloff"] is False                        # Blender's default is True
        assert lt["data"]["shadow_soft_size"] == job_light["radius"]
        np.testing.assert_allclose(_columns(lt["matrix_world"])[3] + origin, job_light["position"], atol=1e-9)
    assert key["data"]["energy"] == 800.0 and key["data"]["color"] == [1.0, 1.0, 1.0]
    assert point["data"]["energy"] == 40.0 and point["data"]["color"] == pytest.approx([0.25, 0.5, 1.0])
    # given by radiance: Blender's power of a sphere of that radiance, 4 pi^2 r^2 L
    assert glow["data"]["energy"] == pytest.approx(4 * math.pi ** 2 * 0.25 * 2.0)


def test_rect_lights_one_and_two_sided(tmp_path):
    fill = {"type": "rect", "name": "fill", "position": (T + [-3.5, -2.5, 0.8]).tolist(),
            "look_at": (T + [0, 0, 0.2]).tolist(), "up": [0, 0, 1], "size": [1.5, 0.5], "power": [45, 47, 52]}
    rim = {"type": "rect", "name": "rim", "position": (T + [0, 2, 4]).tolist(), "direction": [0, -1, -2],
           "up": [0, 0, 1], "size": [2.0, 0.3], "two_sided": True, "power": 280.0}
    panel = {"type": "rect", "position": (T + [3, 0, 1]).tolist(), "direction": [-1, 0, 0], "size": [0.4, 0.8],
             "radiance": 5.0}
    scene, cfg = _export(tmp_path, [fill, rim, panel])
    origin = np.asarray(scene["origin"])
    assert [lt["name"] for lt in cfg["lights"]] == ["fill", "rim", "rim_back", "rect2"]
    lf, lr, lb, lp = cfg["lights"]
    for lt in cfg["lights"]:
        assert lt["type"] == "AREA" and lt["data"]["shape"] == "RECTANGLE"
        assert lt["data"]["spread"] == pytest.approx(math.pi)                  # Lambertian, Blender's default
        _rigid(lt["matrix_world"])
    # the fill: its front (-Z) looks at its look_at, its height (local y) runs along up projected on its plane
    x, y, z, t = _columns(lf["matrix_world"])
    n = np.asarray(fill["look_at"]) - np.asarray(fill["position"])
    np.testing.assert_allclose(-z, n / np.linalg.norm(n), atol=1e-12)
    assert y[2] > 0 and abs(float(y @ z)) < 1e-12 and abs(x[2]) < 1e-12        # y upwards, x horizontal
    np.testing.assert_allclose(t + origin, fill["position"], atol=1e-9)
    assert (lf["data"]["size"], lf["data"]["size_y"]) == pytest.approx((1.5, 0.5))
    assert lf["data"]["energy"] == 52.0 and lf["data"]["color"] == pytest.approx([45 / 52, 47 / 52, 1.0])
    # two-sided: two area lights back to back at the same place, each with the whole power (power per face)
    d = np.array([0, -1, -2]) / math.sqrt(5)
    np.testing.assert_allclose(-_columns(lr["matrix_world"])[2], d, atol=1e-12)
    np.testing.assert_allclose(-_columns(lb["matrix_world"])[2], -d, atol=1e-12)
    np.testing.assert_allclose(_columns(lb["matrix_world"])[3], _columns(lr["matrix_world"])[3], atol=1e-12)
    assert lr["data"] == lb["data"] and lr["data"]["energy"] == 280.0
    assert (lr["data"]["size"], lr["data"]["size_y"]) == pytest.approx((2.0, 0.3))
    # given by radiance: Blender's power of a face of that radiance, pi w h L
    assert lp["data"]["energy"] == pytest.approx(math.pi * 0.4 * 0.8 * 5.0)
    np.testing.assert_allclose(-_columns(lp["matrix_world"])[2], [-1, 0, 0], atol=1e-12)


def _blender_uv(d: np.ndarray) -> np.ndarray:
    """Blender's equirectangular lookup of direction d (measured in test_map_orientation_in_cycles_and_ours:
    u = 0.5 at +x, growing clockwise seen from +z; v from the image's top row at +z)."""
    u = (0.5 - np.arctan2(d[..., 1], d[..., 0]) / (2 * np.pi)) % 1.0
    return np.stack([u, np.arccos(np.clip(d[..., 2], -1, 1)) / np.pi], axis=-1)


def _our_uv(d: np.ndarray, rot: float) -> np.ndarray:
    """Ours (shaders/envmap.glsl): u = 0 at +x turning towards +y, the map turned by rot about +z; v = 0 at +z."""
    u = ((np.arctan2(d[..., 1], d[..., 0]) - rot) / (2 * np.pi)) % 1.0
    return np.stack([u, np.arccos(np.clip(d[..., 2], -1, 1)) / np.pi], axis=-1)


def _mapping(world: dict, d: np.ndarray) -> np.ndarray:
    """Blender's Mapping node of vector type: the Euler XYZ rotation of (scale * d)."""
    from scipy.spatial.transform import Rotation

    m = world["mapping"]
    assert m["vector_type"] == "VECTOR"
    return Rotation.from_euler("xyz", m["rotation"]).apply(d * np.asarray(m["scale"]))


@pytest.mark.parametrize("rotation_deg", [0.0, -100.0, 45.0, 250.0])
def test_world_mapping_gives_our_lat_long_convention(rotation_deg):
    rng = np.random.default_rng(5)
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    env = {"type": "latlong", "file": "/maps/sky.exr", "radiance": [2.0, 2.0, 1.0],
           "rotation_rad": math.radians(rotation_deg)}
    w = peer.blender_world(env)
    assert (w["projection"], w["interpolation"]) == ("EQUIRECTANGULAR", "Linear")
    assert w["strength"] == 2.0 and w["tint"] == [1.0, 1.0, 0.5] and w["file"] == "/maps/sky.exr"
    got, want = _blender_uv(_mapping(w, d)), _our_uv(d, env["rotation_rad"])
    du = (got[:, 0] - want[:, 0] + 0.5) % 1.0 - 0.5                           # u wraps around
    assert np.abs(du).max() < 1e-9 and np.abs(got[:, 1] - want[:, 1]).max() < 1e-9
    # without the mirror Blender's map would run the other way round
    unmirrored = _blender_uv(d)
    assert np.abs((unmirrored[:, 0] - want[:, 0] + 0.5) % 1.0 - 0.5).max() > 0.4


def test_uniform_world():
    w = peer.blender_world({"type": "uniform", "radiance": [0.1, 0.2, 0.3], "file": None, "rotation_rad": 0.0})
    assert w == {"type": "uniform", "color": [0.1, 0.2, 0.3], "strength": 1.0}


def test_sky_map_puts_the_sun_where_stated_and_it_carries_most_power(tmp_path):
    img = peer.sky_map(512, 256)
    lum = img.mean(axis=2)
    rows, cols = np.nonzero(lum > 0.5 * lum.max())                  # the disc: 3 deg across, ~4 texels
    assert 4 <= rows.size <= 40
    assert (cols.mean() + 0.5) / 512 * 360 == pytest.approx(peer.SKY_SUN["phi_deg"], abs=0.3)
    assert (rows.mean() + 0.5) / 256 * 180 == pytest.approx(peer.SKY_SUN["theta_deg"], abs=0.3)
    split = peer.map_power_split(img)
    assert split["sun_share"] > 0.7
    # the disc's irradiance at normal incidence is what SKY_SUN says (within the texels' discretisation)
    luma = float(np.asarray(peer.SKY_SUN["color"]) @ peer.LUMA)
    assert split["sun"] == pytest.approx(peer.SKY_SUN["irradiance"] * luma, rel=0.05)
    path = peer.write_sky_map(tmp_path / "sky.exr", 512, 256)
    back = np.asarray(read_beauty(path), np.float64)
    np.testing.assert_allclose(back, img, rtol=1e-6)
    assert back[0].mean(axis=0)[2] > back[0].mean(axis=0)[0]          # the top row is the (blue) zenith
    np.testing.assert_allclose(back[-1].mean(axis=0), peer.SKY_GROUND, rtol=1e-5)


def _in_frame(camera: dict, p: np.ndarray) -> bool:
    pos, at, up = (np.asarray(camera[k], np.float64) for k in ("position", "look_at", "up"))
    f = (at - pos) / np.linalg.norm(at - pos)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    q = p - pos
    half = camera["sensor_width_mm"] / 2 / camera["focal_length_mm"]
    return bool(q @ f > 0 and abs(q @ r) / (q @ f) < half and abs(q @ u) / (q @ f) < half)


@pytest.mark.parametrize("name", peer.PEER_SCENES)
def test_peer_scenes_are_valid_jobs(tmp_path, name):
    job = peer.scene_job(name, tmp_path, 50, 4, 32, 32, 1, 2)
    j = Job.model_validate(job)
    kinds = sorted(lt.type for lt in j.scene.lights)
    if name == "hdri":
        assert kinds == [] and j.scene.environment.type == "latlong"
        assert j.scene.environment.rotation_deg == peer.HDRI_ROTATION_DEG
        assert Path(j.scene.environment.file) == (tmp_path / peer.SKY_MAP_NAME).resolve()
    elif name == "area":
        assert kinds == ["rect", "rect", "sphere"] and j.scene.environment.type == "uniform"
        cam = job["scene"]["camera"]
        records = [light_record(lt, np.zeros(3)) for lt in j.scene.lights]
        objects = peer.blender_lights(records, job["scene"]["lights"])
        assert [o["type"] for o in objects] == ["POINT", "AREA", "AREA", "AREA"]     # the rim is two-sided
        for o in objects:                        # every light, and every corner of a rect, outside the frame
            x, y, _, c = _columns(o["matrix_world"])
            assert not _in_frame(cam, c), o["name"]
            if o["type"] == "AREA":
                w, h = o["data"]["size"] / 2, o["data"]["size_y"] / 2
                for sx in (-1, 1):
                    for sy in (-1, 1):
                        assert not _in_frame(cam, c + sx * w * x + sy * h * y), o["name"]
    else:
        assert kinds == ["directional"]


def test_compare_references_and_reference_key_covers_the_map(tmp_path):
    rng = np.random.default_rng(1)
    c = rng.uniform(0.05, 1.0, size=(16, 16, 3))
    mask = np.zeros((16, 16), bool)
    mask[4:12, 4:12] = True
    ours = np.where(mask[..., None], 1.05 * c, c)         # the subject 5 % brighter, the environment the same
    got = peer.compare_references(ours, c, mask)
    assert got["delta_lum_subject"] == pytest.approx(0.05) and got["subject_fraction"] == 0.25
    assert 0 < got["delta_lum"] < 0.05 and got["rel_mse"] > 0
    assert peer.compare_references(ours, c)["delta_lum_subject"] is None
    job = peer.scene_job("hdri", tmp_path, 50, 4, 32, 32, 1, 2)
    k1 = peer.reference_key("cycles", job, 64)
    m = Path(job["scene"]["environment"]["file"])
    m.write_bytes(m.read_bytes() + b"\0")          # same path, other content: another reference
    assert peer.reference_key("cycles", job, 64) != k1


# ------------------------------------------------------------------------------------------------------------
# The map's orientation, rendered: Cycles (bpy, the exported world) and hairpt, the same spot map and rotations.
# ------------------------------------------------------------------------------------------------------------
def _spot_map(path: Path, phi_deg: float, theta_deg: float, w: int = 256, h: int = 128, radius_deg: float = 3.0):
    import OpenImageIO as oiio

    u, v = (np.arange(w) + 0.5) / w, (np.arange(h) + 0.5) / h
    phi, th = np.meshgrid(2 * np.pi * u, np.pi * v)
    d = np.stack([np.sin(th) * np.cos(phi), np.sin(th) * np.sin(phi), np.cos(th)], axis=-1)
    c = _direction(phi_deg, theta_deg)
    img = np.full((h, w, 3), 0.01, np.float32)
    img[(d @ c) > math.cos(math.radians(radius_deg))] = 10.0
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), oiio.ImageSpec(w, h, 3, "float"))
    out.write_image(img)
    out.close()


def _direction(phi_deg: float, theta_deg: float) -> np.ndarray:
    p, t = math.radians(phi_deg), math.radians(theta_deg)
    return np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)])


def _spot_offset(img: np.ndarray) -> tuple[float, float, int]:
    lum = np.asarray(img, np.float64).mean(axis=2)
    ys, xs = np.nonzero(lum > 0.5 * lum.max())
    return float(xs.mean() - (img.shape[1] - 1) / 2), float(ys.mean() - (img.shape[0] - 1) / 2), int(xs.size)


def _spot_job(tmp_path: Path, phi_deg: float, theta_deg: float, rot: float) -> tuple[str, dict]:
    """A camera aimed where our convention puts the spot of a map (turned by ``rot``) at nothing but the map."""
    name = f"p{phi_deg:g}_r{rot:g}"
    _spot_map(tmp_path / f"{name}.exr", phi_deg, theta_deg)
    look = _direction(phi_deg + rot, theta_deg)      # where our convention puts the spot, turned by rot
    job = {"scene": {"grooms": [],
                     "meshes": [{"source": "builtin:sphere", "radius": 0.01, "center": (-50 * look).tolist()}],
                     "camera": {"position": [0, 0, 0], "look_at": look.tolist(), "up": [0, 0, 1],
                                "focal_length_mm": 60, "sensor_width_mm": 36},   # 33 deg wide, 0.5 deg a pixel
                     "lights": [],
                     "environment": {"type": "latlong", "file": str(tmp_path / f"{name}.exr"),
                                     "radiance": [1, 1, 1], "rotation_deg": rot}},
           "render": {"width": 64, "height": 64, "spp": 4, "max_bounces": 1, "aovs": [], "reuse": False}}
    return name, job


SPOT_CASES = ((30.0, 60.0, 0.0), (30.0, 60.0, -100.0), (200.0, 100.0, 45.0))


def test_map_orientation_in_ours(tmp_path):
    """hairpt alone (the cheap half of the next test): the spot lands in the middle of the frame at each rotation."""
    from hairlook.renderer import render_job

    for phi_deg, theta_deg, rot in SPOT_CASES:
        name, job = _spot_job(tmp_path, phi_deg, theta_deg, rot)
        r = render_job(job, tmp_path / name, job_path=tmp_path / f"{name}.json", previews=False)
        dx, dy, n = _spot_offset(read_beauty(r.exr))
        assert n > 50 and math.hypot(dx, dy) < 1.5, (phi_deg, theta_deg, rot, dx, dy, n)


@pytest.mark.slow        # ~16 s: five Cycles renders (make test-all); Cycles in make test: test_cycles_light_units
def test_map_orientation_in_cycles_and_ours(tmp_path):
    from hairlook.renderer import require_hairpt

    py = peer.peer_python()
    env = dict(os.environ, HAIRLOOK_HAIRPT=require_hairpt())
    script = peer.BLENDER_SCRIPT_PATH
    for phi_deg, theta_deg, rot in SPOT_CASES:
        name, job = _spot_job(tmp_path, phi_deg, theta_deg, rot)
        jp = tmp_path / f"{name}.json"
        jp.write_text(json.dumps(job))
        r = subprocess.run([sys.executable, "-m", "hairlook", "render", str(jp), "--out", str(tmp_path / name),
                            "--quiet"], capture_output=True, text=True, env=env, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        cfg = peer.export_prepared(prepare(jp, tmp_path / f"{name}_prep"), tmp_path / f"{name}_peer",
                                   tmp_path / f"{name}_cycles.exr")
        r = subprocess.run([str(py), str(script), str(cfg)], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, (r.stdout + r.stderr)[-2000:]
        for who, exr in (("ours", tmp_path / name / "render.exr"), ("cycles", tmp_path / f"{name}_cycles.exr")):
            dx, dy, n = _spot_offset(read_beauty(exr))
            assert n > 50 and math.hypot(dx, dy) < 1.5, (who, phi_deg, theta_deg, rot, dx, dy, n)
        if rot == 0.0:   # Blender's own convention, no Mapping node: the spot is at 180 - phi, not at phi
            c = json.loads(cfg.read_text())
            c["world"]["mapping"] = {"vector_type": "VECTOR", "scale": [1, 1, 1], "rotation": [0, 0, 0]}
            for phi_b, seen in ((180.0 - phi_deg, True), (phi_deg, False)):
                c["camera"]["look_at"] = _direction(phi_b, theta_deg).tolist()
                c["output"] = str(tmp_path / f"{name}_plain_{phi_b:g}.exr")
                p = cfg.parent / f"plain_{phi_b:g}.json"          # beside the arrays it names
                p.write_text(json.dumps(c))
                r = subprocess.run([str(py), str(script), str(p)], capture_output=True, text=True, timeout=300)
                assert r.returncode == 0, (r.stdout + r.stderr)[-2000:]
                img = np.asarray(read_beauty(c["output"]))
                if seen:
                    dx, dy, n = _spot_offset(img)
                    assert n > 50 and math.hypot(dx, dy) < 1.5, (phi_b, dx, dy, n)
                else:
                    assert img.max() < 0.1
