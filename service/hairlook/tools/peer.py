"""`hairlook bench peer`: the same scene rendered by the renderer a user would pick instead, Blender Cycles.

The prepared scene (the groom exactly as hairpt gets it: strands as polylines with a radius per point, the head
mesh, camera, directional lights, uniform environment, melanin material) is exported to a Blender Python script
that runs with the peer venv's python (`import bpy`, the PyPI wheel ``bpy==5.0.1``, its own venv with numpy < 2,
created on demand; default ``<repo>/.venv-peer``, gitignored). Cycles renders it on the CPU with:

* curves: ``THICK_LINEAR`` (Cycles' linear swept spheres), poly curve type, per-point ``radius`` attribute;
* hair: Principled Hair BSDF, ``CHIANG`` model, melanin parametrization (Blender's melanin is the same
  normalised concentration as ours), Roughness = beta_m, Radial Roughness = beta_n, Offset = cuticle tilt, IOR;
* head: Diffuse BSDF (Lambert) with the mesh albedo;
* camera: same position / look-at / up, focal length and sensor width (horizontal fit);
* light: a Sun whose strength in W/m^2 is our irradiance, same direction and angular diameter;
* world: a Background of our uniform radiance (strength 1);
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
* sweep: ``--quality-spp`` (default 1,2,4,8,16,32), four variants: ours with its defaults (Russian roulette from
  bounce 3, the schema default) and with ``render.denoise`` (OIDN through pyoidn on the beauty alone: our N AOV
  as a guide makes OIDN worse on hair, :func:`ours_quality_job`);
  Cycles with adaptive sampling (Blender's threshold 0.01, the spp as its maximum) and with its OpenImageDenoise
  denoiser (albedo + normal guides; the bpy 5.0.1 wheel has OIDN: ``_cycles.with_openimagedenoise``). Whole
  processes as above, median of ``--runs``, ours and Cycles interleaved; rel-MSE (``trade.rel_mse``) and FLIP
  (``trade.flip_error``) of each image against its renderer's reference;
* target: ``--target-rel-mse``, default the rel-MSE ours reaches un-denoised at ``--spp`` (the equal-samples run's
  image: "how long does each renderer need for the quality of our 16-spp image"). The time to reach it is
  interpolated log-log between the two sweep points (in spp order) that bracket it; never extrapolated ("not
  reached within the sweep"; a target met by the first point reports that point's time, an upper bound). Ratios
  ours / Cycles: un-denoised, denoised and best variant of each.

Outputs: ``peer.json`` (the equal-samples result plus ``quality``), BMF (``--json``; ``peer/*`` and
``peer_quality/<variant>`` with ``time_to_target_s``, ``wall_s_spp<N>``, ``rel_mse_spp<N>``, ``flip_spp<N>``,
``peer_quality/ratio``, ``peer_quality/reference``) and ``peer_quality.png`` (rel-MSE vs wall time, log-log).
``--quick``: a tiny scene (400 strands x 8 segments, 48 x 48, 4 bounces), 1,2,4,8 spp, one run.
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
from hairlook.renderer import require_hairpt
from hairlook.tools.trade import _renderer_fingerprint, flip_error, rel_mse  # one rel-MSE / FLIP / cache key

BPY_VERSION = "5.0.1"


def default_peer_venv() -> Path:
    """$HAIRLOOK_PEER_VENV, else .venv-peer in a source checkout, else ~/.cache/hairlook/venv-peer."""
    named = settings().peer_venv
    if named:
        return Path(named)
    root = source_checkout()
    return root / ".venv-peer" if root is not None else Path.home() / ".cache" / "hairlook" / "venv-peer"


def peer_job(strands: int, segments: int, width: int, height: int, spp: int, bounces: int,
             radius: float = 0.002) -> dict[str, Any]:
    """The peer scene: the bench groom (straight strands on a sphere head), Chiang hair, one sun, uniform sky."""
    return {
        "scene": {
            "grooms": [{"source": f"builtin:straight?strands={strands}&segments={segments}&seed=3&radius={radius}",
                        "material": {"model": "chiang", "melanin": 0.5, "melanin_redness": 0.0,
                                     "longitudinal_roughness": 0.3, "azimuthal_roughness": 0.3,
                                     "cuticle_tilt_deg": 2.0, "ior": 1.55}}],
            "meshes": [{"source": "builtin:sphere", "radius": 1.0, "albedo": [0.18, 0.18, 0.18]}],
            "camera": {"position": [0, -4.5, 0.6], "look_at": [0, 0, 0.2], "up": [0, 0, 1],
                       "focal_length_mm": 40, "sensor_width_mm": 36},
            "lights": [{"type": "directional", "direction_to_light": [1, -1, 2], "irradiance": 3.0}],
            "environment": {"type": "uniform", "radiance": [0.5, 0.5, 0.5]},
        },
        "render": {"width": width, "height": height, "spp": spp, "max_bounces": bounces,
                   "max_opaque_bounces": bounces, "seed": 1, "aovs": [], "reuse": False,   # a timing
                   "roulette_start": 1},  # Cycles: RR after min_light_bounces = 0, i.e. from bounce 1
    }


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
    if scene["environment"]["type"] != "uniform":
        raise SystemExit("hairlook bench peer: only uniform environments are exported")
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
           "lights": [{"direction": lt["direction"], "irradiance": lt["irradiance"],
                       "angle": 2.0 * math.acos(min(1.0, lt["cos_angle"]))} for lt in scene["lights"]],
           "environment": scene["environment"]["radiance"],
           "render": {"width": r["width"], "height": r["height"], "spp": r["spp"],
                      "bounces": max(r["max_bounces"], r["max_opaque_bounces"]), "seed": r["seed"]},
           "output": str(image)}
    path = out_dir / "peer_scene.json"
    path.write_text(json.dumps(cfg, indent=1))
    return path


# The Blender side: runs in the peer venv (`python cycles_peer.py peer_scene.json`).
BLENDER_SCRIPT = r'''
import json, math, sys, time
from pathlib import Path
import numpy as np
import bpy
from mathutils import Matrix, Vector

cfg_path = Path(sys.argv[1])
cfg = json.loads(cfg_path.read_text())
d = cfg_path.parent
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
scene.render.engine = "CYCLES"
c = scene.cycles
c.device = "CPU"
r = cfg["render"]
c.samples = r["spp"]
c.use_adaptive_sampling = bool(r.get("adaptive", False))   # the equal-samples run: off; the quality sweep: on
if c.use_adaptive_sampling and r.get("adaptive_threshold"):
    c.adaptive_threshold = r["adaptive_threshold"]
c.use_denoising = bool(r.get("denoise", False))
if c.use_denoising:
    import _cycles
    if not _cycles.with_openimagedenoise:
        sys.exit("this Cycles build has no OpenImageDenoise")
    c.denoiser = "OPENIMAGEDENOISE"        # Blender's defaults: albedo + normal guides, accurate prefilter, high
    c.denoising_input_passes = "RGB_ALBEDO_NORMAL"
for k in ("max_bounces", "diffuse_bounces", "glossy_bounces", "transmission_bounces", "volume_bounces",
          "transparent_max_bounces"):
    setattr(c, k, r["bounces"])
c.min_light_bounces = 0
c.min_transparent_bounces = 0
c.blur_glossy = 0.0
c.caustics_reflective = True
c.caustics_refractive = True
c.sample_clamp_direct = 0.0
c.sample_clamp_indirect = 0.0
c.pixel_filter_type = "BOX"
c.filter_width = 1.0
c.seed = r["seed"]
scene.cycles_curves.shape = "THICK_LINEAR"
scene.render.resolution_x = r["width"]
scene.render.resolution_y = r["height"]
scene.render.resolution_percentage = 100
scene.render.film_transparent = False
scene.view_settings.view_transform = "Standard"
scene.render.image_settings.file_format = "OPEN_EXR"
scene.render.image_settings.color_depth = "32"
scene.render.filepath = cfg["output"]

cam = cfg["camera"]
cd = bpy.data.cameras.new("camera")
cd.lens = cam["focal_length_mm"]
cd.sensor_width = cam["sensor_width_mm"]
cd.sensor_fit = "HORIZONTAL"
cd.clip_start = 1e-3
cd.clip_end = 1e5
co = bpy.data.objects.new("camera", cd)
pos, at, up = Vector(cam["position"]), Vector(cam["look_at"]), Vector(cam["up"])
fwd = (at - pos).normalized()
right = fwd.cross(up).normalized()
upv = right.cross(fwd)
co.matrix_world = Matrix(((right.x, upv.x, -fwd.x, pos.x), (right.y, upv.y, -fwd.y, pos.y),
                          (right.z, upv.z, -fwd.z, pos.z), (0, 0, 0, 1)))
scene.collection.objects.link(co)
scene.camera = co

for i, lt in enumerate(cfg["lights"]):
    ld = bpy.data.lights.new(f"sun{i}", "SUN")
    irr = lt["irradiance"]
    peak = max(irr)
    ld.energy = peak                       # W/m^2 = our irradiance at normal incidence
    ld.color = [x / peak for x in irr] if peak > 0 else (1, 1, 1)
    ld.angle = lt["angle"]
    lo = bpy.data.objects.new(f"sun{i}", ld)
    lo.rotation_mode = "QUATERNION"
    lo.rotation_quaternion = Vector(lt["direction"]).to_track_quat("Z", "Y")   # local +Z towards the light
    scene.collection.objects.link(lo)

world = bpy.data.worlds.new("world")
world.use_nodes = True
bg = world.node_tree.nodes["Background"]
bg.inputs["Color"].default_value = (*cfg["environment"], 1.0)
bg.inputs["Strength"].default_value = 1.0
scene.world = world

for i, m in enumerate(cfg["meshes"]):
    p = np.load(d / m["positions"])
    f = np.load(d / m["indices"])
    me = bpy.data.meshes.new(f"mesh{i}")
    me.vertices.add(p.shape[0])
    me.vertices.foreach_set("co", p.ravel())
    me.loops.add(f.size)
    me.loops.foreach_set("vertex_index", f.ravel())
    me.polygons.add(f.shape[0])
    me.polygons.foreach_set("loop_start", np.arange(0, f.size, 3, dtype=np.int32))
    me.update()
    me.shade_smooth()
    mat = bpy.data.materials.new(f"mesh{i}")
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    bsdf = nt.nodes.new("ShaderNodeBsdfDiffuse")
    bsdf.inputs["Color"].default_value = (*m["albedo"], 1.0)
    bsdf.inputs["Roughness"].default_value = 0.0
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    me.materials.append(mat)
    ob = bpy.data.objects.new(f"mesh{i}", me)
    scene.collection.objects.link(ob)

for i, g in enumerate(cfg["grooms"]):
    pts = np.load(d / g["points"])
    rad = np.load(d / g["radius"])
    counts = np.load(d / g["counts"])
    hc = bpy.data.hair_curves.new(f"groom{i}")
    hc.add_curves(counts.tolist())
    hc.set_types(type="POLY")
    hc.position_data.foreach_set("vector", pts.ravel())
    ra = hc.attributes.get("radius") or hc.attributes.new("radius", "FLOAT", "POINT")
    ra.data.foreach_set("value", rad)
    mat = bpy.data.materials.new(f"hair{i}")
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    h = nt.nodes.new("ShaderNodeBsdfHairPrincipled")
    h.model = "CHIANG"
    h.parametrization = "MELANIN"
    h.inputs["Melanin"].default_value = g["melanin"]
    h.inputs["Melanin Redness"].default_value = g["redness"]
    h.inputs["Tint"].default_value = (1, 1, 1, 1)
    h.inputs["Roughness"].default_value = g["roughness"]
    h.inputs["Radial Roughness"].default_value = g["radial_roughness"]
    h.inputs["Coat"].default_value = g["coat"]
    h.inputs["IOR"].default_value = g["ior"]
    h.inputs["Offset"].default_value = g["offset"]
    h.inputs["Random Color"].default_value = 0.0
    h.inputs["Random Roughness"].default_value = 0.0
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(h.outputs["BSDF"], out.inputs["Surface"])
    hc.materials.append(mat)
    ob = bpy.data.objects.new(f"groom{i}", hc)
    scene.collection.objects.link(ob)

t0 = time.perf_counter()
bpy.ops.render.render(write_still=True)
print(f"cycles render call: {time.perf_counter() - t0:.3f} s", flush=True)
'''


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
             out_dir: Path, device: int | None = None) -> dict[str, Any]:
    py = peer_python()
    hairpt = require_hairpt()
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="hairlook-peer-") as tmp:
        work = Path(tmp)
        job = work / "peer_job.json"
        job.write_text(json.dumps(peer_job(strands, segments, width, height, spp, bounces)))
        scene_json = prepare(job, work / "prepared")
        cycles_exr = work / "cycles.exr"
        cfg = export_prepared(scene_json, work / "peer", cycles_exr)
        script = work / "peer" / "cycles_peer.py"
        script.write_text(BLENDER_SCRIPT)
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
        "scene": {"strands": strands, "segments": segs, "width": width, "height": height, "spp": spp,
                  "bounces": bounces},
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
                       scene["bounces"], runs, args.out, args.device)
    else:
        res = {"bmf": {}}
    if not args.no_quality:
        q = run_quality(scene["strands"], scene["segments"], scene["width"], scene["height"], scene["bounces"],
                        args.out, quality_spp=qspp, reference_spp=args.reference_spp, runs=runs,
                        target_rel_mse=args.target_rel_mse, target_spp=args.spp, device=args.device,
                        cache_dir=args.cache, refresh_reference=args.refresh_reference, progress=not args.json)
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
        f"equal samples: {s['strands']} strands, {s['segments']} segments, {s['width']}x{s['height']}, "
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
# Quality = rel-MSE (hairlook.tools.trade.rel_mse, the same function as `hairlook trade`) of a render against the
# renderer's own high-spp reference of the same scene; FLIP (trade.flip_error) is reported beside it.
QUALITY_SPP = (1, 2, 4, 8, 16, 32)
VARIANTS = ("ours", "ours_denoised", "cycles", "cycles_denoised")
VARIANT_LABELS = {"ours": "ours", "ours_denoised": "ours + OIDN", "cycles": "Cycles (adaptive)",
                  "cycles_denoised": "Cycles (adaptive) + OIDN"}
REFERENCE_SPP_FACTOR = 16          # default reference: 16 x the largest sweep spp (its noise ~1/16 of that point's)
QUICK_SCENE = {"strands": 400, "segments": 8, "width": 48, "height": 48, "bounces": 4}
QUICK_QUALITY_SPP = (1, 2, 4, 8)
SWEEP_SEED = 1
REFERENCE_SEEDS = (7_000_001, 7_000_002)   # the two halves of a reference; never a sweep seed


def ours_quality_job(base: dict, spp: int, denoise: bool, seed: int = SWEEP_SEED) -> dict:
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


def _reference_noise(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """(mean, noise) of two independent half references: rel_mse(a, mean) estimates the mean's own rel-MSE
    against the converged image (E (a - m)^2 = var(a) / 2 = var(m))."""
    m = 0.5 * (a + b)
    return m, rel_mse(a, m)


def reference_key(renderer: str, base_job: dict, ref_spp: int, hairpt: str | None = None) -> str:
    """Cache key of a reference: the scene (the peer job, spp and seed left out), the reference spp and the
    renderer version (hairpt: its binary and shaders, trade's fingerprint; Cycles: the bpy version and the
    Blender script), plus the hairlook version (prepare and the export)."""
    j = copy.deepcopy(base_job)
    for k in ("spp", "seed", "roulette_start", "denoise", "aovs"):
        j["render"].pop(k, None)
    if renderer == "ours":
        version = _renderer_fingerprint(hairpt or require_hairpt())
    else:
        version = BPY_VERSION + hashlib.sha256(BLENDER_SCRIPT.encode()).hexdigest()
    text = json.dumps({"renderer": renderer, "job": j, "spp": int(ref_spp), "version": version,
                       "hairlook": hairlook.__version__, "seeds": REFERENCE_SEEDS}, sort_keys=True)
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
                progress: bool = True) -> dict[str, Any]:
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
    base = peer_job(strands, segments, width, height, 1, bounces)
    env = dict(os.environ, HAIRLOOK_HAIRPT=hairpt)
    with tempfile.TemporaryDirectory(prefix="hairlook-peerq-") as tmp:
        work = Path(tmp)
        base_job = work / "base_job.json"
        base_job.write_text(json.dumps(base))
        scene_json = prepare(base_job, work / "prepared")
        base_cfg = export_prepared(scene_json, work / "peer", work / "unused.exr")
        script = work / "peer" / "cycles_peer.py"
        script.write_text(BLENDER_SCRIPT)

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
        for run in range(runs):                # interleaved: ours, Cycles, ours, Cycles ... over the whole sweep
            for spp in spps:
                for dn in (False, True):
                    name = "ours_denoised" if dn else "ours"
                    cmd, exr = ours_cmd(ours_quality_job(base, spp, dn), f"{name}_{spp}")
                    walls[name][spp].append(_timed(cmd, env))
                    if run == 0:
                        img = np.asarray(read_denoised(exr) if dn else read_beauty(exr), np.float64)
                        errs[name][spp] = rel_mse(img, refs["ours"]["rgb"])
                        flips[name][spp] = flip_error(img, refs["ours"]["rgb"])
                    cname = "cycles_denoised" if dn else "cycles"
                    cexr = work / f"{cname}_{spp}.exr"
                    walls[cname][spp].append(_timed(cycles_cmd(f"{cname}_{spp}", spp, dn, True, SWEEP_SEED, cexr)))
                    if run == 0:
                        img = np.asarray(read_beauty(cexr), np.float64)
                        errs[cname][spp] = rel_mse(img, refs["cycles"]["rgb"])
                        flips[cname][spp] = flip_error(img, refs["cycles"]["rgb"])
                    if progress:
                        print(f"peer quality: run {run + 1}/{runs} {spp:4d} spp {'denoised' if dn else 'raw':8s} "
                              f"ours {walls[name][spp][-1]:6.2f} s rel-MSE {errs[name][spp]:.3g} | cycles "
                              f"{walls[cname][spp][-1]:6.2f} s rel-MSE {errs[cname][spp]:.3g}",
                              file=sys.stderr, flush=True)
        shutil.copy(script, out_dir / "cycles_peer.py")

    if target_rel_mse is not None:
        target, target_from = float(target_rel_mse), "--target-rel-mse"
    else:
        ts = target_spp if target_spp in spps else spps[len(spps) // 2]
        target, target_from = errs["ours"][ts], f"ours un-denoised at {ts} spp"
    ref_noise = {k: refs[k]["noise_rel_mse"] for k in refs}
    bias = rel_mse(refs["ours"]["rgb"], refs["cycles"]["rgb"])
    res: dict[str, Any] = {
        "scene": {"strands": strands, "segments_per_strand": segments, "width": width, "height": height,
                  "bounces": bounces},
        "quality_spp": spps, "runs": runs, "cycles": caps,
        "settings": {"ours": "schema defaults (roulette_start 3), no AOVs; denoised: OIDN (pyoidn) on the beauty, "
                             "no guides",
                     "cycles": "adaptive sampling (threshold 0.01, automatic minimum), samples = spp as the "
                               "maximum; denoised: OpenImageDenoise, albedo + normal guides"},
        "references": {k: {kk: refs[k][kk] for kk in ("spp", "noise_rel_mse", "dir", "cached", "render_s",
                                                       "seconds_this_run")} for k in refs},
        "reference_bias_rel_mse": bias,
        "reference_bias_minus_noise": max(0.0, bias - ref_noise["ours"] - ref_noise["cycles"]),
        "variants": {v: {"label": VARIANT_LABELS[v], "spp": spps, "wall_s": [_stats(walls[v][s]) for s in spps],
                         "rel_mse": [errs[v][s] for s in spps], "flip": [flips[v][s] for s in spps]}
                     for v in VARIANTS},
    }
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

    best_ours, best_ours_t = best(("ours", "ours_denoised"))
    best_cyc, best_cyc_t = best(("cycles", "cycles_denoised"))
    res["ratio_time_to_target_ours_over_cycles"] = {
        "raw": ratio(variants["ours"]["time_to_target_s"], variants["cycles"]["time_to_target_s"]),
        "denoised": ratio(variants["ours_denoised"]["time_to_target_s"],
                          variants["cycles_denoised"]["time_to_target_s"]),
        "best": ratio(best_ours_t, best_cyc_t), "best_ours": best_ours, "best_cycles": best_cyc}
    bounded = {k: [n for n in pair if variants[n]["time_to_target_status"] == "first_point"]
               for k, pair in (("raw", ("ours", "cycles")), ("denoised", ("ours_denoised", "cycles_denoised")),
                               ("best", (best_ours, best_cyc)) if best_ours and best_cyc else ("best", ()))}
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
                                 for k in ("raw", "denoised", "best") if r[k] is not None}
    out["peer_quality/reference"] = {
        "target_rel_mse": {"value": res["target_rel_mse"]},
        "bias_rel_mse_ours_vs_cycles": {"value": res["reference_bias_rel_mse"]},
        "ours_noise_rel_mse": {"value": res["references"]["ours"]["noise_rel_mse"]},
        "cycles_noise_rel_mse": {"value": res["references"]["cycles"]["noise_rel_mse"]}}
    return out


def plot_quality(res: dict, path: Path) -> None:
    """rel-MSE against wall time (log-log), both renderers, denoised and not, the target and where it is met."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    style = {"ours": ("#1f77b4", "-", "o"), "ours_denoised": ("#1f77b4", "--", "s"),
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
    ax.set_title(f"hairlook bench peer: time to equal quality ({s['strands']} strands x {s['segments_per_strand']}, "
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
    head = f"{'spp':>5s} | " + " | ".join(f"{v[n]['label']:>26s}" for n in VARIANTS)
    sub = f"{'':>5s} | " + " | ".join(f"{'wall s':>8s} {'rel-MSE':>9s} {'FLIP':>7s}" for _ in VARIANTS)
    lines += [head, sub, "-" * len(head)]
    for i, s in enumerate(res["quality_spp"]):
        cells = []
        for n in VARIANTS:
            d = v[n]
            cells.append(f"{d['wall_s'][i]['value']:8.2f} {d['rel_mse'][i]:9.3g} {d['flip'][i]:7.4f}")
        lines.append(f"{s:5d} | " + " | ".join(cells))
    ttt = []
    for n in VARIANTS:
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
    if any(ub.values()):
        lines.append("  * a term met at the first sweep point (an upper bound): lower the target or the first spp")
    if "warning" in res:
        lines.append("warning: " + res["warning"])
    lines.append(f"plot: {res['plot']}")
    return "\n".join(lines)
