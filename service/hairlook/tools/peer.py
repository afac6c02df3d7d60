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
"""

from __future__ import annotations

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

from hairlook.config import settings, source_checkout
from hairlook.prepare.pipeline import prepare
from hairlook.renderer import require_hairpt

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
                   "max_opaque_bounces": bounces, "seed": 1, "aovs": [],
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
c.use_adaptive_sampling = False
c.use_denoising = False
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
    p = bsub.add_parser("peer", help="whole-process time of ours vs Blender Cycles (bpy, own venv) on one scene")
    p.add_argument("--strands", type=int, default=10000)
    p.add_argument("--segments", type=int, default=32, help="segments per strand")
    p.add_argument("--width", type=int, default=256)
    p.add_argument("--height", type=int, default=256)
    p.add_argument("--spp", type=int, default=16)
    p.add_argument("--bounces", type=int, default=8)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--device", type=int, default=None)
    p.add_argument("--out", type=Path, default=Path("out/bench"), help="folder of the images and the result JSON")
    p.add_argument("--json", action="store_true", help="print BMF JSON")
    p.set_defaults(func=_cmd_peer)


def _cmd_peer(args) -> int:
    res = run_peer(args.strands, args.segments, args.width, args.height, args.spp, args.bounces, args.runs,
                   args.out, args.device)
    (args.out / "peer.json").write_text(json.dumps(res, indent=1))
    if args.json:
        print(json.dumps(res["bmf"], indent=1))
        return 0
    s = res["scene"]
    print(f"scene: {s['strands']} strands, {s['segments']} segments, {s['width']}x{s['height']}, {s['spp']} spp, "
          f"{s['bounces']} bounces; median of {res['runs']} interleaved runs (whole processes)")
    o, c, r = res["ours"]["wall_s"], res["cycles"]["wall_s"], res["ratio_ours_over_cycles"]
    print(f"ours   ({res['ours']['device']['name']}, {res['ours']['geometry_mode']}): {o['value']:8.2f} s "
          f"[{o['lower_value']:.2f}, {o['upper_value']:.2f}]")
    print(f"cycles (bpy {BPY_VERSION}, CPU):       {c['value']:8.2f} s [{c['lower_value']:.2f}, {c['upper_value']:.2f}]")
    print(f"ours / cycles: {r['value']:.2f}x [{r['lower_value']:.2f}, {r['upper_value']:.2f}]")
    im = res["images"]
    print(f"images: {res['image']} (mean ours {im['mean_ours']:.4f}, cycles {im['mean_cycles']:.4f}, "
          f"8x8-block rel. L1 {im['rel_l1_of_8x8_block_means']:.3f})")
    return 0
