"""``hairlook bench budget``: how well a time budget's prediction holds on jobs unlike the trade scene.

Two sets of renders, interleaved so that the drift of a shared machine hits both alike:

* **the trade table**: the trade's scene (``quality.knobs.standard_job(quick=True)``, 48 x 48, 500 strands x 10
  segments: what CI posts) rendered once per trade setting of the full sweep (``trade.sweep_settings``: spp 1 to
  256, bounces 0 to 16, dots, far-field, roulette, LOD, denoise and the combos), ``seeds`` times each, one
  ``hairpt render`` process per render as ``hairlook trade`` does. Its ``time_ms`` (hairpt ``timings_ms.total``
  plus the denoiser, mean over seeds) is the table a budget chose from before the cost model;
* **the jobs**: ``jobs`` scenes unlike it (builtin straight / wavy / curly grooms of 1 k to 2.4 M segments,
  64 x 64 to 1024 x 1024, cameras near and far, with and without the head mesh, AOVs or none, extra sphere and
  rect lights), each with the knobs of one trade setting applied (what a budget does to a job), rendered on one
  warm renderer (``hairpt serve``) as the service's workers do, its geometry cache cleared before each render
  (every render is a job's first). Most are small; the few big ones (BIG) have 1 spp. Each job is rendered
  ``passes`` times (the second pass in the reverse order, a third for a cheap job whose two disagree by more
  than GOAL) and its **actual** time is the fastest: on a machine shared with other engineers the fastest
  render is the one least slowed by them (``pass_spread``: how much the passes disagree).

Each job is predicted twice, the way a budget would have predicted it when it was submitted:

* **before**: the trade row's ``time_ms`` as measured (the table-row method);
* **after**: :mod:`hairlook.quality.cost_model`, fitted on the trade table and on every *other* job
  (leave-one-out), evaluated on the job's document alone (its segment count estimated from the groom source
  and LOD, never read from its metrics). Also **after, table only**: fitted on the trade table alone (a device
  with no finished jobs yet).

Reported per method: the share of jobs predicted within +-30 %, the median and p90 of |predicted / actual - 1|
(actual = hairpt ``timings_ms.total`` + denoise, as a job's budget shows it), the same against every single
render, and the passes' own spread (slower / faster - 1: the machine's noise, a floor for any prediction). BMF
JSON (``--json``) has one benchmark per method (``budget/before``, ``budget/after``, ``budget/after_table_only``)
with measures ``within_30pct``, ``median_abs_rel_error``, ``p90_abs_rel_error`` and ``jobs``, and
``budget/pass_spread``.
"""

from __future__ import annotations

import copy
import json
import math
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from hairlook.quality import cost_model
from hairlook.quality.knobs import apply_knobs, knobs_of, standard_job
from hairlook.tools.trade import sweep_settings

GOAL = 0.30                    # |predicted / actual - 1| <= GOAL counts as held
STYLES = ("straight", "wavy", "curly")
# (strands, segments per strand): 32 k to 2.4 M segments; most small
GROOMS = ((2000, 16), (4000, 8), (2000, 24), (4000, 16), (3000, 32), (8000, 16), (6000, 24), (10000, 16),
          (12000, 24), (10000, 32), (20000, 16), (16000, 32), (30000, 24), (25000, 48), (50000, 48))
SIZES = ((64, 64), (96, 96), (128, 128), (128, 72), (160, 160), (192, 192), (256, 256), (256, 144),
         (320, 320), (384, 216), (512, 512), (768, 432), (1024, 1024))
PIXEL_SAMPLES_CAP = 200_000    # pixels x spp of an ordinary job (the big ones get 1 spp)
# the big ones: (size, groom), 1 spp, a camera at 4.5 m or more
BIG = (((1024, 1024), (10000, 32)), ((512, 512), (50000, 48)), ((768, 432), (25000, 48)),
       ((1024, 576), (20000, 16)), ((640, 360), (50000, 48)), ((512, 512), (30000, 24)))
TIEBREAK_MS = 5000.0           # a job faster than this whose passes disagree by more than GOAL gets one more


def trade_table_job() -> dict:
    return standard_job(quick=True)


def trade_settings() -> list[tuple[str, dict]]:
    """(name, knobs) of the trade's full sweep around the trade scene's own knobs (emulated LSS: lavapipe)."""
    base_job = trade_table_job()
    base = knobs_of(base_job)
    if base["mode"] == "auto":
        base["mode"] = "lss_emulated"
    segs = validate_segments(base_job)
    return [(s.name, {**base, **s.knobs}) for s in sweep_settings(base, quick=False, native_lss=False,
                                                                  segments=segs)]


def validate_segments(job: dict) -> int:
    est = cost_model.estimate_segments(job)
    return int(est.segments)


def _scene(rng: random.Random, i: int, size: tuple[int, int], groom: tuple[int, int], far: bool = False) -> dict:
    style = STYLES[i % len(STYLES)]
    strands, segs = groom
    dist = rng.choice((4.5, 5.5, 7.0) if far else (3.2, 3.8, 4.5, 5.5, 7.0))
    focal = rng.choice((35.0, 40.0, 50.0, 60.0))
    scene: dict[str, Any] = {
        "grooms": [{"source": f"builtin:{style}?strands={strands}&segments={segs}&seed={101 + i}",
                    "material": {"model": "chiang", "melanin": rng.choice((0.1, 0.35, 0.6, 0.9)),
                                 "longitudinal_roughness": rng.choice((0.2, 0.3, 0.45)),
                                 "azimuthal_roughness": 0.3}}],
        "meshes": [{"source": "builtin:sphere", "radius": 1.0, "albedo": [0.18, 0.18, 0.18]}],
        "camera": {"position": [rng.uniform(-0.6, 0.6), -dist, rng.uniform(0.2, 1.2)],
                   "look_at": [0.0, 0.0, rng.uniform(0.1, 0.5)], "up": [0.0, 0.0, 1.0],
                   "focal_length_mm": focal, "sensor_width_mm": 36.0},
        "lights": [{"type": "directional", "direction_to_light": [1.0, -1.0, 2.0], "irradiance": 3.0}],
        "environment": {"type": "uniform", "radiance": [0.5, 0.5, 0.5]},
    }
    if i % 7 == 3:                       # no head: the groom alone
        scene["meshes"] = []
    if i % 5 == 2:                       # lookdev lights
        scene["lights"].append({"type": "sphere", "position": [-2.0, -2.0, 2.0], "radius": 0.3, "power": 400.0})
    if i % 6 == 4:
        scene["lights"].append({"type": "rect", "position": [2.0, -1.5, 2.5], "size": [1.0, 1.0],
                                "power": 300.0})
    render: dict[str, Any] = {"width": size[0], "height": size[1], "seed": 1 + i, "reuse": False,
                              "max_opaque_bounces": rng.choice((1, 2, 2, 4))}
    if i % 4 == 1:
        render["aovs"] = []              # no AOVs: the visibility passes are skipped
    return {"scene": scene, "geometry": {"mode": "auto"}, "lod": {"strand_fraction": 1.0}, "render": render}


def budget_jobs(n: int = 48, seed: int = 18) -> list[dict]:
    """``n`` jobs unlike the trade scene: {name, setting, knobs, document}, deterministic for a seed. Sizes,
    grooms and settings are drawn so that each trade setting appears about equally often and the pixels x
    spp of a job stays under PIXEL_SAMPLES_CAP; every eighth job is a big one (512 x 512 to 1024 x 1024,
    up to 2.4 M segments; BIG) with the 1-spp setting."""
    rng = random.Random(seed)
    settings = trade_settings()
    one_spp = next(s for s in settings if s[1]["spp"] == 1)
    out = []
    order = list(range(len(settings)))
    rng.shuffle(order)
    k = 0
    for i in range(n):
        big = i % 8 == 7
        if big:                          # a big one
            size, groom = BIG[(i // 8) % len(BIG)]
            name, knobs = one_spp
        else:
            name, knobs = settings[order[k % len(order)]]
            k += 1
            fits = [s for s in SIZES[:-2] if s[0] * s[1] * knobs["spp"] <= PIXEL_SAMPLES_CAP] or [SIZES[0]]
            size = rng.choice(fits)
            groom = rng.choice(GROOMS[:-2])
        doc = apply_knobs(_scene(rng, i, size, groom, far=big), knobs)
        out.append({"name": f"job{i:02d}", "setting": name, "knobs": knobs, "document": doc})
    return out


# ------------------------------------------------------------------------------------------------ rendering
def _actual_ms(metrics: dict, denoise_ms: float) -> float:
    return float(metrics["timings_ms"]["total"]) + float(denoise_ms)


def _record(kind: str, name: str, setting: str, doc: dict, r, order: int) -> dict:
    dn = float(r.denoise["ms"]) if r.denoise else 0.0
    keep = ("timings_ms", "counts", "device", "geometry_mode", "render", "cache", "grooms", "skipped",
            "path_loop", "memory_bytes", "pipeline_cache", "materials")
    return {"kind": kind, "name": name, "setting": setting, "document": doc, "order": order,
            "metrics": {k: r.metrics[k] for k in keep if k in r.metrics},
            "timings": {"seconds": {**dict(r.seconds), "denoise": dn / 1e3},
                        "timings_ms": r.metrics.get("timings_ms", {})},
            "actual_ms": _actual_ms(r.metrics, dn)}


def run_renders(jobs: list[dict], seeds: int = 2, passes: int = 2, progress: bool = True,
                exe: str | None = None, device: str | None = None) -> list[dict]:
    """Render the trade table (one-shot) and the jobs (warm renderer, its geometry cache cleared before each:
    every render is a job's first) ``passes`` times (the second pass in the reverse order), the trade renders
    spread evenly among the jobs, then once more each job under TIEBREAK_MS whose renders disagree by more
    than GOAL; every record has the document, the metrics, the actual time, its pass and the machine's load
    average when it ended."""
    import os

    from hairlook.renderer import RendererSession, render_job

    settings = trade_settings()
    base = trade_table_job()
    trade_queue = [(name, knobs, s) for s in range(seeds) for name, knobs in settings]
    job_queue = [(j, k) for k in range(passes) for j in (jobs if k % 2 == 0 else jobs[::-1])]
    records: list[dict] = []
    t0 = time.perf_counter()

    def trade_render(i: int, root: Path) -> None:
        name, knobs, s = trade_queue[i]
        doc = apply_knobs(base, knobs, seed=1 + 7919 * s)
        doc["render"]["reuse"] = False
        r = render_job(doc, root / f"trade{i}", exe=exe, device=device, previews=False)
        records.append({**_record("trade", f"trade/{name}#{s}", name, doc, r, len(records)), "pass": s,
                        "load": os.getloadavg()[0]})

    def job_render(job: dict, k: int, root: Path) -> None:
        session.clear_cache()            # every render is a first one: no geometry kept from a pass before
        r = render_job(job["document"], root / f"{job['name']}-{k}", session=session, previews=False)
        rec = {**_record("job", job["name"], job["setting"], job["document"], r, len(records)),
               "pass": k, "load": os.getloadavg()[0]}
        records.append(rec)
        if progress:
            print(f"bench budget: pass {k} {job['name']} {job['setting']:22s} {rec['actual_ms']:9.0f} ms"
                  f"  load {rec['load']:4.1f}  [{time.perf_counter() - t0:6.0f} s]", file=sys.stderr)

    with tempfile.TemporaryDirectory(prefix="hairlook-budget-bench-") as tmp:
        root = Path(tmp)
        session = RendererSession(exe=exe, device=device)
        session.start()                  # its start-up and warm-up are not a job's
        try:
            ratio = len(trade_queue) / max(1, len(job_queue))
            done_t = 0
            for n, (job, k) in enumerate(job_queue):
                while done_t < len(trade_queue) and done_t <= ratio * (n + 1) - 1:
                    trade_render(done_t, root)
                    done_t += 1
                job_render(job, k, root)
            while done_t < len(trade_queue):
                trade_render(done_t, root)
                done_t += 1
            if passes >= 2:              # a cheap job whose renders disagree: once more
                for job in jobs:
                    t = [r["actual_ms"] for r in records if r["kind"] == "job" and r["name"] == job["name"]]
                    if min(t) < TIEBREAK_MS and max(t) > (1.0 + GOAL) * min(t):
                        job_render(job, passes, root)
        finally:
            session.close()
    return records


# ------------------------------------------------------------------------------------------------ evaluation
def trade_table(records: list[dict]) -> dict[str, dict]:
    """setting -> {time_ms (mean over seeds), knobs, document} of the trade renders."""
    by: dict[str, list[dict]] = {}
    for r in records:
        if r["kind"] == "trade":
            by.setdefault(r["setting"], []).append(r)
    return {name: {"time_ms": statistics.fmean(x["actual_ms"] for x in rs), "document": rs[0]["document"]}
            for name, rs in by.items()}


def errors_summary(pairs: list[tuple[float, float]]) -> dict[str, float]:
    """Share within GOAL, median and p90 of |pred / actual - 1| over (predicted, actual) pairs."""
    errs = sorted(abs(p / a - 1.0) for p, a in pairs if a > 0)
    if not errs:
        return {"jobs": 0, "within_30pct": float("nan"), "median_abs_rel_error": float("nan"),
                "p90_abs_rel_error": float("nan")}
    return {"jobs": len(errs), "within_30pct": sum(e <= GOAL for e in errs) / len(errs),
            "median_abs_rel_error": statistics.median(errs),
            "p90_abs_rel_error": cost_model.quantile(errs, 0.9)}


def job_records(records: list[dict]) -> list[dict]:
    """One record per job (its first pass), ``actual_ms`` the fastest of its passes (``passes_ms`` all of
    them): on a shared machine the fastest render is the one least slowed by others."""
    by: dict[str, list[dict]] = {}
    for r in records:
        if r["kind"] == "job":
            by.setdefault(r["name"], []).append(r)
    out = []
    for rs in by.values():
        rs = sorted(rs, key=lambda x: x.get("pass", 0))
        best = min(rs, key=lambda x: x["actual_ms"])
        out.append({**best, "passes_ms": [x["actual_ms"] for x in rs]})
    return sorted(out, key=lambda x: x["name"])


def evaluate(records: list[dict], device_class: str = "lavapipe") -> dict[str, Any]:
    """Before / after / after-table-only predictions of every job (leave-one-out over the jobs), against the
    fastest of its passes and against each pass alone."""
    table = trade_table(records)
    trade_samples = [cost_model.Sample.from_trade_row(v["document"], v["time_ms"], f"trade/{k}")
                     for k, v in table.items()]
    jobs = job_records(records)
    job_samples = [cost_model.Sample.from_job(r["document"], r["metrics"], r["timings"], r["name"]) for r in jobs]
    table_only = cost_model.fit(trade_samples, device_class)
    rows = []
    for i, r in enumerate(jobs):
        others = [s for k, s in enumerate(job_samples) if k != i]
        model = cost_model.fit(trade_samples + others, device_class)
        after = model.predict(r["document"])
        rows.append({"name": r["name"], "setting": r["setting"], "actual_ms": r["actual_ms"],
                     "passes_ms": r["passes_ms"],
                     "before_ms": table[r["setting"]]["time_ms"], "after_ms": after.total_ms,
                     "after_table_only_ms": table_only.predict(r["document"]).total_ms,
                     "pixels": after.features["pixels"], "spp": after.features["spp"],
                     "segments_est": after.features["segments"], "hair_coverage": after.features["hair_coverage"],
                     "segments": job_samples[i].features["segments"], "parts_ms": dict(after.parts)})
    methods = {m: errors_summary([(x[f"{m}_ms"], x["actual_ms"]) for x in rows])
               for m in ("before", "after", "after_table_only")}
    single = {m: errors_summary([(x[f"{m}_ms"], t) for x in rows for t in x["passes_ms"]])
              for m in ("before", "after")}
    spread = [max(x["passes_ms"]) / min(x["passes_ms"]) - 1.0 for x in rows if len(x["passes_ms"]) > 1]
    full = cost_model.fit(trade_samples + job_samples, device_class)
    return {"device_class": device_class, "methods": methods, "single_render": single, "rows": rows,
            "pass_spread": {"median": statistics.median(spread) if spread else float("nan"),
                            "p90": cost_model.quantile(spread, 0.9) if spread else float("nan"),
                            "within_30pct": (sum(e <= GOAL for e in spread) / len(spread)) if spread
                            else float("nan")},
            "model": full.to_json(), "goal": GOAL, "trade_rows": len(table), "jobs": len(rows)}


def bmf(ev: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for m, s in ev["methods"].items():
        out[f"budget/{m}"] = {k: {"value": float(v)} for k, v in s.items() if math.isfinite(float(v))}
    sp = ev["pass_spread"]
    out["budget/pass_spread"] = {k: {"value": float(v)} for k, v in sp.items() if math.isfinite(float(v))}
    return out


def format_report(ev: dict[str, Any]) -> str:
    lines = [f"{'job':6s} {'setting':18s} {'px':>8s} {'spp':>4s} {'segments':>9s} {'actual':>9s} "
             f"{'before':>9s} {'after':>9s} {'after/act':>9s}"]
    for x in ev["rows"]:
        lines.append(f"{x['name']:6s} {x['setting']:18s} {x['pixels']:8.0f} {x['spp']:4.0f} {x['segments']:9.0f} "
                     f"{x['actual_ms']:9.0f} {x['before_ms']:9.0f} {x['after_ms']:9.0f} "
                     f"{x['after_ms'] / x['actual_ms']:9.2f}")
    lines.append("")
    lines.append(f"{'method':18s} {'jobs':>4s} {'within 30%':>10s} {'median |e|':>10s} {'p90 |e|':>8s}")
    for m, s in ev["methods"].items():
        lines.append(f"{m:18s} {s['jobs']:4d} {s['within_30pct']:10.0%} {s['median_abs_rel_error']:10.3f} "
                     f"{s['p90_abs_rel_error']:8.3f}")
    for m, s in ev["single_render"].items():
        lines.append(f"{m + ' (each pass)':18s} {s['jobs']:4d} {s['within_30pct']:10.0%} "
                     f"{s['median_abs_rel_error']:10.3f} {s['p90_abs_rel_error']:8.3f}")
    sp = ev["pass_spread"]
    lines.append(f"the machine's own spread (slower / faster pass - 1): median {sp['median']:.3f}, p90 "
                 f"{sp['p90']:.3f}, within 30 %: {sp['within_30pct']:.0%}")
    return "\n".join(lines)


def add_budget_bench_parser(bench_parser) -> None:
    """Adds `budget` to the subcommands of `hairlook bench` (``bench_parser``: its argparse parser)."""
    import argparse

    bsub = next(a for a in bench_parser._actions if isinstance(a, argparse._SubParsersAction))
    b = bsub.add_parser("budget", help="time-budget predictions against actual times: the trade-table row "
                                       "against the cost model, on jobs unlike the trade scene")
    b.add_argument("--jobs", type=int, default=48, help="jobs to render (default 48)")
    b.add_argument("--seed", type=int, default=18, help="seed of the job set (default 18)")
    b.add_argument("--seeds", type=int, default=2, help="renders of each trade setting (default 2)")
    b.add_argument("--passes", type=int, default=2, help="renders of each job, the second pass in the reverse "
                                                        "order; the fastest counts (default 2)")
    b.add_argument("--records", type=Path, default=None, metavar="PATH",
                   help="write every render's document, metrics and time here (JSON)")
    b.add_argument("--from", dest="from_records", type=Path, default=None, metavar="PATH",
                   help="evaluate the records of an earlier run instead of rendering")
    b.add_argument("--device", default=None, help="hairpt device index or UUID")
    b.add_argument("--json", type=Path, default=None, metavar="PATH", help="write BMF JSON here")
    b.add_argument("--out", type=Path, default=None, help="also write the full result JSON here")
    b.set_defaults(func=_cmd_budget)


def _cmd_budget(args) -> int:
    if args.from_records:
        records = json.loads(args.from_records.read_text())["records"]
    else:
        records = run_renders(budget_jobs(args.jobs, args.seed), seeds=args.seeds, passes=args.passes,
                              device=args.device)
        if args.records:
            args.records.parent.mkdir(parents=True, exist_ok=True)
            args.records.write_text(json.dumps({"records": records}) + "\n")
    dev = next((r["metrics"].get("device", {}) for r in records if r["kind"] == "job"), {})
    ev = evaluate(copy.deepcopy(records), str(dev.get("backend") or "unknown"))
    ev["device"] = dev
    print(format_report(ev))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(bmf(ev), indent=2) + "\n")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(ev, indent=2) + "\n")
    return 0
