"""The artist web page of the service: ``/`` and ``/jobs/{id}`` (pages.py; templates/ and static/ of this
package, no CDN) and the /v1 endpoints they use (previews.py: the job schema, AOV previews at an exposure, the A/B
difference of two jobs). ``router`` holds both."""

from __future__ import annotations

from fastapi import APIRouter

from hairlook.api.web import pages, previews

router = APIRouter()
router.include_router(previews.router)
router.include_router(pages.router)

__all__ = ["router"]
