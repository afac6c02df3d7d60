"""Speed vs accuracy (``hairlook trade``): sweep the quality knobs of a job against a cached high-quality reference.

For a job (default: the standard scene, :func:`hairlook.quality.knobs.standard_job`) a reference is rendered
once (Chiang BSDF, native LSS where the device has it else emulated LSS, 16 hair bounces, full LOD, smooth
tangents, many samples) and cached under ``OUT/cache/<hash>/`` (the hash covers the reference job and the
renderer binary and shaders, :func:`hairlook.quality.fingerprint.renderer_fingerprint`). Then every setting of
the sweep is rendered with several seeds and compared with it:

* knobs (:mod:`hairlook.quality.knobs`): ``mode`` (dots / lss_emulated / lss), ``bsdf`` (far_field / chiang),
  ``bounces`` (render.max_bounces), ``roulette`` (render.roulette_start: Russian roulette from that bounce,
  None = off), ``spp``, ``strand_fraction`` and ``segment_budget`` (LOD), ``smooth_tangents``, ``denoise``
  (OIDN, :mod:`hairlook.images.denoise`). Each is swept alone around the baseline (the job's own values) and in
  the combinations users pick (``COMBOS``);
* per setting (the error measures: :mod:`hairlook.quality.metrics`): ``time_ms`` (hairpt's own
  ``timings_ms.total`` -- device init, acceleration structures, pipelines, passes, read-back -- plus the
  denoiser; mean over seeds), ``wall_ms`` (prepare + hairpt process + denoise), the GPU pass times, BLAS bytes,
  ``rel_mse`` (mean over seeds of mean((x - ref)^2 / (ref^2 + 0.01)) over pixels and RGB), ``flip`` (HDR-FLIP,
  flip-evaluator, mean over seeds) and ``bias2`` / ``noise``: with K seeds, ``noise`` = the per-pixel sample
  variance across seeds in the same relative weighting (the variance part of one render's rel_mse) and
  ``bias2`` = max(0, rel_mse(mean of the K renders) - noise / K), so rel_mse ~ bias2 + noise. bias2 also holds
  the reference's own noise, ``ref_noise_est`` in the summary;
* ``pareto``: true on the frontier of (time_ms, rel_mse): no other setting is at least as fast and at least
  as accurate and strictly better in one.

Outputs in OUT (default ``out/trade``): ``trade.csv``, ``trade.bmf.json`` (Bencher Metric Format: per setting
the measures time_ms, rel_mse, flip, blas_bytes, each with value / lower_value / upper_value over seeds),
``trade.json`` (rows + summary), ``pareto.png`` (time vs rel_mse, frontier drawn) and ``report.md`` (the table,
the frontier and the best setting for given time budgets).
"""

from __future__ import annotations

import copy
import csv
import hashlib
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hairlook.images.io import read_beauty
from hairlook.quality.fingerprint import renderer_fingerprint
from hairlook.quality.knobs import KNOBS, apply_knobs, knobs_of, standard_job
from hairlook.quality.metrics import bias_noise, flip_error, pareto_flags, rel_mse
from hairlook.renderer import list_devices, render_job, require_hairpt
from hairlook.schema.job import load_job, validate_job


class TradeError(ValueError):
    """Unusable trade arguments (bad job, impossible setting)."""


# ------------------------------------------------------------------------------------------------ reference
def reference_knobs(native_lss: bool) -> dict:
    return {"mode": "lss" if native_lss else "lss_emulated", "bsdf": "chiang", "bounces": 16, "roulette": None,
            "strand_fraction": 1.0, "segment_budget": None, "smooth_tangents": True, "denoise": False,
            "adaptive": None}


def reference_job(job: dict, native_lss: bool, ref_spp: int) -> dict:
    j = apply_knobs(job, {**reference_knobs(native_lss), "spp": ref_spp}, seed=987_654_321)
    lod = j.setdefault("lod", {})
    lod["vertex_skip"] = False
    for g in j.get("scene", {}).get("grooms", []):
        g.pop("lod", None)
    r = j["render"]
    r["clamp"] = 0.0
    r["spp_per_batch"] = None
    return j


# ------------------------------------------------------------------------------------------------ settings
@dataclass
class Setting:
    name: str
    knobs: dict            # only the knobs that differ from the baseline
    group: str             # "baseline", "sweep:<knob>" or "combo"


COMBOS: dict[str, dict] = {
    # what people pick: a fast look preview, an interactive lookdev setting, a final-ish one, each denoised
    "preview": {"mode": "dots", "bsdf": "far_field", "bounces": 2, "spp": 4, "strand_fraction": 0.5,
                "denoise": True},
    "interactive": {"mode": "lss_emulated", "bsdf": "far_field", "bounces": 4, "spp": 8, "denoise": True},
    "final_denoised": {"bsdf": "chiang", "bounces": 8, "spp": 32, "denoise": True},
    "dots_denoised": {"mode": "dots", "spp": 16, "denoise": True},
    # adaptive sampling: pixels stop at the threshold, spp is the cap (does it belong on the Pareto front?)
    "adaptive_0.1": {"adaptive": 0.1, "spp": 256},
    "adaptive_0.05": {"adaptive": 0.05, "spp": 256},
    "adaptive_0.02": {"adaptive": 0.02, "spp": 256},
    "adaptive_0.01": {"adaptive": 0.01, "spp": 256},
    "adaptive_0.02_denoised": {"adaptive": 0.02, "spp": 256, "denoise": True},
}
QUICK_COMBOS = ("preview", "interactive", "adaptive_0.05")


def sweep_settings(base: dict, quick: bool, native_lss: bool, segments: int | None) -> list[Setting]:
    """One-knob sweeps around ``base`` plus COMBOS; settings equal to the baseline are dropped."""
    if quick:
        values: dict[str, list] = {"mode": ["dots"], "bsdf": ["far_field"], "bounces": [0, 2, 16],
                                   "roulette": [None, 1], "spp": [4, 64], "strand_fraction": [0.5], "segment_budget": [],
                                   "smooth_tangents": [False], "denoise": [True], "adaptive": []}
        combos = {k: COMBOS[k] for k in QUICK_COMBOS}
    else:
        values = {"mode": ["dots", "lss_emulated", "lss"], "bsdf": ["far_field", "chiang"],
                  "bounces": [0, 1, 2, 4, 6, 8, 16], "roulette": [None, 1, 2, 3], "spp": [1, 4, 16, 64, 256],
                  "strand_fraction": [0.25, 0.5, 1.0], "segment_budget": [],
                  "smooth_tangents": [True, False], "denoise": [False, True], "adaptive": []}
        combos = dict(COMBOS)
    if segments:
        values["segment_budget"] = [max(1, int(segments * f)) for f in ((0.5,) if quick else (0.25, 0.5))]
    if not native_lss:
        values["mode"] = [m for m in values["mode"] if m != "lss"]
    out = [Setting("baseline", {}, "baseline")]
    for knob in KNOBS:
        for v in values[knob]:
            if v == base[knob]:
                continue
            out.append(Setting(f"{knob}={_fmt(v)}", {knob: v}, f"sweep:{knob}"))
    for name, k in combos.items():
        if not native_lss and k.get("mode") == "lss":
            continue
        out.append(Setting(name, dict(k), "combo"))
    return out


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "on" if v else "off"
    if v is None:
        return "none"
    return str(v)


# ------------------------------------------------------------------------------------------------ rendering
def _device_native_lss(exe: str, device: int | str | None) -> tuple[bool, str]:
    d = list_devices(exe, device).find(device)
    if d is None:
        raise TradeError(f"no Vulkan device {device!r}" if device is not None else "no Vulkan device")
    return d.native_lss, d.name


@dataclass
class RenderOut:
    rgb: np.ndarray
    metrics: dict
    wall_ms: float
    denoise_ms: float = 0.0
    extra: dict = field(default_factory=dict)


def render_one(exe: str, job: dict, out_dir: Path, device: int | str | None = None) -> RenderOut:
    """render_job (prepare, hairpt, denoise when the job asks); returns the image that is compared."""
    out_dir.mkdir(parents=True, exist_ok=True)
    jp = out_dir / "job.json"
    job = {**job, "render": {**job.get("render", {}), "reuse": False}}   # a timing: always rendered
    jp.write_text(json.dumps(job, indent=1))
    t0 = time.perf_counter()
    r = render_job(jp, out_dir, device=device, previews=False, exe=exe)
    rgb = r.beauty()
    wall = (time.perf_counter() - t0) * 1e3
    dn_ms = r.denoise["ms"] if r.denoise else 0.0
    return RenderOut(rgb=np.asarray(rgb, np.float64), metrics=r.metrics, wall_ms=wall, denoise_ms=dn_ms)


def get_reference(exe: str, job: dict, cache_root: Path, device: int | None, refresh: bool,
                  progress: bool) -> tuple[np.ndarray, dict, Path, bool]:
    """(rgb, metrics, dir, cached?) of the reference; rendered once per (reference job, renderer)."""
    key = hashlib.sha256((json.dumps(job, sort_keys=True) + renderer_fingerprint(exe)).encode()).hexdigest()[:16]
    d = cache_root / key
    exr, met = d / "render.exr", d / "metrics.json"
    if exr.is_file() and met.is_file() and not refresh:
        return np.asarray(read_beauty(exr), np.float64), json.loads(met.read_text()), d, True
    if progress:
        print(f"trade: rendering the reference ({job['render']['spp']} spp) into {d}", file=sys.stderr)
    r = render_one(exe, job, d, device)
    return r.rgb, r.metrics, d, False


# ------------------------------------------------------------------------------------------------ budgets
GPU_PASSES = ("blas_build", "hair_geometry", "tlas_build", "opaque_primary", "hair_primary", "path_tracing",
              "pipeline_create", "pipeline_warmup")


def best_for_budgets(rows: list[dict], budgets_ms: list[float]) -> list[dict]:
    out = []
    for b in budgets_ms:
        fit = [r for r in rows if r["time_ms"] <= b and math.isfinite(r["rel_mse"])]
        best = min(fit, key=lambda r: r["rel_mse"]) if fit else None
        out.append({"budget_ms": b, "setting": best["setting"] if best else None,
                    "time_ms": best["time_ms"] if best else None, "rel_mse": best["rel_mse"] if best else None,
                    "flip": best["flip"] if best else None})
    return out


# ------------------------------------------------------------------------------------------------ sweep
def run_trade(job: str | Path | dict | None = None, out: str | Path = "out/trade", quick: bool = False,
              seeds: int | None = None, ref_spp: int | None = None, size: tuple[int, int] | None = None,
              device: int | None = None, budgets_ms: list[float] | None = None, refresh_reference: bool = False,
              progress: bool = True) -> dict:
    exe = require_hairpt()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    base_dir = None
    if job is None:
        data = standard_job(quick)
        source = "standard scene" + (" (quick)" if quick else "")
    elif isinstance(job, dict):
        data = copy.deepcopy(job)
        source = "job dict"
    else:
        jp = Path(job).resolve()
        load_job(jp)  # validation with the file's name in the errors
        data = json.loads(jp.read_text())
        base_dir = jp.parent
        source = str(jp)
    if size is not None:
        data.setdefault("render", {}).update({"width": int(size[0]), "height": int(size[1])})
    if base_dir is not None:
        data = _absolutise_paths(data, base_dir)
    if not validate_job(data).scene.grooms:
        raise TradeError("the trade needs a job with at least one groom")
    seeds = seeds if seeds is not None else (2 if quick else 3)
    if seeds < 1:
        raise TradeError("--seeds must be at least 1")
    ref_spp = ref_spp if ref_spp is not None else (256 if quick else 2048)
    native_lss, device_name = _device_native_lss(exe, device)

    base = knobs_of(data)
    if base["mode"] == "auto":
        base["mode"] = "lss" if native_lss else "lss_emulated"
    if base["mode"] == "lss" and not native_lss:
        raise TradeError("the job asks for geometry.mode 'lss' but the device has no native LSS")
    data = apply_knobs(data, base)
    ref_job = reference_job(data, native_lss, ref_spp)
    validate_job(ref_job)
    t_ref = time.perf_counter()
    ref, ref_metrics, ref_dir, cached = get_reference(exe, ref_job, out / "cache", device, refresh_reference,
                                                      progress)
    ref_secs = time.perf_counter() - t_ref

    runs = out / "runs"
    rows: list[dict] = []
    settings = None
    done_settings: set[str] = set()
    queue = [Setting("baseline", {}, "baseline")]
    while queue:
        st = queue.pop(0)
        if st.name in done_settings:
            continue
        done_settings.add(st.name)
        knobs = {**base, **st.knobs}
        sj = apply_knobs(data, knobs)
        validate_job(sj)
        imgs, res = [], []
        for k in range(seeds):
            seed = 1 + 7919 * k
            r = render_one(exe, apply_knobs(sj, {}, seed=seed), runs / _slug(st.name) / f"seed{k}", device)
            if r.rgb.shape != ref.shape:
                raise TradeError(f"setting {st.name}: image {r.rgb.shape} differs from the reference {ref.shape}")
            imgs.append(r.rgb)
            res.append(r)
        errs = [rel_mse(x, ref) for x in imgs]
        flips = [flip_error(x, ref) for x in imgs]
        times = [r.metrics["timings_ms"]["total"] + r.denoise_ms for r in res]
        b2, noise = bias_noise(imgs, ref)
        m0 = res[0].metrics
        row = {
            "setting": st.name, "group": st.group, "settings": knobs, "changed": st.knobs,
            "time_ms": float(np.mean(times)), "time_ms_min": float(np.min(times)),
            "time_ms_max": float(np.max(times)),
            "wall_ms": float(np.mean([r.wall_ms for r in res])),
            "denoise_ms": float(np.mean([r.denoise_ms for r in res])),
            "gpu_ms": {p: float(np.mean([r.metrics["timings_ms"].get(p, 0.0) for r in res])) for p in GPU_PASSES},
            "blas_bytes": int(m0["memory_bytes"].get("hair_blas", 0)),
            "segments": int(m0["counts"].get("segments", 0)),
            "geometry_mode": m0.get("geometry_mode"),
            "rel_mse": float(np.mean(errs)), "rel_mse_min": float(np.min(errs)), "rel_mse_max": float(np.max(errs)),
            "flip": float(np.mean(flips)), "flip_min": float(np.min(flips)), "flip_max": float(np.max(flips)),
            "bias2": b2, "noise": noise, "seeds": seeds,
        }
        rows.append(row)
        if progress:
            print(f"trade: {st.name:24s} {row['time_ms']:9.1f} ms  rel_mse {row['rel_mse']:.4g}  "
                  f"flip {row['flip']:.4f}", file=sys.stderr)
        if settings is None:  # after the baseline: the sweep (the budget values need the live segment count)
            settings = sweep_settings(base, quick, native_lss, row["segments"])
            queue += [s for s in settings if s.name != "baseline"]

    flags = pareto_flags([r["time_ms"] for r in rows], [r["rel_mse"] for r in rows])
    for r, f in zip(rows, flags, strict=True):
        r["pareto"] = bool(f)

    base_row = rows[0]
    if budgets_ms is None:
        ts = sorted(r["time_ms"] for r in rows)
        budgets_ms = sorted({float(_round_sig(x)) for x in (ts[0] * 1.05, base_row["time_ms"] * 0.75,
                                                             base_row["time_ms"] * 1.25, ts[-1] * 1.01)})
    summary = {
        "source": source, "device": device_name, "native_lss": native_lss, "quick": quick, "seeds": seeds,
        "size": [int(data["render"].get("width", 256)), int(data["render"].get("height", 256))],
        "baseline": base, "reference": {"knobs": {**reference_knobs(native_lss), "spp": ref_spp},
                                         "dir": str(ref_dir), "cached": cached,
                                         "time_ms": ref_metrics["timings_ms"]["total"],
                                         "seconds_this_run": ref_secs},
        # The reference's own noise, extrapolated from the baseline's (same look, more samples): part of bias2.
        "ref_noise_est": (base_row["noise"] * base["spp"] / ref_spp) if base_row["noise"] is not None else None,
        "budgets": best_for_budgets(rows, list(budgets_ms)),
        "skipped": ([] if native_lss else ["mode=lss (the device has no native linear swept spheres)"]),
    }
    files = write_outputs(out, rows, summary)
    return {"rows": rows, "summary": summary, "files": files}


def _round_sig(x: float, sig: int = 2) -> float:
    if x <= 0:
        return x
    return round(x, -int(math.floor(math.log10(x))) + sig - 1)


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def _absolutise_paths(data: dict, base: Path) -> dict:
    """file: sources and environment files made absolute, so the job can be written anywhere."""
    d = copy.deepcopy(data)
    sc = d.get("scene", {})
    for item in sc.get("grooms", []) + sc.get("meshes", []):
        s = item.get("source", "")
        if s.startswith("file:") and not Path(s[5:]).is_absolute():
            item["source"] = "file:" + str((base / s[5:]).resolve())
    env = sc.get("environment", {})
    if env.get("file") and not Path(env["file"]).is_absolute():
        env["file"] = str((base / env["file"]).resolve())
    return d


# ------------------------------------------------------------------------------------------------ outputs
CSV_FIELDS = ["setting", "group", *KNOBS, "time_ms", "wall_ms", "denoise_ms", *[f"gpu_{p}_ms" for p in GPU_PASSES],
              "blas_bytes", "segments", "rel_mse", "rel_mse_min", "rel_mse_max", "flip", "bias2", "noise", "seeds",
              "pareto"]


def _csv_row(r: dict) -> dict:
    out = {k: r.get(k) for k in CSV_FIELDS if k in r}
    for k in KNOBS:
        out[k] = r["settings"][k]
    for p in GPU_PASSES:
        out[f"gpu_{p}_ms"] = r["gpu_ms"][p]
    return out


def bmf(rows: list[dict]) -> dict:
    """Bencher Metric Format: {benchmark: {measure: {value, lower_value, upper_value}}}."""
    out = {}
    for r in rows:
        out[f"trade/{r['setting']}"] = {
            "time_ms": {"value": r["time_ms"], "lower_value": r["time_ms_min"], "upper_value": r["time_ms_max"]},
            "rel_mse": {"value": r["rel_mse"], "lower_value": r["rel_mse_min"], "upper_value": r["rel_mse_max"]},
            "flip": {"value": r["flip"], "lower_value": r["flip_min"], "upper_value": r["flip_max"]},
            "blas_bytes": {"value": r["blas_bytes"]},
        }
    return out


def format_table(rows: list[dict]) -> str:
    head = f"{'setting':26s} {'time_ms':>9s} {'rel_mse':>9s} {'flip':>7s} {'bias2':>9s} {'noise':>9s} " \
           f"{'blas_KiB':>9s}  pareto"
    lines = [head, "-" * len(head)]
    for r in rows:
        b2 = f"{r['bias2']:.3g}" if r["bias2"] is not None else "-"
        nz = f"{r['noise']:.3g}" if r["noise"] is not None else "-"
        lines.append(f"{r['setting']:26s} {r['time_ms']:9.1f} {r['rel_mse']:9.4g} {r['flip']:7.4f} {b2:>9s} "
                     f"{nz:>9s} {r['blas_bytes'] / 1024:9.1f}  {'*' if r['pareto'] else ''}")
    return "\n".join(lines)


def plot_pareto(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5.5), dpi=110)
    t = np.array([r["time_ms"] for r in rows])
    e = np.array([max(r["rel_mse"], 1e-12) for r in rows])
    p = np.array([r["pareto"] for r in rows])
    ax.scatter(t[~p], e[~p], c="#888888", s=22, label="setting")
    ax.scatter(t[p], e[p], c="#d62728", s=34, label="Pareto frontier")
    order = np.argsort(t[p])
    ax.plot(t[p][order], e[p][order], c="#d62728", lw=1.2, drawstyle="steps-post")
    for r, ti, ei in zip(rows, t, e, strict=True):
        ax.annotate(r["setting"], (ti, ei), fontsize=6.5, xytext=(3, 3), textcoords="offset points")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("time per frame [ms] (hairpt total + denoise)")
    ax.set_ylabel("relative MSE vs reference")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def report_markdown(rows: list[dict], summary: dict) -> str:
    ref = summary["reference"]
    lines = [
        "# hairlook trade: speed vs accuracy", "",
        f"Scene: {summary['source']}, {summary['size'][0]} x {summary['size'][1]} px; device: {summary['device']}"
        f"; {summary['seeds']} seed(s) per setting.",
        f"Reference: {json.dumps(ref['knobs'])} ({ref['time_ms'] / 1e3:.1f} s, "
        f"{'cached' if ref['cached'] else 'rendered this run'}). Estimated reference noise (part of bias2): "
        + (f"{summary['ref_noise_est']:.3g}." if summary["ref_noise_est"] is not None else "n/a."),
        f"Baseline (the job's own knobs): {json.dumps(summary['baseline'])}.", "",
        "time_ms = hairpt's timings_ms.total (+ OIDN); rel_mse = mean (x - ref)^2 / (ref^2 + 0.01); "
        "flip = mean HDR-FLIP; rel_mse ~ bias2 + noise.", "",
        "## Best setting per time budget", "",
        "| budget (ms) | best setting | time (ms) | rel_mse | FLIP |", "|---:|---|---:|---:|---:|",
    ]
    for b in summary["budgets"]:
        if b["setting"] is None:
            lines.append(f"| {b['budget_ms']:g} | (nothing fits) | | | |")
        else:
            lines.append(f"| {b['budget_ms']:g} | {b['setting']} | {b['time_ms']:.1f} | {b['rel_mse']:.4g} | "
                         f"{b['flip']:.4f} |")
    front = sorted((r for r in rows if r["pareto"]), key=lambda r: r["time_ms"])
    lines += ["", "## Pareto frontier (fastest first)", ""]
    lines += [f"* **{r['setting']}**: {r['time_ms']:.1f} ms, rel_mse {r['rel_mse']:.4g}, FLIP {r['flip']:.4f}"
              for r in front]
    lines += ["", "## All settings", "",
              "| setting | time (ms) | path tracing (ms) | BLAS (KiB) | rel_mse | FLIP | bias2 | noise | Pareto |",
              "|---|---:|---:|---:|---:|---:|---:|---:|:-:|"]
    for r in rows:
        b2 = f"{r['bias2']:.3g}" if r["bias2"] is not None else "-"
        nz = f"{r['noise']:.3g}" if r["noise"] is not None else "-"
        lines.append(f"| {r['setting']} | {r['time_ms']:.1f} | {r['gpu_ms']['path_tracing']:.1f} | "
                     f"{r['blas_bytes'] / 1024:.1f} | {r['rel_mse']:.4g} | {r['flip']:.4f} | {b2} | {nz} | "
                     f"{'yes' if r['pareto'] else ''} |")
    if summary["skipped"]:
        lines += ["", "Skipped: " + "; ".join(summary["skipped"])]
    lines += ["", "![Pareto frontier](pareto.png)", ""]
    return "\n".join(lines)


def write_outputs(out: Path, rows: list[dict], summary: dict) -> dict:
    files = {"csv": out / "trade.csv", "bmf": out / "trade.bmf.json", "json": out / "trade.json",
             "plot": out / "pareto.png", "report": out / "report.md"}
    with files["csv"].open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow(_csv_row(r))
    files["bmf"].write_text(json.dumps(bmf(rows), indent=1) + "\n")
    files["json"].write_text(json.dumps({"rows": rows, "summary": summary}, indent=1) + "\n")
    plot_pareto(rows, files["plot"], f"hairlook trade: {summary['source']} on {summary['device']}")
    files["report"].write_text(report_markdown(rows, summary))
    return {k: str(v) for k, v in files.items()}


__all__ = ["TradeError", "format_table", "run_trade", "sweep_settings"]
