"""Benchmarks of the renderer (numbers, not pass/fail): `hairlook bench table|scaling|peer` (peer: peer.py);
`hairlook bench post` sends a result to the service's performance dashboard (bench_post.py).

Every figure is a median over `--runs` renders of one prepared scene, with min/max as bounds, measured in one
process on one device, and written as Bencher Metric Format (BMF) JSON:
    {"<benchmark>": {"<measure>": {"value": x, "lower_value": lo, "upper_value": hi}}}
Timings are the renderer's GPU timestamp queries (metrics.json timings_ms).
"""

from __future__ import annotations

import copy
import json
import math
import statistics
import tempfile
from pathlib import Path
from typing import Any

from hairlook.prepare.pipeline import prepare_job
from hairlook.renderer import list_devices, render_job
from hairlook.schema.job import load_job

MODES_ALL = ("off", "dots", "lss_emulated", "lss")
# The seed's table rows: (label, where in metrics.json, unit)
TABLE_ROWS = (
    ("hair primary ray", ("timings_ms", "hair_primary"), "ms"),
    ("path tracing main", ("timings_ms", "path_tracing"), "ms"),
    ("BLAS build", ("timings_ms", "blas_build"), "ms"),
    ("hair BLAS memory", ("memory_bytes", "hair_blas"), "MB"),
)


def standard_job(strands: int, segments: int, width: int, height: int, spp: int, bounces: int,
                 radius: float = 0.002, geometry: dict | None = None, render: dict | None = None) -> dict[str, Any]:
    """The standard bench scene: straight strands on a sphere head, one directional light, far-field BSDF.
    ``geometry``: extra job geometry settings (segment_order, segments_per_box); ``render``: extra render
    settings (roulette_start)."""
    job = {"geometry": dict(geometry or {}),
        "scene": {
            "grooms": [{"source": f"builtin:straight?strands={strands}&segments={segments}&seed=3&radius={radius}",
                        "material": {"model": "far_field", "melanin": 0.5}}],
            "meshes": [{"source": "builtin:sphere", "radius": 1.0}],
            "lights": [{"type": "directional", "direction_to_light": [1, -1, 2], "irradiance": 3.0}],
        },
        # no per-frame budget: the bench measures the segment count it asks for
        "lod": {"segment_budget": None},
        "render": {"width": width, "height": height, "spp": spp, "spp_per_batch": spp, "max_bounces": bounces,
                   "max_opaque_bounces": 2, "seed": 1, "reuse": False,   # a timing: always rendered
                   "aovs": ["Z"]},  # Z keeps the hair-only visibility pass, whose time the table reports
    }
    job["render"].update(render or {})
    return job


def devices() -> list[dict]:
    return [d.model_dump() for d in list_devices().devices]


def prepare_mode(job: dict, mode: str, work: Path) -> tuple[dict, Path]:
    """(job with geometry.mode = mode, its prepared scene.json under work/prepared_<mode>)."""
    data = copy.deepcopy(job)
    data.setdefault("geometry", {})["mode"] = mode
    jp = work / f"job_{mode}.json"
    jp.write_text(json.dumps(data))
    return data, prepare_job(load_job(jp), jp, work / f"prepared_{mode}")


def render_prepared(job: dict, scene_json: Path, out: Path, device: int | str | None = None) -> dict:
    """render_job of a job already prepared into ``scene_json`` (the runs repeat one job); returns metrics."""
    return render_job(job, out, job_path=scene_json.parent / "job.json", prepared=scene_json, device=device,
                      previews=False).metrics


def _get(m: dict, path: tuple[str, str]) -> float:
    return float(m[path[0]].get(path[1], 0.0))


def _stats(values: list[float]) -> dict[str, float]:
    return {"value": statistics.median(values), "lower_value": min(values), "upper_value": max(values)}


def run_table(strands: int, segments: int, width: int, height: int, spp: int, bounces: int, runs: int,
              modes: list[str] | None = None, device: int | None = None, work: Path | None = None,
              geometry: dict | None = None, render: dict | None = None) -> dict:
    """Renders the standard scene in every geometry mode `runs` times; returns rows, ratios and BMF."""
    native = any(d.get("native_lss") and d.get("can_trace") for d in devices())
    modes = [m for m in (modes or MODES_ALL) if m != "lss" or native]
    tmp = tempfile.TemporaryDirectory(prefix="hairlook-bench-") if work is None else None
    work = Path(tmp.name) if tmp else work
    job = standard_job(strands, segments, width, height, spp, bounces, geometry=geometry, render=render)
    prepared = {mode: prepare_mode(job, mode, work) for mode in modes}
    per_mode: dict[str, list[dict]] = {m: [] for m in modes}
    for _ in range(runs):           # modes interleaved run by run: drift of a shared machine hits every mode alike
        for mode in modes:
            per_mode[mode].append(render_prepared(*prepared[mode], work / f"out_{mode}", device))
    first = next(iter(per_mode.values()))[0]
    result: dict[str, Any] = {
        "device": first["device"], "runs": runs, "modes": modes,
        "scene": {"strands": strands, "segments_per_strand": segments, "segments": strands * segments,
                  "width": width, "height": height, "spp": spp, "max_bounces": bounces,
                  "geometry": dict(geometry or {}), "render": dict(render or {})},
        "rows": [], "bmf": {},
    }
    for mode, ms in per_mode.items():
        bmf: dict[str, dict] = {}
        for _label, path, unit in TABLE_ROWS:
            scale = 1e-6 if unit == "MB" else 1.0
            bmf[f"{path[1]}_{unit.lower()}"] = _stats([_get(m, path) * scale for m in ms])
        bmf["hair_blas_bytes_per_segment"] = _stats([_get(m, ("memory_bytes", "hair_blas_per_segment")) for m in ms])
        result["bmf"][f"table/{mode}"] = bmf
    for label, path, unit in TABLE_ROWS:
        key = f"{path[1]}_{unit.lower()}"
        row = {"row": label, "unit": unit}
        dots = result["bmf"].get("table/dots", {}).get(key, {}).get("value")
        for mode in modes:
            v = result["bmf"][f"table/{mode}"][key]
            row[mode] = v
            if dots and mode != "dots":
                row[f"{mode}/dots"] = v["value"] / dots if dots else math.nan
        result["rows"].append(row)
    if tmp:
        tmp.cleanup()
    return result


def format_table(res: dict) -> str:
    modes = res["modes"]
    lines = [f"device: {res['device']['name']} ({res['device']['driver']}), runs: {res['runs']}, scene: "
             f"{res['scene']['segments']} segments, {res['scene']['width']}x{res['scene']['height']}, "
             f"{res['scene']['spp']} spp, {res['scene']['max_bounces']} hair bounces",
             f"{'':20s}" + "".join(f"{m:>24s}" for m in modes)]
    for row in res["rows"]:
        cells = []
        for m in modes:
            v = row[m]
            ratio = f" ({row[f'{m}/dots']:.2f}x)" if f"{m}/dots" in row else ""
            cells.append(f"{v['value']:.3f} {row['unit']}{ratio}".rjust(24))
        lines.append(f"{row['row']:20s}" + "".join(cells))
    lines.append("median of runs; ratios are to DOTS; min/max in --json (BMF lower_value/upper_value)")
    return "\n".join(lines)


def run_scaling(segment_counts: list[int], segments_per_strand: int, width: int, height: int, runs: int,
                mode: str = "lss_emulated", device: int | None = None, plot: Path | None = None,
                geometry: dict | None = None) -> dict:
    """BLAS build time, BLAS bytes and hair primary time against segment count; fits log-log exponents."""
    import numpy as np

    rows = []
    with tempfile.TemporaryDirectory(prefix="hairlook-scaling-") as tmp:
        for n in segment_counts:
            strands = max(1, n // segments_per_strand)
            work = Path(tmp) / f"n{n}"
            work.mkdir()
            job, scene = prepare_mode(standard_job(strands, segments_per_strand, width, height, 1, 0,
                                                   geometry=geometry), mode, work)
            ms = [render_prepared(job, scene, work / "out", device) for _ in range(runs)]
            hp = statistics.median(_get(m, ("timings_ms", "hair_primary")) for m in ms)
            hits = ms[0]["counts"].get("hair_primary_hits", 0.0)
            rows.append({"segments": int(ms[0]["counts"]["segments"]),
                         "blas_build_ms": statistics.median(_get(m, ("timings_ms", "blas_build")) for m in ms),
                         "hair_blas_bytes": _get(ms[0], ("memory_bytes", "hair_blas")),
                         "hair_primary_ms": hp,
                         # the pass's cost split from the hair's growing screen coverage (more strands, more hits)
                         "hair_coverage": hits / float(width * height),
                         "hair_primary_us_per_hit": 1e3 * hp / hits if hits else math.nan})
    x = np.log([r["segments"] for r in rows])
    fits = {}
    for key in ("blas_build_ms", "hair_blas_bytes", "hair_primary_ms", "hair_coverage", "hair_primary_us_per_hit"):
        ok = [i for i, r in enumerate(rows) if math.isfinite(r[key]) and r[key] > 0]
        y = np.log([rows[i][key] for i in ok])
        fits[key] = float(np.polyfit(x[ok], y, 1)[0]) if len(ok) > 1 else math.nan
    res = {"mode": mode, "device": ms[0]["device"], "rows": rows, "exponents": fits,
           "bmf": {f"scaling/{mode}": {f"exponent_{k}": {"value": v} for k, v in fits.items()}}}
    if plot:
        try:
            import matplotlib
        except ImportError:  # plotting is optional where matplotlib is missing (GPU hosts)
            return res

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        n = [r["segments"] for r in rows]
        for key, label in (("blas_build_ms", "BLAS build (ms)"), ("hair_primary_ms", "hair primary (ms)"),
                           ("hair_blas_bytes", "hair BLAS (MB)"),
                           ("hair_primary_us_per_hit", "hair primary per hair pixel (us)")):
            ys = [r[key] / (1e6 if key == "hair_blas_bytes" else 1) for r in rows]
            ax.loglog(n, ys, "o-", label=f"{label}, n^{fits[key]:.2f}")
        ax.set_xlabel("segments")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
        ax.set_title(f"{mode} on {res['device']['name']}")
        fig.tight_layout()
        fig.savefig(plot, dpi=120)
        res["plot"] = str(plot)
    return res


# ------------------------------------------------------------------------------------------------ CLI
def add_bench_parser(sub) -> None:
    b = sub.add_parser("bench", help="benchmarks (BMF JSON): the seed's table, cost growth")
    bsub = b.add_subparsers(dest="bench_cmd", required=True)
    t = bsub.add_parser("table", help="the seed's table (hair primary, PT main, BLAS build, BLAS memory) per mode")
    t.add_argument("--strands", type=int, default=10000)
    t.add_argument("--segments", type=int, default=32, help="segments per strand")
    t.add_argument("--width", type=int, default=512)
    t.add_argument("--height", type=int, default=512)
    t.add_argument("--spp", type=int, default=1)
    t.add_argument("--bounces", type=int, default=6)
    t.add_argument("--runs", type=int, default=3)
    t.add_argument("--modes", default=",".join(MODES_ALL), help="comma-separated geometry modes")
    t.add_argument("--device", type=int, default=None)
    t.add_argument("--json", action="store_true", help="print BMF JSON instead of the table")
    t.add_argument("--out", type=Path, default=None, help="also write the full result JSON here")
    _geometry_args(t)
    t.add_argument("--roulette-start", default=None,
                   help="job render.roulette_start: a bounce number or 'off' (default: the job default)")
    t.add_argument("--hair-primary-bounds", choices=("on", "off"), default=None,
                   help="job render.hair_primary_bounds (default: the job default, off)")
    t.set_defaults(func=_cmd_table)
    s = bsub.add_parser("scaling", help="cost growth with segment count; fitted log-log exponents and a plot")
    s.add_argument("--counts", default="10000,32000,100000,320000,1000000,3000000")
    s.add_argument("--segments", type=int, default=32, help="segments per strand")
    s.add_argument("--width", type=int, default=256)
    s.add_argument("--height", type=int, default=256)
    s.add_argument("--runs", type=int, default=3)
    s.add_argument("--mode", default="lss_emulated")
    s.add_argument("--device", type=int, default=None)
    s.add_argument("--plot", type=Path, default=Path("out/bench/scaling.png"))
    s.add_argument("--json", action="store_true")
    s.add_argument("--out", type=Path, default=None, help="also write the full result JSON here")
    _geometry_args(s)
    s.set_defaults(func=_cmd_scaling)
    from hairlook.tools.peer import add_peer_parser

    add_peer_parser(bsub)
    from hairlook.tools.bench_post import add_post_parser

    add_post_parser(bsub)


def _geometry_args(p) -> None:
    p.add_argument("--segment-order", default=None, help="job geometry.segment_order (default: the job default)")
    p.add_argument("--segments-per-box", type=int, default=None,
                   help="job geometry.segments_per_box (default: the job default)")
    p.add_argument("--boxes-per-segment", type=int, default=None,
                   help="job geometry.boxes_per_segment (default: the job default)")


def _geometry(args) -> dict:
    g = {}
    if args.segment_order is not None:
        g["segment_order"] = args.segment_order
    if args.segments_per_box is not None:
        g["segments_per_box"] = args.segments_per_box
    if args.boxes_per_segment is not None:
        g["boxes_per_segment"] = args.boxes_per_segment
    return g


def _render_args(args) -> dict:
    out: dict = {}
    if args.hair_primary_bounds is not None:
        out["hair_primary_bounds"] = args.hair_primary_bounds == "on"
    v = args.roulette_start
    if v is None:
        return out
    if v == "off":
        return {**out, "roulette_start": None}
    try:
        return {**out, "roulette_start": int(v)}
    except ValueError:
        raise SystemExit(f"--roulette-start: {v!r} is not a bounce number (0-64) or 'off'") from None


def _cmd_table(args) -> int:
    res = run_table(args.strands, args.segments, args.width, args.height, args.spp, args.bounces, args.runs,
                    [m for m in args.modes.split(",") if m], args.device, geometry=_geometry(args),
                    render=_render_args(args))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=1))
    print(json.dumps(res["bmf"], indent=1) if args.json else format_table(res))
    return 0


def _cmd_scaling(args) -> int:
    args.plot.parent.mkdir(parents=True, exist_ok=True)
    res = run_scaling([int(c) for c in args.counts.split(",")], args.segments, args.width, args.height, args.runs,
                      args.mode, args.device, args.plot, geometry=_geometry(args))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=1))
    if args.json:
        print(json.dumps(res["bmf"], indent=1))
    else:
        for r in res["rows"]:
            print(f"{r['segments']:>9d} segments  BLAS {r['blas_build_ms']:9.3f} ms  {r['hair_blas_bytes'] / 1e6:9.2f} MB"
                  f"  hair primary {r['hair_primary_ms']:9.3f} ms  coverage {r['hair_coverage']:6.3f}"
                  f"  {r['hair_primary_us_per_hit']:8.4f} us/hit")
        print("exponents: " + ", ".join(f"{k} n^{v:.3f}" for k, v in res["exponents"].items()))
        print(f"plot: {res.get('plot', 'not drawn (no matplotlib)')}")
    return 0

