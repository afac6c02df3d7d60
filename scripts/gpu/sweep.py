"""GPU-machine side of scripts/gpu/run.sh: the standard-scene table for each lever (hairlook.tools.bench.run_table).
VARIANTS: which of the variants below; writes $OUT/sweep.json."""
import json
import os
import time
from pathlib import Path

from hairlook.tools.bench import run_table

out = Path(os.environ["OUT"])
quick = os.environ.get("QUICK") == "1"
S, K, W, H = (500, 8, 64, 64) if quick else (50000, 48, 1920, 1080)
runs = 1 if quick else 3
variants = [
    ("base", ["off", "dots", "lss_emulated"], {}, {}),
    ("roulette_off", ["dots", "lss_emulated"], {}, {"roulette_start": None}),
    ("spb2", ["lss_emulated"], {"segments_per_box": 2}, {}),
    ("spb4", ["lss_emulated"], {"segments_per_box": 4}, {}),
    ("bps2", ["lss_emulated"], {"boxes_per_segment": 2}, {}),
    ("rect_on", ["dots", "lss_emulated"], {}, {"hair_primary_bounds": True}),
    ("endcaps_none", ["lss_emulated"], {"end_caps": "none"}, {}),
]
only = os.environ.get("VARIANTS")
if only:
    variants = [v for v in variants if v[0] in only.split(",")]
res = {}
def _mk(p):
    p.mkdir(parents=True, exist_ok=True)
    return p
for name, modes, geo, ren in variants:
    t0 = time.time()
    try:
        r = run_table(S, K, W, H, 1, 6, runs, modes=modes, work=_mk(Path(f"/tmp/w_{name}")), geometry=geo, render=ren)
    except Exception as e:  # keep the other variants
        print(name, "FAILED", repr(e)[-800:], flush=True)
        continue
    r["metrics"] = {m: json.loads((Path(f"/tmp/w_{name}") / f"out_{m}" / "metrics.json").read_text()) for m in modes}
    res[name] = r
    print(f"== {name} ({time.time() - t0:.0f} s)", flush=True)
    for row in r["rows"]:
        print("  ", row["row"], {m: round(row[m]["value"], 3) for m in modes})
    (out / "sweep.json").write_text(json.dumps(res, indent=1))
