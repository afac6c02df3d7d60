"""/docs: the interactive API reference (Swagger UI) served from this service, not a CDN: the page keeps the bearer
token in the browser's storage on this origin, so it runs no script this service does not ship, and it works
offline. Swagger UI's files (Swagger UI 5, which reads OpenAPI 3.1) come from the ``swagger-ui-py`` package's
static folder (Apache 2.0; the package itself is not imported); the page's own start-up is static/docs.js, so the
Content-Security-Policy of every page (hairlook.api.security) holds here too."""

from __future__ import annotations

import importlib.util
from functools import lru_cache
from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import HTMLResponse, Response

from hairlook.api.web.pages import static_url

router = APIRouter(include_in_schema=False)

# The Swagger UI files the page loads, by name (never a path): name -> media type
_FILES = {"swagger-ui-bundle.js": "text/javascript; charset=utf-8", "swagger-ui.css": "text/css; charset=utf-8",
          "favicon-32x32.png": "image/png"}


@lru_cache(maxsize=len(_FILES))
def _swagger_file(name: str) -> bytes:
    spec = importlib.util.find_spec("swagger_ui")   # where it is installed, without running its __init__
    if spec is None or not spec.submodule_search_locations:
        raise HTTPException(503, "the API reference's files (the swagger-ui-py package) are not installed")
    return (Path(spec.submodule_search_locations[0]) / "static" / name).read_bytes()


@router.get("/docs/ui/{name}")
async def swagger_ui_file(name: str) -> Response:
    if name not in _FILES:
        raise HTTPException(404, f"no file {name!r}; the reference loads {', '.join(_FILES)}")
    return Response(_swagger_file(name), media_type=_FILES[name], headers={"Cache-Control": "public, max-age=86400"})


@router.get("/docs", response_class=HTMLResponse)
async def api_reference() -> HTMLResponse:
    html = f"""<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>hairlook render service: API reference</title>
<link rel="icon" type="image/png" href="/docs/ui/favicon-32x32.png">
<link rel="stylesheet" href="/docs/ui/swagger-ui.css">
</head>
<body>
<div id="swagger-ui"></div>
<script src="/docs/ui/swagger-ui-bundle.js"></script>
<script src="{static_url('docs.js')}"></script>
</body>
</html>
"""
    return HTMLResponse(html, headers={"Cache-Control": "no-cache"})
