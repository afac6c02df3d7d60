"""GPU-machine side of scripts/gpu/run.sh: the warm renderer against a process per job, on the renderer session
directly (the service's own packages do not travel to the GPU machine; the job schema and prepare do).

Writes $OUT/warm.json and prints a summary:
* wedge: the demo-sized 16-job material wedge (2 000 strands x 16 segments, 256^2, 16 spp), prepared per job
  through the prepare cache, rendered (a) by `hairpt render` per job and (b) by one warmed-up `hairpt serve`;
  jobs per second, wall, the GPU work (every GPU pass the metrics time) and its share of the wall, per-job overhead;
* turntable: 24 frames of the standard groom (50 000 x 48, 2.4 M segments) at 512^2, 16 spp, the camera orbiting
  (warm): how many frames built a BLAS;
* path_loop: megakernel against wavefront per geometry mode on the warm renderer (the standard groom at 512^2,
  16 spp), path-tracing GPU ms.
The build is .gpu/build_new (portable: the EXR is written as render.exr.f32).
"""
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from hairlook.prepare.cache import PrepareCache
from hairlook.prepare.pipeline import prepare_job
from hairlook.renderer.session import RendererSession
from hairlook.schema.job import validate_job
from hairlook.tools.bench import standard_job

out = Path(os.environ["OUT"])
exe = os.environ.get("HAIRPT", str(Path(".gpu/build_new/hairpt").resolve()))
quick = os.environ.get("QUICK") == "1"
work = Path("/tmp/warm")
work.mkdir(exist_ok=True)
cache = PrepareCache(work / "prepare-cache")
GPU_PASSES = ("skinning", "hair_geometry", "blas_build", "blas_compact", "tlas_build", "opaque_primary",
              "hair_primary", "path_tracing")
res: dict = {"hairpt": exe}


def demo(melanin, rough, w=256, h=256, spp=16):
    return {"scene": {"grooms": [{"source": "builtin:wavy?strands=2000&segments=16&seed=7",
                                  "material": {"model": "far_field", "melanin": melanin,
                                               "longitudinal_roughness": rough}}],
                      "meshes": [{"source": "builtin:sphere", "radius": 1.0, "albedo": [0.18, 0.18, 0.18]}],
                      "camera": {"position": [0, -4.5, 0.6], "look_at": [0, 0, 0.2], "up": [0, 0, 1],
                                 "focal_length_mm": 40, "sensor_width_mm": 36},
                      "lights": [{"type": "directional", "direction_to_light": [1, -1, 2], "irradiance": 3.0}],
                      "environment": {"type": "uniform", "radiance": [0.5, 0.5, 0.5]}},
            "geometry": {"mode": "auto"}, "render": {"width": w, "height": h, "spp": spp, "seed": 1}}


def prepared(doc, name):
    jp = work / f"{name}.json"
    jp.write_text(json.dumps(doc))
    return prepare_job(validate_job(doc, str(jp)), jp, work / name / "prepared", cache=cache)


def gpu_ms(m):
    t = m["timings_ms"]
    hit = m.get("cache", {}).get("geometry", {}).get("hit")
    skip = ("skinning", "hair_geometry", "blas_build", "blas_compact", "tlas_build") if hit else ()
    return sum(float(t.get(k, 0.0)) for k in GPU_PASSES if k not in skip)


def one_shot(scene, o):
    p = subprocess.run([exe, "render", str(scene), "--out", str(o)], capture_output=True, text=True)
    if p.returncode:
        raise RuntimeError(p.stdout[-2000:] + p.stderr[-2000:])
    return json.loads((o / "metrics.json").read_text())


wedge = [demo(m, r) for m in (0.1, 0.35, 0.6, 0.85) for r in (0.15, 0.3, 0.45, 0.6)]
if quick:   # a check of the script on lavapipe
    wedge = [demo(0.2 * k, 0.3, 32, 32, 2) for k in range(4)]
rounds = int(os.environ.get("ROUNDS", "3"))
t0 = time.perf_counter()
session = RendererSession(exe=exe, scene_cache_bytes=None)
session.start()
res["session_start_ms"] = (time.perf_counter() - t0) * 1e3
res["warm_up"] = session.warmed_up
res["wedge"] = {"one_shot": [], "warm": []}
for r in range(rounds):
    for mode in ("one_shot", "warm"):
        metrics = []
        t0 = time.perf_counter()
        for i, doc in enumerate(wedge):
            scene = prepared(doc, f"w{r}_{mode}_{i}")
            o = work / f"o_{r}_{mode}_{i}"
            if mode == "warm":
                session.render(scene, o)
                metrics.append(json.loads((o / "metrics.json").read_text()))
            else:
                metrics.append(one_shot(scene, o))
        wall = (time.perf_counter() - t0) * 1e3
        g = sum(gpu_ms(m) for m in metrics)
        res["wedge"][mode].append({"wall_ms": wall, "jobs_per_s": len(wedge) / (wall / 1e3), "gpu_ms": g,
                                   "gpu_busy": g / wall, "overhead_per_job_ms": (wall - g) / len(wedge),
                                   "hits": sum(bool(m.get("cache", {}).get("geometry", {}).get("hit"))
                                               for m in metrics),
                                   "upload_ms": [m["timings_ms"].get("upload") for m in metrics][:2]})
        print(mode, json.dumps(res["wedge"][mode][-1]), flush=True)
for mode in ("one_shot", "warm"):
    runs = res["wedge"][mode]
    res["wedge"][mode + "_median"] = {k: statistics.median(x[k] for x in runs)
                                      for k in ("wall_ms", "jobs_per_s", "gpu_ms", "gpu_busy", "overhead_per_job_ms")}
print("wedge medians", json.dumps({k: v for k, v in res["wedge"].items() if k.endswith("median")}), flush=True)

# the renderer alone: the same prepared scene rendered again and again (no prepare, no Python I/O)
scene = prepared(wedge[0], "alone")
walls = []
for i in range(5 if quick else 30):
    t0 = time.perf_counter()
    session.render(scene, work / "o_alone")
    walls.append((time.perf_counter() - t0) * 1e3)
m = json.loads((work / "o_alone" / "metrics.json").read_text())
res["renderer_alone"] = {"median_ms": statistics.median(walls), "jobs_per_s": 1e3 / statistics.median(walls),
                         "gpu_ms": gpu_ms(m), "timings_ms": m["timings_ms"]}
print("renderer alone", json.dumps({k: v for k, v in res["renderer_alone"].items() if k != "timings_ms"}), flush=True)

# turntable of the standard groom, the camera orbiting: BLAS builds
S, K = (2000, 16) if quick else (50000, 48)
frames = 4 if quick else 24
built, tt = [], []
for k in range(frames):
    a = 2 * math.pi * k / frames
    doc = standard_job(S, K, *((32, 32, 1) if quick else (512, 512, 16)), 6)
    cam = doc["scene"]["camera"] = {"position": [0, -4.5, 0.6], "look_at": [0, 0, 0.2], "up": [0, 0, 1],
                                    "focal_length_mm": 40, "sensor_width_mm": 36}
    px, py, pz = cam["position"]
    lx, ly, lz = cam["look_at"]
    rx, ry = px - lx, py - ly
    cam["position"] = [lx + rx * math.cos(a) - ry * math.sin(a), ly + rx * math.sin(a) + ry * math.cos(a), pz]
    t0 = time.perf_counter()
    sc = prepared(doc, f"tt{k}")
    t_prep = (time.perf_counter() - t0) * 1e3
    t0 = time.perf_counter()
    session.render(sc, work / "o_tt")
    mm = json.loads((work / "o_tt" / "metrics.json").read_text())
    built.append(not mm["cache"]["geometry"]["hit"])
    tt.append({"prepare_ms": t_prep, "render_ms": (time.perf_counter() - t0) * 1e3, "gpu_ms": gpu_ms(mm),
               "hit": mm["cache"]["geometry"]["hit"], "blas_build_ms": mm["timings_ms"]["blas_build"]})
    print("frame", k, json.dumps(tt[-1]), flush=True)
res["turntable"] = {"frames": frames, "blas_built": sum(built), "per_frame": tt}

# path loops per geometry mode, warm (the standard groom, 512^2, 16 spp)
res["path_loop"] = {}
for mode in ("dots", "lss_emulated"):
    doc = standard_job(S, K, *((32, 32, 1) if quick else (512, 512, 16)), 6, geometry={"mode": mode})
    for loop in ("megakernel", "wavefront"):
        doc["render"]["path_loop"] = loop
        sc = prepared(doc, f"pl_{mode}_{loop}")
        pts = []
        for r in range(3):
            session.render(sc, work / "o_pl")
            pts.append(json.loads((work / "o_pl" / "metrics.json").read_text())["timings_ms"]["path_tracing"])
        res["path_loop"][f"{mode}/{loop}"] = {"path_tracing_ms": statistics.median(pts), "runs": pts}
        print("path loop", mode, loop, statistics.median(pts), flush=True)
res["stats"] = session.stats()
session.close()
(out / "warm.json").write_text(json.dumps(res, indent=1))
print("done", file=sys.stderr)
