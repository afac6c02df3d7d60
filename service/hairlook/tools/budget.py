"""A time budget instead of knobs: pick a job's quality setting from a ``hairlook trade`` table. Pure: the
caller supplies the table (the service: the latest trade run posted for the device class) and gets back the
choice and the document with its knobs applied.

The table is the trade's BMF (``trade/<setting>``: ``time_ms``, ``rel_mse``, ... each {value, lower_value,
upper_value}) plus, per setting, the knobs it names (``trade.json`` rows' ``settings``: mode, bsdf, bounces,
roulette, spp, strand_fraction, segment_budget, smooth_tangents, denoise; see hairlook.tools.trade).

Rule: among the settings on the Pareto front of (time_ms, rel_mse) (no other setting at least as fast and at
least as accurate and strictly better in one), the one with the lowest rel_mse whose measured time_ms is at
most the budget; ties go to the faster one. (The most accurate setting that fits is always on the front, so
this equals "the most accurate setting that fits".) The time and error are predictions: they were measured
on the trade's scene, not on the job's.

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

from hairlook.tools.trade import KNOBS, apply_knobs, pareto_flags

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


def apply_choice(document: Mapping[str, Any], choice: Choice) -> dict:
    """A copy of the job document with the chosen knobs set (hairlook.tools.trade.apply_knobs)."""
    return apply_knobs(dict(document), dict(choice.knobs))


__all__ = ["BudgetError", "Choice", "DEVICE_CLASS_RE", "TradeRow", "apply_choice", "choose",
           "infer_device_class", "trade_rows"]
