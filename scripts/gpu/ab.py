"""GPU-machine side of scripts/gpu/run.sh: the standard scene prepared once per mode, rendered by several hairpt
builds interleaved. BINS="name=path[:shader_dir],..."; ARGS_<name>: extra hairpt arguments; ENV_<name>: "VAR=value ..." for that build; writes $OUT/ab.json
(every metrics.json) and prints medians."""
import json
import os
import statistics
import subprocess
import time
from pathlib import Path

from hairlook.prepare.pipeline import prepare_job
from hairlook.schema.job import load_job
from hairlook.tools.bench import standard_job

out = Path(os.environ["OUT"])
quick = os.environ.get("QUICK") == "1"
S, K, W, H = (500, 8, 64, 64) if quick else (50000, 48, 1920, 1080)
runs = int(os.environ.get("RUNS", "1" if quick else "3"))
modes = os.environ.get("MODES", "dots,lss_emulated").split(",")
bins = []
for item in os.environ["BINS"].split(","):
    name, rest = item.split("=", 1)
    exe, _, sh = rest.partition(":")
    bins.append((name, exe, sh))
work = Path("/tmp/ab")
work.mkdir(exist_ok=True)
scenes = {}
for m in modes:
    job = standard_job(S, K, W, H, 1, 6, geometry={"mode": m})
    jp = work / f"job_{m}.json"
    jp.write_text(json.dumps(job))
    t0 = time.time()
    scenes[m] = prepare_job(load_job(jp), jp, work / f"prep_{m}")
    print(f"prepared {m} in {time.time() - t0:.1f} s", flush=True)
res = {}
for r in range(runs):
    for m in modes:
        for name, exe, sh in bins:
            env = dict(os.environ)
            env.pop("HAIRLOOK_SHADER_DIR", None)
            if sh:
                env["HAIRLOOK_SHADER_DIR"] = sh
            extra = os.environ.get(f"ARGS_{name}", "").split()
            env.pop("HAIRPT_PATH_LOOP", None)
            env.update(kv.split("=", 1) for kv in os.environ.get(f"ENV_{name}", "").split())
            o = work / f"o_{name}_{m}"
            t0 = time.time()
            p = subprocess.run([exe, "render", str(scenes[m]), "--out", str(o), *extra], capture_output=True, text=True, env=env)
            wall = time.time() - t0
            if p.returncode:
                print(name, m, "FAILED", p.returncode, p.stderr[-1500:], flush=True)
                continue
            met = json.loads((o / "metrics.json").read_text())
            met["wall_s"] = wall
            res.setdefault(f"{name}/{m}", []).append(met)
            t = met["timings_ms"]
            print(f"{r} {name:10s} {m:13s} wall {wall:6.2f} s  " + " ".join(f"{k} {v:.2f}" for k, v in t.items() if isinstance(v, (int, float))), flush=True)
    (out / "ab.json").write_text(json.dumps(res))
print("medians (ms):")
for key, ms in res.items():
    keys = ms[0]["timings_ms"].keys()
    print(key, {k: round(statistics.median(x["timings_ms"].get(k, 0) for x in ms), 3) for k in keys if isinstance(ms[0]["timings_ms"][k], (int, float))},
          "wall", round(statistics.median(x["wall_s"] for x in ms), 2), "mem", {k: v for k, v in ms[0]["memory_bytes"].items()})
