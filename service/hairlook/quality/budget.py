"""A time budget instead of knobs: pick a job's quality setting from a ``hairlook trade`` table. Pure: the
caller supplies the table (the service: the latest trade run posted for the device class) and gets back the
choice and the document with its knobs applied.

The table is the trade's BMF (``trade/<setting>``: ``time_ms``, ``rel_mse``, ... each {value, lower_value,
upper_value}) plus, per setting, the knobs it names (``trade.json`` rows' ``settings``: mode, bsdf, bounces,
roulette, spp, strand_fraction, segment_budget, smooth_tangents, denoise; see hairlook.quality.knobs).

Rule (:func:`choose_for_job`, what the service does): every setting of the table is applied to the job at
hand and its time predicted by the device class's cost model (:mod:`hairlook.quality.cost_model`: the job's
own pixels, samples, bounces, live segments, frame coverage, mode and passes); the one with the lowest
rel_mse whose *predicted* time is at most the budget wins, ties to the faster one. The error is the trade's
(measured on its scene); the time is the job's own. :func:`choose` is the rule without a model: among the
Pareto settings of (time_ms, rel_mse) the most accurate whose *measured* time_ms fits (the trade scene's
times, whatever the job), kept for a table whose scene no model can be fitted from.

Device class: the ``backend`` hairpt reports for a device (``hairpt devices --json``: lavapipe, nvidia, ...),
the same string workers register; a benchmark post names it, or it is inferred from the device name
(:func:`infer_device_class`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from hairlook.quality import cost_model
from hairlook.quality.knobs import KNOBS, apply_knobs, standard_job
from hairlook.quality.metrics import pareto_flags

TRADE_PREFIX = "trade/"
TIME_MEASURE = "time_ms"
ERROR_MEASURE = "rel_mse"

# device name patterns -> hairpt backend names (the first match wins)
_CLASS_PATTERNS = (
    (re.compile(r"llvmpipe|lavapipe", re.I), "lavapipe"),
    (re.compile(r"nvidia|geforce|quadro|tesla|\brtx\b|\b[ahbl]\d{2,3}\b|\bgh200\b", re.I), "nvidia"),
    (re.compile(r"\bradv\b|\bamd\b|radeon", re.I), "radv"),
    (re.compile(r"\banv\b|\bintel\b", re.I), "anv"),
    (re.compile(r"swiftshader", re.I), "swiftshader"),
)
DEVICE_CLASS_RE = re.compile(r"[a-z0-9][a-z0-9_.-]{0,63}")


class BudgetError(ValueError):
    """No setting can be chosen (no table, no knobs, nothing fits); the message says why."""


@dataclass(frozen=True, slots=True)
class TradeRow:
    setting: str                 # the trade's setting name ("baseline", "spp=4", "preview", ...)
    time_ms: float
    error: float                 # rel_mse
    knobs: Mapping[str, Any] | None
    pareto: bool = False


@dataclass(frozen=True, slots=True)
class Choice:
    setting: str
    knobs: Mapping[str, Any]
    predicted_ms: float
    predicted_error: float
    budget_ms: float
    measured_ms: float | None = None          # the row's time on the trade scene
    prediction: Mapping[str, Any] | None = None   # the cost model's parts (cost_model.Prediction.to_json())


def infer_device_class(device: str) -> str | None:
    """The hairpt backend a device name belongs to ("llvmpipe (LLVM 15.0.6, 256 bits)" -> "lavapipe",
    "NVIDIA H200" -> "nvidia"); None when the name says nothing known."""
    for pattern, name in _CLASS_PATTERNS:
        if pattern.search(device or ""):
            return name
    return None


def trade_rows(results: Mapping[str, Mapping[str, Mapping[str, Any]]],
               settings: Mapping[str, Mapping[str, Any]] | None) -> list[TradeRow]:
    """The trade rows of a BMF document (benchmarks ``trade/<setting>`` with finite time_ms and rel_mse),
    Pareto flags computed over them. ``settings``: benchmark (or setting) name -> knobs."""
    settings = settings or {}
    raw = []
    for bench, measures in results.items():
        if not bench.startswith(TRADE_PREFIX):
            continue
        t = (measures.get(TIME_MEASURE) or {}).get("value")
        e = (measures.get(ERROR_MEASURE) or {}).get("value")
        if not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in (t, e)):
            continue
        name = bench[len(TRADE_PREFIX):]
        knobs = settings.get(bench, settings.get(name))
        raw.append((name, float(t), float(e), dict(knobs) if isinstance(knobs, Mapping) else None))
    flags = pareto_flags([r[1] for r in raw], [r[2] for r in raw])
    return [TradeRow(*r, pareto=bool(f)) for r, f in zip(raw, flags, strict=True)]


def choose(rows: list[TradeRow], budget_ms: float) -> Choice:
    """The Pareto setting with the lowest error whose time fits ``budget_ms``; BudgetError when none does."""
    if not (isinstance(budget_ms, int | float) and math.isfinite(budget_ms) and budget_ms > 0):
        raise BudgetError(f"time_budget_ms must be a finite number of milliseconds > 0, got {budget_ms!r}")
    if not rows:
        raise BudgetError("the trade table has no rows with a finite time_ms and rel_mse")
    usable = [r for r in rows if r.pareto and r.knobs]
    if not usable:
        raise BudgetError("the trade table names no knobs for its Pareto settings (post trade.json, whose rows "
                          "carry their settings, not only trade.bmf.json)")
    fit = [r for r in usable if r.time_ms <= budget_ms]
    if not fit:
        fastest = min(usable, key=lambda r: r.time_ms)
        raise BudgetError(f"no setting fits a time budget of {budget_ms:g} ms: the fastest Pareto setting, "
                          f"{fastest.setting!r}, was measured at {fastest.time_ms:.4g} ms")
    best = min(fit, key=lambda r: (r.error, r.time_ms))
    return Choice(best.setting, {k: v for k, v in best.knobs.items() if k in KNOBS}, best.time_ms, best.error,
                  float(budget_ms))


def choose_for_job(rows: list[TradeRow], budget_ms: float, document: Mapping[str, Any],
                   model: cost_model.CostModel) -> Choice:
    """The most accurate setting whose time *predicted for this job* fits ``budget_ms``: each row's knobs
    applied to ``document`` and the result timed by ``model``. BudgetError when none fits (naming the
    fastest prediction) or no row can be applied."""
    if not (isinstance(budget_ms, int | float) and math.isfinite(budget_ms) and budget_ms > 0):
        raise BudgetError(f"time_budget_ms must be a finite number of milliseconds > 0, got {budget_ms!r}")
    if not rows:
        raise BudgetError("the trade table has no rows with a finite time_ms and rel_mse")
    usable = [r for r in rows if r.knobs]
    if not usable:
        raise BudgetError("the trade table names no knobs for its settings (post trade.json, whose rows "
                          "carry their settings, not only trade.bmf.json)")
    predicted: list[tuple[TradeRow, cost_model.Prediction]] = []
    for r in usable:
        knobs = {k: v for k, v in r.knobs.items() if k in KNOBS}
        try:
            predicted.append((r, model.predict(apply_knobs(dict(document), knobs))))
        except (ValueError, TypeError):   # a setting this job cannot take (JobError is a ValueError)
            continue
    if not predicted:
        raise BudgetError("no setting of the trade table can be applied to this job")
    fit = [(r, p) for r, p in predicted if p.total_ms <= budget_ms]
    if not fit:
        r, p = min(predicted, key=lambda x: x[1].total_ms)
        raise BudgetError(f"no setting fits a time budget of {budget_ms:g} ms: the fastest setting, "
                          f"{r.setting!r}, is predicted at {p.total_ms:.4g} ms for this job (measured at "
                          f"{r.time_ms:.4g} ms on the trade scene)")
    r, p = min(fit, key=lambda x: (x[0].error, x[1].total_ms))
    return Choice(r.setting, {k: v for k, v in r.knobs.items() if k in KNOBS}, p.total_ms, r.error,
                  float(budget_ms), r.time_ms, p.to_json())


def trade_scene(meta: Mapping[str, Any] | None) -> dict | None:
    """The job a trade run measured, when its meta says it was the standard scene (``hairlook trade``
    without a job: meta.source "standard scene" or "standard scene (quick)", meta.size [w, h]); None for a
    trade of a job of its own (its document was not posted)."""
    meta = meta or {}
    source = meta.get("source")
    if source not in ("standard scene", "standard scene (quick)"):
        return None
    job = standard_job(quick=source.endswith("(quick)"))
    size = meta.get("size")
    if isinstance(size, list | tuple) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size):
        job["render"].update(width=int(size[0]), height=int(size[1]))
    return job


def trade_samples(rows: list[TradeRow], meta: Mapping[str, Any] | None) -> list[cost_model.Sample]:
    """The rows of a trade table as cost-model samples (the trade scene with each row's knobs and its
    measured time); none when the scene is not known (:func:`trade_scene`)."""
    scene = trade_scene(meta)
    if scene is None:
        return []
    out = []
    for r in rows:
        if not r.knobs:
            continue
        try:
            doc = apply_knobs(scene, {k: v for k, v in r.knobs.items() if k in KNOBS})
            out.append(cost_model.Sample.from_trade_row(doc, r.time_ms, f"trade/{r.setting}"))
        except (ValueError, TypeError):
            continue
    return out


def apply_choice(document: Mapping[str, Any], choice: Choice) -> dict:
    """A copy of the job document with the chosen knobs set (hairlook.quality.knobs.apply_knobs)."""
    return apply_knobs(dict(document), dict(choice.knobs))


__all__ = ["BudgetError", "Choice", "DEVICE_CLASS_RE", "TradeRow", "apply_choice", "choose", "choose_for_job",
           "infer_device_class", "trade_rows", "trade_samples", "trade_scene"]
