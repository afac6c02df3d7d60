"""/healthz, /metrics and /v1/workers."""

from __future__ import annotations

import json
import time
from typing import Any

import anyio
from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from hairlook.api.deps import StrictJSONRoute, get_store, read_store, state
from hairlook.contract import Health, HealthUnavailable, WorkerList, answer

router = APIRouter(route_class=StrictJSONRoute)

HEALTH_TTL_S = 1.0


@router.get("/healthz", tags=["system"], response_model=Health, response_model_exclude_unset=True,
            responses={503: {"model": HealthUnavailable, "description": "the job store does not answer"}})
async def healthz(request: Request) -> Response:
    """The service and its store, looked at once per HEALTH_TTL_S at most: probes (and floods of them) share one
    round trip to the store, so a health check costs a request, not a query."""
    st = state(request)
    if st.store is None:
        return JSONResponse(answer(HealthUnavailable, {"status": "starting"}), status_code=503)
    now = time.monotonic()
    cached = st.extra.get("health")
    if cached is None or now - cached[0] > HEALTH_TTL_S:
        try:
            await read_store(st.store, st.store.ping)
        except Exception as e:
            body, code = answer(HealthUnavailable, {"status": "unavailable", "detail": f"the job store does not "
                                                    f"answer: {type(e).__name__}"}), 503
        else:
            workers = len(st.pool.workers) if st.pool is not None else 0
            body, code = answer(Health, {"status": "ok", "store": st.store.backend, "workers": workers}), 200
        cached = st.extra["health"] = (now, code, json.dumps(body, separators=(",", ":")).encode())
    return Response(cached[2], status_code=cached[1], media_type="application/json")


@router.get("/metrics", tags=["system"], response_class=Response,
            responses={200: {"content": {CONTENT_TYPE_LATEST: {}}, "description": "Prometheus text format"}})
async def metrics(request: Request) -> Response:
    registry = state(request).metrics.registry
    body = await anyio.to_thread.run_sync(generate_latest, registry)
    return Response(body, media_type=CONTENT_TYPE_LATEST)


@router.get("/v1/workers", tags=["workers"], response_model=WorkerList, response_model_exclude_unset=True)
async def list_workers(request: Request) -> dict[str, Any]:
    store = get_store(request)
    st = state(request)
    local = {w["id"] for w in st.pool.snapshot()} if st.pool is not None else set()
    records = await anyio.to_thread.run_sync(store.list_workers)
    return {"workers": [{**r.to_json(), "embedded": r.id in local} for r in records]}
