"""The performance dashboard's regression rule, pure (no store, no I/O): one run's measure against a baseline.

Every measure the benchmarks write is lower-is-better (times in ms, memory in MB or bytes, errors). For a run
of one (device, branch), the baseline of a measure is made of the previous ``BASELINE_RUNS`` runs of the same
device and branch that have it:

* baseline value = median of their values, baseline upper = median of their upper bounds (``upper_value``,
  the value where a run has no bounds), baseline lower likewise of the lower bounds;
* the run is a **regression** when value > baseline upper x (1 + ``THRESHOLD``), an **improvement** when
  value < baseline lower x (1 - ``THRESHOLD``), else **ok**; with fewer than ``MIN_BASELINE_RUNS`` earlier
  runs there is **no baseline** and nothing is flagged.

Bounds of one run are the min / max over its repeats (``hairlook bench``) or over seeds (``hairlook trade``),
so the rule asks a run to be slower than the slowest repeat of a typical recent run by more than the
threshold: a noisy machine widens the bounds and with them the tolerance.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import asdict, dataclass

BASELINE_RUNS = 5
MIN_BASELINE_RUNS = 3
THRESHOLD = 0.10

RULE = (f"A run is a regression when its value is above the baseline's upper bound by more than "
        f"{THRESHOLD:.0%}: value > median(upper_value of the previous {BASELINE_RUNS} runs on the same device "
        f"and branch) x {1 + THRESHOLD:g} (an improvement when below the median lower bound x "
        f"{1 - THRESHOLD:g}). Every measure is lower-is-better; with fewer than {MIN_BASELINE_RUNS} earlier "
        f"runs nothing is flagged.")


@dataclass(frozen=True, slots=True)
class Point:
    value: float
    lower_value: float | None = None
    upper_value: float | None = None

    @property
    def upper(self) -> float:
        return self.value if self.upper_value is None else self.upper_value

    @property
    def lower(self) -> float:
        return self.value if self.lower_value is None else self.lower_value


@dataclass(frozen=True, slots=True)
class Verdict:
    status: str                        # "regression" | "improvement" | "ok" | "no_baseline"
    value: float
    baseline: float | None = None      # median of the baseline runs' values
    baseline_upper: float | None = None
    baseline_lower: float | None = None
    limit: float | None = None         # the value above which the run is a regression
    ratio: float | None = None         # value / baseline
    baseline_runs: int = 0

    @property
    def flagged(self) -> bool:
        return self.status == "regression"

    def to_json(self) -> dict:
        return asdict(self)


def judge(point: Point, earlier: Sequence[Point], *, runs: int = BASELINE_RUNS,
          min_runs: int = MIN_BASELINE_RUNS, threshold: float = THRESHOLD) -> Verdict:
    """``point`` against the baseline made of the last ``runs`` of ``earlier`` (oldest first)."""
    base = list(earlier)[-runs:] if runs > 0 else []
    if len(base) < min_runs:
        return Verdict("no_baseline", point.value, baseline_runs=len(base))
    value = statistics.median(p.value for p in base)
    upper = statistics.median(p.upper for p in base)
    lower = statistics.median(p.lower for p in base)
    limit = upper * (1.0 + threshold)
    if point.value > limit:
        status = "regression"
    elif point.value < lower * (1.0 - threshold):
        status = "improvement"
    else:
        status = "ok"
    ratio = point.value / value if value else None
    return Verdict(status, point.value, value, upper, lower, limit, ratio, len(base))


def judge_series(points: Sequence[Point], **kw) -> list[Verdict]:
    """Each point of a history (oldest first) against the points before it."""
    return [judge(p, points[:i], **kw) for i, p in enumerate(points)]


__all__ = ["BASELINE_RUNS", "MIN_BASELINE_RUNS", "RULE", "THRESHOLD", "Point", "Verdict", "judge", "judge_series"]
