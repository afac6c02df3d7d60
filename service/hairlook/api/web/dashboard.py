"""The CI performance dashboard: ``/dashboard`` (HTML, Jinja2 template templates/dashboard.html, no script, no
CDN) and its plots, drawn on the server by matplotlib (Agg) as SVG: ``/dashboard/history.svg`` (one measure of
the seed table's benchmarks over the runs of a device and branch, each run's lower/upper bounds, regressions
marked) and ``/dashboard/pareto.svg`` (the speed-accuracy front of the latest ``hairlook trade`` table of a
device class). The data is what POST /v1/benchmarks stored (hairlook.api.routes.benchmarks); the regression
rule is hairlook.quality.regression.RULE, stated on the page. The "Time budgets" panel shows each device class's
cost model (hairlook.quality.cost_model, what ?time_budget_ms= predicts with): what it was fitted on, its
coefficients and its held-out error over the class's last finished jobs, and the budgeted jobs' recorded
prediction against their real time.
"""

from __future__ import annotations

import io
import math
import threading
from typing import Annotated, Any

import anyio
from fastapi import APIRouter, Query, Request
from fastapi.responses import HTMLResponse, Response

from hairlook.api.budgets import MODEL_ERROR_JOBS, cost_models
from hairlook.api.deps import StrictJSONRoute, get_store
from hairlook.api.routes.benchmarks import regressions
from hairlook.api.web.pages import templates
from hairlook.quality import budget as budgets
from hairlook.quality import cost_model
from hairlook.quality.regression import BASELINE_RUNS, MIN_BASELINE_RUNS, RULE, THRESHOLD, Point, judge_series
from hairlook.store import BenchRunRecord, Store

router = APIRouter(include_in_schema=False, route_class=StrictJSONRoute)

# The seed table: columns (benchmark, label) and rows (measure, label, unit)
MODES = (("table/off", "hair off"), ("table/dots", "DOTS"), ("table/lss_emulated", "LSS emulated"),
         ("table/lss", "LSS native"))
MEASURES = (("hair_primary_ms", "hair primary ray", "ms"), ("path_tracing_ms", "path tracing main", "ms"),
            ("blas_build_ms", "BLAS build", "ms"), ("hair_blas_mb", "hair BLAS memory", "MB"))
HISTORY_MEASURES = (*MEASURES, ("hair_blas_bytes_per_segment", "hair BLAS per segment", "B"))
# The seed's headline (native LSS vs DOTS on an RTX GPU), shown next to each device's own
SEED_HEADLINE = {"primary_speedup": 2.4, "blas_faster": 0.39, "blas_smaller": 3.6}
HISTORY_POINTS = 100
MODE_COLOURS = {"table/off": "#7f7f7f", "table/dots": "#1f77b4", "table/lss_emulated": "#2ca02c",
                "table/lss": "#9467bd"}

_plot_lock = threading.Lock()   # matplotlib's global state (rcParams, font cache) is not thread-safe


# ------------------------------------------------------------------------------------------------ the numbers
def _value(run: BenchRunRecord, bench: str, measure: str) -> dict | None:
    return ((run.results or {}).get(bench) or {}).get(measure)


def headline(run: BenchRunRecord) -> dict[str, Any] | None:
    """DOTS -> LSS (native where measured, else emulated): hair primary speed-up (DOTS / LSS), BLAS build
    "x % faster" (1 - LSS / DOTS), hair BLAS "x times smaller" (DOTS / LSS)."""
    lss = "table/lss" if "table/lss" in (run.results or {}) else "table/lss_emulated"
    out: dict[str, Any] = {"lss": "native" if lss == "table/lss" else "emulated"}
    for key, measure, fn in (("primary_speedup", "hair_primary_ms", lambda d, e: d / e),
                             ("blas_faster", "blas_build_ms", lambda d, e: 1.0 - e / d),
                             ("blas_smaller", "hair_blas_mb", lambda d, e: d / e)):
        d, e = _value(run, "table/dots", measure), _value(run, lss, measure)
        out[key] = fn(d["value"], e["value"]) if d and e and d["value"] > 0 and e["value"] > 0 else None
    return out if any(out[k] is not None for k in SEED_HEADLINE) else None


def seed_table(run: BenchRunRecord, verdicts: list[dict]) -> dict[str, Any]:
    flagged = {(v["benchmark"], v["measure"]) for v in verdicts if v["status"] == "regression"}
    modes = [(b, label) for b, label in MODES if b in (run.results or {})]
    rows = []
    for measure, label, unit in MEASURES:
        cells = []
        for bench, _ in modes:
            m = _value(run, bench, measure)
            cells.append(None if m is None else {**m, "regression": (bench, measure) in flagged})
        ratios = []
        dots = _value(run, "table/dots", measure)
        for bench in ("table/lss_emulated", "table/lss"):
            m = _value(run, bench, measure)
            ratios.append(m["value"] / dots["value"] if m and dots and dots["value"] else None)
        rows.append({"measure": measure, "label": label, "unit": unit, "cells": cells, "ratios": ratios})
    return {"run": run, "modes": modes, "rows": rows, "headline": headline(run),
            "regressions": [v for v in verdicts if v["status"] == "regression"]}


def _fmt(v: float | None, digits: int = 4) -> str:
    if v is None or not math.isfinite(v):
        return "—"
    if v == 0:
        return "0"
    return f"{v:.{digits}g}"


MODEL_TERMS = (("fixed_ms", "per job", "ms"), ("cold_start_ms", "a process of its own", "ms"),
               ("build_us_per_segment", "build per live segment", "µs"), ("pixel_us", "per pixel", "µs"),
               ("sample_us_environment", "per sample seeing the environment", "µs"),
               ("sample_us_mesh", "per sample seeing a mesh", "µs"),
               ("sample_us_hair", "per sample seeing hair (6 bounces, 32 k segments)", "µs"),
               ("bounce_exponent", "exponent of (1 + hair bounces) / 7", ""),
               ("segment_exponent", "exponent of segments / 32 000", ""),
               ("lod_exponent", "exponent of the share of segments LOD kept", ""),
               ("denoise_us_per_pixel", "denoiser per pixel", "µs"))


def _errors(pairs: list[tuple[float, float]]) -> dict[str, Any]:
    errs = [abs(p / a - 1.0) for p, a in pairs if a > 0 and p > 0]
    if not errs:
        return {"jobs": 0, "median": None, "p90": None, "within_30pct": None}
    return {"jobs": len(errs), "median": cost_model.quantile(errs, 0.5), "p90": cost_model.quantile(errs, 0.9),
            "within_30pct": sum(e <= 0.3 for e in errs) / len(errs)}


def cost_model_panel(store: Store, last: int = MODEL_ERROR_JOBS) -> list[dict[str, Any]]:
    """Per device class (those with a trade table or finished jobs): its cost model's summary, the held-out
    error over its last ``last`` finished jobs, and the budgeted ones among them (recorded prediction
    against the real time)."""
    models = cost_models(store)
    _, by = models.job_samples(store)
    classes = sorted(set(by) | {c for _, c, _ in store.bench_devices()
                                if store.latest_bench_run(device_class=c, trade=True) is not None})
    out = []
    for c in classes:
        run = store.latest_bench_run(device_class=c, trade=True)
        m = models.model(store, c, run)
        held = models.held_out(store, c, run, last)
        budgeted = []
        for s in by.get(c, [])[-last:]:
            b = store.get_job_budget(s.ident) if s.ident else None
            if b is not None:
                budgeted.append((b.predicted_ms, s.actual_ms))
        coef = m.explain()
        out.append({"device_class": c, "jobs": m.jobs, "trade_rows": m.trade_rows, "cold": m.cold,
                    "trade_run": run, "terms": [(label, coef[k], unit) for k, label, unit in MODEL_TERMS],
                    "held_out": held, "budgeted": _errors(budgeted), "newest": m.newest})
    return out


def _page_data(store: Store, device: str | None, branch: str | None, device_class: str | None) -> dict:
    combos = store.bench_devices()
    devices = sorted({d for d, _, _ in combos})
    tables = []
    for dev in devices:
        run = store.latest_bench_run(device=dev, table=True)
        if run is not None:
            tables.append(seed_table(run, regressions(store, run)))
    latest = store.latest_bench_run()
    if device is None and latest is not None:   # the device of the newest seed-table run
        device = (store.latest_bench_run(table=True) or latest).device
    branches = sorted({b for d, _, b in combos if d == device})
    if branch is None and branches:
        newest = store.latest_bench_run(device=device, table=True) or store.latest_bench_run(device=device)
        branch = newest.branch if newest is not None else branches[0]
    # the history and its regressions: the seed table's benchmarks of the newest such run
    sel = store.latest_bench_run(device=device, branch=branch, table=True) if device and branch else None
    sel_verdicts = regressions(store, sel) if sel is not None else []
    classes = sorted({c for _, c, _ in combos})
    trade_classes = [c for c in classes if store.latest_bench_run(device_class=c, trade=True) is not None]
    if device_class is None and trade_classes:
        device_class = trade_classes[0]
    trade = store.latest_bench_run(device_class=device_class, trade=True) if device_class else None
    front = []
    if trade is not None:
        front = sorted((r for r in budgets.trade_rows(trade.results or {}, trade.settings) if r.pareto),
                       key=lambda r: r.time_ms)
    history_measures = [m for m in HISTORY_MEASURES
                        if sel is not None and any(m[0] in (sel.results or {}).get(b, {}) for b, _ in MODES)]
    return {"tables": tables, "devices": devices, "device": device, "branches": branches, "branch": branch,
            "selected": sel, "selected_regressions": [v for v in sel_verdicts if v["status"] == "regression"],
            "history_measures": history_measures, "device_classes": trade_classes, "device_class": device_class,
            "trade": trade, "front": front, "empty": latest is None, "cost_models": cost_model_panel(store),
            "model_error_jobs": MODEL_ERROR_JOBS}


@router.get("/dashboard", response_class=HTMLResponse)
async def dashboard(request: Request, device: Annotated[str | None, Query(max_length=255)] = None,
                    branch: Annotated[str | None, Query(max_length=255)] = None,
                    device_class: Annotated[str | None, Query(max_length=64)] = None) -> HTMLResponse:
    store = get_store(request)
    data = await anyio.to_thread.run_sync(_page_data, store, device or None, branch or None, device_class or None)
    html = templates().get_template("dashboard.html").render(
        **data, rule=RULE, threshold=THRESHOLD, baseline_runs=BASELINE_RUNS, min_runs=MIN_BASELINE_RUNS,
        seed=SEED_HEADLINE, fmt=_fmt)
    return HTMLResponse(html)


# ------------------------------------------------------------------------------------------------ plots
def _figure(w: float, h: float):
    import matplotlib

    matplotlib.use("Agg")
    # Device names, branches and measures are client text: never math text ("$\frac{$" would not parse) nor TeX
    matplotlib.rcParams["text.parse_math"] = False
    matplotlib.rcParams["text.usetex"] = False
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=100)


def _svg(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="svg", metadata={"Date": None})
    return buf.getvalue()


def _message_svg(text: str) -> bytes:
    fig = _figure(7.5, 1.2)
    fig.text(0.5, 0.5, text, ha="center", va="center", fontsize=11, color="#555555")
    return _svg(fig)


def history_svg(store: Store, measure: str, device: str | None, branch: str | None,
                benchmarks: list[str] | None = None) -> bytes:
    label = next((f"{lab} [{unit}]" for m, lab, unit in HISTORY_MEASURES if m == measure), measure)
    series = {}
    for bench in benchmarks or [b for b, _ in MODES]:
        pts = store.bench_history(bench, measure, device=device, branch=branch, limit=HISTORY_POINTS)
        if pts:
            series[bench] = pts
    with _plot_lock:
        if not series:
            return _message_svg(f"no {measure} results for {device or 'any device'} / {branch or 'any branch'}")
        runs = sorted({(p.time, p.run_id, p.commit) for pts in series.values() for p in pts})
        index = {rid: i for i, (_, rid, _) in enumerate(runs)}
        fig = _figure(7.5, 3.4)
        ax = fig.add_subplot(1, 1, 1)
        flagged_any = False
        for bench, pts in series.items():
            xs = [index[p.run_id] for p in pts]
            v = [p.value for p in pts]
            lo = [p.value if p.lower_value is None else p.lower_value for p in pts]
            hi = [p.value if p.upper_value is None else p.upper_value for p in pts]
            colour = MODE_COLOURS.get(bench, None)
            name = dict(MODES).get(bench, bench)
            ax.fill_between(xs, lo, hi, color=colour, alpha=0.15, linewidth=0)
            ax.errorbar(xs, v, yerr=[[a - b for a, b in zip(v, lo, strict=True)],
                                     [b - a for a, b in zip(v, hi, strict=True)]],
                        fmt="o-", ms=4, lw=1.3, capsize=3, color=colour, label=name)
            verdicts = judge_series([Point(p.value, p.lower_value, p.upper_value) for p in pts])
            lim_x = [x for x, vd in zip(xs, verdicts, strict=True) if vd.limit is not None]
            lim_y = [vd.limit for vd in verdicts if vd.limit is not None]
            if lim_x:
                ax.plot(lim_x, lim_y, ":", color=colour, lw=1.0)
            bad = [(x, vd.value) for x, vd in zip(xs, verdicts, strict=True) if vd.flagged]
            if bad:
                flagged_any = True
                ax.scatter([b[0] for b in bad], [b[1] for b in bad], marker="X", s=110, color="#d62728",
                           zorder=5, label=None)
        if flagged_any:
            ax.scatter([], [], marker="X", s=80, color="#d62728", label="regression")
        ax.plot([], [], ":", color="#444444", lw=1.0, label=f"limit: baseline upper x {1 + THRESHOLD:g}")
        step = max(1, len(runs) // 12)
        ax.set_xticks(range(0, len(runs), step))
        ax.set_xticklabels([runs[i][2][:8] for i in range(0, len(runs), step)], rotation=30, fontsize=7,
                           ha="right")
        ax.set_xlim(-0.5, len(runs) - 0.5)
        ax.set_ylabel(label, fontsize=9)
        ax.set_title(f"{label} on {device or 'all devices'}, {branch or 'all branches'} (median, min-max)",
                     fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="best")
        fig.tight_layout()
        return _svg(fig)


def pareto_svg(store: Store, device_class: str | None) -> bytes:
    run = store.latest_bench_run(device_class=device_class, trade=True) if device_class else None
    if run is None:
        with _plot_lock:
            return _message_svg(f"no trade table for device class {device_class or '(none)'}: post "
                                "`hairlook trade`'s trade.json with `hairlook bench post`")
    rows = budgets.trade_rows(run.results or {}, run.settings)
    with _plot_lock:
        if not rows:
            return _message_svg("the trade run has no rows with time_ms and rel_mse")
        fig = _figure(7.5, 4.6)
        ax = fig.add_subplot(1, 1, 1)
        for r in rows:
            t = run.results[f"trade/{r.setting}"]["time_ms"]
            e = run.results[f"trade/{r.setting}"]["rel_mse"]
            tlo, thi = t.get("lower_value", r.time_ms), t.get("upper_value", r.time_ms)
            elo, ehi = e.get("lower_value", r.error), e.get("upper_value", r.error)
            colour = "#d62728" if r.pareto else "#888888"
            err = max(r.error, 1e-12)
            ax.errorbar([r.time_ms], [err], xerr=[[r.time_ms - tlo], [thi - r.time_ms]],
                        yerr=[[max(0.0, err - max(elo, 1e-12))], [max(0.0, ehi - err)]],
                        fmt="o", ms=5 if r.pareto else 4, color=colour, elinewidth=0.8, capsize=2)
            ax.annotate(r.setting, (r.time_ms, err), fontsize=6.5, xytext=(3, 3), textcoords="offset points")
        front = sorted((r for r in rows if r.pareto), key=lambda r: r.time_ms)
        ax.plot([r.time_ms for r in front], [max(r.error, 1e-12) for r in front], color="#d62728", lw=1.2,
                drawstyle="steps-post", label="Pareto front")
        ax.scatter([], [], color="#888888", s=16, label="setting")
        if all(r.time_ms > 0 for r in rows):
            ax.set_xscale("log")
        if all(r.error > 0 for r in rows):
            ax.set_yscale("log")
        ax.set_xlabel("time per frame [ms] (hairpt total + denoise), min-max over seeds", fontsize=8)
        ax.set_ylabel("relative MSE vs reference", fontsize=8)
        ax.set_title(f"hairlook trade on {run.device} ({run.device_class}), {run.commit[:8]}, "
                     f"{run.time:%Y-%m-%d %H:%M} UTC", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        return _svg(fig)


_SVG_HEADERS = {"Cache-Control": "no-store"}


@router.get("/dashboard/history.svg", response_class=Response)
async def history_plot(request: Request, measure: Annotated[str, Query(max_length=255)],
                       device: Annotated[str | None, Query(max_length=255)] = None,
                       branch: Annotated[str | None, Query(max_length=255)] = None,
                       benchmark: Annotated[list[str] | None, Query(max_length=255)] = None) -> Response:
    store = get_store(request)
    data = await anyio.to_thread.run_sync(lambda: history_svg(store, measure, device, branch, benchmark))
    return Response(data, media_type="image/svg+xml", headers=_SVG_HEADERS)


@router.get("/dashboard/pareto.svg", response_class=Response)
async def pareto_plot(request: Request,
                      device_class: Annotated[str | None, Query(max_length=64)] = None) -> Response:
    store = get_store(request)
    data = await anyio.to_thread.run_sync(pareto_svg, store, device_class)
    return Response(data, media_type="image/svg+xml", headers=_SVG_HEADERS)
