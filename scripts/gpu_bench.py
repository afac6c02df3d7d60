#!/usr/bin/env python3
"""GPU benchmark of the renderer core: device capabilities, the demo job, and the standard 1080p hair scene
(50 k strands, about 2.4 M segments, 1 spp, 6 hair bounces) in every geometry mode, several runs each.

Runs with the portable renderer build (no OpenImageIO needed) on a machine whose Python has the hairlook package
on PYTHONPATH. Usage: gpu_bench.py HAIRPT OUTDIR [--runs N]
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

STANDARD_JOB = {
    "scene": {
        "grooms": [{"source": "builtin:straight?strands=50000&segments=48&seed=3&radius=0.002",
                    "material": {"model": "far_field", "melanin": 0.5}}],
        "meshes": [{"source": "builtin:sphere", "radius": 1.0}],
        "lights": [{"type": "directional", "direction_to_light": [1, -1, 2], "irradiance": 3.0}],
    },
    "render": {"width": 1920, "height": 1080, "spp": 1, "max_bounces": 6, "max_opaque_bounces": 2, "seed": 1},
}


def run(cmd: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("hairpt")
    ap.add_argument("out", type=Path)
    ap.add_argument("--runs", type=int, default=3)
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    work = Path("/tmp/hairlook-gpu")
    work.mkdir(exist_ok=True)
    results: dict = {}

    dev = run([a.hairpt, "devices", "--json"])
    results["devices"] = json.loads(dev.stdout) if dev.returncode == 0 else {"error": dev.stderr}
    native = any(d.get("native_lss") and d.get("selected") for d in results["devices"]) if dev.returncode == 0 else False

    demo = run([a.hairpt, "render", "examples/demo_job.json", "--out", str(work / "demo")])
    results["demo"] = (json.loads((work / "demo" / "metrics.json").read_text()) if demo.returncode == 0
                       else {"error": demo.stderr[-2000:]})

    job = work / "standard.json"
    job.write_text(json.dumps(STANDARD_JOB))
    t0 = time.time()
    prep = run([sys.executable, "-m", "hairlook", "prepare", str(job), "--out", str(work / "prepared")])
    results["prepare_s"] = time.time() - t0
    if prep.returncode != 0:
        results["prepare_error"] = prep.stderr[-2000:]
    else:
        scene_path = work / "prepared" / "scene.json"
        base = json.loads(scene_path.read_text())
        modes = ["off", "dots", "lss_emulated"] + (["lss"] if native else [])
        for mode in modes:
            base["geometry"]["mode"] = mode
            scene_path.write_text(json.dumps(base))
            runs = []
            for i in range(a.runs):
                r = run([a.hairpt, "render", str(scene_path), "--out", str(work / f"std_{mode}")])
                if r.returncode != 0:
                    runs.append({"error": r.stderr[-2000:]})
                    break
                runs.append(json.loads((work / f"std_{mode}" / "metrics.json").read_text()))
            results[f"standard_{mode}"] = runs
            ok = [m for m in runs if "error" not in m]
            if ok:
                keys = ["blas_build", "tlas_build", "hair_primary", "opaque_primary", "path_tracing", "total"]
                med = {k: statistics.median(m["timings_ms"][k] for m in ok) for k in keys}
                print(mode, "median ms", json.dumps({k: round(v, 3) for k, v in med.items()}),
                      "hair_blas MB", ok[0]["memory_bytes"]["hair_blas"] / 1e6, flush=True)
    (a.out / "gpu_results.json").write_text(json.dumps(results, indent=1))
    print(json.dumps(results["devices"], indent=1)[:3000])
    return 0


if __name__ == "__main__":
    sys.exit(main())
