"""The time budget of a job submission and the cost models behind it, below the routes that use them (POST
/v1/jobs?time_budget_ms, GET /v1/jobs/{id}'s ``budget``, GET /v1/benchmarks/cost-model and the dashboard).

A budget picks the most accurate setting of the latest trade table of a device class that fits
(hairlook.quality.budget), each setting timed for the job at hand by the class's cost model
(hairlook.quality.cost_model), fitted on that table and on the class's finished jobs."""

from __future__ import annotations

import json
import threading
import weakref
from collections import OrderedDict
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from hairlook.api.deps import Invalid
from hairlook.quality import budget as budgets
from hairlook.quality import cost_model
from hairlook.store import BenchRunRecord, JobRecord, JobStatus, Store

WORKERS_SEEN_S = 600.0             # workers whose device classes a time budget considers
MODEL_JOBS = 500                   # the newest finished jobs the cost models are fitted on
MODEL_ERROR_JOBS = 30              # the held-out error of a cost model: over its class's last this many jobs
MODEL_SAMPLES_KEPT = 5000          # finished jobs whose samples are kept between refits (by job id)
METRICS_MAX_BYTES = 8 << 20        # a metrics.json read for a sample


def worker_device_classes(store: Store) -> set[str]:
    """The device classes (hairpt backends) of the workers seen lately."""
    seen = datetime.now(UTC) - timedelta(seconds=WORKERS_SEEN_S)
    classes = set()
    for w in store.list_workers(seen_since=seen):
        for d in w.devices or []:
            if isinstance(d, dict):
                c = d.get("backend") or budgets.infer_device_class(str(d.get("name", "")))
                if c:
                    classes.add(str(c))
    return classes


def job_device_class(rec: JobRecord, metrics: dict | None) -> str | None:
    """The device class a finished job ran on: its metrics' device backend, else inferred from its device."""
    backend = ((metrics or {}).get("device") or {}).get("backend")
    if isinstance(backend, str) and budgets.DEVICE_CLASS_RE.fullmatch(backend):
        return backend
    return budgets.infer_device_class(rec.device or "")


def _read_metrics(rec: JobRecord) -> dict | None:
    if not rec.result_dir:
        return None
    path = Path(rec.result_dir) / "metrics.json"
    try:
        if path.stat().st_size > METRICS_MAX_BYTES:
            return None
        doc = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError):
        return None
    return doc if isinstance(doc, dict) else None


class CostModels:
    """The cost models of one store, per device class, refitted on read: a model is kept until a job has
    finished (the key: the number of succeeded jobs and the newest one) or a newer trade table came; then
    the next budget refits it from the newest MODEL_JOBS finished jobs. Each finished job is read (its
    metrics.json) and turned into a sample once; no thread runs in the background."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._samples: OrderedDict[str, tuple[str | None, cost_model.Sample | None]] = OrderedDict()
        self._models: dict[tuple[str, str | None], tuple[tuple, cost_model.CostModel]] = {}
        self._errors: dict[tuple[str, str | None], tuple[tuple, dict]] = {}
        self._jobs_key: tuple | None = None
        self._by_class: dict[str, list[cost_model.Sample]] = {}

    @staticmethod
    def jobs_key(store: Store) -> tuple:
        newest, _ = store.list_jobs(status=JobStatus.succeeded, limit=1)
        return (store.counts()[JobStatus.succeeded], newest[0].id if newest else None)

    def _sample(self, rec: JobRecord) -> tuple[str | None, cost_model.Sample | None]:
        hit = self._samples.get(rec.id)
        if hit is not None:
            self._samples.move_to_end(rec.id)
            return hit
        if rec.reused_from:                   # nothing was rendered
            out: tuple[str | None, cost_model.Sample | None] = (None, None)
        else:
            metrics = _read_metrics(rec)
            out = (job_device_class(rec, metrics),
                   cost_model.Sample.from_job(rec.document, metrics, rec.timings, rec.id))
        self._samples[rec.id] = out
        while len(self._samples) > MODEL_SAMPLES_KEPT:
            self._samples.popitem(last=False)
        return out

    def job_samples(self, store: Store) -> tuple[tuple, dict[str, list[cost_model.Sample]]]:
        """(key, device class -> samples of its finished jobs, oldest first)."""
        key = self.jobs_key(store)
        with self._lock:
            if key == self._jobs_key:
                return key, self._by_class
            recs: list[JobRecord] = []
            cursor = None
            while len(recs) < MODEL_JOBS:
                page, cursor = store.list_jobs(status=JobStatus.succeeded, limit=min(500, MODEL_JOBS - len(recs)),
                                               cursor=cursor)
                recs += page
                if cursor is None:
                    break
            by: dict[str, list[cost_model.Sample]] = {}
            for rec in reversed(recs):        # oldest first
                cls, sample = self._sample(rec)
                if cls and sample is not None:
                    by.setdefault(cls, []).append(sample)
            self._jobs_key, self._by_class = key, by
            return key, by

    def _trade(self, run: BenchRunRecord | None) -> list[cost_model.Sample]:
        if run is None:
            return []
        return budgets.trade_samples(budgets.trade_rows(run.results or {}, run.settings), run.meta)

    def model(self, store: Store, device_class: str, run: BenchRunRecord | None) -> cost_model.CostModel:
        """The device class's model, fitted on ``run`` (its latest trade table, or None) and its finished jobs."""
        key, by = self.job_samples(store)
        mkey = (key, run.id if run is not None else None)
        with self._lock:
            hit = self._models.get((device_class, mkey[1]))
            if hit is not None and hit[0] == mkey:
                return hit[1]
        m = cost_model.fit(self._trade(run) + by.get(device_class, []), device_class)
        with self._lock:
            self._models[(device_class, mkey[1])] = (mkey, m)
        return m

    def held_out(self, store: Store, device_class: str, run: BenchRunRecord | None,
                 last: int = MODEL_ERROR_JOBS) -> dict[str, Any]:
        """The model's error on each of the class's last ``last`` finished jobs, predicted (as at submission)
        by the model fitted without that job: n, median and p90 of |predicted / actual - 1|, the share
        within 30 %, and the jobs."""
        full = self.model(store, device_class, run)
        key, by = self.job_samples(store)
        ekey = (key, run.id if run is not None else None)
        with self._lock:
            hit = self._errors.get((device_class, ekey[1]))
            if hit is not None and hit[0] == ekey:
                return hit[1]
        trade = self._trade(run)
        pairs = cost_model.leave_one_out(trade + by.get(device_class, []), last, device_class, x0=full.theta)
        errs = [abs(p / s.actual_ms - 1.0) for s, p in pairs]
        out = {"jobs": len(errs),
               "median": cost_model.quantile(errs, 0.5) if errs else None,
               "p90": cost_model.quantile(errs, 0.9) if errs else None,
               "within_30pct": (sum(e <= 0.3 for e in errs) / len(errs)) if errs else None,
               "rows": [{"job": s.ident, "predicted_ms": p, "actual_ms": s.actual_ms} for s, p in pairs]}
        with self._lock:
            self._errors[(device_class, ekey[1])] = (ekey, out)
        return out


_COST_MODELS: weakref.WeakKeyDictionary[Store, CostModels] = weakref.WeakKeyDictionary()
_COST_MODELS_LOCK = threading.Lock()


def cost_models(store: Store) -> CostModels:
    """The cost models of ``store`` (one set per open store of this process)."""
    with _COST_MODELS_LOCK:
        models = _COST_MODELS.get(store)
        if models is None:
            models = _COST_MODELS[store] = CostModels()
        return models


def choose_budget(store: Store, document: dict, budget_ms: float, device_class: str | None,
                  ) -> tuple[dict, budgets.Choice, BenchRunRecord, str]:
    """(document with the chosen knobs, the choice, the trade run, the device class); Invalid (a 422) with the
    reason when there is no table or nothing fits. Each setting of the latest trade table is
    timed for this document by the device class's cost model; a table whose scene is unknown on a class
    with no finished jobs (nothing to fit a model on) is used as measured."""
    if device_class is None:
        classes = worker_device_classes(store)
        if len(classes) != 1:
            have = f"the workers have {', '.join(sorted(classes))}" if classes else "no worker has reported a device"
            raise Invalid(f"time_budget_ms: which device class? {have}; name one with device_class")
        device_class = classes.pop()
    run = store.latest_bench_run(device_class=device_class, trade=True)
    if run is None:
        raise Invalid(f"time_budget_ms: no trade table has been posted for device class {device_class!r} (run "
                      "`hairlook trade` on it and `hairlook bench post out/trade/trade.json`)")
    rows = budgets.trade_rows(run.results or {}, run.settings)
    try:
        model = cost_models(store).model(store, device_class, run)
        if model.jobs or model.trade_rows:
            choice = budgets.choose_for_job(rows, budget_ms, document, model)
        else:
            choice = budgets.choose(rows, budget_ms)
        doc = budgets.apply_choice(document, choice)
    except budgets.BudgetError as e:
        raise Invalid(f"time_budget_ms: {e} (trade run {run.id}, device class {device_class})") from None
    return doc, choice, run, device_class


def record_budget(store: Store, job_id: str, choice: budgets.Choice, run: BenchRunRecord, device_class: str):
    return store.set_job_budget(job_id, budget_ms=choice.budget_ms, device_class=device_class, trade_run=run.id,
                                chosen=choice.setting, settings=dict(choice.knobs),
                                predicted_ms=choice.predicted_ms, predicted_error=choice.predicted_error)


def budget_view(store: Store, job) -> dict[str, Any] | None:
    """The job's ``budget`` object: the choice, its predictions (predicted_ms: the cost model's time for
    this job) and, once the job has rendered, the real time measured the same way (hairpt total + denoise)
    and ``actual_over_predicted``."""
    b = store.get_job_budget(job.id)
    if b is None:
        return None
    actual = cost_model.actual_ms(job.timings) if job.timings else None
    return {"chosen": b.chosen, "settings": b.settings, "predicted_ms": b.predicted_ms,
            "predicted_error": b.predicted_error, "trade_run": b.trade_run, "budget_ms": b.budget_ms,
            "device_class": b.device_class, "actual_ms": actual,
            "actual_over_predicted": (actual / b.predicted_ms) if actual is not None and b.predicted_ms > 0
            else None}
