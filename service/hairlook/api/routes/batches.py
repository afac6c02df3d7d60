"""/v1/batches: wedges (every combination of a few job settings as one job each), turntables (the camera or a
light orbiting the groom, one job per frame), their contact sheets and turntable animations.

``POST /v1/batches`` takes ``{"job": <job document>, "wedge": [{"path": "render.spp", "values": [1, 2]}, ...]}``
with the semantics of ``hairlook wedge`` (hairlook.batches.wedge): dotted paths into the job, integers index lists,
``*`` every element, ``material.X`` every groom's material; the cartesian product of the values, counted first
(at most max_wedge_combinations), then every combination validated before any job is queued (a 422 names the
combination and the field). Each combination becomes a job of the batch, tagged ``wedge``, ``wedge:NNN`` and its
settings label.

``POST /v1/batches`` with ``{"job": <job document>, "turntable": {"frames": N, "orbit": "camera" | "light" | ...,
"degrees": 360, "axis": "up" | "x" | "y" | "z", "light": 0, "fps": 24}}`` (hairlook.batches.turntable) makes N frames,
frame k the job turned by k * degrees / N about the axis (through the camera's look_at for the camera); N is
2..360 and at most max_wedge_combinations, every frame validated before any job is queued. Each frame is a job
tagged ``turntable`` and ``frame:NNN``. A batch has exactly one of ``wedge`` and ``turntable``.

When the last job ends the batch gets a contact sheet, and a turntable an animated GIF (and WebP where the
service can write it) at ``/v1/batches/{id}/animation.gif`` (hairlook.batches.sheets).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import anyio
from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import FileResponse, JSONResponse

from hairlook.api import submission
from hairlook.api.deps import (
    Invalid,
    StrictJSONRoute,
    client_namespace,
    get_store,
    read_json,
    require_disk_space,
    require_writer,
    state,
)
from hairlook.batches.sheets import batch_jobs, combination_index, current_animation, current_sheet
from hairlook.batches.turntable import (
    SPEC_SCHEMA,
    TurntableError,
    parse_spec,
)
from hairlook.batches.wedge import WedgeAxis
from hairlook.contract import Batch, BatchCreated, BatchList, answer
from hairlook.store import FINAL_STATES, BatchRecord, InvalidTransition, JobRecord, JobStatus

router = APIRouter(prefix="/v1/batches", tags=["batches"], route_class=StrictJSONRoute)

_BATCH_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/json": {"schema": {
            "type": "object", "required": ["job"], "additionalProperties": False,
            "oneOf": [{"required": ["wedge"]}, {"required": ["turntable"]}],
            "properties": {
                "job": {"type": "object", "description": "a job document (api/job.schema.json); groom and mesh "
                                                         "sources may name uploads as asset:ID"},
                "wedge": {"type": "array", "minItems": 1, "items": {
                    "type": "object", "required": ["path", "values"],
                    "properties": {"path": {"type": "string", "description": "dotted path into the job, e.g. "
                                                                             "render.spp or material.melanin"},
                                   "values": {"type": "array", "minItems": 1}}}},
                "turntable": SPEC_SCHEMA,
            }}}},
    },
}


def _axes(raw: Any) -> list[WedgeAxis]:
    if not isinstance(raw, list) or not raw:
        raise Invalid("wedge: a non-empty list of {\"path\": ..., \"values\": [...]} is required")
    axes = []
    for i, a in enumerate(raw):
        if not isinstance(a, dict) or set(a) - {"path", "values"}:
            raise Invalid(f"wedge.{i}: an object with exactly 'path' and 'values' is required")
        path, values = a.get("path"), a.get("values")
        if not isinstance(path, str) or not path.strip() or any(not p for p in path.strip().split(".")):
            raise Invalid(f"wedge.{i}.path: a dotted path without empty parts is required, got {path!r}")
        if not isinstance(values, list) or not values:
            raise Invalid(f"wedge.{i}.values: a non-empty list is required, got {values!r}")
        axes.append(WedgeAxis(path.strip(), values))
    paths = [a.path for a in axes]
    if len(set(paths)) != len(paths):
        raise Invalid(f"wedge: a path is set twice: {paths}")
    return axes


@router.post("", status_code=201, dependencies=[Depends(require_writer), Depends(require_disk_space)],
             openapi_extra=_BATCH_BODY,
             response_model=BatchCreated, response_model_exclude_unset=True,
             responses={429: {"description": "the client's queued jobs would pass max_queued_jobs_per_client"},
                        507: {"description": "the data directory's disk has less than min_free_bytes free"},
                        400: {"description": "malformed JSON"}, 401: {"description": "no or a bad token"},
                        413: {"description": "body over max_job_bytes"},
                        415: {"description": "not application/json"},
                        422: {"description": "the job, the wedge, the turntable, a combination or a frame is "
                                             "invalid (the errors name the combination or frame and the "
                                             "field, the value and what is allowed)"}})
async def create_batch(
    request: Request,
    priority: Annotated[int, Query(ge=-1_000_000, le=1_000_000, description="higher runs first")] = 0,
) -> JSONResponse:
    st = state(request)
    settings = st.settings
    body = await read_json(request, limit=settings.max_job_bytes, what="the batch")
    if not isinstance(body, dict):
        raise Invalid("a batch is an object with 'job' and exactly one of 'wedge' or 'turntable'")
    unknown = sorted(str(k) for k in body if k not in ("job", "wedge", "turntable"))
    if unknown:
        raise Invalid(f"a batch is an object with 'job' and exactly one of 'wedge' or 'turntable'; "
                      f"unknown field(s): {', '.join(unknown)}")
    kinds = [k for k in ("wedge", "turntable") if k in body]
    if len(kinds) != 1:
        raise Invalid("a batch has exactly one of 'wedge' or 'turntable', got " + ("both" if kinds else "neither"))
    base = body.get("job")
    if not isinstance(base, dict):
        raise Invalid("job: a job document (JSON object) is required")
    store = get_store(request)
    client = client_namespace(request)
    if kinds == ["turntable"]:
        try:
            turntable = parse_spec(body["turntable"], max_frames=settings.max_wedge_combinations)
        except TurntableError as e:
            raise Invalid(f"invalid turntable: {e}", [str(e)]) from None
        batch, job_ids = await anyio.to_thread.run_sync(
            lambda: submission.submit_turntable(store, settings, base, turntable, priority, client))
    else:
        axes = _axes(body.get("wedge"))
        batch, job_ids = await anyio.to_thread.run_sync(
            lambda: submission.submit_wedge(store, settings, base, axes, priority, client))
    if st.pool is not None:
        st.pool.wake()
    return JSONResponse(answer(BatchCreated, {"id": batch.id, "kind": batch.kind, "job_ids": job_ids,
                                              "count": len(job_ids), "url": f"/v1/batches/{batch.id}"}),
                        status_code=201, headers={"Location": f"/v1/batches/{batch.id}"})


def _summary(batch: BatchRecord, jobs: list[JobRecord], sheet: Path | None,
             animations: dict[str, Path | None]) -> dict[str, Any]:
    spec = batch.spec if isinstance(batch.spec, dict) else {}
    combos = spec.get("combinations") or []
    by_index = {combination_index(j): j for j in jobs}
    counts = {s.value: 0 for s in JobStatus}
    for j in jobs:
        counts[j.status.value] += 1
    rows = []
    for i, c in enumerate(combos):
        j = by_index.get(i)
        row = {"index": i, "label": c.get("label"), "settings": c.get("settings"),
               "job_id": j.id if j else None, "status": j.status.value if j else None,
               "error": j.error if j else None, "url": f"/v1/jobs/{j.id}" if j else None}
        if "angle" in c:
            row["angle"] = c["angle"]
        rows.append(row)
    done = bool(jobs) and all(j.status in FINAL_STATES for j in jobs)
    return {"id": batch.id, "kind": batch.kind, "created_at": batch.created_at.isoformat(),
            "wedge": spec.get("wedge"), "turntable": spec.get("turntable"), "count": len(combos),
            "counts": counts, "done": done, "jobs": rows,
            "contact_sheet": f"/v1/batches/{batch.id}/contact-sheet.png" if sheet else None,
            "animation": f"/v1/batches/{batch.id}/animation.gif" if animations.get("gif") else None,
            "animation_webp": f"/v1/batches/{batch.id}/animation.webp" if animations.get("webp") else None}


@router.get("", response_model=BatchList, response_model_exclude_unset=True)
async def list_batches(
    request: Request,
    cursor: Annotated[str | None, Query(max_length=512)] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
) -> dict[str, Any]:
    store = get_store(request)
    records, next_cursor = await anyio.to_thread.run_sync(
        lambda: store.list_batches(limit=limit, cursor=cursor))
    return {"batches": [{"id": b.id, "kind": b.kind, "created_at": b.created_at.isoformat(),
                         "url": f"/v1/batches/{b.id}"} for b in records], "next_cursor": next_cursor}


@router.get("/{batch_id}", response_model=Batch, response_model_exclude_unset=True,
            responses={404: {"description": "no such batch"}})
async def get_batch(request: Request, batch_id: str) -> dict[str, Any]:
    store = get_store(request)
    settings = state(request).settings

    def read() -> dict[str, Any]:
        batch = store.get_batch(batch_id)
        jobs = batch_jobs(store, batch_id)
        # a retried job makes an earlier sheet stale: the link shows again when the batch has ended again
        done = bool(jobs) and all(j.status in FINAL_STATES for j in jobs)
        sheet = current_sheet(store, batch_id) if done else None
        if done and sheet is None:
            _make_sheet(request, batch_id)
        animations: dict[str, Path | None] = {}
        if sheet is not None and batch.kind == "turntable":
            animations = {kind: current_animation(store, settings, batch_id, kind) for kind in ("gif", "webp")}
        return _summary(batch, jobs, sheet, animations)

    return await anyio.to_thread.run_sync(read)


@router.post("/{batch_id}/cancel", response_model=Batch, response_model_exclude_unset=True,
             dependencies=[Depends(require_writer)], responses={404: {"description": "no such batch"}})
async def cancel_batch(request: Request, batch_id: str) -> dict[str, Any]:
    """Cancel every job of the batch that has not ended (a queued one at once, a running one at its worker's next
    heartbeat, as POST /v1/jobs/{id}/cancel does); ended jobs stay as they are. Returns the batch afterwards."""
    store = get_store(request)
    pool = state(request).pool

    def cancel() -> dict[str, Any]:
        batch = store.get_batch(batch_id)
        for job in batch_jobs(store, batch_id):
            if job.status not in FINAL_STATES:
                try:
                    rec = store.request_cancel(job.id)
                except InvalidTransition:   # it ended meanwhile
                    continue
                if rec.status is JobStatus.running and hasattr(pool, "cancel_requested"):
                    pool.cancel_requested(rec.id)   # an embedded worker hears it at once
        jobs = batch_jobs(store, batch_id)
        if jobs and all(j.status in FINAL_STATES for j in jobs) and current_sheet(store, batch_id) is None:
            _make_sheet(request, batch_id)
        return _summary(batch, jobs, None, {})

    return await anyio.to_thread.run_sync(cancel)


@router.get("/{batch_id}/contact-sheet.png", response_class=FileResponse,
            responses={200: {"content": {"image/png": {}}},
                       404: {"description": "no such batch, or some of its jobs have not ended"}})
async def get_contact_sheet(request: Request, batch_id: str) -> FileResponse:
    store = get_store(request)
    sheet = await anyio.to_thread.run_sync(current_sheet, store, batch_id)
    if sheet is None:
        raise HTTPException(404, await anyio.to_thread.run_sync(_no_sheet, request, store, batch_id),
                            headers={"Retry-After": "2"})
    return FileResponse(sheet, media_type="image/png", filename="contact_sheet.png")


def _make_sheet(request: Request, batch_id: str) -> None:
    """Ask the app's background builder for the sheet of an ended batch that has none (a request never makes
    one itself: hairlook.batches.sheets.SheetBuilder)."""
    builder = state(request).sheets
    if builder is not None:
        builder.request(batch_id)


def _no_sheet(request: Request, store: Any, batch_id: str) -> str:
    jobs = batch_jobs(store, batch_id)
    ended = sum(j.status in FINAL_STATES for j in jobs)
    if ended < len(jobs) or not jobs:
        return (f"batch {batch_id} has no contact sheet yet: it is made when every job of the batch has ended "
                f"({ended} of {len(jobs)} have)")
    _make_sheet(request, batch_id)
    return f"batch {batch_id} has ended; its contact sheet is being made: retry in a moment"


def _no_animation(request: Request, store: Any, batch_id: str, kind: str) -> str:
    batch = store.get_batch(batch_id)
    if batch.kind != "turntable":
        return (f"batch {batch_id} is a {batch.kind} batch: only turntable batches have an animation "
                f"(its contact sheet is at /v1/batches/{batch_id}/contact-sheet.png)")
    jobs = batch_jobs(store, batch_id)
    ended = sum(j.status in FINAL_STATES for j in jobs)
    if ended < len(jobs) or not jobs:
        return (f"batch {batch_id} has no animation yet: it is written when every job of the batch has ended "
                f"({ended} of {len(jobs)} have)")
    if current_sheet(store, batch_id) is None:
        _make_sheet(request, batch_id)
        return f"batch {batch_id} has ended; its animation is being made with its contact sheet: retry in a moment"
    if kind == "webp":
        return (f"batch {batch_id} has no WebP animation: this service cannot write animated WebP (Pillow with "
                f"WebP support is needed); the GIF is at /v1/batches/{batch_id}/animation.gif")
    return f"batch {batch_id} has no animation: it could not be written (see the service log)"


async def _animation(request: Request, batch_id: str, kind: str, media_type: str) -> FileResponse:
    store = get_store(request)
    settings = state(request).settings
    path = await anyio.to_thread.run_sync(current_animation, store, settings, batch_id, kind)
    if path is None:
        raise HTTPException(404, await anyio.to_thread.run_sync(_no_animation, request, store, batch_id, kind),
                            headers={"Retry-After": "2"})
    return FileResponse(path, media_type=media_type, filename=f"animation.{kind}")


@router.get("/{batch_id}/animation.gif", response_class=FileResponse,
            responses={200: {"content": {"image/gif": {}}},
                       404: {"description": "no such batch, not a turntable, or some of its jobs have not "
                                            "ended (the reason says which)"}})
async def get_animation_gif(request: Request, batch_id: str) -> FileResponse:
    """A turntable batch's frames as a looping animated GIF (at the turntable's fps)."""
    return await _animation(request, batch_id, "gif", "image/gif")


@router.get("/{batch_id}/animation.webp", response_class=FileResponse,
            responses={200: {"content": {"image/webp": {}}},
                       404: {"description": "no such batch, not a turntable, some of its jobs have not ended, "
                                            "or this service cannot write WebP (the reason says which)"}})
async def get_animation_webp(request: Request, batch_id: str) -> FileResponse:
    """A turntable batch's frames as a looping animated WebP (where the service can write WebP)."""
    return await _animation(request, batch_id, "webp", "image/webp")
