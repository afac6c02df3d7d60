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

from hairlook.api.deps import get_store, require_writer, state
from hairlook.api.routes.assets import file_source_errors, rewrite_asset_sources
from hairlook.api.routes.jobs import _parse_json, _read_body
from hairlook.batches.sheets import (
    animation_path,
    batch_jobs,
    combination_index,
    ensure_animation,
    ensure_contact_sheet,
    frame_tag,
    index_tag,
)
from hairlook.batches.turntable import (
    SPEC_SCHEMA,
    TurntableError,
    TurntableSpec,
    check_job,
    frame_label,
    iter_frames,
    parse_spec,
)
from hairlook.batches.wedge import WedgeAxis, WedgeError, count_combinations, iter_combinations, label_of
from hairlook.config import Settings
from hairlook.schema.job import MAX_ERRORS, Job, JobError, validate_job
from hairlook.store import FINAL_STATES, BatchRecord, JobRecord, JobStatus

router = APIRouter(prefix="/v1/batches", tags=["batches"])

MAX_TAG = 128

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
        raise HTTPException(422, "wedge: a non-empty list of {\"path\": ..., \"values\": [...]} is required")
    axes = []
    for i, a in enumerate(raw):
        if not isinstance(a, dict) or set(a) - {"path", "values"}:
            raise HTTPException(422, f"wedge.{i}: an object with exactly 'path' and 'values' is required")
        path, values = a.get("path"), a.get("values")
        if not isinstance(path, str) or not path.strip() or any(not p for p in path.strip().split(".")):
            raise HTTPException(422, f"wedge.{i}.path: a dotted path without empty parts is required, "
                                     f"got {path!r}")
        if not isinstance(values, list) or not values:
            raise HTTPException(422, f"wedge.{i}.values: a non-empty list is required, got {values!r}")
        axes.append(WedgeAxis(path.strip(), values))
    paths = [a.path for a in axes]
    if len(set(paths)) != len(paths):
        raise HTTPException(422, f"wedge: a path is set twice: {paths}")
    return axes


def _tag_label(label: str) -> str:
    return label if len(label) <= MAX_TAG else label[:MAX_TAG - 3] + "..."


def _invalid(detail: str, errors: list[str]) -> JSONResponse:
    return JSONResponse({"detail": detail, "errors": errors[:MAX_ERRORS]}, status_code=422)


@router.post("", status_code=201, dependencies=[Depends(require_writer)], openapi_extra=_BATCH_BODY,
             responses={400: {"description": "malformed JSON"}, 401: {"description": "no or a bad token"},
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
    ctype = request.headers.get("content-type", "")
    media = ctype.split(";")[0].strip().lower()
    if media != "application/json" and not media.endswith("+json"):
        raise HTTPException(415, f"a batch must be sent as application/json, not {ctype or 'no content type'!r}")
    body = _parse_json(await _read_body(request, settings.max_job_bytes))
    if not isinstance(body, dict):
        raise HTTPException(422, "a batch is an object with 'job' and exactly one of 'wedge' or 'turntable'")
    unknown = sorted(str(k) for k in body if k not in ("job", "wedge", "turntable"))
    if unknown:
        raise HTTPException(422, f"a batch is an object with 'job' and exactly one of 'wedge' or 'turntable'; "
                                 f"unknown field(s): {', '.join(unknown)}")
    kinds = [k for k in ("wedge", "turntable") if k in body]
    if len(kinds) != 1:
        raise HTTPException(422, "a batch has exactly one of 'wedge' or 'turntable', got "
                                 + ("both" if kinds else "neither"))
    base = body.get("job")
    if not isinstance(base, dict):
        raise HTTPException(422, "job: a job document (JSON object) is required")
    if kinds == ["turntable"]:
        try:
            turntable = parse_spec(body["turntable"], max_frames=settings.max_wedge_combinations)
        except TurntableError as e:
            return _invalid(f"invalid turntable: {e}", [str(e)])
        return await _create_turntable(request, base, turntable, priority)
    axes = _axes(body.get("wedge"))
    store = get_store(request)
    base, errors = await anyio.to_thread.run_sync(rewrite_asset_sources, base, store, settings)
    if errors:
        return _invalid(f"invalid job: {len(errors)} error(s)", [f"job.{e}" for e in errors])
    limit = settings.max_wedge_combinations

    def check() -> list[dict[str, Any]]:
        _readable(validate_job(base), settings, "job")
        count_combinations(axes, limit)
        combos = []
        for i, (chosen, data) in enumerate(iter_combinations(base, axes, limit=limit)):
            if any(a.path.endswith((".source", ".file")) for a in axes):   # a wedge over the files themselves
                _readable(validate_job(data), settings, f"[{label_of(chosen)}] job")
            combos.append({"index": i, "settings": chosen, "label": label_of(chosen)})
        return combos

    try:
        combos = await anyio.to_thread.run_sync(check)
    except WedgeError as e:
        return _invalid(f"invalid wedge: {e}", [str(e)])
    except JobError as e:
        return _invalid(f"invalid job: {e.count} error(s)", list(e.errors))
    spec = {"job": base, "wedge": [{"path": a.path, "values": a.values} for a in axes], "combinations": combos}

    def submit() -> tuple[BatchRecord, list[str]]:
        batch = store.create_batch("wedge", spec)
        ids = []
        for i, (chosen, data) in enumerate(iter_combinations(base, axes, validate=False, limit=limit)):
            rec, _ = store.submit(data, priority=priority, batch_id=batch.id,
                                  tags=["wedge", index_tag(i), _tag_label(label_of(chosen))])
            ids.append(rec.id)
        return batch, ids

    return await _submitted(request, submit)


def _readable(job: Job, settings: Settings, where: str) -> Job:
    """``job`` when every file it names may be read by a service job; else JobError naming each field."""
    errors = file_source_errors(job, settings)
    if errors:
        raise JobError([f"{where}.{e}" for e in errors])
    return job


async def _submitted(request: Request, submit: Any) -> JSONResponse:
    st = state(request)
    try:
        batch, job_ids = await anyio.to_thread.run_sync(submit)
    except (ValueError, TypeError) as e:   # the store's argument checks
        raise HTTPException(422, str(e)) from None
    if st.pool is not None:
        st.pool.wake()
    return JSONResponse({"id": batch.id, "kind": batch.kind, "job_ids": job_ids, "count": len(job_ids),
                         "url": f"/v1/batches/{batch.id}"},
                        status_code=201, headers={"Location": f"/v1/batches/{batch.id}"})


async def _create_turntable(request: Request, base: dict[str, Any], turntable: TurntableSpec,
                            priority: int) -> JSONResponse:
    settings = state(request).settings
    store = get_store(request)
    base, errors = await anyio.to_thread.run_sync(rewrite_asset_sources, base, store, settings)
    if errors:
        return _invalid(f"invalid job: {len(errors)} error(s)", [f"job.{e}" for e in errors])

    def check() -> list[dict[str, Any]]:
        check_job(turntable, _readable(validate_job(base), settings, "job"))
        combos = []
        for k, angle, data in iter_frames(base, turntable):
            try:
                validate_job(data)
            except JobError as e:
                raise JobError([f"[turntable {frame_label(k, angle)}] {line}" for line in e.errors[:MAX_ERRORS]],
                               count=e.count) from None
            combos.append({"index": k, "angle": angle, "label": frame_label(k, angle),
                           "settings": {"angle_deg": angle}})
        return combos

    try:
        combos = await anyio.to_thread.run_sync(check)
    except TurntableError as e:
        return _invalid(f"invalid turntable: {e}", [str(e)])
    except JobError as e:
        return _invalid(f"invalid job: {e.count} error(s)", list(e.errors))
    spec = {"job": base, "turntable": turntable.to_json(), "combinations": combos}

    def submit() -> tuple[BatchRecord, list[str]]:
        batch = store.create_batch("turntable", spec)
        ids = []
        for k, _, data in iter_frames(base, turntable):
            rec, _ = store.submit(data, priority=priority, batch_id=batch.id, tags=["turntable", frame_tag(k)])
            ids.append(rec.id)
        return batch, ids

    return await _submitted(request, submit)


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


@router.get("")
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


@router.get("/{batch_id}", responses={404: {"description": "no such batch"}})
async def get_batch(request: Request, batch_id: str) -> dict[str, Any]:
    store = get_store(request)
    settings = state(request).settings

    def read() -> dict[str, Any]:
        batch = store.get_batch(batch_id)
        jobs = batch_jobs(store, batch_id)
        # a retried job makes an earlier sheet stale: the link shows again when the batch has ended again
        done = bool(jobs) and all(j.status in FINAL_STATES for j in jobs)
        sheet = ensure_contact_sheet(store, settings, batch_id) if done else None
        animations: dict[str, Path | None] = {}
        if done and batch.kind == "turntable":
            animations["gif"] = ensure_animation(store, settings, batch_id, "gif")
            webp = animation_path(settings, batch_id, "webp")
            animations["webp"] = webp if webp.is_file() else None
        return _summary(batch, jobs, sheet, animations)

    return await anyio.to_thread.run_sync(read)


@router.get("/{batch_id}/contact-sheet.png", response_class=FileResponse,
            responses={200: {"content": {"image/png": {}}},
                       404: {"description": "no such batch, or some of its jobs have not ended"}})
async def get_contact_sheet(request: Request, batch_id: str) -> FileResponse:
    store = get_store(request)
    settings = state(request).settings
    sheet = await anyio.to_thread.run_sync(ensure_contact_sheet, store, settings, batch_id)
    if sheet is None:
        raise HTTPException(404, f"batch {batch_id} has no contact sheet yet: it is written when every job "
                                 f"of the batch has ended")
    return FileResponse(sheet, media_type="image/png", filename="contact_sheet.png")


def _no_animation(store: Any, batch_id: str, kind: str) -> str:
    batch = store.get_batch(batch_id)
    if batch.kind != "turntable":
        return (f"batch {batch_id} is a {batch.kind} batch: only turntable batches have an animation "
                f"(its contact sheet is at /v1/batches/{batch_id}/contact-sheet.png)")
    jobs = batch_jobs(store, batch_id)
    ended = sum(j.status in FINAL_STATES for j in jobs)
    if ended < len(jobs) or not jobs:
        return (f"batch {batch_id} has no animation yet: it is written when every job of the batch has ended "
                f"({ended} of {len(jobs)} have)")
    if kind == "webp":
        return (f"batch {batch_id} has no WebP animation: this service cannot write animated WebP (Pillow with "
                f"WebP support is needed); the GIF is at /v1/batches/{batch_id}/animation.gif")
    return f"batch {batch_id} has no animation: it could not be written (see the service log)"


async def _animation(request: Request, batch_id: str, kind: str, media_type: str) -> FileResponse:
    store = get_store(request)
    settings = state(request).settings
    path = await anyio.to_thread.run_sync(ensure_animation, store, settings, batch_id, kind)
    if path is None:
        raise HTTPException(404, await anyio.to_thread.run_sync(_no_animation, store, batch_id, kind))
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
