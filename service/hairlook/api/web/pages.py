"""The artist pages: ``/`` (the job form, wedges and turntables, the job list) and ``/jobs/{id}`` (preview with
exposure, AOVs, metrics, downloads, A/B compare). Jinja2 templates and plain JavaScript / CSS from this package's
templates/ and static/ folders; nothing is loaded from elsewhere, so the pages work offline.

The form is built in the browser from the job JSON Schema embedded in the page (the same document as
``GET /v1/schema/job``), the builtin groom parameters from ``hairlook.schema.sources.GROOM_PARAMS`` and the
turntable options from the batch endpoint's own schema, so defaults, ranges, enums and descriptions have one
source. The pages are not part of the OpenAPI document.
"""

from __future__ import annotations

import hashlib
import re
from functools import lru_cache
from importlib import resources
from typing import Any

import anyio
from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import HTMLResponse, Response
from jinja2 import Environment, PackageLoader, select_autoescape

from hairlook.api.deps import get_store, state
from hairlook.api.routes.batches import _TURNTABLE
from hairlook.schema.job import job_json_schema
from hairlook.schema.sources import BUILTIN_GROOMS, GROOM_PARAMS
from hairlook.store import NotFound

router = APIRouter(include_in_schema=False)

_STATIC_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,100}")
_MEDIA = {".js": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml",
          ".png": "image/png", ".html": "text/html; charset=utf-8", ".json": "application/json"}


@lru_cache(maxsize=1)
def _env() -> Environment:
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
    html = _env().get_template(name).render(
        auth_required=bool(settings.tokens()), page=name.removesuffix(".html"), **context)
    return HTMLResponse(html, status_code=status, headers={"Cache-Control": "no-cache"})


@router.get("/", response_class=HTMLResponse)
async def artist_page(request: Request) -> HTMLResponse:
    return _page("artist.html", request, schema=job_json_schema(), groom_sources=_groom_params(),
                 turntable=_TURNTABLE,
                 limits={"max_wedge_combinations": state(request).settings.max_wedge_combinations})


@router.get("/jobs/{job_id}", response_class=HTMLResponse)
async def job_page(request: Request, job_id: str) -> HTMLResponse:
    store = get_store(request)
    try:
        await anyio.to_thread.run_sync(store.get, job_id)
    except NotFound as e:
        return _page("error.html", request, status=404, title="No such job", message=str(e))
    return _page("job.html", request, job_id=job_id)


@router.get("/static/{name}")
async def static_file(name: str) -> Response:
    found = _static_file(name)
    if found is None:
        raise HTTPException(404, f"no static file {name!r}")
    data, _ = found
    media = next((m for ext, m in _MEDIA.items() if name.endswith(ext)), "application/octet-stream")
    return Response(data, media_type=media, headers={"Cache-Control": "public, max-age=86400"})

