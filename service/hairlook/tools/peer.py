"""`hairlook bench peer`: the same scene rendered by the renderer a user would pick instead, Blender Cycles.

The prepared scene (the groom exactly as hairpt gets it: strands as polylines with a radius per point, the head
mesh, camera, lights, environment, melanin material) is exported (``peer_scene.json`` and ``.npy`` arrays) for
the Blender script ``peer_blender.py`` beside this module, which runs with the peer venv's python (`import bpy`,
the PyPI wheel ``bpy==5.0.1``, its own venv with numpy < 2, created on demand; default ``<repo>/.venv-peer``,
gitignored). Cycles renders it on the CPU with:

* curves: ``THICK_LINEAR`` (Cycles' linear swept spheres), poly curve type, per-point ``radius`` attribute;
* hair: Principled Hair BSDF, ``CHIANG`` model, melanin parametrization (Blender's melanin is the same
  normalised concentration as ours), Roughness = beta_m, Radial Roughness = beta_n, Offset = cuticle tilt, IOR;
* head: Diffuse BSDF (Lambert) with the mesh albedo;
* camera: same position / look-at / up, focal length and sensor width (horizontal fit);
* lights (:func:`blender_lights`, the job's power in W being Blender's Power): directional = a Sun whose Strength
  in W/m^2 is our irradiance, angle = 2 x our angular radius; sphere = a Point light of that power, radius = ours,
  soft falloff off (Blender's default soft falloff darkens receivers near the light, not the physical sphere we
  render); rect = an Area light, shape RECTANGLE, size = [w, h], spread 180 deg (Lambertian), one-sided, its -Z
  along our facing normal; two_sided = two such lights back to back, the power per face;
* world (:func:`blender_world`): uniform = a Background of our radiance (strength 1); latlong = an Environment
  Texture (equirectangular, Linear interpolation, the map as scene-linear Rec.709) times our radiance multiplier
  (Background Strength), fed the ray direction through a Mapping node: Blender's equirectangular has u = 0.5 at
  +x with u growing clockwise seen from +z (u = 0.5 - atan2(y, x) / 2 pi), ours u = 0 at +x growing towards +y
  (u = (atan2(y, x) - rotation) / 2 pi), v = 0 at +z in both (the file's top row): the direction is mirrored
  (y -> -y) and turned by pi + rotation about +z (measured with bpy 5.0.1: tests/tools/test_peer_lights.py);
* the same spp (no adaptive sampling, no denoising), every bounce limit = our bounce count, blur_glossy 0,
  no clamping, box pixel filter of width 1 (ours jitters uniformly inside the pixel), the same resolution.

Both whole processes are timed (`hairlook render JOB` for ours: preparation, BVH, pipeline, rendering and
image output; the Blender script for Cycles: bpy import, scene construction, BVH, rendering and EXR output),
interleaved A B A B, median of N runs; the ratio is ours / Cycles. Both images are written side by side
(`peer_side_by_side.png`, same sRGB preview transform) for a visual check.

Time to equal quality (:func:`run_quality`, on by default, ``--no-quality`` skips it): the user-facing comparison,
each renderer at its own best settings and judged against its own converged image.

* references: each renderer renders the same scene at ``--reference-spp`` samples (default 16 x the largest sweep
  spp), as two halves with independent seeds; their mean is the reference and rel_mse(half, mean) its own noise.
  Cached under ``OUT/cache/peer_reference/<renderer>-<key>/`` (``--cache``), the key covering the scene, the spp and
  the renderer version (hairpt binary + shaders as in ``hairlook trade``; bpy version + the Blender script) and the
  hairlook version. The rel-MSE between the two references is the bias between the renderers;
* sweep: ``--quality-spp`` (default 1,2,4,8,16,32), eight variants (:data:`VARIANTS`), each un-denoised and
  denoised: ours with its defaults (Russian roulette from bounce 3, the schema default) and with
  ``render.denoise`` (OIDN through pyoidn on the beauty alone: our N AOV as a guide makes OIDN worse on hair,
  :func:`ours_quality_job`); ours with adaptive sampling (``render.adaptive`` = OURS_ADAPTIVE: threshold 0.01 like
  Blender's default, min_spp 16 clamped to the spp, the spp as the cap; none at 1 spp, where min_spp 2 cannot
  fit); Cycles uniform (adaptive sampling off) and Cycles with adaptive sampling (Blender's threshold 0.01 and its
  automatic minimum, the spp as its maximum), both also with its OpenImageDenoise
  denoiser (albedo + normal guides; the bpy 5.0.1 wheel has OIDN: ``_cycles.with_openimagedenoise``). Whole
  processes as above, median of ``--runs``, ours and Cycles interleaved; rel-MSE
  (``hairlook.quality.metrics.rel_mse``) and FLIP (``hairlook.quality.metrics.flip_error``) of each image against
  its renderer's reference;
* target: ``--target-rel-mse``, default the rel-MSE ours reaches un-denoised at ``--spp`` (the equal-samples run's
  image: "how long does each renderer need for the quality of our 16-spp image"). The time to reach it is
  interpolated log-log between the two sweep points (in spp order) that bracket it; never extrapolated ("not
  reached within the sweep"; a target met by the first point reports that point's time, an upper bound). Ratios
  ours / Cycles: un-denoised, denoised and best variant of each (ours uniform against Cycles adaptive, the
  original pairing), ours uniform / Cycles uniform and ours adaptive / Cycles adaptive (``uniform_*``,
  ``adaptive_*``).

Outputs: ``peer.json`` (the equal-samples result plus ``quality``), BMF (``--json``; ``peer/*`` and
``peer_quality/<variant>`` with ``time_to_target_s``, ``wall_s_spp<N>``, ``rel_mse_spp<N>``, ``flip_spp<N>``,
``peer_quality/ratio``, ``peer_quality/reference``) and ``peer_quality.png`` (rel-MSE vs wall time, log-log).
``--quick``: a tiny scene (400 strands x 8 segments, 48 x 48, 4 bounces), 1,2,4,8 spp, one run.

Scenes (``--scene``, :func:`peer_job`): ``standard`` (one sun and a uniform sky, the default), ``hdri`` (lit only
by a sun-and-sky lat-long map that :func:`write_sky_map` writes into OUT, turned by ``rotation_deg``) and ``area``
(a studio: a sphere key, a rect fill, a two-sided rect rim and a dim uniform environment). The quality sweep also
compares the two converged references directly: ``references_compared`` (delta of mean luminance, over the
whole frame and over the groom and head, FLIP).
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

import hairlook
from hairlook.config import settings, source_checkout
from hairlook.images.denoise import read_denoised
from hairlook.images.io import read_beauty
from hairlook.prepare.pipeline import prepare
from hairlook.quality.fingerprint import renderer_fingerprint
from hairlook.quality.metrics import flip_error, rel_mse  # one rel-MSE / FLIP as `hairlook trade`
from hairlook.renderer import require_hairpt

BPY_VERSION = "5.0.1"


def default_peer_venv() -> Path:
    """$HAIRLOOK_PEER_VENV, else .venv-peer in a source checkout, else ~/.cache/hairlook/venv-peer."""
    named = settings().peer_venv
    if named:
        return Path(named)
    root = source_checkout()
    return root / ".venv-peer" if root is not None else Path.home() / ".cache" / "hairlook" / "venv-peer"


PEER_SCENES = ("standard", "hdri", "area")
SKY_MAP_NAME = "peer_sky.exr"
# The hdri scene's map: the sun's centre in the map's own frame (theta from +z, phi from +x towards +y), its
# angular radius, its irradiance at normal incidence (W/m^2) and colour; the sky gradient and the ground.
SKY_SUN = {"theta_deg": 40.0, "phi_deg": 30.0, "radius_deg": 1.5, "irradiance": 8.0, "color": (1.0, 0.93, 0.82)}
SKY_ZENITH, SKY_HORIZON, SKY_GROUND = (0.10, 0.16, 0.32), (0.32, 0.36, 0.42), (0.06, 0.05, 0.04)
HDRI_ROTATION_DEG = -100.0   # turns the map's sun (phi 30) to phi -70: the camera (at phi -90) sees it front-right
LUMA = np.array([0.2126, 0.7152, 0.0722])   # Rec. 709 luminance


def peer_job(strands: int, segments: int, width: int, height: int, spp: int, bounces: int,
             radius: float = 0.002, scene: str = "standard", env_map: str | Path | None = None) -> dict[str, Any]:
    """The peer scene: the bench groom (straight strands on a sphere head), Chiang hair, and the lighting of
    ``scene``: ``standard`` one sun and a uniform sky; ``hdri`` only the lat-long map ``env_map`` (a
    :func:`write_sky_map` map), turned by HDRI_ROTATION_DEG; ``area`` a studio of a sphere key, a rect fill, a
    two-sided rect rim (all outside the frame) and a dim uniform environment."""
    if scene not in PEER_SCENES:
        raise SystemExit(f"hairlook bench peer: unknown scene {scene!r}; allowed: {', '.join(PEER_SCENES)}")
    if scene == "standard":
        lights: list[dict[str, Any]] = [{"type": "directional", "direction_to_light": [1, -1, 2], "irradiance": 3.0}]
        environment: dict[str, Any] = {"type": "uniform", "radiance": [0.5, 0.5, 0.5]}
    elif scene == "hdri":
        if env_map is None:
            raise SystemExit("hairlook bench peer: the hdri scene needs its map (write_sky_map)")
        lights = []
        environment = {"type": "latlong", "file": str(env_map), "radiance": [1.0, 1.0, 1.0],
                       "rotation_deg": HDRI_ROTATION_DEG}
    else:
        # irradiance at the subject (origin): key ~3 W/m^2 (P / (4 pi d^2)), fill ~0.75, rim ~4.5 (P / (pi d^2))
        lights = [
            {"type": "sphere", "name": "key", "position": [2.5, -3.0, 2.5], "radius": 0.25, "power": 800.0},
            {"type": "rect", "name": "fill", "position": [-3.5, -2.5, 0.8], "look_at": [0.0, 0.0, 0.2],
             "size": [1.5, 1.5], "power": [45.0, 47.0, 52.0]},
            {"type": "rect", "name": "rim", "position": [0.0, 2.0, 4.0], "look_at": [0.0, 0.0, 0.5],
             "size": [1.5, 0.3], "two_sided": True, "power": 280.0},
        ]
        environment = {"type": "uniform", "radiance": [0.05, 0.05, 0.05]}
    return {
        "scene": {
            "grooms": [{"source": f"builtin:straight?strands={strands}&segments={segments}&seed=3&radius={radius}",
                        "material": {"model": "chiang", "melanin": 0.5, "melanin_redness": 0.0,
                                     "longitudinal_roughness": 0.3, "azimuthal_roughness": 0.3,
                                     "cuticle_tilt_deg": 2.0, "ior": 1.55}}],
            "meshes": [{"source": "builtin:sphere", "radius": 1.0, "albedo": [0.18, 0.18, 0.18]}],
            "camera": {"position": [0, -4.5, 0.6], "look_at": [0, 0, 0.2], "up": [0, 0, 1],
                       "focal_length_mm": 40, "sensor_width_mm": 36},
            "lights": lights,
            "environment": environment,
        },
        "render": {"width": width, "height": height, "spp": spp, "max_bounces": bounces,
                   "max_opaque_bounces": bounces, "seed": 1, "aovs": [], "reuse": False,   # a timing
                   "roulette_start": 1},  # Cycles: RR after min_light_bounces = 0, i.e. from bounce 1
    }


def sky_map(width: int = 1024, height: int = 512, sun: dict | None = None) -> np.ndarray:
    """A sun-and-sky lat-long map (height x width x 3, float32) in our convention (+z up, u = 0 at +x turning
    towards +y, v = 0 at +z, texel centres at (i + 0.5) / size): a sky from SKY_HORIZON to SKY_ZENITH (by the
    square root of the elevation's sine), SKY_GROUND below the horizon, and a sun disc (4 x 4 supersampled) of
    uniform radiance E / (pi sin^2 r), E its irradiance at normal incidence, r its angular radius: the sun carries
    most of the map's power (:func:`map_power_split`)."""
    sun = {**SKY_SUN, **(sun or {})}
    ss = 4
    u = (np.arange(width * ss) + 0.5) / (width * ss)
    v = (np.arange(height * ss) + 0.5) / (height * ss)
    phi, theta = np.meshgrid(2 * np.pi * u, np.pi * v)
    d = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1)
    z = d[..., 2:3]
    t = np.sqrt(np.clip(z, 0.0, 1.0))
    sky = np.where(z > 0, (1 - t) * np.asarray(SKY_HORIZON) + t * np.asarray(SKY_ZENITH), np.asarray(SKY_GROUND))
    st, sp = math.radians(sun["theta_deg"]), math.radians(sun["phi_deg"])
    sd = np.array([math.sin(st) * math.cos(sp), math.sin(st) * math.sin(sp), math.cos(st)])
    r = math.radians(sun["radius_deg"])
    disc = (d @ sd) >= math.cos(r)
    radiance = sun["irradiance"] / (math.pi * math.sin(r) ** 2)
    img = np.where(disc[..., None], radiance * np.asarray(sun["color"]), sky)
    return img.reshape(height, ss, width, ss, 3).mean(axis=(1, 3)).astype(np.float32)


def map_power_split(img: np.ndarray, sun: dict | None = None) -> dict[str, float]:
    """The map's luminance integrated over the sphere (W m^-2: its irradiance on a small sphere, x 4), the part of
    it inside the sun disc (and its edge texels) and that part's share."""
    sun = {**SKY_SUN, **(sun or {})}
    h, w = img.shape[:2]
    theta = (np.arange(h) + 0.5) / h * np.pi
    domega = (2 * np.pi / w) * (np.pi / h) * np.sin(theta)[:, None]
    lum = img @ LUMA
    st, sp = math.radians(sun["theta_deg"]), math.radians(sun["phi_deg"])
    phi = (np.arange(w) + 0.5) / w * 2 * np.pi
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    cosd = (np.sin(th) * np.cos(ph) * math.sin(st) * math.cos(sp) + np.sin(th) * np.sin(ph) * math.sin(st)
            * math.sin(sp) + np.cos(th) * math.cos(st))
    near = cosd >= math.cos(math.radians(sun["radius_deg"]) + 2 * math.pi / w)   # the disc and its edge texels
    total = float((lum * domega).sum())
    return {"total": total, "sun": float((lum * domega)[near].sum()),
            "sun_share": float((lum * domega)[near].sum() / total)}


def write_sky_map(path: Path, width: int = 1024, height: int = 512) -> Path:
    """Writes :func:`sky_map` as a float EXR (OpenImageIO, the file's top row = v 0 = +z); returns the path."""
    import OpenImageIO as oiio

    img = sky_map(width, height)
    path.parent.mkdir(parents=True, exist_ok=True)
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise RuntimeError(f"cannot write {path}: {oiio.geterror()}")
    spec = oiio.ImageSpec(width, height, 3, "float")
    spec.attribute("compression", "zip")
    try:
        if not out.open(str(path), spec) or not out.write_image(np.ascontiguousarray(img)):
            raise RuntimeError(f"cannot write {path}: {out.geterror()}")
    finally:
        out.close()
    return path


def scene_job(scene: str, out_dir: Path, strands: int, segments: int, width: int, height: int, spp: int,
              bounces: int) -> dict[str, Any]:
    """:func:`peer_job` of ``scene``; the hdri scene's map is written into ``out_dir`` first."""
    env_map = write_sky_map(Path(out_dir).resolve() / SKY_MAP_NAME) if scene == "hdri" else None
    return peer_job(strands, segments, width, height, spp, bounces, scene=scene, env_map=env_map)


# ------------------------------------------------------------------------------------------------ peer venv
def peer_python(venv: Path | None = None, create: bool = True) -> Path:
    """The peer venv's python with bpy importable; creates the venv and installs bpy on first use."""
    venv = venv or default_peer_venv()
    py = venv / "bin" / "python"
    if py.is_file() and _bpy_ok(py):
        return py
    if not create:
        raise SystemExit(f"hairlook bench peer: no working bpy in {venv}")
    if not py.is_file():
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    r = subprocess.run([str(py), "-m", "pip", "install", "--quiet", f"bpy=={BPY_VERSION}", "numpy<2"],
                       capture_output=True, text=True)
    if r.returncode != 0 or not _bpy_ok(py):
        raise SystemExit(f"hairlook bench peer: cannot install bpy=={BPY_VERSION} into {venv} with "
                         f"{sys.version.split()[0]}: {(r.stderr or r.stdout).strip()[-2000:]}")
    return py


def _bpy_ok(py: Path) -> bool:
    r = subprocess.run([str(py), "-c", "import bpy, sys; sys.stdout.write(bpy.app.version_string)"],
                       capture_output=True, text=True)
    return r.returncode == 0 and r.stdout.strip().startswith(BPY_VERSION)


# ------------------------------------------------------------------------------------------------ export
def export_prepared(scene_json: Path, out_dir: Path, image: Path) -> Path:
    """Writes the Cycles version of a prepared scene: ``peer_scene.json`` + ``.npy`` arrays; returns the json."""
    scene = json.loads(scene_json.read_text())
    base = scene_json.parent
    job = scene["job"]
    out_dir.mkdir(parents=True, exist_ok=True)
    grooms = []
    for gi, g in enumerate(scene["grooms"]):
        v = np.fromfile(base / g["vertices_file"], "<f4").reshape(-1, 4)
        segs = np.fromfile(base / g["segments_file"], "<u4").reshape(-1, 4)
        # Vertices are strand-contiguous in the emitted strand order; a strand of k segments has k + 1 points.
        counts = np.bincount(segs[:, 1].astype(np.int64), minlength=int(g["strands_emitted"])) + 1
        assert int(counts.sum()) == v.shape[0], "vertices are not strand-contiguous"
        np.save(out_dir / f"groom{gi}_points.npy", np.ascontiguousarray(v[:, :3], np.float32))
        np.save(out_dir / f"groom{gi}_radius.npy", np.ascontiguousarray(v[:, 3], np.float32))
        np.save(out_dir / f"groom{gi}_counts.npy", counts.astype(np.int32))
        m = g["material"]
        grooms.append({"points": f"groom{gi}_points.npy", "radius": f"groom{gi}_radius.npy",
                       "counts": f"groom{gi}_counts.npy", "melanin": m["melanin"][0], "redness": m["melanin"][2],
                       "roughness": m["beta_m"], "radial_roughness": m["beta_n"], "offset": m["alpha_rad"],
                       "ior": m["eta"], "coat": m.get("coat", 0.0)})
    meshes = []
    for mi, m in enumerate(scene["meshes"]):
        p = np.fromfile(base / m["positions_file"], "<f4").reshape(-1, 4)[:, :3]
        idx = np.fromfile(base / m["indices_file"], "<u4").reshape(-1, 3)
        np.save(out_dir / f"mesh{mi}_positions.npy", np.ascontiguousarray(p, np.float32))
        np.save(out_dir / f"mesh{mi}_indices.npy", idx.astype(np.int32))
        meshes.append({"positions": f"mesh{mi}_positions.npy", "indices": f"mesh{mi}_indices.npy",
                       "albedo": m["albedo"]})
    # The prepared positions are in render space (world minus scene["origin"], prepare.py); so is the camera here.
    origin = np.asarray(scene.get("origin", [0.0, 0.0, 0.0]), np.float64)
    cam = dict(job["scene"]["camera"])
    for k in ("position", "look_at"):
        cam[k] = (np.asarray(cam[k], np.float64) - origin).tolist()
    r = scene["render"]
    cfg = {"grooms": grooms, "meshes": meshes, "camera": cam,
           "lights": blender_lights(scene["lights"], job["scene"]["lights"]),
           "world": blender_world(scene["environment"]),
           "render": {"width": r["width"], "height": r["height"], "spp": r["spp"],
                      "bounces": max(r["max_bounces"], r["max_opaque_bounces"]), "seed": r["seed"]},
           "output": str(image)}
    path = out_dir / "peer_scene.json"
    path.write_text(json.dumps(cfg, indent=1))
    return path


def _rgb_energy(rgb: list[float] | float) -> tuple[float, list[float]]:
    """Blender's (scalar energy, colour) of an RGB quantity: the peak channel and the colour relative to it."""
    v = [float(rgb)] * 3 if isinstance(rgb, int | float) else [float(x) for x in rgb]
    peak = max(v)
    return peak, ([x / peak for x in v] if peak > 0 else [1.0, 1.0, 1.0])


def _matrix(x: np.ndarray, y: np.ndarray, z: np.ndarray, t: np.ndarray) -> list[list[float]]:
    """A 4 x 4 object matrix (rows) whose local axes are the columns x, y, z and whose origin is t."""
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, t
    return m.tolist()


def _unit(v: Any) -> np.ndarray:
    a = np.asarray(v, np.float64)
    return a / np.linalg.norm(a)


def blender_lights(records: list[dict], job_lights: list[dict]) -> list[dict[str, Any]]:
    """The Blender light objects of the prepared lights (scene.json records, render space) beside the job's own
    lights (same order): per object its Blender type, ``matrix_world`` (rows) and the light data's properties.

    Power in W is the job's ``power`` as given (a user types the same number into Blender); a light given by
    radiance gets Blender's power for it (sphere 4 pi^2 r^2 L, rect pi w h L). Blender's sun shines along its
    local -Z, a point light ignores its rotation, an area light emits from its front along local -Z over
    ``size`` x ``size_y`` (local x, y)."""
    out: list[dict[str, Any]] = []
    for i, (rec, jl) in enumerate(zip(records, job_lights, strict=True)):
        kind = rec["type"]
        name = jl.get("name") or f"{kind}{i}"
        if kind == "directional":
            z = _unit(rec["direction"])
            helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
            x = _unit(np.cross(helper, z))
            energy, color = _rgb_energy(rec["irradiance"])
            out.append({"name": name, "type": "SUN", "matrix_world": _matrix(x, np.cross(z, x), z, np.zeros(3)),
                        "data": {"energy": energy, "color": color,
                                 "angle": 2.0 * math.acos(min(1.0, rec["cos_angle"]))}})
            continue
        pos = np.asarray(rec["position"], np.float64)
        if kind == "sphere":
            r = float(rec["radius"])
            power = jl.get("power")
            if power is None:
                power = [4.0 * math.pi ** 2 * r * r * x for x in rec["radiance"]]
            energy, color = _rgb_energy(power)
            out.append({"name": name, "type": "POINT", "matrix_world": _matrix(np.eye(3)[0], np.eye(3)[1],
                                                                              np.eye(3)[2], pos),
                        "data": {"energy": energy, "color": color, "shadow_soft_size": r,
                                 "use_soft_falloff": False}})
            continue
        au, av = np.asarray(rec["axis_u"], np.float64), np.asarray(rec["axis_v"], np.float64)
        w, h = 2.0 * float(np.linalg.norm(au)), 2.0 * float(np.linalg.norm(av))
        n = _unit(rec["direction"])
        power = jl.get("power")
        if power is None:
            power = [math.pi * w * h * x for x in rec["radiance"]]
        energy, color = _rgb_energy(power)
        data = {"energy": energy, "color": color, "shape": "RECTANGLE", "size": w, "size_y": h,
                "spread": math.pi}
        v = _unit(av)
        faces = [n, -n] if rec["two_sided"] else [n]
        for k, f in enumerate(faces):      # local -Z along the face's normal, y along our v ("up"), x = y x z
            z = -f
            out.append({"name": name if k == 0 else f"{name}_back", "type": "AREA",
                        "matrix_world": _matrix(np.cross(v, z), v, z, pos), "data": dict(data)})
    return out


def blender_world(env: dict) -> dict[str, Any]:
    """Blender's world of the prepared environment: a uniform Background colour, or the lat-long map as an
    Environment Texture whose ray direction goes through a Mapping node (vector type: rotation after scale) of
    scale (1, -1, 1) and Z rotation pi + ours, so that Blender's u = 0.5 - atan2(y', x') / 2 pi equals our
    u = (atan2(y, x) - rotation) / 2 pi; Background Strength = the multiplier's peak, times its colour."""
    if env["type"] == "uniform":
        return {"type": "uniform", "color": [float(x) for x in env["radiance"]], "strength": 1.0}
    strength, tint = _rgb_energy(env["radiance"])
    return {"type": "latlong", "file": str(env["file"]), "strength": strength, "tint": tint,
            "mapping": {"vector_type": "VECTOR", "scale": [1.0, -1.0, 1.0],
                        "rotation": [0.0, 0.0, math.pi + float(env.get("rotation_rad", 0.0))]},
            "interpolation": "Linear", "projection": "EQUIRECTANGULAR", "colorspace": "Linear Rec.709"}


# The Blender side: runs in the peer venv (``python peer_blender.py peer_scene.json``), a script of its own.
BLENDER_SCRIPT_PATH = Path(__file__).with_name("peer_blender.py")


# ------------------------------------------------------------------------------------------------ timing
def _timed(cmd: list[str], env: dict | None = None) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({r.returncode}): {(r.stderr or r.stdout).strip()[-2000:]}")
    return dt


def _stats(values: list[float]) -> dict[str, float]:
    return {"value": statistics.median(values), "lower_value": min(values), "upper_value": max(values)}


def _mean_spp(metrics_json: Path, spp: int) -> float | None:
    """The mean samples a pixel took in one of our renders (metrics.json ``counts.adaptive_mean_spp``, else the
    spp of a uniform render); None without metrics."""
    try:
        c = json.loads(Path(metrics_json).read_text()).get("counts", {})
    except (OSError, ValueError):
        return None
    v = c.get("adaptive_mean_spp")
    return float(v) if v is not None else float(spp)


def side_by_side(ours_exr: Path, peer_exr: Path, png: Path) -> dict[str, float]:
    """Writes both beauty images (same sRGB preview transform) side by side; returns simple image statistics."""
    from hairlook.images.io import read_beauty, tonemap_preview, write_png

    a, b = read_beauty(ours_exr), read_beauty(peer_exr)
    gap = np.full((a.shape[0], 4, 3), 255, np.uint8)
    write_png(png, np.concatenate([tonemap_preview(a), gap, tonemap_preview(b)], axis=1))
    la, lb = a.mean(axis=2), b.mean(axis=2)
    return {"mean_ours": float(la.mean()), "mean_cycles": float(lb.mean()),
            "mean_ratio_ours_over_cycles": float(la.mean() / max(lb.mean(), 1e-12)),
            "rel_l1_of_8x8_block_means": float(
                np.abs(_blocks(la) - _blocks(lb)).mean() / max(_blocks(lb).mean(), 1e-12))}


def _blocks(x: np.ndarray, k: int = 8) -> np.ndarray:
    h, w = (x.shape[0] // k) * k, (x.shape[1] // k) * k
    return x[:h, :w].reshape(h // k, k, w // k, k).mean(axis=(1, 3))


def run_peer(strands: int, segments: int, width: int, height: int, spp: int, bounces: int, runs: int,
             out_dir: Path, device: int | None = None, scene: str = "standard") -> dict[str, Any]:
    py = peer_python()
    hairpt = require_hairpt()
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="hairlook-peer-") as tmp:
        work = Path(tmp)
        job = work / "peer_job.json"
        job.write_text(json.dumps(scene_job(scene, out_dir, strands, segments, width, height, spp, bounces)))
        scene_json = prepare(job, work / "prepared")
        cycles_exr = work / "cycles.exr"
        cfg = export_prepared(scene_json, work / "peer", cycles_exr)
        script = BLENDER_SCRIPT_PATH
        ours_cmd = [sys.executable, "-m", "hairlook", "render", str(job), "--out", str(work / "ours"), "--quiet"]
        if device is not None:
            ours_cmd += ["--device", str(device)]
        cycles_cmd = [str(py), str(script), str(cfg)]
        env = dict(os.environ, HAIRLOOK_HAIRPT=hairpt)
        ours_s, cycles_s, ratios = [], [], []
        for _ in range(runs):                      # interleaved A B A B: drift of the shared machine cancels
            a = _timed(ours_cmd, env)
            b = _timed(cycles_cmd)
            ours_s.append(a)
            cycles_s.append(b)
            ratios.append(a / b)
        metrics = json.loads((work / "ours" / "metrics.json").read_text())
        shutil.copy(work / "ours" / "render.exr", out_dir / "peer_ours.exr")
        shutil.copy(cycles_exr, out_dir / "peer_cycles.exr")
        shutil.copy(script, out_dir / "cycles_peer.py")
        png = out_dir / "peer_side_by_side.png"
        images = side_by_side(out_dir / "peer_ours.exr", out_dir / "peer_cycles.exr", png)
    segs = int(metrics["counts"]["segments"])
    return {
        "scene": {"name": scene, "strands": strands, "segments": segs, "width": width, "height": height,
                  "spp": spp, "bounces": bounces},
        "ours": {"device": metrics["device"], "geometry_mode": metrics.get("geometry_mode"),
                 "wall_s": _stats(ours_s), "path_tracing_ms": metrics["timings_ms"]["path_tracing"]},
        "cycles": {"bpy": BPY_VERSION, "wall_s": _stats(cycles_s)},
        "ratio_ours_over_cycles": _stats(ratios), "runs": runs, "image": str(png), "images": images,
        "bmf": {"peer/ours": {"wall_s": _stats(ours_s)}, "peer/cycles": {"wall_s": _stats(cycles_s)},
                "peer/ratio": {"ours_over_cycles": _stats(ratios)}},
    }


def add_peer_parser(bsub) -> None:
    p = bsub.add_parser("peer", help="ours vs Blender Cycles (bpy, own venv) on one scene: whole-process time at "
                                     "equal samples, and time to equal quality (rel-MSE against own references)")
    p.add_argument("--strands", type=int, default=None, help="default 10000 (--quick: 400)")
    p.add_argument("--segments", type=int, default=None, help="segments per strand; default 32 (--quick: 8)")
    p.add_argument("--width", type=int, default=None, help="default 256 (--quick: 48)")
    p.add_argument("--height", type=int, default=None, help="default 256 (--quick: 48)")
    p.add_argument("--spp", type=int, default=16, help="samples of the equal-samples run")
    p.add_argument("--bounces", type=int, default=None, help="default 8 (--quick: 4)")
    p.add_argument("--runs", type=int, default=None, help="interleaved runs per point; default 3 (--quick: 1)")
    p.add_argument("--device", type=int, default=None)
    p.add_argument("--quality-spp", type=_spp_list, default=None,
                   help="spp of the time-to-equal-quality sweep, comma separated; default 1,2,4,8,16,32 "
                        "(--quick: 1,2,4,8)")
    p.add_argument("--reference-spp", type=int, default=None,
                   help=f"samples of each renderer's reference; default {REFERENCE_SPP_FACTOR} x the largest "
                        "sweep spp")
    p.add_argument("--target-rel-mse", type=float, default=None,
                   help="quality target; default the rel-MSE ours reaches un-denoised at --spp samples (the "
                        "middle sweep point when --spp is not in the sweep)")
    p.add_argument("--no-quality", action="store_true", help="only the equal-samples timing")
    p.add_argument("--no-equal-samples", action="store_true", help="only the time-to-equal-quality sweep")
    p.add_argument("--scene", choices=PEER_SCENES, default="standard",
                   help="lighting: standard (one sun, uniform sky), hdri (a sun-and-sky lat-long map only, written "
                        "into --out), area (sphere key, rect fill and rim, dim uniform sky); default standard")
    p.add_argument("--quick", action="store_true", help="a tiny scene and a short sweep (tests, smoke runs)")
    p.add_argument("--cache", type=Path, default=None,
                   help="folder of the cached references (default OUT/cache/peer_reference)")
    p.add_argument("--refresh-reference", action="store_true", help="render the references again")
    p.add_argument("--out", type=Path, default=Path("out/bench"), help="folder of the images and the result JSON")
    p.add_argument("--json", action="store_true", help="print BMF JSON")
    p.set_defaults(func=_cmd_peer)


def _spp_list(text: str) -> list[int]:
    try:
        out = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"not a comma-separated list of integers: {text!r}") from None
    if not out or min(out) < 1:
        raise ValueError("sample counts must be positive")
    return out


def _cmd_peer(args) -> int:
    scene = dict(QUICK_SCENE) if args.quick else {"strands": 10000, "segments": 32, "width": 256, "height": 256,
                                                  "bounces": 8}
    for k in scene:
        if getattr(args, k) is not None:
            scene[k] = getattr(args, k)
    runs = args.runs if args.runs is not None else (1 if args.quick else 3)
    qspp = args.quality_spp or list(QUICK_QUALITY_SPP if args.quick else QUALITY_SPP)
    res: dict[str, Any] = {}
    if not args.no_equal_samples:
        res = run_peer(scene["strands"], scene["segments"], scene["width"], scene["height"], args.spp,
                       scene["bounces"], runs, args.out, args.device, scene=args.scene)
    else:
        res = {"bmf": {}}
    if not args.no_quality:
        q = run_quality(scene["strands"], scene["segments"], scene["width"], scene["height"], scene["bounces"],
                        args.out, quality_spp=qspp, reference_spp=args.reference_spp, runs=runs,
                        target_rel_mse=args.target_rel_mse, target_spp=args.spp, device=args.device,
                        cache_dir=args.cache, refresh_reference=args.refresh_reference, progress=not args.json,
                        scene=args.scene)
        res["bmf"] = {**res["bmf"], **q["bmf"]}
        res["quality"] = q
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "peer.json").write_text(json.dumps(res, indent=1))
    if args.json:
        print(json.dumps(res["bmf"], indent=1))
        return 0
    if not args.no_equal_samples:
        print(format_equal_samples(res))
    if "quality" in res:
        print(format_quality(res["quality"]))
    return 0


def format_equal_samples(res: dict) -> str:
    s = res["scene"]
    o, c, r = res["ours"]["wall_s"], res["cycles"]["wall_s"], res["ratio_ours_over_cycles"]
    im = res["images"]
    return "\n".join([
        f"equal samples ({s.get('name', 'standard')}): {s['strands']} strands, {s['segments']} segments, {s['width']}x{s['height']}, "
        f"{s['spp']} spp, {s['bounces']} bounces; median of {res['runs']} interleaved runs (whole processes)",
        f"ours   ({res['ours']['device']['name']}, {res['ours']['geometry_mode']}): {o['value']:8.2f} s "
        f"[{o['lower_value']:.2f}, {o['upper_value']:.2f}]",
        f"cycles (bpy {BPY_VERSION}, CPU):       {c['value']:8.2f} s [{c['lower_value']:.2f}, "
        f"{c['upper_value']:.2f}]",
        f"ours / cycles: {r['value']:.2f}x [{r['lower_value']:.2f}, {r['upper_value']:.2f}]",
        f"images: {res['image']} (mean ours {im['mean_ours']:.4f}, cycles {im['mean_cycles']:.4f}, "
        f"8x8-block rel. L1 {im['rel_l1_of_8x8_block_means']:.3f})"])


# ------------------------------------------------------------------------------------------------ time to equal quality
# The user-facing comparison: how long each renderer, at its own best settings, takes to reach one image quality.
# Quality = rel-MSE (hairlook.quality.metrics.rel_mse, the same function as `hairlook trade`) of a render
# against the renderer's own high-spp reference of the same scene; FLIP (quality.metrics.flip_error) is reported
# beside it.
QUALITY_SPP = (1, 2, 4, 8, 16, 32)
# "cycles" is Cycles with adaptive sampling (the name kept from the four-variant sweep, for old peer.json / BMF)
VARIANTS = ("ours", "ours_denoised", "ours_adaptive", "ours_adaptive_denoised",
            "cycles_uniform", "cycles_uniform_denoised", "cycles", "cycles_denoised")
VARIANT_LABELS = {"ours": "ours", "ours_denoised": "ours + OIDN", "ours_adaptive": "ours (adaptive)",
                  "ours_adaptive_denoised": "ours (adaptive) + OIDN", "cycles_uniform": "Cycles (uniform)",
                  "cycles_uniform_denoised": "Cycles (uniform) + OIDN", "cycles": "Cycles (adaptive)",
                  "cycles_denoised": "Cycles (adaptive) + OIDN"}
# ours adaptive: Cycles' default threshold; min_spp 16 (clamped to the spp cap; render.adaptive needs 2 ... spp)
OURS_ADAPTIVE = {"noise_threshold": 0.01, "min_spp": 16}
# (ours variant, Cycles variant) pairs of the ratios: key -> names
RATIO_PAIRS = {"raw": ("ours", "cycles"), "denoised": ("ours_denoised", "cycles_denoised"),
               "uniform_raw": ("ours", "cycles_uniform"), "uniform_denoised": ("ours_denoised",
                                                                               "cycles_uniform_denoised"),
               "adaptive_raw": ("ours_adaptive", "cycles"),
               "adaptive_denoised": ("ours_adaptive_denoised", "cycles_denoised")}
REFERENCE_SPP_FACTOR = 16          # default reference: 16 x the largest sweep spp (its noise ~1/16 of that point's)
QUICK_SCENE = {"strands": 400, "segments": 8, "width": 48, "height": 48, "bounces": 4}
QUICK_QUALITY_SPP = (1, 2, 4, 8)
SWEEP_SEED = 1
REFERENCE_SEEDS = (7_000_001, 7_000_002)   # the two halves of a reference; never a sweep seed


def ours_adaptive(spp: int) -> dict | None:
    """``render.adaptive`` of the adaptive variant at a cap of ``spp``: OURS_ADAPTIVE with min_spp clamped to
    the cap; None at 1 spp (min_spp is at least 2), where the variant renders uniformly."""
    if int(spp) < 2:
        return None
    return {"noise_threshold": OURS_ADAPTIVE["noise_threshold"],
            "min_spp": max(2, min(int(OURS_ADAPTIVE["min_spp"]), int(spp)))}


def ours_quality_job(base: dict, spp: int, denoise: bool, seed: int = SWEEP_SEED, adaptive: bool = False) -> dict:
    """Ours at its own best settings: the schema defaults (Russian roulette from bounce 3: the peer job's
    ``roulette_start`` 1, there to match Cycles' rule, is removed), no AOVs, and when denoised OIDN on the beauty
    alone. No guides: on hair our N AOV makes OIDN worse as the samples grow (default peer scene, rel-MSE at 1 / 4 /
    8 spp: colour only 0.0109 / 0.0080 / 0.0068, + albedo 0.0120 / 0.0085 / 0.0069, + albedo + N 0.0130 / 0.0165 /
    0.0168), and the albedo guide gains nothing while its AOV costs time."""
    j = copy.deepcopy(base)
    r = j["render"]
    r.pop("roulette_start", None)
    r.update({"spp": int(spp), "seed": int(seed), "denoise": bool(denoise),
              "aovs": []})
    a = ours_adaptive(spp) if adaptive else None
    if a is not None:
        r["adaptive"] = a          # render.spp is the cap
    else:
        r.pop("adaptive", None)
    return j


def cycles_quality_cfg(base_cfg: Path, name: str, spp: int, denoise: bool, adaptive: bool, seed: int,
                       image: Path) -> Path:
    """A copy of the exported Cycles scene (same arrays, same folder) with its own samples, adaptive sampling
    (Blender's default threshold 0.01 and automatic minimum), OIDN denoiser and output image."""
    cfg = json.loads(base_cfg.read_text())
    cfg["render"].update({"spp": int(spp), "seed": int(seed), "adaptive": bool(adaptive), "denoise": bool(denoise)})
    cfg["output"] = str(image)
    path = base_cfg.parent / f"peer_{name}.json"
    path.write_text(json.dumps(cfg, indent=1))
    return path


def cycles_capabilities(py: Path) -> dict[str, Any]:
    """What the bpy wheel's Cycles has (OIDN, Embree), asked from the peer python."""
    code = ("import json, sys, bpy, _cycles; sys.stdout.write(json.dumps({'bpy': bpy.app.version_string, "
            "'oidn': bool(_cycles.with_openimagedenoise), 'embree': bool(_cycles.with_embree)}))")
    r = subprocess.run([str(py), "-c", code], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"cannot query Cycles in {py}: {(r.stderr or r.stdout).strip()[-1000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def time_to_target(times: list[float], errors: list[float], target: float) -> dict[str, Any]:
    """Wall time at which the sweep (points in spp order) first reaches ``target`` rel-MSE.

    Between the two sweep points that bracket the target the time is interpolated linearly in log(time) against
    log(rel-MSE). Never extrapolated: a target above the first point's error gives the first point's time
    (status "first_point", an upper bound), one below every point "not_reached" (time None)."""
    pts = [(t, e) for t, e in zip(times, errors, strict=True)
           if math.isfinite(t) and math.isfinite(e) and t > 0 and e > 0]
    if not pts or target <= 0:
        return {"time_s": None, "status": "not_reached", "between_spp_index": None}
    if pts[0][1] <= target:
        return {"time_s": pts[0][0], "status": "first_point", "between_spp_index": [0, 0]}
    for i in range(len(pts) - 1):
        (t0, e0), (t1, e1) = pts[i], pts[i + 1]
        if e0 > target >= e1:
            f = (math.log(target) - math.log(e0)) / (math.log(e1) - math.log(e0))
            return {"time_s": math.exp(math.log(t0) + f * (math.log(t1) - math.log(t0))), "status": "interpolated",
                    "between_spp_index": [i, i + 1]}
    return {"time_s": None, "status": "not_reached", "between_spp_index": None}


def compare_references(ours: np.ndarray, cycles: np.ndarray, subject: np.ndarray | None = None) -> dict[str, Any]:
    """The two converged images side by side: the relative difference of their mean luminance (ours / Cycles - 1),
    the same over the ``subject`` pixels (a mask: where our camera rays hit the groom or the head; the rest is the
    environment seen directly), FLIP and rel-MSE."""
    lo, lc = np.asarray(ours, np.float64) @ LUMA, np.asarray(cycles, np.float64) @ LUMA
    out: dict[str, Any] = {"delta_lum": float(lo.mean() / max(lc.mean(), 1e-12) - 1.0), "delta_lum_subject": None,
                           "subject_fraction": None}
    if subject is not None and subject.any():
        out["delta_lum_subject"] = float(lo[subject].mean() / max(lc[subject].mean(), 1e-12) - 1.0)
        out["subject_fraction"] = float(subject.mean())
    out["flip"] = flip_error(np.asarray(ours, np.float64), np.asarray(cycles, np.float64))
    out["rel_mse"] = rel_mse(np.asarray(ours, np.float64), np.asarray(cycles, np.float64))
    return out


def subject_mask(exr: Path) -> np.ndarray | None:
    """Where an image of ours covers geometry: its alpha (the fraction of a pixel's camera rays that hit the
    groom or a mesh) above one half; None without an alpha channel."""
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(str(exr))
    names = list(buf.spec().channelnames)
    if "A" not in names:
        return None
    px = np.asarray(buf.get_pixels(oiio.FLOAT))
    return px[..., names.index("A")] > 0.5


def _reference_noise(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """(mean, noise) of two independent half references: rel_mse(a, mean) estimates the mean's own rel-MSE
    against the converged image (E (a - m)^2 = var(a) / 2 = var(m))."""
    m = 0.5 * (a + b)
    return m, rel_mse(a, m)


def reference_key(renderer: str, base_job: dict, ref_spp: int, hairpt: str | None = None) -> str:
    """Cache key of a reference: the scene (the peer job, spp and seed left out), the reference spp and the
    renderer version (hairpt: its binary and shaders, trade's fingerprint; Cycles: the bpy version and the
    Blender script), plus the hairlook version (prepare and the export) and the content of a lat-long map."""
    j = copy.deepcopy(base_job)
    for k in ("spp", "seed", "roulette_start", "denoise", "aovs"):
        j["render"].pop(k, None)
    if renderer == "ours":
        version = renderer_fingerprint(hairpt or require_hairpt())
    else:
        version = BPY_VERSION + hashlib.sha256(BLENDER_SCRIPT_PATH.read_bytes()).hexdigest()
    env = j["scene"].get("environment", {})
    env_digest = (hashlib.sha256(Path(env["file"]).read_bytes()).hexdigest()
                  if env.get("type") == "latlong" and env.get("file") else None)
    text = json.dumps({"renderer": renderer, "job": j, "spp": int(ref_spp), "version": version,
                       "hairlook": hairlook.__version__, "seeds": REFERENCE_SEEDS, "map": env_digest},
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def get_reference(renderer: str, key: str, cache_root: Path, ref_spp: int, render_half, refresh: bool = False,
                  progress: bool = True) -> dict[str, Any]:
    """The renderer's reference of ``ref_spp`` samples, cached under ``cache_root/<renderer>-<key>/``: rendered
    as two halves of ref_spp / 2 samples with independent seeds (``render_half(spp, seed, exr)`` renders one),
    whose mean is the reference and whose difference estimates its own noise."""
    d = cache_root / f"{renderer}-{key}"
    npy, meta_path = d / "reference.npy", d / "reference.json"
    if npy.is_file() and meta_path.is_file() and not refresh:
        meta = json.loads(meta_path.read_text())
        return {**meta, "rgb": np.load(npy).astype(np.float64), "dir": str(d), "cached": True,
                "seconds_this_run": 0.0}
    d.mkdir(parents=True, exist_ok=True)
    half = max(1, (int(ref_spp) + 1) // 2)
    if progress:
        print(f"peer: rendering the {renderer} reference (2 x {half} spp) into {d}", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    halves = []
    for i, seed in enumerate(REFERENCE_SEEDS):
        exr = d / f"half{i}.exr"
        render_half(half, seed, exr)
        halves.append(np.asarray(read_beauty(exr), np.float64))
    secs = time.perf_counter() - t0
    m, noise = _reference_noise(*halves)
    np.save(npy, m.astype(np.float32))
    meta = {"renderer": renderer, "key": key, "spp": 2 * half, "halves_spp": half, "seeds": list(REFERENCE_SEEDS),
            "noise_rel_mse": noise, "render_s": secs}
    meta_path.write_text(json.dumps(meta, indent=1))
    return {**meta, "rgb": m, "dir": str(d), "cached": False, "seconds_this_run": secs}


def run_quality(strands: int, segments: int, width: int, height: int, bounces: int, out_dir: Path,
                quality_spp: list[int] | tuple[int, ...] = QUALITY_SPP, reference_spp: int | None = None,
                runs: int = 3, target_rel_mse: float | None = None, target_spp: int = 16,
                device: int | None = None, cache_dir: Path | None = None, refresh_reference: bool = False,
                progress: bool = True, scene: str = "standard") -> dict[str, Any]:
    """Time to equal quality: both renderers swept over ``quality_spp`` (each denoised and not), rel-MSE of each
    render against the renderer's own cached reference, whole-process wall time (median of ``runs``, ours and
    Cycles interleaved), and the time each needs to reach ``target_rel_mse`` (default: the rel-MSE that ours
    reaches un-denoised at ``target_spp``, the equal-samples run's quality)."""
    spps = sorted({int(s) for s in quality_spp})
    if not spps or spps[0] < 1:
        raise SystemExit("hairlook bench peer: --quality-spp needs positive sample counts")
    ref_spp = int(reference_spp) if reference_spp else REFERENCE_SPP_FACTOR * spps[-1]
    if ref_spp < 2 * spps[-1]:
        raise SystemExit(f"hairlook bench peer: --reference-spp {ref_spp} is not well above the sweep's "
                         f"{spps[-1]} spp")
    py = peer_python()
    hairpt = require_hairpt()
    caps = cycles_capabilities(py)
    out_dir.mkdir(parents=True, exist_ok=True)
    cache_root = Path(cache_dir) if cache_dir is not None else out_dir / "cache" / "peer_reference"
    base = scene_job(scene, out_dir, strands, segments, width, height, 1, bounces)
    env = dict(os.environ, HAIRLOOK_HAIRPT=hairpt)
    with tempfile.TemporaryDirectory(prefix="hairlook-peerq-") as tmp:
        work = Path(tmp)
        base_job = work / "base_job.json"
        base_job.write_text(json.dumps(base))
        scene_json = prepare(base_job, work / "prepared")
        base_cfg = export_prepared(scene_json, work / "peer", work / "unused.exr")
        script = BLENDER_SCRIPT_PATH

        def ours_cmd(job: dict, name: str) -> tuple[list[str], Path]:
            jp = work / f"job_{name}.json"
            jp.write_text(json.dumps(job))
            cmd = [sys.executable, "-m", "hairlook", "render", str(jp), "--out", str(work / name), "--quiet"]
            if device is not None:
                cmd += ["--device", str(device)]
            return cmd, work / name / "render.exr"

        def cycles_cmd(name: str, spp: int, denoise: bool, adaptive: bool, seed: int,
                       image: Path) -> list[str]:
            return [str(py), str(script), str(cycles_quality_cfg(base_cfg, name, spp, denoise, adaptive, seed, image))]

        def ours_half(spp: int, seed: int, exr: Path) -> None:
            cmd, made = ours_cmd(ours_quality_job(base, spp, False, seed), f"ref_ours_{seed}")
            _timed(cmd, env)
            shutil.copy(made, exr)

        def cycles_half(spp: int, seed: int, exr: Path) -> None:  # no adaptive sampling, no denoiser
            _timed(cycles_cmd(f"ref_{seed}", spp, False, False, seed, exr))

        refs = {
            "ours": get_reference("ours", reference_key("ours", base, ref_spp, hairpt), cache_root, ref_spp,
                                  ours_half, refresh_reference, progress),
            "cycles": get_reference("cycles", reference_key("cycles", base, ref_spp), cache_root, ref_spp,
                                    cycles_half, refresh_reference, progress),
        }
        walls: dict[str, dict[int, list[float]]] = {v: {s: [] for s in spps} for v in VARIANTS}
        errs: dict[str, dict[int, float]] = {v: {} for v in VARIANTS}
        flips: dict[str, dict[int, float]] = {v: {} for v in VARIANTS}
        mean_spp: dict[str, dict[int, float | None]] = {v: {} for v in ("ours_adaptive", "ours_adaptive_denoised")}
        for run in range(runs):                # interleaved: ours, Cycles, ours, Cycles ... over the whole sweep
            for spp in spps:
                for dn in (False, True):
                    sfx = "_denoised" if dn else ""
                    for adaptive in (False, True):      # ours uniform, Cycles uniform, ours / Cycles adaptive
                        name = ("ours_adaptive" if adaptive else "ours") + sfx
                        job = ours_quality_job(base, spp, dn, adaptive=adaptive)
                        cmd, exr = ours_cmd(job, f"{name}_{spp}")
                        walls[name][spp].append(_timed(cmd, env))
                        if run == 0:
                            img = np.asarray(read_denoised(exr) if dn else read_beauty(exr), np.float64)
                            errs[name][spp] = rel_mse(img, refs["ours"]["rgb"])
                            flips[name][spp] = flip_error(img, refs["ours"]["rgb"])
                            if adaptive:
                                mean_spp[name][spp] = _mean_spp(exr.parent / "metrics.json", spp)
                        cname = ("cycles" if adaptive else "cycles_uniform") + sfx
                        cexr = work / f"{cname}_{spp}.exr"
                        walls[cname][spp].append(_timed(cycles_cmd(f"{cname}_{spp}", spp, dn, adaptive, SWEEP_SEED,
                                                                   cexr)))
                        if run == 0:
                            img = np.asarray(read_beauty(cexr), np.float64)
                            errs[cname][spp] = rel_mse(img, refs["cycles"]["rgb"])
                            flips[cname][spp] = flip_error(img, refs["cycles"]["rgb"])
                        if progress:
                            print(f"peer quality: run {run + 1}/{runs} {spp:4d} spp {'denoised' if dn else 'raw':8s} "
                                  f"{'adaptive' if adaptive else 'uniform':8s} ours {walls[name][spp][-1]:6.2f} s "
                                  f"rel-MSE {errs[name][spp]:.3g} | cycles {walls[cname][spp][-1]:6.2f} s "
                                  f"rel-MSE {errs[cname][spp]:.3g}", file=sys.stderr, flush=True)
        shutil.copy(script, out_dir / "cycles_peer.py")

    if target_rel_mse is not None:
        target, target_from = float(target_rel_mse), "--target-rel-mse"
    else:
        ts = target_spp if target_spp in spps else spps[len(spps) // 2]
        target, target_from = errs["ours"][ts], f"ours un-denoised at {ts} spp"
    ref_noise = {k: refs[k]["noise_rel_mse"] for k in refs}
    bias = rel_mse(refs["ours"]["rgb"], refs["cycles"]["rgb"])
    res: dict[str, Any] = {
        "scene": {"name": scene, "strands": strands, "segments_per_strand": segments, "width": width,
                  "height": height, "bounces": bounces},
        "quality_spp": spps, "runs": runs, "cycles": caps,
        "settings": {"ours": "schema defaults (roulette_start 3), no AOVs; denoised: render.denoise (OIDN)",
                     "ours_adaptive": f"as ours plus render.adaptive {OURS_ADAPTIVE} (min_spp clamped to the "
                                      "spp, the spp as the cap; none at 1 spp)",
                     "cycles_uniform": "adaptive sampling off, samples = spp; denoised: OpenImageDenoise, albedo + "
                                       "normal guides",
                     "cycles": "adaptive sampling (threshold 0.01, automatic minimum), samples = spp as the "
                               "maximum; denoised: OpenImageDenoise, albedo + normal guides"},
        "references": {k: {kk: refs[k][kk] for kk in ("spp", "noise_rel_mse", "dir", "cached", "render_s",
                                                       "seconds_this_run")} for k in refs},
        "reference_bias_rel_mse": bias,
        "reference_bias_minus_noise": max(0.0, bias - ref_noise["ours"] - ref_noise["cycles"]),
        "references_compared": compare_references(refs["ours"]["rgb"], refs["cycles"]["rgb"],
                                                  subject_mask(Path(refs["ours"]["dir"]) / "half0.exr")),
        "variants": {v: {"label": VARIANT_LABELS[v], "spp": spps, "wall_s": [_stats(walls[v][s]) for s in spps],
                         "rel_mse": [errs[v][s] for s in spps], "flip": [flips[v][s] for s in spps],
                         **({"mean_spp": [mean_spp[v][s] for s in spps]} if v in mean_spp else {})}
                     for v in VARIANTS},
    }
    if scene == "hdri":
        env_file = Path(base["scene"]["environment"]["file"])
        res["scene"]["map"] = {"file": str(env_file), "sun": dict(SKY_SUN),
                               **map_power_split(np.asarray(read_beauty(env_file), np.float64))}
    apply_target(res, target, target_from)
    png = out_dir / "peer_quality.png"
    plot_quality(res, png)
    res["plot"] = str(png)
    return res


def apply_target(res: dict, target: float, target_from: str = "--target-rel-mse") -> dict:
    """Sets (in place, and returns) the time to ``target`` rel-MSE of every variant, the ours / Cycles ratios
    (un-denoised, denoised, and the best variant of each), a warning when the target is near a reference's own
    noise, and the BMF; a finished sweep can be judged against another target without rendering again."""
    res["target_rel_mse"], res["target_from"] = float(target), target_from
    variants = res["variants"]
    for d in variants.values():
        ttt = time_to_target([w["value"] for w in d["wall_s"]], d["rel_mse"], float(target))
        d["time_to_target_s"], d["time_to_target_status"] = ttt["time_s"], ttt["status"]

    def ratio(a: float | None, b: float | None) -> float | None:
        return a / b if a is not None and b is not None and b > 0 else None

    def best(names: tuple[str, ...]) -> tuple[str | None, float | None]:
        got = [(variants[n]["time_to_target_s"], n) for n in names if variants[n]["time_to_target_s"] is not None]
        return (min(got)[1], min(got)[0]) if got else (None, None)

    best_ours, best_ours_t = best(tuple(n for n in variants if n.startswith("ours")))
    best_cyc, best_cyc_t = best(tuple(n for n in variants if n.startswith("cycles")))
    pairs = {k: p for k, p in RATIO_PAIRS.items() if p[0] in variants and p[1] in variants}   # old sweeps: 4
    res["ratio_time_to_target_ours_over_cycles"] = {
        **{k: ratio(variants[a]["time_to_target_s"], variants[b]["time_to_target_s"]) for k, (a, b) in pairs.items()},
        "best": ratio(best_ours_t, best_cyc_t), "best_ours": best_ours, "best_cycles": best_cyc}
    bounded = {k: [n for n in pair if variants[n]["time_to_target_status"] == "first_point"]
               for k, pair in [*pairs.items(),
                               ("best", (best_ours, best_cyc)) if best_ours and best_cyc else ("best", ())]}
    # a time met at the first sweep point is an upper bound: a ratio of such times is only indicative
    res["ratio_time_to_target_ours_over_cycles"]["upper_bound_terms"] = bounded
    noise = max(r["noise_rel_mse"] for r in res["references"].values())
    res.pop("warning", None)
    if target < 3.0 * noise:
        res["warning"] = (f"the target rel-MSE {target:.3g} is within 3x of a reference's own noise ({noise:.3g}): "
                          "raise --reference-spp")
    res["bmf"] = quality_bmf(res)
    return res


def quality_bmf(res: dict) -> dict:
    """Bencher Metric Format of the quality sweep: per variant ``peer_quality/<variant>`` with time_to_target_s
    (only when reached: BMF values are numbers) and wall_s / rel_mse / flip per spp; the ratios; the references."""
    out: dict[str, dict] = {}
    for v, d in res["variants"].items():
        m: dict[str, dict] = {}
        if d["time_to_target_s"] is not None:
            m["time_to_target_s"] = {"value": d["time_to_target_s"]}
        for i, s in enumerate(d["spp"]):
            m[f"wall_s_spp{s}"] = d["wall_s"][i]
            m[f"rel_mse_spp{s}"] = {"value": d["rel_mse"][i]}
            if math.isfinite(d["flip"][i]):
                m[f"flip_spp{s}"] = {"value": d["flip"][i]}
        out[f"peer_quality/{v}"] = m
    r = res["ratio_time_to_target_ours_over_cycles"]
    out["peer_quality/ratio"] = {f"time_to_target_ours_over_cycles_{k}": {"value": r[k]}
                                 for k in (*RATIO_PAIRS, "best") if r.get(k) is not None}
    out["peer_quality/reference"] = {
        "target_rel_mse": {"value": res["target_rel_mse"]},
        "bias_rel_mse_ours_vs_cycles": {"value": res["reference_bias_rel_mse"]},
        "ours_noise_rel_mse": {"value": res["references"]["ours"]["noise_rel_mse"]},
        "cycles_noise_rel_mse": {"value": res["references"]["cycles"]["noise_rel_mse"]}}
    rc = res.get("references_compared")
    if rc:
        out["peer_quality/reference"]["delta_lum_ours_vs_cycles"] = {"value": rc["delta_lum"]}
        if rc.get("delta_lum_subject") is not None:
            out["peer_quality/reference"]["delta_lum_subject_ours_vs_cycles"] = {"value": rc["delta_lum_subject"]}
        if math.isfinite(rc["flip"]):
            out["peer_quality/reference"]["flip_ours_vs_cycles"] = {"value": rc["flip"]}
    return out


def plot_quality(res: dict, path: Path) -> None:
    """rel-MSE against wall time (log-log), both renderers, denoised and not, the target and where it is met."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    style = {"ours": ("#1f77b4", "-", "o"), "ours_denoised": ("#1f77b4", "--", "s"),
             "ours_adaptive": ("#2ca02c", "-", "^"), "ours_adaptive_denoised": ("#2ca02c", "--", "v"),
             "cycles_uniform": ("#ff7f0e", "-", "^"), "cycles_uniform_denoised": ("#ff7f0e", "--", "v"),
             "cycles": ("#d62728", "-", "o"), "cycles_denoised": ("#d62728", "--", "s")}
    fig, ax = plt.subplots(figsize=(8, 5.5), dpi=110)
    for v, d in res["variants"].items():
        col, ls, mk = style[v]
        t = [w["value"] for w in d["wall_s"]]
        e = [max(x, 1e-12) for x in d["rel_mse"]]
        ax.plot(t, e, color=col, ls=ls, marker=mk, ms=4, lw=1.3, label=d["label"])
        for ti, ei, s in zip(t, e, d["spp"], strict=True):
            ax.annotate(str(s), (ti, ei), fontsize=6.5, xytext=(3, 3), textcoords="offset points", color=col)
        if d["time_to_target_status"] == "interpolated":      # where the target is met
            ax.plot([d["time_to_target_s"]], [res["target_rel_mse"]], marker="x", color=col, ms=9, mew=2)
        elif d["time_to_target_status"] == "first_point":     # met already by the first point: circle it
            ax.plot([t[0]], [e[0]], marker="o", mfc="none", color=col, ms=11, mew=1.5)
    ax.axhline(res["target_rel_mse"], color="#555555", lw=0.9, ls=":",
               label=f"target rel-MSE {res['target_rel_mse']:.3g} ({res['target_from']})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("wall time per frame [s] (whole process, median)")
    ax.set_ylabel("relative MSE vs the renderer's own reference")
    s = res["scene"]
    ax.set_title(f"hairlook bench peer {s.get('name', 'standard')}: time to equal quality ({s['strands']} strands x {s['segments_per_strand']}, "
                 f"{s['width']}x{s['height']}, {s['bounces']} bounces; labels = spp)", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def format_quality(res: dict) -> str:
    """The readable table of the quality sweep."""
    v = res["variants"]
    lines = []
    refs = res["references"]
    lines.append(f"time to equal quality: target rel-MSE {res['target_rel_mse']:.4g} ({res['target_from']}); "
                 f"median of {res['runs']} interleaved runs (whole processes)")
    for k, name in (("ours", "ours"), ("cycles", "Cycles")):
        r = refs[k]
        how = "cached" if r["cached"] else f"rendered in {r['render_s']:.1f} s"
        lines.append(f"  reference {name:6s}: {r['spp']} spp, own noise rel-MSE {r['noise_rel_mse']:.3g} ({how})")
    lines.append(f"  references ours vs Cycles: rel-MSE {res['reference_bias_rel_mse']:.4g} "
                 f"(minus both references' noise: {res['reference_bias_minus_noise']:.4g})")
    rc = res.get("references_compared")
    if rc:
        subj = ("" if rc.get("delta_lum_subject") is None else
                f" (groom and head, {100 * rc['subject_fraction']:.0f} % of the frame: "
                f"{100 * rc['delta_lum_subject']:+.2f} %)")
        lines.append(f"  references ours vs Cycles: delta mean luminance {100 * rc['delta_lum']:+.2f} %{subj}, "
                     f"FLIP {rc['flip']:.4f}")
    names = [n for n in VARIANTS if n in v]
    for group in (names[i:i + 4] for i in range(0, len(names), 4)):     # tables of four variants
        head = f"{'spp':>5s} | " + " | ".join(f"{v[n]['label']:>26s}" for n in group)
        sub = f"{'':>5s} | " + " | ".join(f"{'wall s':>8s} {'rel-MSE':>9s} {'FLIP':>7s}" for _ in group)
        lines += [head, sub, "-" * len(head)]
        for i, s in enumerate(res["quality_spp"]):
            cells = []
            for n in group:
                d = v[n]
                cells.append(f"{d['wall_s'][i]['value']:8.2f} {d['rel_mse'][i]:9.3g} {d['flip'][i]:7.4f}")
            lines.append(f"{s:5d} | " + " | ".join(cells))
    for n in names:
        if v[n].get("mean_spp") and any(x is not None for x in v[n]["mean_spp"]):
            lines.append(f"{v[n]['label']}: mean spp per pixel " + ", ".join(
                f"{s}: {m:.1f}" if m is not None else f"{s}: n/a" for s, m in zip(res["quality_spp"], v[n]["mean_spp"],
                                                                            strict=True)))
    ttt = []
    for n in names:
        d = v[n]
        if d["time_to_target_s"] is None:
            ttt.append(f"{d['label']}: not reached within the sweep")
        else:
            note = " (at the first point, an upper bound)" if d["time_to_target_status"] == "first_point" else ""
            ttt.append(f"{d['label']}: {d['time_to_target_s']:.2f} s{note}")
    lines.append("time to target: " + "; ".join(ttt))
    r = res["ratio_time_to_target_ours_over_cycles"]

    def fmt(x: float | None) -> str:
        return f"{x:.2f}x" if x is not None else "n/a"

    ub = r.get("upper_bound_terms", {})

    def mark(k: str) -> str:
        return "*" if ub.get(k) else ""

    lines.append(f"ours / Cycles (time to target): raw {fmt(r['raw'])}{mark('raw')}, denoised "
                 f"{fmt(r['denoised'])}{mark('denoised')}, best of each {fmt(r['best'])}{mark('best')} "
                 f"({r['best_ours']} vs {r['best_cycles']})")
    if "adaptive_raw" in r:
        lines.append(f"ours adaptive / Cycles adaptive: raw {fmt(r['adaptive_raw'])}{mark('adaptive_raw')}, denoised "
                     f"{fmt(r['adaptive_denoised'])}{mark('adaptive_denoised')}; ours uniform / Cycles uniform: raw "
                     f"{fmt(r['uniform_raw'])}{mark('uniform_raw')}, denoised {fmt(r['uniform_denoised'])}"
                     f"{mark('uniform_denoised')}")
    if any(ub.values()):
        lines.append("  * a term met at the first sweep point (an upper bound): lower the target or the first spp")
    if "warning" in res:
        lines.append("warning: " + res["warning"])
    lines.append(f"plot: {res['plot']}")
    return "\n".join(lines)
