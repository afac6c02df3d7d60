"""The artist pages: ``/`` (the job form, wedges and turntables, the job list) and ``/jobs/{id}`` (preview with
exposure, AOVs, metrics, downloads, A/B compare). Jinja2 templates and plain JavaScript / CSS from this package's
templates/ and static/ folders; nothing is loaded from elsewhere, so the pages work offline.

The form is built in the browser from the job JSON Schema embedded in the page (the same document as
``GET /v1/schema/job``), the builtin groom parameters from ``hairlook.schema.sources.GROOM_PARAMS`` and the
turntable options from the batch endpoint's own schema, so defaults, ranges, enums and descriptions have one
source. The lights are a list of the schema's light union (a card per light, its fields those of its type).

``POST /ui/lights`` (for the page) validates the lighting of a job document (``scene.camera``, ``scene.lights``,
``scene.rig``, ``scene.environment``; nothing else is read) with the job schema itself and answers
``{"lights": [...]}``, the lights the job would render: its own, then the ones scene.rig expands into. The page
lists them and, for a job with a rig, submits that list, so the job document names exactly the lights rendered.
An invalid lighting is answered ``{"errors": [...]}``, the job's own error lines (a 200: the answer of a check
the page makes while the artist types). The pages are not part of the OpenAPI document.
"""

from __future__ import annotations

import hashlib
import re
from functools import lru_cache
from importlib import resources
from typing import Any

import anyio
from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import HTMLResponse, JSONResponse, Response
from jinja2 import Environment, PackageLoader, select_autoescape

from hairlook.api.deps import StrictJSONRoute, get_store, read_json, state
from hairlook.batches.turntable import SPEC_SCHEMA as TURNTABLE_SCHEMA
from hairlook.contract import job_statuses
from hairlook.schema.job import JobError, job_json_schema, validate_job
from hairlook.schema.sources import BUILTIN_GROOMS, GROOM_PARAMS
from hairlook.store import NotFound

router = APIRouter(include_in_schema=False, route_class=StrictJSONRoute)

_STATIC_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,100}")
_MEDIA = {".js": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml",
          ".png": "image/png", ".html": "text/html; charset=utf-8", ".json": "application/json"}


@lru_cache(maxsize=1)
def templates() -> Environment:
    """The pages' Jinja environment (templates/, autoescaped; ``static(NAME)`` gives a file's cache-busting URL)."""
    env = Environment(loader=PackageLoader("hairlook.api.web", "templates"), autoescape=select_autoescape(),
                      trim_blocks=True, lstrip_blocks=True)
    env.globals["static"] = static_url
    env.policies["json.dumps_kwargs"] = {"sort_keys": False}   # keep the schema's field order
    return env


def _static_dir():
    return resources.files("hairlook.api.web") / "static"


@lru_cache(maxsize=64)
def _static_file(name: str) -> tuple[bytes, str] | None:
    if not _STATIC_NAME.fullmatch(name) or ".." in name:
        return None
    f = _static_dir() / name
    if not f.is_file():
        return None
    data = f.read_bytes()
    return data, hashlib.sha256(data).hexdigest()[:12]


def static_url(name: str) -> str:
    """/static/NAME?v=<content hash>, so a changed file is never served from a stale cache."""
    found = _static_file(name)
    return f"/static/{name}" + (f"?v={found[1]}" if found else "")


def _groom_params() -> dict[str, Any]:
    out = {}
    for key, (typ, default, lo, lo_incl, hi) in GROOM_PARAMS.items():
        out[key] = {"type": "integer" if typ is int else "number", "default": default,
                    ("minimum" if lo_incl else "exclusiveMinimum"): lo, "maximum": hi}
    return {"names": list(BUILTIN_GROOMS), "params": out}


def _page(name: str, request: Request, status: int = 200, **context: Any) -> HTMLResponse:
    settings = state(request).settings
    html = templates().get_template(name).render(
        auth_required=bool(settings.tokens()), page=name.removesuffix(".html"), job_statuses=job_statuses(),
        **context)
    return HTMLResponse(html, status_code=status, headers={"Cache-Control": "no-cache"})


@router.get("/", response_class=HTMLResponse)
async def artist_page(request: Request) -> HTMLResponse:
    return _page("artist.html", request, schema=job_json_schema(), groom_sources=_groom_params(),
                 turntable=TURNTABLE_SCHEMA,
                 limits={"max_wedge_combinations": state(request).settings.max_wedge_combinations})


@router.get("/jobs/{job_id}", response_class=HTMLResponse)
async def job_page(request: Request, job_id: str) -> HTMLResponse:
    store = get_store(request)
    try:
        await anyio.to_thread.run_sync(store.get, job_id)
    except NotFound as e:
        return _page("error.html", request, status=404, title="No such job", message=str(e))
    return _page("job.html", request, job_id=job_id)


LIGHTING_KEYS = ("camera", "lights", "rig", "environment")


def lighting_of(document: Any) -> dict[str, Any]:
    """The lights a job document renders (its own, then its rig's), as the validated job lists them; raises
    JobError for an invalid lighting. Only scene.camera / lights / rig / environment are read."""
    scene = document.get("scene") if isinstance(document, dict) else None
    if not isinstance(scene, dict):
        scene = {}
    job = validate_job({"scene": {k: scene[k] for k in LIGHTING_KEYS if k in scene}})
    return {"lights": [light.model_dump(mode="json") for light in job.scene.lights]}


@router.post("/ui/lights")
async def lights_of_a_document(request: Request) -> Response:
    document = await read_json(request, what="the job document")
    try:
        return JSONResponse(lighting_of(document))
    except JobError as e:
        # a check's answer, not a refused request: the page asks while the artist types (no console noise)
        return JSONResponse({"detail": f"invalid lighting: {e.count} error(s)", "errors": e.errors})


@router.get("/static/{name}")
async def static_file(name: str) -> Response:
    found = _static_file(name)
    if found is None:
        raise HTTPException(404, f"no static file {name!r}")
    data, _ = found
    media = next((m for ext, m in _MEDIA.items() if name.endswith(ext)), "application/octet-stream")
    return Response(data, media_type=media, headers={"Cache-Control": "public, max-age=86400"})

