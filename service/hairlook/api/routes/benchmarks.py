"""/v1/benchmarks: the CI performance dashboard's data. Ingest BMF results with their provenance, list them,
export them (BMF JSON, CSV), judge a run against its baseline (hairlook.quality.regression), and the time budget
of a job submission (hairlook.quality.budget: the settings of the latest trade table of a device class, each
timed for the job at hand by the device class's cost model, hairlook.quality.cost_model, fitted on that table and
on the class's finished jobs; GET /v1/benchmarks/cost-model shows it)."""

from __future__ import annotations

import csv
import io
import json
import math
import re
import threading
import weakref
from collections import OrderedDict
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Annotated, Any

import anyio
from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import JSONResponse, Response

from hairlook.api.deps import get_store, require_writer
from hairlook.quality import budget as budgets
from hairlook.quality import cost_model
from hairlook.quality.knobs import KNOBS
from hairlook.quality.regression import BASELINE_RUNS, RULE, Point, judge
from hairlook.store import BenchRunRecord, InvalidCursor, JobRecord, JobStatus, Store
from hairlook.store.cursor import encode_cursor

router = APIRouter(prefix="/v1/benchmarks", tags=["benchmarks"])

MAX_BENCH_BYTES = 4_000_000        # one POST body
MAX_BENCHMARKS = 2000              # benchmarks of one run
MAX_MEASURES = 64                  # measures of one benchmark
MAX_NAME = 255                     # benchmark / measure / branch / device names
MAX_META_BYTES = 65536
EXPORT_MAX = 1000                  # runs of one export
_HISTORY_SCAN = 50                 # earlier runs read to find each measure's baseline
_NAME_RE = re.compile(r"[^\x00-\x1f\x7f]+")
_FIELDS = ("commit", "branch", "device", "device_class", "time", "results", "settings", "meta")
WORKERS_SEEN_S = 600.0             # workers whose device classes a time budget considers
MODEL_JOBS = 500                   # the newest finished jobs the cost models are fitted on
MODEL_ERROR_JOBS = 30              # the held-out error of a cost model: over its class's last this many jobs
MODEL_SAMPLES_KEPT = 5000          # finished jobs whose samples are kept between refits (by job id)
METRICS_MAX_BYTES = 8 << 20        # a metrics.json read for a sample


# ------------------------------------------------------------------------------------------------ validation
def _text(errors: list[str], name: str, v: Any, limit: int, required: bool = True) -> str | None:
    if v is None and not required:
        return None
    if not isinstance(v, str) or not v:
        errors.append(f"{name}: must be a non-empty string (got {v!r})")
    elif len(v) > limit:
        errors.append(f"{name}: at most {limit} characters (got {len(v)})")
    elif not _NAME_RE.fullmatch(v):
        errors.append(f"{name}: must not contain control characters (got {v!r})")
    else:
        return v
    return None


def _number(errors: list[str], name: str, v: Any, required: bool) -> float | None:
    if v is None and not required:
        return None
    if v is None:
        errors.append(f"{name}: missing (a finite number is required)")
    elif isinstance(v, bool) or not isinstance(v, int | float):
        errors.append(f"{name}: must be a number (got {type(v).__name__} {v!r:.80})")
    elif not _is_finite(v):
        errors.append(f"{name}: must be a finite number (got {v!r:.80})")
    else:
        return float(v)
    return None


def _is_finite(v: int | float) -> bool:
    try:
        return math.isfinite(float(v))
    except OverflowError:   # an integer beyond a double
        return False


def validate_results(errors: list[str], bmf: Any) -> dict:
    """The BMF of a post, every bad field named in ``errors``."""
    out: dict[str, dict] = {}
    if not isinstance(bmf, dict) or not bmf:
        errors.append(f"results: must be a non-empty BMF object {{benchmark: {{measure: {{value, lower_value, "
                      f"upper_value}}}}}} (got {type(bmf).__name__})")
        return out
    if len(bmf) > MAX_BENCHMARKS:
        errors.append(f"results: at most {MAX_BENCHMARKS} benchmarks (got {len(bmf)})")
        return out
    for bench, measures in bmf.items():
        where = f"results.{bench}"
        if _text(errors, f"results: benchmark name {bench[:80]!r}", bench, MAX_NAME) is None:
            continue
        if not isinstance(measures, dict) or not measures:
            errors.append(f"{where}: must be a non-empty object of measures (got {measures!r:.80})")
            continue
        if len(measures) > MAX_MEASURES:
            errors.append(f"{where}: at most {MAX_MEASURES} measures (got {len(measures)})")
            continue
        for measure, m in measures.items():
            mw = f"{where}.{measure}"
            if _text(errors, f"{where}: measure name {measure[:80]!r}", measure, MAX_NAME) is None:
                continue
            if not isinstance(m, dict):
                errors.append(f"{mw}: must be an object {{value, lower_value, upper_value}} (got {m!r:.80})")
                continue
            extra = sorted(set(m) - {"value", "lower_value", "upper_value"})
            if extra:
                errors.append(f"{mw}: unknown field(s) {', '.join(extra)} (allowed: value, lower_value, "
                              f"upper_value)")
            value = _number(errors, f"{mw}.value", m.get("value"), True)
            lo = _number(errors, f"{mw}.lower_value", m.get("lower_value"), False)
            hi = _number(errors, f"{mw}.upper_value", m.get("upper_value"), False)
            if value is None:
                continue
            if lo is not None and lo > value:
                errors.append(f"{mw}.lower_value: {lo!r} is above the value {value!r}")
            if hi is not None and hi < value:
                errors.append(f"{mw}.upper_value: {hi!r} is below the value {value!r}")
            out.setdefault(bench, {})[measure] = {k: x for k, x in
                                                  (("value", value), ("lower_value", lo), ("upper_value", hi))
                                                  if x is not None}
    return out


def validate_post(doc: Any) -> tuple[dict, list[str]]:
    """The fields of a POST /v1/benchmarks body and the errors (each names its field)."""
    errors: list[str] = []
    if not isinstance(doc, dict):
        return {}, [f"body: must be a JSON object with {', '.join(_FIELDS)} (got {type(doc).__name__})"]
    unknown = sorted(set(doc) - set(_FIELDS))
    if unknown:
        errors.append(f"body: unknown field(s) {', '.join(map(str, unknown))} (allowed: {', '.join(_FIELDS)})")
    out: dict[str, Any] = {
        "commit": _text(errors, "commit", doc.get("commit"), 64),
        "branch": _text(errors, "branch", doc.get("branch"), MAX_NAME),
        "device": _text(errors, "device", doc.get("device"), MAX_NAME),
        "results": validate_results(errors, doc.get("results")),
    }
    cls = doc.get("device_class")
    if cls is not None:
        if not isinstance(cls, str) or not budgets.DEVICE_CLASS_RE.fullmatch(cls):
            errors.append(f"device_class: must be a lower-case backend name like lavapipe or nvidia "
                          f"([a-z0-9_.-], at most 64 characters; got {cls!r})")
            cls = None
    elif out["device"] is not None:
        cls = budgets.infer_device_class(out["device"])
        if cls is None:
            errors.append(f"device_class: missing, and the device name {out['device']!r} does not say which "
                          f"backend it is: name it (hairpt devices --json 'backend': lavapipe, nvidia, ...)")
    out["device_class"] = cls
    t = doc.get("time")
    out["time"] = None
    if t is not None:
        try:
            if not isinstance(t, str):
                raise ValueError
            when = datetime.fromisoformat(t)
            if when.tzinfo is None:
                errors.append(f"time: needs a time zone (e.g. {t}Z or +00:00; got {t!r})")
            else:
                out["time"] = when.astimezone(UTC)
        except (ValueError, OverflowError):
            errors.append(f"time: must be an ISO 8601 date and time with a zone (got {t!r:.80})")
    settings = doc.get("settings")
    out["settings"] = None
    if settings is not None:
        if not isinstance(settings, dict):
            errors.append(f"settings: must be an object {{benchmark: {{knob: value}}}} (got {type(settings).__name__})")
        else:
            clean: dict[str, dict] = {}
            results = doc.get("results")
            named = results if isinstance(results, dict) else {}   # (a results of another type is reported above)
            for bench, knobs in settings.items():
                if bench not in named:
                    errors.append(f"settings.{bench[:80]}: names no benchmark of results")
                elif not isinstance(knobs, dict):
                    errors.append(f"settings.{bench}: must be an object of knobs (got {knobs!r:.80})")
                else:
                    bad = sorted(set(knobs) - set(KNOBS))
                    if bad:
                        errors.append(f"settings.{bench}: unknown knob(s) {', '.join(map(str, bad))} "
                                      f"(knobs: {', '.join(KNOBS)})")
                    for k, v in knobs.items():
                        if not (v is None or isinstance(v, bool | str) or
                                (isinstance(v, int | float) and _is_finite(v))):
                            errors.append(f"settings.{bench}.{k}: must be null, a boolean, a string or a finite "
                                          f"number (got {v!r:.80})")
                    clean[bench] = knobs
            out["settings"] = clean
    meta = doc.get("meta")
    out["meta"] = None
    if meta is not None:
        if not isinstance(meta, dict):
            errors.append(f"meta: must be an object (got {type(meta).__name__})")
        else:
            try:
                size = len(json.dumps(meta, allow_nan=False))
            except (ValueError, OverflowError):
                errors.append("meta: numbers must be finite")
            except RecursionError:
                errors.append("meta: nested too deeply")
            else:
                if size > MAX_META_BYTES:
                    errors.append(f"meta: at most {MAX_META_BYTES} bytes of JSON (got {size})")
                else:
                    out["meta"] = meta
    return out, errors


async def _read_body(request: Request, limit: int) -> bytes:
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            n = int(declared)
        except ValueError:
            raise HTTPException(400, f"Content-Length {declared!r} is not a number") from None
        if n > limit:
            raise HTTPException(413, f"body: {n} bytes; at most {limit} are accepted (MAX_BENCH_BYTES)")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise HTTPException(413, f"body: over {limit} bytes; at most {limit} are accepted (MAX_BENCH_BYTES)")
        chunks.append(chunk)
    return b"".join(chunks)


def _parse(body: bytes) -> Any:
    if not body.strip():
        raise HTTPException(400, "body: empty; send a JSON object with commit, branch, device and results")
    try:
        # NaN / Infinity are read so that validation can name the field that holds them
        return json.loads(body.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise HTTPException(400, f"body: not UTF-8: {e}") from None
    except json.JSONDecodeError as e:
        raise HTTPException(400, f"body: malformed JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    except RecursionError:
        raise HTTPException(400, "body: malformed JSON: nested too deeply") from None


# ------------------------------------------------------------------------------------------------ views
def run_view(rec: BenchRunRecord) -> dict[str, Any]:
    out = rec.to_json()
    if rec.results is None:
        out.pop("results")
    return out


def regressions(store: Store, run: BenchRunRecord) -> list[dict[str, Any]]:
    """Every measure of ``run`` judged against its baseline: the previous runs of the same device and branch
    that have the measure (hairlook.quality.regression.RULE)."""
    earlier, _ = store.list_bench_runs(device=run.device, branch=run.branch, limit=_HISTORY_SCAN,
                                       cursor=encode_cursor(run.time, run.id), results=True)
    earlier.reverse()   # oldest first
    out = []
    for bench, measures in (run.results or {}).items():
        for measure, m in measures.items():
            hist = [Point(**r.results[bench][measure]) for r in earlier
                    if r.results and measure in r.results.get(bench, {})][-BASELINE_RUNS:]
            v = judge(Point(**m), hist)
            out.append({"benchmark": bench, "measure": measure, **v.to_json()})
    return out


# ------------------------------------------------------------------------------------------------ routes
_POST_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/json": {"schema": {
            "type": "object", "required": ["commit", "branch", "device", "results"],
            "additionalProperties": False,
            "properties": {
                "commit": {"type": "string", "maxLength": 64}, "branch": {"type": "string", "maxLength": MAX_NAME},
                "device": {"type": "string", "maxLength": MAX_NAME},
                "device_class": {"type": "string", "description": "hairpt's backend (lavapipe, nvidia, ...); "
                                                                  "inferred from device when left out"},
                "time": {"type": "string", "format": "date-time", "description": "when it ran (default: now)"},
                "results": {"type": "object", "description": "BMF: {benchmark: {measure: {value, lower_value, "
                                                             "upper_value}}}, finite numbers",
                            "additionalProperties": {"type": "object", "additionalProperties": {
                                "type": "object", "required": ["value"],
                                "properties": {"value": {"type": "number"}, "lower_value": {"type": "number"},
                                               "upper_value": {"type": "number"}}}}},
                "settings": {"type": "object", "description": "trade rows: benchmark -> the knobs it names"},
                "meta": {"type": "object"},
            }}}},
    },
}


@router.post("", status_code=201, dependencies=[Depends(require_writer)], openapi_extra=_POST_BODY,
             responses={400: {"description": "malformed JSON"}, 401: {"description": "no or a bad token"},
                        413: {"description": "body over MAX_BENCH_BYTES"},
                        415: {"description": "not application/json"},
                        422: {"description": "invalid result (one line per field)"}})
async def post_benchmarks(request: Request) -> JSONResponse:
    ctype = request.headers.get("content-type", "")
    media = ctype.split(";")[0].strip().lower()
    if media != "application/json" and not media.endswith("+json"):
        raise HTTPException(415, f"send the result as application/json, not {ctype or 'no content type'!r}")
    doc = _parse(await _read_body(request, MAX_BENCH_BYTES))
    fields, errors = validate_post(doc)
    if errors:
        return JSONResponse({"detail": f"invalid benchmark result: {len(errors)} error(s)", "errors": errors},
                            status_code=422)
    store = get_store(request)
    try:
        rec = await anyio.to_thread.run_sync(lambda: store.add_bench_run(
            fields["results"], commit=fields["commit"], branch=fields["branch"], device=fields["device"],
            device_class=fields["device_class"], time=fields["time"], settings=fields["settings"],
            meta=fields["meta"]))
    except (ValueError, TypeError) as e:
        raise HTTPException(422, str(e)) from None
    return JSONResponse(run_view(rec), status_code=201, headers={"Location": f"/v1/benchmarks/{rec.id}"})


Text = Annotated[str | None, Query(max_length=MAX_NAME)]


async def _runs(request: Request, **kw) -> tuple[list[BenchRunRecord], str | None]:
    store = get_store(request)
    try:
        return await anyio.to_thread.run_sync(lambda: store.list_bench_runs(**kw))
    except InvalidCursor as e:
        raise HTTPException(400, str(e)) from None
    except ValueError as e:
        raise HTTPException(422, str(e)) from None


@router.get("")
async def list_benchmarks(request: Request, device: Text = None, branch: Text = None, device_class: Text = None,
                          cursor: Annotated[str | None, Query(max_length=512)] = None,
                          limit: Annotated[int, Query(ge=1, le=500)] = 50,
                          results: Annotated[bool, Query(description="include each run's BMF")] = False,
                          ) -> dict[str, Any]:
    """Runs, newest first (by the time they were measured)."""
    runs, nxt = await _runs(request, device=device, branch=branch, device_class=device_class, cursor=cursor,
                            limit=limit, results=results)
    return {"runs": [run_view(r) for r in runs], "next_cursor": nxt}


@router.get("/export.json")
async def export_json(request: Request, device: Text = None, branch: Text = None, device_class: Text = None,
                      limit: Annotated[int, Query(ge=1, le=EXPORT_MAX)] = EXPORT_MAX) -> JSONResponse:
    """The newest runs with their BMF results: {"runs": [{id, time, commit, branch, device, device_class,
    results}]}, newest first."""
    runs, _ = await _runs(request, device=device, branch=branch, device_class=device_class, limit=limit,
                          results=True)
    keep = ("id", "time", "commit", "branch", "device", "device_class", "settings", "results")
    return JSONResponse({"runs": [{k: v for k, v in run_view(r).items() if k in keep} for r in runs]},
                        headers={"Content-Disposition": 'attachment; filename="benchmarks.json"'})


CSV_COLUMNS = ("run_id", "time", "commit", "branch", "device", "device_class", "benchmark", "measure", "value",
               "lower_value", "upper_value")


@router.get("/export.csv", response_class=Response,
            responses={200: {"content": {"text/csv": {}}, "description": "one row per run and measure"}})
async def export_csv(request: Request, device: Text = None, branch: Text = None, device_class: Text = None,
                     limit: Annotated[int, Query(ge=1, le=EXPORT_MAX)] = EXPORT_MAX) -> Response:
    runs, _ = await _runs(request, device=device, branch=branch, device_class=device_class, limit=limit,
                          results=True)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in runs:
        for bench, measures in (r.results or {}).items():
            for measure, m in measures.items():
                w.writerow([r.id, r.time.isoformat(), r.commit, r.branch, r.device, r.device_class, bench,
                            measure, repr(m["value"]), repr(m["lower_value"]) if "lower_value" in m else "",
                            repr(m["upper_value"]) if "upper_value" in m else ""])
    return Response(buf.getvalue(), media_type="text/csv; charset=utf-8",
                    headers={"Content-Disposition": 'attachment; filename="benchmarks.csv"'})


@router.get("/trade", responses={404: {"description": "no trade table for that device class"}})
async def latest_trade(request: Request,
                       device_class: Annotated[str, Query(max_length=64, description="hairpt backend")]
                       ) -> dict[str, Any]:
    """The latest trade table of a device class: its rows with Pareto flags (what time budgets choose from)."""
    store = get_store(request)
    run = await anyio.to_thread.run_sync(lambda: store.latest_bench_run(device_class=device_class, trade=True))
    if run is None:
        raise HTTPException(404, f"no trade table has been posted for device class {device_class!r}")
    rows = budgets.trade_rows(run.results or {}, run.settings)
    return {"run": {k: v for k, v in run_view(run).items() if k not in ("results", "settings")},
            "rows": [{"setting": r.setting, "time_ms": r.time_ms, "rel_mse": r.error, "pareto": r.pareto,
                      "knobs": r.knobs} for r in rows]}


@router.get("/cost-model")
async def get_cost_model(request: Request,
                         device_class: Annotated[str, Query(max_length=64, description="hairpt backend")],
                         errors: Annotated[bool, Query(description="also the held-out error over the class's "
                                                       f"last {MODEL_ERROR_JOBS} finished jobs")] = False,
                         ) -> dict[str, Any]:
    """The render-time model of a device class that time budgets use: its form, coefficients and what it was
    fitted on (the latest trade table and the class's finished jobs); it is refitted when a job has finished."""
    store = get_store(request)

    def read():
        run = store.latest_bench_run(device_class=device_class, trade=True)
        models = cost_models(store)
        out = models.model(store, device_class, run).to_json()
        out["trade_run"] = run.id if run is not None else None
        if errors:
            out["held_out"] = models.held_out(store, device_class, run)
        return out

    return await anyio.to_thread.run_sync(read)


@router.get("/{run_id}", responses={404: {"description": "no such run"}})
async def get_benchmark(request: Request, run_id: str) -> dict[str, Any]:
    """One run with its results and each measure judged against its baseline (``rule``)."""
    store = get_store(request)

    def read():
        run = store.get_bench_run(run_id)
        return run, regressions(store, run)

    run, verdicts = await anyio.to_thread.run_sync(read)
    return {**run_view(run), "rule": RULE, "regressions": [v for v in verdicts if v["status"] == "regression"],
            "verdicts": verdicts}


# ------------------------------------------------------------------------------------------------ budgets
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
    """(document with the chosen knobs, the choice, the trade run, the device class); HTTPException(422)
    with the reason when there is no table or nothing fits. Each setting of the latest trade table is
    timed for this document by the device class's cost model; a table whose scene is unknown on a class
    with no finished jobs (nothing to fit a model on) is used as measured."""
    if device_class is None:
        classes = worker_device_classes(store)
        if len(classes) != 1:
            have = f"the workers have {', '.join(sorted(classes))}" if classes else "no worker has reported a device"
            raise HTTPException(422, f"time_budget_ms: which device class? {have}; name one with device_class")
        device_class = classes.pop()
    run = store.latest_bench_run(device_class=device_class, trade=True)
    if run is None:
        raise HTTPException(422, f"time_budget_ms: no trade table has been posted for device class "
                                 f"{device_class!r} (run `hairlook trade` on it and `hairlook bench post "
                                 f"out/trade/trade.json`)")
    rows = budgets.trade_rows(run.results or {}, run.settings)
    try:
        model = cost_models(store).model(store, device_class, run)
        if model.jobs or model.trade_rows:
            choice = budgets.choose_for_job(rows, budget_ms, document, model)
        else:
            choice = budgets.choose(rows, budget_ms)
        doc = budgets.apply_choice(document, choice)
    except budgets.BudgetError as e:
        raise HTTPException(422, f"time_budget_ms: {e} (trade run {run.id}, device class {device_class})") from None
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
