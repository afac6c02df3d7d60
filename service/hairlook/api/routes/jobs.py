"""/v1/jobs: submit, list, read, cancel, retry, outputs, server-sent events, the progressive preview.

While a job renders, its worker publishes the beauty so far after the renderer's batches (hairlook.worker.previews):
``GET /v1/jobs/{id}/progress.png`` serves it while the job runs that attempt, and the events stream announces each
one as a ``preview`` event (its URL, samples so far). A preview is never a result: it is not among the outputs, and
once the job has succeeded the URL leads to the result (303 to outputs/render.png); a job that is not running has
none (404)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import anyio
from fastapi import APIRouter, Depends, Header, HTTPException, Query, Request, Response
from fastapi.responses import FileResponse, JSONResponse, StreamingResponse

from hairlook.api import submission
from hairlook.api.budgets import budget_view
from hairlook.api.deps import (
    StrictJSONRoute,
    client_namespace,
    get_store,
    read_json,
    read_store,
    require_disk_space,
    require_writer,
    state,
    stream_client,
)
from hairlook.api.events import TooManyStreams
from hairlook.contract import Job, JobDetail, JobList, answer
from hairlook.schema.job import TARGET_ERROR_SPP_CAP
from hairlook.schema.sources import uploads_named
from hairlook.store import JobRecord, JobStatus, Store
from hairlook.worker import data_dirs
from hairlook.worker.previews import current_for, progress_png, read_progress

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], route_class=StrictJSONRoute)

# The outputs a client may download, by name (never a path): name -> media type.
OUTPUTS: dict[str, str] = {
    "render.exr": "image/x-exr",
    "metrics.json": "application/json",
    "render.png": "image/png",
    "render_denoised.png": "image/png",
    "preview.png": "image/png",                # the tonemapped preview: render.png under its role's name
    "preview_denoised.png": "image/png",
}
_FILE_OF = {"preview.png": "render.png", "preview_denoised.png": "render_denoised.png"}

_HIDDEN = frozenset({"document", "result_dir", "idempotency_key", "lease_owner", "dispatched_at", "client"})


def job_view(rec: JobRecord, *, document: bool = False) -> dict[str, Any]:
    """The job as the API shows it (no server paths, no idempotency key)."""
    out = rec.to_json(omit=_HIDDEN)
    if rec.status is JobStatus.succeeded and rec.result_dir:
        folder = Path(rec.result_dir)
        out["outputs"] = {n: f"/v1/jobs/{rec.id}/outputs/{n}" for n in OUTPUTS
                          if (folder / _FILE_OF.get(n, n)).is_file()}
    else:
        out["outputs"] = {}
    if document:
        out["document"] = rec.document
    return out


_JOB_BODY = {
    "requestBody": {
        "required": True,
        "description": "a job document exactly as `hairlook render` reads it (api/job.schema.json)",
        "content": {"application/json": {"schema": {"type": "object",
                                                    "externalDocs": {"url": "api/job.schema.json"}}}},
    },
}


@router.post("", status_code=201, dependencies=[Depends(require_writer), Depends(require_disk_space)],
             openapi_extra=_JOB_BODY,
             response_model=Job, response_model_exclude_unset=True,
             responses={429: {"description": "the client's queued jobs would pass max_queued_jobs_per_client"},
                        507: {"description": "the data directory's disk has less than min_free_bytes free"},
                        200: {"model": Job, "description": "an Idempotency-Key replay: the job first submitted "
                                                           "with it"},
                        400: {"description": "malformed JSON"}, 401: {"description": "no or a bad token"},
                        409: {"description": "Idempotency-Key reused for a different submission"},
                        413: {"description": "body over max_job_bytes"},
                        415: {"description": "not application/json"},
                        422: {"description": "the job is invalid (one line per field: path, value, allowed)"}})
async def submit_job(
    request: Request,
    priority: Annotated[int, Query(ge=-1_000_000, le=1_000_000, description="higher runs first")] = 0,
    tag: Annotated[list[str] | None, Query(description="a tag (repeatable)")] = None,
    requires: Annotated[str | None, Query(max_length=64, description="a capability the worker must offer")] = None,
    time_limit_s: Annotated[float | None, Query(gt=0, description="seconds one attempt may render")] = None,
    max_attempts: Annotated[int, Query(ge=1, le=100)] = 3,
    time_budget_ms: Annotated[float | None, Query(gt=0, description="pick the quality knobs: the most accurate "
                                                  "Pareto setting of the latest trade table that fits")] = None,
    target_error: Annotated[float | None, Query(gt=0, le=1, description="a quality target instead of a time: "
                                                "render until the frame's estimated rel-MSE is at most this "
                                                "(render.target_error; render.spp, the cap, becomes "
                                                f"{TARGET_ERROR_SPP_CAP} unless the job gives it)")] = None,
    device_class: Annotated[str | None, Query(max_length=64, description="the trade table's device class "
                                              "(hairpt backend); default: the workers' one")] = None,
    idempotency_key: Annotated[str | None, Header(min_length=1, max_length=200,
                                                  description="a repeat with the same key and submission "
                                                              "returns the first job (200)")] = None,
) -> Response:
    st = state(request)
    document = await read_json(request, limit=st.settings.max_job_bytes, what="the job document")
    store = get_store(request)
    options = submission.JobOptions(priority=priority, tags=tuple(tag or ()), requires=requires, time_limit_s=time_limit_s,
                         max_attempts=max_attempts,
                         idempotency_key=None if idempotency_key is None
                         else f"{client_namespace(request)}:{idempotency_key}", client=client_namespace(request))
    done = await anyio.to_thread.run_sync(lambda: submission.submit_job(
        store, st.settings, document, options, target_error=target_error, time_budget_ms=time_budget_ms,
        device_class=device_class))
    view = job_view(done.record)
    if done.budget is not None:
        view["budget"] = done.budget
    if done.created and st.pool is not None:
        st.pool.wake()
    headers = {"Location": f"/v1/jobs/{done.record.id}"}
    if not done.created:
        headers["Idempotent-Replayed"] = "true"
    return JSONResponse(answer(Job, view), status_code=201 if done.created else 200, headers=headers)


@router.get("", response_model=JobList, response_model_exclude_unset=True)
async def list_jobs(
    request: Request,
    status: JobStatus | None = None,
    tag: Annotated[str | None, Query(max_length=128)] = None,
    batch: Annotated[str | None, Query(max_length=64)] = None,
    cursor: Annotated[str | None, Query(max_length=512)] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
) -> dict[str, Any]:
    store = get_store(request)
    records, next_cursor = await read_store(store, lambda: store.list_jobs(
        status=status, tag=tag, batch_id=batch, limit=limit, cursor=cursor, documents=False))
    return {"jobs": [job_view(r) for r in records], "next_cursor": next_cursor}


@router.get("/{job_id}", response_model=JobDetail, response_model_exclude_unset=True,
            responses={404: {"description": "no such job"}})
async def get_job(request: Request, job_id: str) -> dict[str, Any]:
    store = get_store(request)

    assets = submission.assets_dir(state(request).settings)

    def read() -> dict[str, Any]:
        rec = store.get(job_id)
        view = job_view(rec, document=True)
        view["document"] = uploads_named(rec.document, assets)[0]   # asset:ID, not the data folder
        return {**view, "budget": budget_view(store, rec)}

    return await read_store(store, read)


@router.post("/{job_id}/cancel", dependencies=[Depends(require_writer)], response_model=Job,
             response_model_exclude_unset=True,
             responses={404: {"description": "no such job"}, 409: {"description": "the job has succeeded or failed"}})
async def cancel_job(request: Request, job_id: str) -> dict[str, Any]:
    store = get_store(request)
    rec = await anyio.to_thread.run_sync(store.request_cancel, job_id)
    pool = state(request).pool
    if rec.status is JobStatus.running and hasattr(pool, "cancel_requested"):   # an embedded worker: at once
        pool.cancel_requested(job_id)
    return job_view(rec)


@router.post("/{job_id}/retry", dependencies=[Depends(require_writer)], response_model=Job,
             response_model_exclude_unset=True,
             responses={404: {"description": "no such job"},
                        409: {"description": "only failed or canceled jobs can be retried"}})
async def retry_job(request: Request, job_id: str) -> dict[str, Any]:
    store = get_store(request)
    rec = await anyio.to_thread.run_sync(store.retry, job_id)
    pool = state(request).pool
    if pool is not None:
        pool.wake()
    return job_view(rec)


@router.get("/{job_id}/outputs/{name}", response_class=FileResponse,
            responses={404: {"description": "no such job or output, or the job has not succeeded"}})
async def get_output(request: Request, job_id: str, name: str) -> FileResponse:
    if name not in OUTPUTS:
        raise HTTPException(404, f"no output named {name!r}; outputs are {', '.join(OUTPUTS)}")
    store = get_store(request)
    rec = await anyio.to_thread.run_sync(store.get, job_id)
    if rec.status is not JobStatus.succeeded or not rec.result_dir:
        raise HTTPException(404, f"job {job_id} is {rec.status.value}; its outputs exist once it has succeeded")
    path = Path(rec.result_dir) / _FILE_OF.get(name, name)
    if not path.is_file():
        raise HTTPException(404, f"job {job_id} has no {name}" + (" (the job did not ask for denoising)"
                                                                   if "denoised" in name else ""))
    return FileResponse(path, media_type=OUTPUTS[name], filename=name)


def _progress_of(outputs: Path, rec: JobRecord) -> dict[str, Any] | None:
    """The running attempt's progress preview state (None: it has none)."""
    state = read_progress(outputs, rec.id)
    return state if current_for(state, rec.status.value, rec.attempts, rec.lease_owner) else None


@router.get("/{job_id}/progress.png", response_class=Response,
            responses={200: {"content": {"image/png": {}},
                             "description": "the beauty so far (sRGB, exposure 0, as render.png); headers "
                                            "X-Hairlook-Samples and X-Hairlook-Spp"},
                       303: {"description": "the job has succeeded: its result, outputs/render.png"},
                       404: {"description": "no such job, or it is not running or has no preview yet"}})
async def get_progress_preview(request: Request, job_id: str) -> Response:
    """The running job's progressive preview: the beauty after the renderer's latest published batch. Any query
    (``?spp=N``, as the ``preview`` events' URLs carry) only tells caches apart. Once the job has succeeded the
    result supersedes it: 303 to outputs/render.png."""
    store = get_store(request)
    rec = await anyio.to_thread.run_sync(store.get, job_id)
    if rec.status is JobStatus.succeeded and rec.result_dir:
        return Response(status_code=303, headers={"Location": f"/v1/jobs/{job_id}/outputs/render.png",
                                                  "Cache-Control": "no-store"})
    outputs = data_dirs(state(request).settings)["outputs"]

    def read() -> tuple[dict[str, Any], bytes] | None:
        st = _progress_of(outputs, rec)
        try:   # one read: the worker replaces the file (a rename) while this runs
            return (st, progress_png(outputs, job_id).read_bytes()) if st is not None else None
        except OSError:
            return None

    found = await anyio.to_thread.run_sync(read)
    if found is None:
        raise HTTPException(404, f"job {job_id} is {rec.status.value} and has no progress preview")
    st, png = found
    return Response(png, media_type="image/png",
                    headers={"Cache-Control": "no-store", "X-Hairlook-Samples": str(st.get("samples", 0)),
                             "X-Hairlook-Spp": str(st.get("spp", 0))})


@router.get("/{job_id}/events", response_class=StreamingResponse,
            responses={200: {"content": {"text/event-stream": {}},
                             "description": "`status` events on every status change, `progress` events while "
                                            "running, `preview` events (url, spp, spp_total, batch, attempt, "
                                            "width, height, published_at) for each progressive preview of the running "
                                            "attempt; the stream ends after the job's final status"},
                       404: {"description": "no such job"},
                       429: {"description": "too many event streams open (the service's or this client's limit, "
                                            "max_event_streams / max_event_streams_per_client); Retry-After"}})
async def job_events(request: Request, job_id: str) -> StreamingResponse:
    store: Store = get_store(request)
    first = await read_store(store, store.get, job_id)   # 404 before the stream starts
    try:   # 429 over the bounds, before the stream starts
        stream = state(request).events.open(first, stream_client(request))
    except TooManyStreams as e:
        raise HTTPException(429, e.message, headers={"Retry-After": str(e.retry_after_s)}) from None
    return StreamingResponse(stream, media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
