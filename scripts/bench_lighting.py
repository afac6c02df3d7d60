"""The cost of lookdev lighting (docs/PERFORMANCE.md): path-tracing time per sample of one prepared scene under
the build before it (BEFORE, which reads scene.json version 2) and this build (AFTER), interleaved, for the demo
scene (one directional light: next-event estimation as before, now through the emitter picker) and the sun-and-sky
scene (the map reached by BSDF sampling before, importance-sampled under MIS after); the CDF build of a 4096 x 2048
map; the memory of a map. Medians of --runs, ratios after / before, BMF JSON to --out.

    python scripts/bench_lighting.py BEFORE_HAIRPT AFTER_HAIRPT [--runs 5] [--out bench_lighting.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from lighting.maps import sun_and_sky, write_map  # noqa: E402


def _v2(scene: dict) -> dict:
    """The same prepared scene as version 2 (directional lights only, no light_sampling)."""
    s = json.loads(json.dumps(scene))
    s["version"] = 2
    s["lights"] = [{"direction": lt["direction"], "cos_angle": lt["cos_angle"], "irradiance": lt["irradiance"]}
                   for lt in s["lights"] if lt["type"] == "directional"]
    s["render"].pop("light_sampling", None)
    return s


def _prepare(job: dict, work: Path, name: str) -> tuple[Path, Path]:
    d = work / name
    d.mkdir(parents=True)
    (d / "job.json").write_text(json.dumps(job))
    subprocess.run([sys.executable, "-m", "hairlook", "prepare", str(d / "job.json"), "--out", str(d / "prep"),
                    "--quiet"], check=True, cwd=ROOT)
    v3 = d / "prep" / "scene.json"
    v2 = d / "prep" / "scene_v2.json"
    v2.write_text(json.dumps(_v2(json.loads(v3.read_text()))))
    return v2, v3


def _per_spp(exe: str, scene: Path, out: Path) -> tuple[float, dict]:
    subprocess.run([exe, "render", str(scene), "--out", str(out)], check=True, capture_output=True)
    m = json.loads((out / "metrics.json").read_text())
    return m["timings_ms"]["path_tracing_per_spp"], m


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("before")
    ap.add_argument("after")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--out", default="bench_lighting.json")
    a = ap.parse_args()
    demo = json.loads((ROOT / "examples" / "demo_job.json").read_text())
    demo["render"].update(width=128, height=128, spp=8)
    bmf: dict = {}
    with tempfile.TemporaryDirectory(prefix="hairlook-bench-lighting-") as tmp:
        work = Path(tmp)
        sky = sun_and_sky(work / "sky.exr")
        env_job = json.loads(json.dumps(demo))
        env_job["scene"]["lights"] = []
        env_job["scene"]["environment"] = {"type": "latlong", "file": str(sky), "radiance": [1, 1, 1]}
        for name, job in (("demo_directional", demo), ("sun_and_sky_map", env_job)):
            v2, v3 = _prepare(job, work, name)
            before, after = [], []
            for i in range(a.runs):  # interleaved: B A B A ...
                before.append(_per_spp(a.before, v2, work / name / f"b{i}")[0])
                t, m = _per_spp(a.after, v3, work / name / f"a{i}")
                after.append(t)
            b, f = statistics.median(before), statistics.median(after)
            print(f"{name}: path tracing per spp, before {b:.2f} ms, after {f:.2f} ms, after/before {f / b:.3f} "
                  f"({a.runs} runs each, interleaved)")
            bmf[f"lighting/{name}"] = {"before_ms_per_spp": {"value": b}, "after_ms_per_spp": {"value": f},
                                       "ratio": {"value": f / b}}
            if "env_map" in m["memory_bytes"]:
                bmf[f"lighting/{name}"]["env_map_bytes"] = {"value": m["memory_bytes"]["env_map"]}
        # the CDF build of a 4k map (hairpt probe-env builds it as a render does; one query)
        w, h = 4096, 2048
        rng = np.random.default_rng(1)
        big = write_map(work / "4k.exr", rng.random((h, w, 3), np.float32) * 4.0)
        q = np.zeros((1, 8), np.float32)
        q.tofile(work / "q.bin")
        builds = []
        for _ in range(a.runs):
            r = subprocess.run([a.after, "probe-env", str(big), str(work / "q.bin"), str(work / "r.bin")],
                               check=True, capture_output=True, text=True)
            builds.append(json.loads(r.stdout.strip().splitlines()[-1])["build_ms"])
        cdf = statistics.median(builds)
        mem = w * h * 16 + h * 4
        print(f"CDF build of a {w} x {h} map: {cdf:.1f} ms (median of {a.runs}); device memory of the map "
              f"{mem / 2**20:.1f} MiB ({w * h} texels x 16 B, the conditional CDFs in the texels' w, + {h * 4} B "
              "of marginal)")
        bmf["lighting/env_cdf_build_4k"] = {"build_ms": {"value": cdf}, "map_bytes": {"value": mem}}
    Path(a.out).write_text(json.dumps(bmf, indent=1) + "\n")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
