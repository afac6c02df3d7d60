"""The HTTP contract of the render service: the pydantic models of every JSON answer of the API, shared by the
service (hairlook.api: each route's ``response_model``, so api/openapi.json describes every body), the client
(hairlook.client.http) and the distributed worker (hairlook.worker.remote), which parse the answers with them.

The models describe the bodies exactly as the routes build them: the same keys in the same order, times as the
ISO-8601 strings ``datetime.isoformat()`` writes (``+00:00``; typed ``str`` with ``format: date-time``), numbers
as they were computed (an integer stays an integer). A key that only some answers have (a job's ``document`` and
``budget``, a run's ``results``) has no default in the body: it is absent there, never null (the routes serialise
with ``exclude_unset``). Every model forbids unknown keys, so a view that drifts from its model fails the
service's tests at once; a client parses with ``parse`` (unknown keys ignored: a newer service may add some).

The job statuses are the store's ``JobStatus`` (hairlook.store.status, the transition table's states), re-exported
here; nothing else restates them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, RootModel, WithJsonSchema

from hairlook.store import BATCH_KINDS, FINAL_STATES, JobStatus

__all__ = [
    "FINAL_STATES", "AovName", "Asset", "AssetList", "AttemptOutcome", "Batch", "BatchCreated", "BatchJob",
    "BatchList", "BatchListItem", "BenchExport", "BenchRun", "BenchRunDetail", "BenchRunList", "Budget",
    "ClaimAnswer", "ClaimAsset", "ClaimedJob", "Comparison", "CostModel", "ErrorBody", "ExportedRun", "Health",
    "HealthUnavailable", "HeldOut", "HeldOutRow", "Job", "JobAovs", "JobDetail", "JobEvent", "JobList",
    "JobSchemaDocument", "JobStatus", "LeaseAnswer", "Measure", "PreviewEvent", "PreviewTaken", "ReuseAnswer",
    "TradeRow", "TradeRun", "TradeTable", "TurntableSpec", "Verdict", "WedgeAxis", "Worker", "WorkerKnown",
    "WorkerList", "WorkerRegistered", "answer", "job_statuses", "parse",
]

M = TypeVar("M", bound=BaseModel)

# ---------------------------------------------------------------------------------------------------- field types
Time = Annotated[str, WithJsonSchema({"type": "string", "format": "date-time"})]
"""An instant as ``datetime.isoformat()`` writes it (UTC, ``+00:00``)."""

Number = Annotated[int | float, WithJsonSchema({"type": "number"})]
"""A JSON number, kept as it was computed (an int is not turned into a float)."""

BatchKind = Literal[BATCH_KINDS]  # type: ignore[valid-type]   # the store's batch kinds: wedge, turntable

AovName = Literal["beauty", "denoised", "albedo", "specular_albedo", "normal", "depth", "roughness", "ids",
                  "model_ids", "alpha"]
"""The views of a render's EXR that the previews serve (hairlook.api.web.previews.VIEWS has one entry each)."""


def _no_default(schema: dict[str, Any]) -> None:
    schema.pop("default", None)


def absent(description: str) -> Any:
    """A key that only some answers have: absent where it does not apply (never null), so not required."""
    return Field(None, description=description, json_schema_extra=_no_default)


class _Answer(BaseModel):
    """A JSON answer of the service: exactly these keys (a view with another key is an error, not dropped)."""

    model_config = ConfigDict(extra="forbid")


# ---------------------------------------------------------------------------------------------------- errors
class ErrorBody(_Answer):
    """Every 4xx answer of the service."""

    model_config = ConfigDict(title="Error")

    detail: str = Field(description="one line: what was refused and why")
    errors: list[str] = absent("invalid requests and jobs: one line per field (path, value, what is allowed)")
    job_id: str = absent("an Idempotency-Key conflict (409): the job first submitted with the key")


# ---------------------------------------------------------------------------------------------------- jobs
class Budget(_Answer):
    """What a time budget chose for a job (POST /v1/jobs?time_budget_ms=): the trade table's setting, its
    predictions for this job and, once it has rendered, the time it took, measured the same way."""

    chosen: str = Field(description="the trade table's setting (e.g. 'spp=4', 'preview')")
    settings: dict[str, Any] = Field(description="the knobs that setting names, as written into the job")
    predicted_ms: Number = Field(description="the device class's cost model's time for this job (ms)")
    predicted_error: Number = Field(description="the setting's rel-MSE on the trade scene")
    trade_run: str = Field(description="the benchmark run of the trade table")
    budget_ms: Number = Field(description="the budget asked for (ms)")
    device_class: str = Field(description="the trade table's device class (hairpt backend)")
    actual_ms: Number | None = Field(description="hairpt's total plus the denoiser once the job has rendered "
                                                 "(ms); null before")
    actual_over_predicted: Number | None = Field(description="actual_ms / predicted_ms; null before the job has "
                                                             "rendered")


class _JobFields(_Answer):
    """A job as the API shows it: its record without server paths, the idempotency key or the lease owner."""

    id: str = Field(description="the job's id (hex)")
    status: JobStatus = Field(description="where the job is: queued, running, or a final status")
    priority: int = Field(description="higher runs first")
    tags: list[str] = Field(description="the job's tags (a batch's jobs carry its kind and index)")
    batch_id: str | None = Field(description="the batch the job belongs to")
    requires: str | None = Field(description="a capability its worker must offer")
    time_limit_s: Number | None = Field(description="seconds one attempt may render")
    attempts: int = Field(description="claims so far (a lost or transiently failed attempt counts)")
    max_attempts: int = Field(description="attempts before the job fails")
    lease_expires_at: Time | None = Field(description="while running: when the worker's lease ends unless it "
                                                      "heartbeats")
    heartbeat_at: Time | None = Field(description="the running attempt's last heartbeat")
    worker: str | None = Field(description="the worker of the latest attempt")
    device: str | None = Field(description="the device (UUID) of the latest attempt")
    progress: Number = Field(description="0..1 of the running attempt")
    error: str | None = Field(description="why the job failed or was canceled (one line)")
    error_kind: str | None = Field(description="the error's kind (e.g. 'time_limit', 'invalid_job')")
    created_at: Time = Field(description="when it was submitted")
    started_at: Time | None = Field(description="when the latest attempt started")
    finished_at: Time | None = Field(description="when it reached its final status")
    timings: Any = Field(description="the renderer's timings of the result (seconds, timings_ms, memory_bytes); "
                                     "null before")
    cancel_requested: bool = Field(description="a client asked to cancel the running job; the worker stops it")
    reuse_key: str | None = Field(description="what the result was made of (a later identical job reuses it)")
    reused_from: str | None = Field(description="the job whose result answered this one (nothing was rendered)")
    outputs: dict[str, str] = Field(description="once succeeded: output name -> its URL path (render.exr, "
                                                "metrics.json, render.png, ...); empty before")


class Job(_JobFields):
    """A job (the answer to a submission, a cancel, a retry, and each job of a listing)."""

    budget: Budget = absent("a submission with time_budget_ms: what the budget chose")


class JobDetail(_JobFields):
    """GET /v1/jobs/{id}: the job with its document and its time budget."""

    document: Any = Field(description="the job document as submitted (asset: sources rewritten to the "
                                      "service's files)")
    budget: Budget | None = Field(description="what a time budget chose (null: none was asked for)")


class JobList(_Answer):
    """One page of jobs, newest first."""

    jobs: list[Job] = Field(description="the page's jobs")
    next_cursor: str | None = Field(description="pass it back as ?cursor= for the next page; null: the last page")


class JobEvent(_Answer):
    """The data of a job's ``status`` and ``progress`` server-sent events (GET /v1/jobs/{id}/events)."""

    id: str = Field(description="the job's id")
    status: JobStatus = Field(description="the job's status")
    progress: Number = Field(description="0..1 of the running attempt")
    attempts: int = Field(description="claims so far")
    error: str | None = Field(description="why the job failed or was canceled")
    error_kind: str | None = Field(description="the error's kind")


class PreviewEvent(_Answer):
    """The data of a job's ``preview`` server-sent event: a progressive preview of the running attempt."""

    id: str = Field(description="the job's id")
    url: str = Field(description="the preview's URL path (progress.png?attempt=A&spp=N, one per preview)")
    spp: int = Field(description="samples per pixel so far")
    spp_total: int = Field(description="samples per pixel of the render")
    batch: int = Field(description="the renderer's batch")
    attempt: int = Field(description="the attempt")
    width: int = Field(description="pixels")
    height: int = Field(description="pixels")
    published_at: Number | None = Field(description="when the worker published it (seconds since the epoch)")


# ---------------------------------------------------------------------------------------------------- batches
class BatchCreated(_Answer):
    """The answer to POST /v1/batches: the batch and its queued jobs."""

    id: str = Field(description="the batch's id")
    kind: BatchKind = Field(description="wedge or turntable")
    job_ids: list[str] = Field(description="its jobs, one per combination or frame, in order")
    count: int = Field(description="the number of jobs")
    url: str = Field(description="the batch's URL path")


class WedgeAxis(_Answer):
    """One axis of a wedge: a dotted path into the job and its values."""

    path: str = Field(description="dotted path into the job, e.g. render.spp or material.melanin")
    values: list[Any] = Field(description="the values it takes")


class TurntableSpec(_Answer):
    """A turntable as the service read it (hairlook.batches.turntable.TurntableSpec, every field given)."""

    frames: int = Field(description="the number of frames")
    orbit: str = Field(description="what turns: the camera, a light, the environment or the rig")
    degrees: Number = Field(description="the angle of the whole turn")
    axis: str = Field(description="the axis it turns about")
    light: int | None = Field(description="the light that orbits (orbit 'light')")
    fps: int = Field(description="frames per second of the animation")


class BatchJob(_Answer):
    """One combination (wedge) or frame (turntable) of a batch and its job."""

    index: int = Field(description="the combination's or frame's index")
    label: str | None = Field(description="its settings as a label (e.g. 'spp=4', 'frame 001 180 deg')")
    settings: dict[str, Any] | None = Field(description="the values it sets, by path")
    job_id: str | None = Field(description="its job")
    status: JobStatus | None = Field(description="its job's status")
    error: str | None = Field(description="its job's error")
    url: str | None = Field(description="its job's URL path")
    angle: Number = absent("turntables: the frame's angle (degrees)")


class Batch(_Answer):
    """GET /v1/batches/{id}: a batch, its jobs' statuses and, once every job has ended, its sheets."""

    id: str = Field(description="the batch's id")
    kind: BatchKind = Field(description="wedge or turntable")
    created_at: Time = Field(description="when it was submitted")
    wedge: list[WedgeAxis] | None = Field(description="a wedge's axes (null for a turntable)")
    turntable: TurntableSpec | None = Field(description="a turntable's spec (null for a wedge)")
    count: int = Field(description="the number of combinations or frames")
    counts: dict[JobStatus, int] = Field(description="its jobs by status (every status, 0 included)")
    done: bool = Field(description="every job of the batch has ended")
    jobs: list[BatchJob] = Field(description="the combinations or frames, in order")
    contact_sheet: str | None = Field(description="the contact sheet's URL path once every job has ended")
    animation: str | None = Field(description="a turntable's animated GIF once every job has ended")
    animation_webp: str | None = Field(description="a turntable's animated WebP, where the service can write it")


class BatchListItem(_Answer):
    """A batch in a listing."""

    id: str = Field(description="the batch's id")
    kind: BatchKind = Field(description="wedge or turntable")
    created_at: Time = Field(description="when it was submitted")
    url: str = Field(description="the batch's URL path")


class BatchList(_Answer):
    """One page of batches, newest first."""

    batches: list[BatchListItem] = Field(description="the page's batches")
    next_cursor: str | None = Field(description="pass it back as ?cursor= for the next page; null: the last page")


# ---------------------------------------------------------------------------------------------------- assets
class Asset(_Answer):
    """An uploaded groom or mesh file (its id is the SHA-256 of its bytes)."""

    id: str = Field(description="SHA-256 hex of the content")
    filename: str = Field(description="the name it was uploaded with")
    kind: str = Field(description="its format: hair, obj or usd")
    size: int = Field(description="bytes")
    created_at: Time = Field(description="when it was first uploaded")
    source: str = Field(description="how a job names it as a groom or mesh source (asset:ID)")
    url: str = Field(description="the asset's URL path")


class AssetList(_Answer):
    """One page of assets, newest first."""

    assets: list[Asset] = Field(description="the page's assets")
    next_cursor: str | None = Field(description="pass it back as ?cursor= for the next page; null: the last page")


# ---------------------------------------------------------------------------------------------------- workers
class Worker(_Answer):
    """A worker the service has seen (embedded or distributed)."""

    id: str = Field(description="the worker's id")
    name: str = Field(description="a readable name (host, device)")
    devices: list[Any] = Field(description="its devices as hairpt describes them (hairpt devices --json)")
    queues: list[str] = Field(description="the capabilities it offers")
    heartbeat_at: Time = Field(description="its last heartbeat")
    current_job: str | None = Field(description="the job it renders")
    embedded: bool = Field(description="a worker of this service process")


class WorkerList(_Answer):
    """GET /v1/workers."""

    workers: list[Worker] = Field(description="every worker the store knows")


class WorkerRegistered(_Answer):
    """The answer to a distributed worker's registration."""

    id: str = Field(description="the worker's id")
    heartbeat_s: Number = Field(description="how often it should heartbeat (seconds)")


class WorkerKnown(_Answer):
    """The answer to a worker heartbeat."""

    known: bool = Field(description="false: the service does not know this worker (register again)")


class ClaimedJob(_Answer):
    """The job of a claim: what the worker renders."""

    id: str = Field(description="the job's id")
    document: Any = Field(description="the job document (uploads named asset:ID, fetched by the worker)")
    attempts: int = Field(description="this attempt's number")
    max_attempts: int = Field(description="attempts before the job fails")
    time_limit_s: Number | None = Field(description="seconds this attempt may render")


class ClaimAsset(_Answer):
    """An uploaded asset the claimed job uses."""

    id: str = Field(description="the asset's id (SHA-256 of its bytes)")
    file: str = Field(description="its file name (ID.ext)")
    url: str = Field(description="where to download it")


class ClaimAnswer(_Answer):
    """The answer to a claim: the job, leased to the worker."""

    job: ClaimedJob = Field(description="the job")
    lease_s: Number = Field(description="the lease (seconds); heartbeats renew it")
    assets: list[ClaimAsset] = Field(description="the uploads it names")


class LeaseAnswer(_Answer):
    """The answer to a job heartbeat."""

    held: bool = Field(description="false: the lease is lost (stop and publish nothing)")
    cancel_requested: bool = Field(description="a client asked to cancel: stop and report canceled")
    lease_s: Number = Field(description="the lease (seconds)")


class AttemptOutcome(_Answer):
    """The answer to an attempt's report (failure, cancel, result)."""

    status: JobStatus | None = Field(description="the job's status now; null: the report was not taken (the "
                                                 "lease was lost)")


class PreviewTaken(_Answer):
    """The answer to a progress preview upload."""

    samples: int = Field(description="the samples of the preview taken")


class ReuseAnswer(_Answer):
    """The answer to a reuse lookup."""

    status: JobStatus | None = Field(description="the job's status now that the earlier result answered it")
    reused_from: str | None = Field(description="the job whose result was reused; null: none (render it)")


# ---------------------------------------------------------------------------------------------------- benchmarks
class Measure(_Answer):
    """A BMF measure."""

    value: Number = Field(description="the measure")
    lower_value: Number = absent("its lower bound")
    upper_value: Number = absent("its upper bound")


BMF = dict[str, dict[str, Measure]]


class _RunFields(_Answer):
    id: str = Field(description="the run's id")
    time: Time = Field(description="when it was measured")
    received_at: Time = Field(description="when it was posted")
    commit: str = Field(description="the commit measured")
    branch: str = Field(description="its branch")
    device: str = Field(description="the device name")
    device_class: str = Field(description="hairpt's backend (lavapipe, nvidia, ...)")
    has_table: bool = Field(description="it holds a seed table (table/...)")
    has_trade: bool = Field(description="it holds a trade table (trade/...)")


class BenchRun(_RunFields):
    """A benchmark run: one posted BMF document and where and when it was measured."""

    settings: dict[str, Any] | None = Field(description="trade rows: benchmark -> the knobs it names")
    meta: dict[str, Any] | None = Field(description="what the poster added")
    results: BMF = absent("the BMF {benchmark: {measure: {value, lower_value, upper_value}}} (listings: with "
                          "?results=true)")


class Verdict(_Answer):
    """One measure of a run judged against its baseline (hairlook.quality.regression)."""

    benchmark: str = Field(description="the benchmark")
    measure: str = Field(description="the measure")
    status: Literal["regression", "improvement", "ok", "no_baseline"] = Field(description="the verdict")
    value: Number = Field(description="the run's value")
    baseline: Number | None = Field(description="median of the baseline runs' values")
    baseline_upper: Number | None = Field(description="median of their upper bounds")
    baseline_lower: Number | None = Field(description="median of their lower bounds")
    limit: Number | None = Field(description="the value above which the run is a regression")
    ratio: Number | None = Field(description="value / baseline")
    baseline_runs: int = Field(description="the earlier runs the baseline is made of")


class BenchRunDetail(BenchRun):
    """GET /v1/benchmarks/{id}: a run with every measure judged against its baseline."""

    rule: str = Field(description="the regression rule, in words")
    regressions: list[Verdict] = Field(description="the verdicts that are regressions")
    verdicts: list[Verdict] = Field(description="every measure's verdict")


class BenchRunList(_Answer):
    """One page of runs, newest first (by the time they were measured)."""

    runs: list[BenchRun] = Field(description="the page's runs")
    next_cursor: str | None = Field(description="pass it back as ?cursor= for the next page; null: the last page")


class ExportedRun(_Answer):
    """A run of export.json."""

    id: str = Field(description="the run's id")
    time: Time = Field(description="when it was measured")
    commit: str = Field(description="the commit measured")
    branch: str = Field(description="its branch")
    device: str = Field(description="the device name")
    device_class: str = Field(description="hairpt's backend")
    settings: dict[str, Any] | None = Field(description="trade rows: benchmark -> the knobs it names")
    results: BMF = absent("the run's BMF")


class BenchExport(_Answer):
    """GET /v1/benchmarks/export.json: the newest runs with their results."""

    runs: list[ExportedRun] = Field(description="newest first")


class TradeRun(_RunFields):
    """The run of a trade table (without its results and settings: the rows have them)."""

    meta: dict[str, Any] | None = Field(description="the trade's scene and size")


class TradeRow(_Answer):
    """One setting of a trade table."""

    setting: str = Field(description="the setting's name ('baseline', 'spp=4', 'preview', ...)")
    time_ms: Number = Field(description="its time on the trade scene")
    rel_mse: Number = Field(description="its error against the reference")
    pareto: bool = Field(description="no other setting is both faster and more accurate")
    knobs: dict[str, Any] | None = Field(description="the knobs it sets (what a time budget applies)")


class TradeTable(_Answer):
    """GET /v1/benchmarks/trade: the latest trade table of a device class."""

    run: TradeRun = Field(description="its run")
    rows: list[TradeRow] = Field(description="its settings")


class HeldOutRow(_Answer):
    """A finished job predicted by the model fitted without it."""

    job: str | None = Field(description="the job")
    predicted_ms: Number = Field(description="its predicted time")
    actual_ms: Number = Field(description="its time")


class HeldOut(_Answer):
    """The cost model's held-out error over the class's last finished jobs: |predicted / actual - 1|."""

    jobs: int = Field(description="the jobs")
    median: Number | None = Field(description="the median error")
    p90: Number | None = Field(description="the 90th percentile")
    within_30pct: Number | None = Field(description="the share of jobs within 30 %")
    rows: list[HeldOutRow] = Field(description="each job")


class CostModel(_Answer):
    """GET /v1/benchmarks/cost-model: the render-time model of a device class that time budgets use."""

    device_class: str | None = Field(description="the device class")
    jobs: int = Field(description="finished jobs fitted")
    trade_rows: int = Field(description="trade rows fitted")
    cold: bool = Field(description="its predictions include a process start")
    auto_mode: str = Field(description="what geometry.mode auto became on this class's jobs")
    newest_job: str | None = Field(description="the newest job fitted")
    params: dict[str, Number] = Field(description="the fitted parameters")
    coefficients: dict[str, Number] = Field(description="the coefficients in their own units")
    fit_error: dict[str, Number] = Field(description="in-sample median and p90 of |predicted / actual - 1|")
    trade_run: str | None = Field(description="the trade table it was fitted on")
    held_out: HeldOut = absent("with ?errors=true: the held-out error")


# ---------------------------------------------------------------------------------------------------- system
class Health(_Answer):
    """GET /healthz when the service is up."""

    status: Literal["ok"] = Field(description="ok")
    store: str = Field(description="the job store's backend (sqlite, postgresql)")
    workers: int = Field(description="embedded workers")


class HealthUnavailable(_Answer):
    """GET /healthz (503) while the service starts or its store does not answer."""

    status: Literal["starting", "unavailable"] = Field(description="starting, or unavailable")
    detail: str = absent("why it is unavailable")


# ---------------------------------------------------------------------------------------------------- previews
class AovView(_Answer):
    """A view of a render's EXR and its preview."""

    name: AovName = Field(description="the view")
    channels: list[str] = Field(description="the EXR channels it shows")
    exposure: bool = Field(description="exposure applies to it (colour views)")
    url: str = Field(description="its preview's URL path (PNG)")


class JobAovs(_Answer):
    """GET /v1/jobs/{id}/aovs: a render's size, EXR channels and the views it supports."""

    job_id: str = Field(description="the job")
    width: int = Field(description="pixels")
    height: int = Field(description="pixels")
    channels: list[str] = Field(description="the EXR's channels")
    aovs: list[AovView] = Field(description="the views it supports")


class Comparison(_Answer):
    """GET /v1/compare: the difference of two jobs' renders as numbers."""

    a: str = Field(description="job A (the reference)")
    b: str = Field(description="job B")
    aov: AovName = Field(description="the view compared")
    exposure: Number = Field(description="stops (colour views)")
    width: int = Field(description="pixels")
    height: int = Field(description="pixels")
    rmse: Number = Field(description="root mean square of the linear difference")
    mean_abs: Number = Field(description="mean absolute difference")
    max_abs: Number = Field(description="largest absolute difference")
    differing_pixels: Number = Field(description="the fraction of pixels differing by more than 1e-3")
    psnr_db: Number | None = Field(description="PSNR of the sRGB previews (dB); null when they are identical")


class JobSchemaDocument(RootModel[dict[str, Any]]):
    """GET /v1/schema/job: the job document's JSON Schema (api/job.schema.json, what `hairlook job schema`
    prints)."""


# ---------------------------------------------------------------------------------------------------- helpers
def answer(model: type[M], data: Mapping[str, Any]) -> dict[str, Any]:
    """``data`` checked against ``model`` and made JSON-ready as a route's ``response_model`` would (keys it
    does not have stay absent): for routes that build their JSONResponse themselves (a status, headers)."""
    return model.model_validate(data).model_dump(mode="json", exclude_unset=True)


def parse(model: type[M], content: str | bytes) -> M:
    """An answer of the service (JSON text) as ``model``; keys the model does not know are ignored (a newer
    service may add some). pydantic.ValidationError when it does not fit."""
    return model.model_validate_json(content, extra="ignore")


def job_statuses() -> dict[str, list[str]]:
    """The job statuses in their order and the final ones, for pages that render them."""
    return {"statuses": [s.value for s in JobStatus], "final": [s.value for s in JobStatus if s in FINAL_STATES]}
