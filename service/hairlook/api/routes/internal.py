"""/v1/internal: what distributed workers (``hairlook worker``) call instead of opening the database.

A worker registers (its devices as ``hairpt devices --json`` describes them, its queues), heartbeats, claims the
job a Celery message names, renews the lease with progress, and reports the outcome: a failure, an
acknowledged cancel, or its outputs (multipart), which the API stages under ``<data_dir>/tmp`` and publishes
exactly as an embedded worker's (hairlook.worker.attempt.publish_outputs). While it renders, the lease holder
sends progressive previews (one PNG each), kept as an embedded worker's are (hairlook.worker.previews). Every state change is the store's
guarded transition, so a stale worker (lease lost, job requeued) is told so and changes nothing. These routes
need the worker token (HAIRLOOK_WORKER_TOKEN, else an API token) when the service has one.
"""

from __future__ import annotations

import math
import re
import shutil
import uuid
from typing import Annotated, Any

import anyio
from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi import Path as PathParam
from pydantic import BaseModel, ConfigDict, Field
from starlette.datastructures import UploadFile

from hairlook.api.deps import Invalid, StrictJSONRoute, get_store, read_body, require_worker, state
from hairlook.contract import (
    AttemptOutcome,
    ClaimAnswer,
    LeaseAnswer,
    PreviewTaken,
    ReuseAnswer,
    WorkerKnown,
    WorkerRegistered,
)
from hairlook.schema.job import JobError, parse_job_json
from hairlook.schema.sources import uploads_named
from hairlook.store import JobRecord, JobStatus
from hairlook.worker import data_dirs
from hairlook.worker.attempt import publish_outputs, result_problems
from hairlook.worker.previews import PNG_SIGNATURE, clear_progress, write_progress
from hairlook.worker.reuse import publish_reused

router = APIRouter(prefix="/v1/internal", tags=["internal"], dependencies=[Depends(require_worker)],
                   route_class=StrictJSONRoute,
                   responses={401: {"description": "no or a bad worker token"},
                              404: {"description": "the internal API is off (the embedded queue: "
                                                   "HAIRLOOK_QUEUE=embedded), or no such job"}})
_NO_JOB = {404: {"description": "no such job"}}

WorkerId = Annotated[str, PathParam(min_length=1, max_length=255, pattern=r"^[A-Za-z0-9@._:-]+$")]
JobId = Annotated[str, PathParam(min_length=1, max_length=64, pattern=r"^[0-9a-f]{1,64}$")]
_WORKER_RE = r"^[A-Za-z0-9@._:-]{1,255}$"
_CAP_RE = r"^[A-Za-z0-9._-]{1,64}$"
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
MAX_OUTPUT_FILES = 256


class _Strict(BaseModel):
    """A worker's report: exact JSON types (no "1" for 1, no false for 0), no unknown fields."""

    model_config = ConfigDict(strict=True, extra="forbid")


class Registration(_Strict):
    name: str = Field(min_length=1, max_length=255)
    devices: list[dict[str, Any]] = Field(default_factory=list, max_length=64)
    queues: list[Annotated[str, Field(pattern=_CAP_RE)]] = Field(default_factory=list, max_length=64)


class WorkerBeat(_Strict):
    current_job: Annotated[str, Field(pattern=r"^[0-9a-f]{1,64}$")] | None = None


class Claim(_Strict):
    worker_id: Annotated[str, Field(pattern=_WORKER_RE)]
    capabilities: list[Annotated[str, Field(pattern=_CAP_RE)]] = Field(default_factory=list, max_length=64)


class JobBeat(_Strict):
    worker_id: Annotated[str, Field(pattern=_WORKER_RE)]
    progress: float | None = Field(None, ge=0.0, le=1.0)


class Failure(_Strict):
    worker_id: Annotated[str, Field(pattern=_WORKER_RE)]
    error: str = Field(max_length=1 << 20)
    kind: Annotated[str, Field(pattern=_CAP_RE)]
    transient: bool
    seconds: float = Field(0.0, ge=0.0, le=1e9)


class ReuseAsk(_Strict):
    worker_id: Annotated[str, Field(pattern=_WORKER_RE)]
    attempt: int = Field(ge=1)
    reuse_key: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]
    seconds: float = Field(0.0, ge=0.0, le=1e9)


class Ack(_Strict):
    worker_id: Annotated[str, Field(pattern=_WORKER_RE)]
    seconds: float = Field(0.0, ge=0.0, le=1e9)


def _report(request: Request, job: JobRecord, status: JobStatus | None, seconds: float) -> None:
    pool = state(request).pool
    if pool is not None:
        pool.report(job, status, seconds)


async def _attempt_over(request: Request, job: JobRecord, worker_id: str) -> None:
    """The lease holder's attempt ends without a result: its progress preview goes before the outcome is recorded,
    so none outlives the attempt (a stale worker's report leaves the current attempt's alone)."""
    if job.lease_owner == worker_id:
        await anyio.to_thread.run_sync(clear_progress, data_dirs(state(request).settings)["outputs"], job.id)


@router.post("/workers/{worker_id}", response_model=WorkerRegistered, response_model_exclude_unset=True)
async def register_worker(request: Request, worker_id: WorkerId, body: Registration) -> dict[str, Any]:
    store = get_store(request)
    rec = await anyio.to_thread.run_sync(lambda: store.upsert_worker(
        worker_id, name=body.name, devices=body.devices, queues=body.queues))
    return {"id": rec.id, "heartbeat_s": 10.0}


@router.post("/workers/{worker_id}/heartbeat", response_model=WorkerKnown, response_model_exclude_unset=True,
             responses={404: {"description": "no such job"}})
async def worker_heartbeat(request: Request, worker_id: WorkerId, body: WorkerBeat) -> dict[str, Any]:
    store = get_store(request)
    known = await anyio.to_thread.run_sync(store.worker_heartbeat, worker_id, body.current_job)
    return {"known": known}


@router.post("/jobs/{job_id}/claim", response_model=ClaimAnswer, response_model_exclude_unset=True,
             responses={**_NO_JOB, 409: {"description": "the job cannot be claimed (not queued, or it needs "
                                                        "another capability)"}})
async def claim_job(request: Request, job_id: JobId, body: Claim) -> dict[str, Any]:
    st = state(request)
    store = get_store(request)
    lease_s = st.settings.lease_s
    rec = await anyio.to_thread.run_sync(store.claim_job, job_id, body.worker_id, body.capabilities, lease_s)
    if rec is None:
        current = await anyio.to_thread.run_sync(store.get, job_id)   # NotFound -> 404
        if current.status is JobStatus.queued:
            why = f"it requires {current.requires!r}, which this worker does not offer"
        else:
            why = f"it is {current.status.value}"
        raise HTTPException(409, f"job {job_id} cannot be claimed: {why}")
    document, assets = uploads_named(rec.document, data_dirs(st.settings)["assets"].resolve())
    return {"job": {"id": rec.id, "document": document, "attempts": rec.attempts,
                    "max_attempts": rec.max_attempts, "time_limit_s": rec.time_limit_s},
            "lease_s": lease_s, "assets": assets}


@router.post("/jobs/{job_id}/heartbeat", response_model=LeaseAnswer, response_model_exclude_unset=True)
async def job_heartbeat(request: Request, job_id: JobId, body: JobBeat) -> dict[str, Any]:
    st = state(request)
    store = get_store(request)
    hb = await anyio.to_thread.run_sync(
        lambda: store.heartbeat(job_id, body.worker_id, st.settings.lease_s, progress=body.progress))
    return {"held": hb.held, "cancel_requested": hb.cancel_requested, "lease_s": st.settings.lease_s}


@router.post("/jobs/{job_id}/fail", response_model=AttemptOutcome, response_model_exclude_unset=True,
             responses=_NO_JOB)
async def fail_job(request: Request, job_id: JobId, body: Failure) -> dict[str, Any]:
    store = get_store(request)
    before = await anyio.to_thread.run_sync(store.get, job_id)
    await _attempt_over(request, before, body.worker_id)
    status = await anyio.to_thread.run_sync(
        lambda: store.fail(job_id, body.worker_id, body.error, kind=body.kind, transient=body.transient))
    if status is not None:
        await anyio.to_thread.run_sync(_report, request, before, status, body.seconds)
    return {"status": None if status is None else status.value}


@router.post("/jobs/{job_id}/canceled", response_model=AttemptOutcome, response_model_exclude_unset=True,
             responses=_NO_JOB)
async def job_canceled(request: Request, job_id: JobId, body: Ack) -> dict[str, Any]:
    store = get_store(request)
    before = await anyio.to_thread.run_sync(store.get, job_id)
    await _attempt_over(request, before, body.worker_id)
    done = await anyio.to_thread.run_sync(store.canceled, job_id, body.worker_id)
    if done:
        await anyio.to_thread.run_sync(_report, request, before, JobStatus.canceled, body.seconds)
    return {"status": JobStatus.canceled.value if done else None}


def _manifest(text: Any, count: int) -> list[str]:
    try:
        names = parse_job_json(text) if isinstance(text, str) else None
    except JobError:
        names = None
    if not isinstance(names, list) or len(names) != count:
        raise Invalid(f"manifest: a JSON list naming each of the {count} uploaded file(s) is required")
    for n in names:
        parts = n.split("/") if isinstance(n, str) else []
        if not parts or len(parts) > 4 or not all(_NAME.fullmatch(p) for p in parts):
            raise Invalid(f"manifest: {n!r} is not an allowed output name (relative, at most 4 "
                                     f"levels of [A-Za-z0-9._-], no '..' or hidden parts)")
    if len(set(names)) != len(names):
        raise Invalid("manifest: a file is named twice")
    return names


@router.post("/jobs/{job_id}/result", response_model=AttemptOutcome, response_model_exclude_unset=True,
             openapi_extra={"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
                 "type": "object", "required": ["worker_id", "attempt", "manifest", "files"],
                 "properties": {"worker_id": {"type": "string"}, "attempt": {"type": "integer"},
                                "manifest": {"type": "string", "description": "JSON list of the files' names"},
                                "timings": {"type": "string", "description": "JSON object"},
                                "device": {"type": "string"}, "seconds": {"type": "number"},
                                "files": {"type": "array", "items": {"type": "string", "format": "binary"}}}}}}}},
             responses={**_NO_JOB, 400: {"description": "not valid multipart/form-data"},
                        409: {"description": "the worker does not hold this attempt's lease"},
                        413: {"description": "the outputs are larger than max_upload_bytes"},
                        415: {"description": "not multipart/form-data"}})
async def upload_result(request: Request, job_id: JobId) -> dict[str, Any]:
    st = state(request)
    store = get_store(request)
    ctype = request.headers.get("content-type", "")
    if not ctype.lower().startswith("multipart/form-data"):
        raise HTTPException(415, f"a result is sent as multipart/form-data, not {ctype or 'no content type'!r}")
    try:
        form = await request.form(max_files=MAX_OUTPUT_FILES, max_fields=16)
    except Exception as e:   # malformed multipart, too many parts
        raise HTTPException(400, f"the result is not valid multipart/form-data: {e}") from None
    try:
        worker_id = form.get("worker_id")
        if not isinstance(worker_id, str) or not re.fullmatch(_WORKER_RE, worker_id):
            raise Invalid(f"worker_id: {worker_id!r} is not a worker id")
        try:
            attempt = int(str(form.get("attempt")))
        except ValueError:
            raise Invalid(f"attempt: {form.get('attempt')!r} is not an integer") from None
        try:
            timings = parse_job_json(str(form.get("timings") or "{}"))
            seconds = float(str(form.get("seconds") or 0))
        except (JobError, ValueError):
            raise Invalid("timings / seconds: a JSON object and a number are required") from None
        if not isinstance(timings, dict) or not math.isfinite(seconds) or seconds < 0:
            raise Invalid("timings / seconds: a JSON object and a finite number >= 0 are required")
        device = form.get("device")
        if device is not None and (not isinstance(device, str) or len(device) > 255):
            raise Invalid("device: a device UUID of at most 255 characters is required")
        files = [f for f in form.getlist("files") if isinstance(f, UploadFile)]
        if not files:
            raise Invalid("files: at least one output file is required")
        names = _manifest(form.get("manifest"), len(files))
        job = await anyio.to_thread.run_sync(store.get, job_id)
        if job.status is not JobStatus.running or job.lease_owner != worker_id or job.attempts != attempt:
            raise HTTPException(409, f"job {job_id}: worker {worker_id} does not hold the lease of attempt "
                                     f"{attempt} (the job is {job.status.value}, attempt {job.attempts})")
        limit = st.settings.max_upload_bytes
        dirs = data_dirs(st.settings)
        staging = dirs["tmp"] / f"{job_id}-{attempt}-upload-{uuid.uuid4().hex[:8]}"
        try:
            total = 0
            for name, up in zip(names, files, strict=True):
                dest = staging / name
                dest.parent.mkdir(parents=True, exist_ok=True)
                with open(dest, "wb") as out:
                    while chunk := await up.read(1 << 20):
                        total += len(chunk)
                        if total > limit:
                            raise HTTPException(413, f"the outputs exceed {limit} bytes (max_upload_bytes)")
                        await anyio.to_thread.run_sync(out.write, chunk)
            problems = await anyio.to_thread.run_sync(result_problems, staging)
            if problems:   # served as what their names say: a forged file is refused, not published
                raise Invalid(f"the upload is not a render's result: {'; '.join(problems)}", problems)
            status = await anyio.to_thread.run_sync(
                lambda: publish_outputs(store, dirs["outputs"], job_id, attempt, worker_id, staging, timings,
                                        device))
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    finally:
        await form.close()
    if status is not None:
        await anyio.to_thread.run_sync(_report, request, job, status, seconds)
    return {"status": None if status is None else status.value}



_Count = Annotated[int, Query(ge=0, le=1 << 30)]


@router.post("/jobs/{job_id}/preview", response_model=PreviewTaken, response_model_exclude_unset=True,
             openapi_extra={"requestBody": {"required": True, "content": {"image/png": {"schema": {
                 "type": "string", "format": "binary"}}}}},
             responses={**_NO_JOB, 409: {"description": "the worker does not hold this attempt's lease"},
                        413: {"description": "the PNG is larger than max_upload_bytes"},
                        415: {"description": "not image/png"}, 422: {"description": "the body is not a PNG"}})
async def upload_preview(request: Request, job_id: JobId,
                         worker_id: Annotated[str, Query(pattern=_WORKER_RE)],
                         attempt: Annotated[int, Query(ge=1)], samples: _Count, spp: _Count = 0, batch: _Count = 0,
                         width: _Count = 0, height: _Count = 0, seq: _Count = 0) -> dict[str, Any]:
    """A progressive preview of the running attempt (the beauty so far, tone-mapped as render.png): shown at
    GET /v1/jobs/{id}/progress.png and announced by the job's ``preview`` event while the attempt runs. Never a
    result: it is removed when the attempt ends."""
    st = state(request)
    store = get_store(request)
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype != "image/png":
        raise HTTPException(415, f"a preview is sent as image/png, not {ctype or 'no content type'!r}")
    png = await read_body(request, st.settings.max_upload_bytes, "the preview")
    if not png.startswith(PNG_SIGNATURE):
        raise Invalid("the body is not a PNG")
    job = await anyio.to_thread.run_sync(store.get, job_id)
    if job.status is not JobStatus.running or job.lease_owner != worker_id or job.attempts != attempt:
        raise HTTPException(409, f"job {job_id}: worker {worker_id} does not hold the lease of attempt "
                                 f"{attempt} (the job is {job.status.value}, attempt {job.attempts})")
    info = {"attempt": attempt, "worker_id": worker_id, "samples": samples, "spp": spp, "batch": batch,
            "width": width, "height": height, "seq": seq}
    await anyio.to_thread.run_sync(write_progress, data_dirs(st.settings)["outputs"], job_id, png, info)
    return {"samples": samples}


@router.post("/jobs/{job_id}/reuse", response_model=ReuseAnswer, response_model_exclude_unset=True,
             responses={**_NO_JOB, 409: {"description": "the worker does not hold this attempt's lease"}})
async def reuse_result(request: Request, job_id: JobId, body: ReuseAsk) -> dict[str, Any]:
    """Answer the claimed job from the result of an earlier job with the same reuse key (hairlook.worker.reuse),
    when there is one: its outputs are linked and published as this attempt's result. ``reused_from`` null:
    there is none; the worker renders."""
    st = state(request)
    store = get_store(request)
    job = await anyio.to_thread.run_sync(store.get, job_id)
    if job.status is not JobStatus.running or job.lease_owner != body.worker_id or job.attempts != body.attempt:
        raise HTTPException(409, f"job {job_id}: worker {body.worker_id} does not hold the lease of attempt "
                                 f"{body.attempt} (the job is {job.status.value}, attempt {job.attempts})")
    dirs = data_dirs(st.settings)
    staging = dirs["tmp"] / f"{job_id}-{body.attempt}-reuse-{uuid.uuid4().hex[:8]}"
    found = await anyio.to_thread.run_sync(lambda: publish_reused(
        store, dirs["outputs"], staging, job_id, body.attempt, body.worker_id, body.reuse_key))
    if found is None:
        return {"status": None, "reused_from": None}
    if found.status is not None:
        await anyio.to_thread.run_sync(_report, request, job, found.status, body.seconds)
    return {"status": None if found.status is None else found.status.value, "reused_from": found.source}
