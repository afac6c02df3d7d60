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
from datetime import UTC, datetime
from typing import Annotated, Any

import anyio
from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import JSONResponse, Response

from hairlook.api.budgets import MODEL_ERROR_JOBS, cost_models
from hairlook.api.deps import Invalid, StrictJSONRoute, get_store, read_json, require_writer
from hairlook.contract import (
    BenchExport,
    BenchRun,
    BenchRunDetail,
    BenchRunList,
    CostModel,
    TradeTable,
    answer,
)
from hairlook.quality import budget as budgets
from hairlook.quality.knobs import KNOBS
from hairlook.quality.regression import BASELINE_RUNS, RULE, Point, judge
from hairlook.store import BenchRunRecord, Store
from hairlook.store.cursor import encode_cursor

router = APIRouter(prefix="/v1/benchmarks", tags=["benchmarks"], route_class=StrictJSONRoute)

MAX_BENCH_BYTES = 4_000_000        # one POST body
MAX_BENCHMARKS = 2000              # benchmarks of one run
MAX_MEASURES = 64                  # measures of one benchmark
MAX_NAME = 255                     # benchmark / measure / branch / device names
MAX_META_BYTES = 65536
EXPORT_MAX = 1000                  # runs of one export
_HISTORY_SCAN = 50                 # earlier runs read to find each measure's baseline
_NAME_RE = re.compile(r"[^\x00-\x1f\x7f]+")
_FIELDS = ("commit", "branch", "device", "device_class", "time", "results", "settings", "meta")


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
             response_model=BenchRun, response_model_exclude_unset=True,
             responses={400: {"description": "malformed JSON"}, 401: {"description": "no or a bad token"},
                        413: {"description": "body over MAX_BENCH_BYTES"},
                        415: {"description": "not application/json"},
                        422: {"description": "invalid result (one line per field)"}})
async def post_benchmarks(request: Request) -> JSONResponse:
    doc = await read_json(request, limit=MAX_BENCH_BYTES, what="the benchmark result")
    fields, errors = validate_post(doc)
    if errors:
        raise Invalid(f"invalid benchmark result: {len(errors)} error(s)", errors)
    store = get_store(request)
    rec = await anyio.to_thread.run_sync(lambda: store.add_bench_run(
        fields["results"], commit=fields["commit"], branch=fields["branch"], device=fields["device"],
        device_class=fields["device_class"], time=fields["time"], settings=fields["settings"],
        meta=fields["meta"]))
    return JSONResponse(answer(BenchRun, run_view(rec)), status_code=201,
                        headers={"Location": f"/v1/benchmarks/{rec.id}"})


Text = Annotated[str | None, Query(max_length=MAX_NAME)]


async def _runs(request: Request, **kw) -> tuple[list[BenchRunRecord], str | None]:
    store = get_store(request)
    return await anyio.to_thread.run_sync(lambda: store.list_bench_runs(**kw))


@router.get("", response_model=BenchRunList, response_model_exclude_unset=True)
async def list_benchmarks(request: Request, device: Text = None, branch: Text = None, device_class: Text = None,
                          cursor: Annotated[str | None, Query(max_length=512)] = None,
                          limit: Annotated[int, Query(ge=1, le=500)] = 50,
                          results: Annotated[bool, Query(description="include each run's BMF")] = False,
                          ) -> dict[str, Any]:
    """Runs, newest first (by the time they were measured)."""
    runs, nxt = await _runs(request, device=device, branch=branch, device_class=device_class, cursor=cursor,
                            limit=limit, results=results)
    return {"runs": [run_view(r) for r in runs], "next_cursor": nxt}


@router.get("/export.json", response_model=BenchExport, response_model_exclude_unset=True)
async def export_json(request: Request, device: Text = None, branch: Text = None, device_class: Text = None,
                      limit: Annotated[int, Query(ge=1, le=EXPORT_MAX)] = EXPORT_MAX) -> JSONResponse:
    """The newest runs with their BMF results: {"runs": [{id, time, commit, branch, device, device_class,
    results}]}, newest first."""
    runs, _ = await _runs(request, device=device, branch=branch, device_class=device_class, limit=limit,
                          results=True)
    keep = ("id", "time", "commit", "branch", "device", "device_class", "settings", "results")
    return JSONResponse(answer(BenchExport, {"runs": [{k: v for k, v in run_view(r).items() if k in keep}
                                                      for r in runs]}),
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


@router.get("/trade", response_model=TradeTable, response_model_exclude_unset=True,
            responses={404: {"description": "no trade table for that device class"}})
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


@router.get("/cost-model", response_model=CostModel, response_model_exclude_unset=True)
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


@router.get("/{run_id}", response_model=BenchRunDetail, response_model_exclude_unset=True,
            responses={404: {"description": "no such run"}})
async def get_benchmark(request: Request, run_id: str) -> dict[str, Any]:
    """One run with its results and each measure judged against its baseline (``rule``)."""
    store = get_store(request)

    def read():
        run = store.get_bench_run(run_id)
        return run, regressions(store, run)

    run, verdicts = await anyio.to_thread.run_sync(read)
    return {**run_view(run), "rule": RULE, "regressions": [v for v in verdicts if v["status"] == "regression"],
            "verdicts": verdicts}
