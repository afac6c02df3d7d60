"""Benchmark runs of the CI performance dashboard, and the settings a job's time budget chose.

A run is one posted BMF document (``{benchmark: {measure: {value, lower_value, upper_value}}}``) with where and
when it was measured (commit, branch, device, device class, time). Its measures are rows of bench_results, so
the history of one measure is one indexed query. ``settings`` keeps, for the rows of a ``hairlook trade``
table, the knobs each setting names (what a time budget applies to a job).

The API validates what clients send (names every bad field); the checks here are the store's own argument
checks (one InvalidArgument naming the argument), so no call can store a non-finite number or an unbounded string.
"""

from __future__ import annotations

import math
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from datetime import datetime
from typing import Any

from sqlalchemy import bindparam, insert, select
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError

from hairlook.store.checks import json_value, page_size, text_arg
from hairlook.store.columns import bound_time
from hairlook.store.cursor import encode_cursor, keyset_after
from hairlook.store.errors import InvalidArgument, NotFound
from hairlook.store.models import BENCH_RESULTS, BENCH_RUNS, JOB_BUDGETS, JOBS
from hairlook.store.records import _json_value

MAX_NAME_CHARS = 255
MAX_RESULTS_PER_RUN = 20_000     # measures of one run (benchmarks x measures)

R = BENCH_RUNS.c
M = BENCH_RESULTS.c


# Read statements built once (a route's reads then skip building and cache-keying a statement per call)
_BUDGET_OF = select(JOB_BUDGETS).where(JOB_BUDGETS.c.job_id == bindparam("job_id"))


@dataclass(frozen=True, slots=True)
class BenchRunRecord:
    id: str
    time: datetime
    received_at: datetime
    commit: str
    branch: str
    device: str
    device_class: str
    has_table: bool
    has_trade: bool
    settings: Any | None
    meta: Any | None
    results: Mapping[str, Mapping[str, Mapping[str, float]]] | None = None   # BMF, when asked for

    @classmethod
    def from_row(cls, row: Mapping[str, Any], results: dict | None = None) -> BenchRunRecord:
        kw = {f.name: row[f.name] for f in fields(cls) if f.name != "results"}
        kw["has_table"] = bool(kw["has_table"])
        kw["has_trade"] = bool(kw["has_trade"])
        return cls(**kw, results=results)

    def to_json(self) -> dict[str, Any]:
        return {f.name: _json_value(getattr(self, f.name)) for f in fields(self)}


@dataclass(frozen=True, slots=True)
class JobBudgetRecord:
    job_id: str
    budget_ms: float
    device_class: str
    trade_run: str
    chosen: str
    settings: Any
    predicted_ms: float
    predicted_error: float
    created_at: datetime

    @classmethod
    def from_row(cls, row: Mapping[str, Any]) -> JobBudgetRecord:
        return cls(**{f.name: row[f.name] for f in fields(cls)})

    def to_json(self) -> dict[str, Any]:
        return {f.name: _json_value(getattr(self, f.name)) for f in fields(self)}


@dataclass(frozen=True, slots=True)
class HistoryPoint:
    """One run's value of one (benchmark, measure)."""

    run_id: str
    time: datetime
    commit: str
    branch: str
    device: str
    value: float
    lower_value: float | None
    upper_value: float | None


def _finite(name: str, v: Any, optional: bool = False) -> float | None:
    if v is None and optional:
        return None
    try:
        ok = not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(float(v))
    except OverflowError:
        ok = False
    if not ok:
        raise InvalidArgument(f"{name} must be a finite number, got {v!r:.80}")
    return float(v)


def _result_rows(run_id: str, results: Mapping[str, Any]) -> list[dict]:
    if not isinstance(results, Mapping) or not results:
        raise InvalidArgument("results must be a non-empty BMF object {benchmark: {measure: {value, ...}}}")
    rows = []
    for bench, measures in results.items():
        text_arg("benchmark", bench, limit=MAX_NAME_CHARS)
        if not isinstance(measures, Mapping) or not measures:
            raise InvalidArgument(f"results[{bench!r}] must be a non-empty object of measures")
        for measure, m in measures.items():
            text_arg("measure", measure, limit=MAX_NAME_CHARS)
            where = f"results[{bench!r}][{measure!r}]"
            if not isinstance(m, Mapping):
                raise InvalidArgument(f"{where} must be an object with value, lower_value, upper_value")
            rows.append({"run_id": run_id, "benchmark": bench, "measure": measure,
                         "value": _finite(f"{where}.value", m.get("value")),
                         "lower_value": _finite(f"{where}.lower_value", m.get("lower_value"), True),
                         "upper_value": _finite(f"{where}.upper_value", m.get("upper_value"), True)})
    if len(rows) > MAX_RESULTS_PER_RUN:
        raise InvalidArgument(f"results has {len(rows)} measures; at most {MAX_RESULTS_PER_RUN} per run")
    return rows


def _bmf(rows) -> dict[str, dict[str, dict[str, float]]]:
    out: dict[str, dict[str, dict[str, float]]] = {}
    for r in rows:
        m = {"value": r["value"]}
        if r["lower_value"] is not None:
            m["lower_value"] = r["lower_value"]
        if r["upper_value"] is not None:
            m["upper_value"] = r["upper_value"]
        out.setdefault(r["benchmark"], {})[r["measure"]] = m
    return out


class BenchmarkOps:
    """Benchmark-run and job-budget methods of hairlook.store.Store."""

    _engine: Engine
    _now: Callable[[], datetime]

    # ------------------------------------------------------------------------------------------- runs

    def add_bench_run(self, results: Mapping[str, Any], *, commit: str, branch: str, device: str,
                      device_class: str, time: datetime | None = None, settings: Mapping[str, Any] | None = None,
                      meta: Mapping[str, Any] | None = None) -> BenchRunRecord:
        """Store one BMF result (every measure finite) with its provenance; ``time`` (default now) is when
        it was measured and orders the history."""
        run_id = uuid.uuid4().hex
        rows = _result_rows(run_id, results)
        now = self._now()
        if time is not None and (not isinstance(time, datetime) or time.tzinfo is None):
            raise InvalidArgument(f"time must be a timezone-aware datetime, got {time!r}")
        run = {"id": run_id, "time": time or now, "received_at": now,
               "commit": text_arg("commit", commit, limit=64), "branch": text_arg("branch", branch),
               "device": text_arg("device", device), "device_class": text_arg("device_class", device_class,
                                                                                limit=64),
               "has_table": any(b.startswith("table/") for b in results),
               "has_trade": any(b.startswith("trade/") for b in results),
               "settings": None if settings is None else json_value("settings", dict(settings)),
               "meta": None if meta is None else json_value("meta", dict(meta))}
        with self._engine.begin() as conn:
            stored = conn.execute(insert(BENCH_RUNS).values(run).returning(*BENCH_RUNS.c)).mappings().one()
            conn.execute(insert(BENCH_RESULTS), rows)
        return BenchRunRecord.from_row(stored, _bmf(rows))

    def _results_of(self, conn, run_ids: list[str]) -> dict[str, dict]:
        out: dict[str, list] = {i: [] for i in run_ids}
        for start in range(0, len(run_ids), 500):
            chunk = run_ids[start:start + 500]
            stmt = (select(BENCH_RESULTS).where(M.run_id.in_(chunk))
                    .order_by(M.run_id, M.benchmark, M.measure))
            for r in conn.execute(stmt).mappings():
                out[r["run_id"]].append(r)
        return {i: _bmf(rows) for i, rows in out.items()}

    def get_bench_run(self, run_id: str, *, results: bool = True) -> BenchRunRecord:
        with self._engine.connect() as conn:
            row = conn.execute(select(BENCH_RUNS).where(R.id == run_id)).mappings().first()
            if row is None:
                raise NotFound("benchmark run", run_id)
            res = self._results_of(conn, [run_id])[run_id] if results else None
        return BenchRunRecord.from_row(row, res)

    def list_bench_runs(self, *, device: str | None = None, branch: str | None = None,
                        device_class: str | None = None, trade: bool | None = None, table: bool | None = None,
                        limit: int = 50, cursor: str | None = None, results: bool = False,
                        ) -> tuple[list[BenchRunRecord], str | None]:
        """A page of runs, newest (measurement time) first; the cursor continues after the page's last run."""
        limit = page_size(limit)
        where = []
        if device is not None:
            where.append(R.device == device)
        if branch is not None:
            where.append(R.branch == branch)
        if device_class is not None:
            where.append(R.device_class == device_class)
        if trade is not None:
            where.append(R.has_trade == bool(trade))
        if table is not None:
            where.append(R.has_table == bool(table))
        after = keyset_after(R.time, R.id, cursor)
        if after is not None:
            where.append(after)
        stmt = select(BENCH_RUNS).where(*where).order_by(R.time.desc(), R.id.desc()).limit(limit + 1)
        with self._engine.connect() as conn:
            rows = conn.execute(stmt).mappings().all()
            page = rows[:limit]
            res = self._results_of(conn, [r["id"] for r in page]) if results else {}
        records = [BenchRunRecord.from_row(r, res.get(r["id"])) for r in page]
        nxt = encode_cursor(records[-1].time, records[-1].id) if len(rows) > limit else None
        return records, nxt

    def latest_bench_run(self, *, device: str | None = None, branch: str | None = None,
                         device_class: str | None = None, trade: bool | None = None,
                         table: bool | None = None) -> BenchRunRecord | None:
        """The newest run matching the filters, with its results; None when there is none."""
        runs, _ = self.list_bench_runs(device=device, branch=branch, device_class=device_class, trade=trade,
                                       table=table, limit=1, results=True)
        return runs[0] if runs else None

    def bench_devices(self) -> list[tuple[str, str, str]]:
        """Every (device, device_class, branch) that has runs, sorted."""
        stmt = select(R.device, R.device_class, R.branch).distinct().order_by(R.device, R.device_class, R.branch)
        with self._engine.connect() as conn:
            return [tuple(r) for r in conn.execute(stmt).all()]

    def bench_history(self, benchmark: str, measure: str, *, device: str | None = None,
                      branch: str | None = None, before: datetime | None = None,
                      limit: int = 200) -> list[HistoryPoint]:
        """The newest ``limit`` values of one measure, oldest first (for plots and the regression rule)."""
        limit = page_size(limit)
        where = [M.benchmark == benchmark, M.measure == measure]
        if device is not None:
            where.append(R.device == device)
        if branch is not None:
            where.append(R.branch == branch)
        if before is not None:
            where.append(R.time < bound_time(before))
        stmt = (select(R.id, R.time, R.commit, R.branch, R.device, M.value, M.lower_value, M.upper_value)
                .join(BENCH_RUNS, R.id == M.run_id).where(*where).order_by(R.time.desc(), R.id.desc())
                .limit(limit))
        with self._engine.connect() as conn:
            rows = conn.execute(stmt).all()
        return [HistoryPoint(*r) for r in reversed(rows)]

    # ------------------------------------------------------------------------------------------ budgets

    def set_job_budget(self, job_id: str, *, budget_ms: float, device_class: str, trade_run: str, chosen: str,
                       settings: Mapping[str, Any], predicted_ms: float, predicted_error: float) -> JobBudgetRecord:
        """Record the setting a job's time budget chose (once per job; a second call returns the first)."""
        row = {"job_id": text_arg("job_id", job_id, limit=32), "budget_ms": _finite("budget_ms", budget_ms),
               "device_class": text_arg("device_class", device_class, limit=64),
               "trade_run": text_arg("trade_run", trade_run, limit=32),
               "chosen": text_arg("chosen", chosen, limit=MAX_NAME_CHARS),
               "settings": json_value("settings", dict(settings)),
               "predicted_ms": _finite("predicted_ms", predicted_ms),
               "predicted_error": _finite("predicted_error", predicted_error), "created_at": self._now()}
        existing = self.get_job_budget(job_id)
        if existing is not None:
            return existing
        with self._engine.connect() as conn:
            if conn.execute(select(JOBS.c.id).where(JOBS.c.id == job_id)).first() is None:
                raise NotFound("job", job_id)
        try:
            with self._engine.begin() as conn:
                stored = conn.execute(insert(JOB_BUDGETS).values(row).returning(*JOB_BUDGETS.c)).mappings().one()
        except IntegrityError:   # recorded meanwhile by another call
            first = self.get_job_budget(job_id)
            if first is None:
                raise
            return first
        return JobBudgetRecord.from_row(stored)

    def get_job_budget(self, job_id: str) -> JobBudgetRecord | None:
        """The budget choice of a job, or None when it was submitted without a time budget."""
        with self._engine.connect() as conn:
            row = conn.execute(_BUDGET_OF, {"job_id": job_id}).mappings().first()
        return None if row is None else JobBudgetRecord.from_row(row)
