"""create_app(settings): the FastAPI app of the render service. Its lifespan opens the job store and starts the
embedded worker pool (``start_workers``), or with HAIRLOOK_QUEUE=celery the dispatcher that feeds distributed
workers (they call /v1/internal); shutdown stops the renders (their jobs go back to the queue) and
closes the store. Every store refusal maps to a 4xx with its one-line reason; nothing a client sends yields 500.
"""

from __future__ import annotations

import logging
import re
from contextlib import asynccontextmanager
from pathlib import Path

import anyio
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import InterfaceError, OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException

from hairlook.api.deps import Invalid, ServiceState
from hairlook.api.events import EventHub
from hairlook.api.metrics import ServiceMetrics
from hairlook.api.routes import assets, batches, benchmarks, internal, jobs, system
from hairlook.api.security import SecurityHeaders
from hairlook.api.submission import OverQuota
from hairlook.api.web import router as web_router
from hairlook.api.web.dashboard import router as dashboard_router
from hairlook.api.web.docs import router as docs_router
from hairlook.batches.sheets import SheetBuilder
from hairlook.config import Settings
from hairlook.contract import ErrorBody
from hairlook.schema.job import JobError
from hairlook.store import (
    IdempotencyConflict,
    InvalidArgument,
    InvalidCursor,
    InvalidTransition,
    NotFound,
    StoreError,
    open_store,
)
from hairlook.worker import WorkerPool, data_dirs
from hairlook.worker.dispatch import CeleryDispatcher
from hairlook.worker.retention import Janitor

log = logging.getLogger("hairlook.api")

API_VERSION = "1"


def _error(status: int, detail: str, **extra) -> JSONResponse:
    return JSONResponse({"detail": detail, **extra}, status_code=status)


def _documented_methods(app: FastAPI, path: str) -> set[str]:
    """The methods the OpenAPI document lists for the paths that match ``path``."""
    table = getattr(app.state, "method_table", None)
    if table is None:
        table = []
        for template, item in app.openapi().get("paths", {}).items():
            pattern = re.sub(r"\\\{[^/]+?\\\}", "[^/]+", re.escape(template))
            table.append((re.compile(f"^{pattern}$"), {m.upper() for m in item}))
        app.state.method_table = table
    return set().union(*(m for rx, m in table if rx.match(path)))


def _install_errors(app: FastAPI) -> None:
    @app.exception_handler(NotFound)
    async def _not_found(request: Request, e: NotFound):
        return _error(404, str(e))

    @app.exception_handler(InvalidTransition)
    async def _transition(request: Request, e: InvalidTransition):
        return _error(409, e.message)

    @app.exception_handler(IdempotencyConflict)
    async def _idem(request: Request, e: IdempotencyConflict):
        key = e.key.partition(":")[2] or e.key   # the client's key, without the service's namespace
        return _error(409, f"Idempotency-Key {key!r} was first used for job {e.job_id} with a different "
                           f"submission (differs in: {', '.join(e.fields)})", job_id=e.job_id)

    @app.exception_handler(Invalid)
    async def _invalid(request: Request, e: Invalid):
        return _error(422, e.detail, errors=e.errors)

    @app.exception_handler(JobError)
    async def _job(request: Request, e: JobError):
        return _error(422, f"invalid job: {e.count} error(s)", errors=e.errors)

    @app.exception_handler(InvalidArgument)
    async def _argument(request: Request, e: InvalidArgument):   # the store's argument checks: one line
        return _error(422, str(e), errors=[str(e)])

    @app.exception_handler(OverQuota)
    async def _quota(request: Request, e: OverQuota):
        return JSONResponse({"detail": e.message}, status_code=429, headers={"Retry-After": "30"})

    @app.exception_handler(InvalidCursor)
    async def _cursor(request: Request, e: InvalidCursor):
        return _error(400, str(e))

    @app.exception_handler(StoreError)
    async def _store(request: Request, e: StoreError):
        return _error(409, str(e))

    @app.exception_handler(OperationalError)
    @app.exception_handler(InterfaceError)
    async def _store_unavailable(request: Request, e: OperationalError | InterfaceError):
        # the database does not answer (PostgreSQL stopped or unreachable, a connection lost): 503 as /healthz,
        # with the error's type only (its message names hosts); the next request after it is back succeeds
        return JSONResponse({"detail": f"the job store does not answer ({type(e.orig or e).__name__}); try "
                                       "again later"}, status_code=503, headers={"Retry-After": "5"})

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, e: StarletteHTTPException):
        headers = dict(e.headers or {})
        if e.status_code == 405:   # Allow: every method of the path, not only those of the first route matched
            methods = _documented_methods(app, request.url.path)
            if methods:
                headers = {k: v for k, v in headers.items() if k.lower() != "allow"}
                headers["Allow"] = ", ".join(sorted(methods))
        return JSONResponse({"detail": e.detail}, status_code=e.status_code, headers=headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, e: RequestValidationError):
        errors = []
        for err in e.errors():
            where = ".".join(str(p) for p in err.get("loc", ()))
            errors.append(f"{where}: {err.get('msg')} (got {err.get('input')!r})")
        return _error(422, "; ".join(errors) or "invalid request", errors=errors)


def _document_errors(app: FastAPI) -> None:
    """The OpenAPI document says what the handlers above send: every 4xx body is hairlook.contract.ErrorBody (as
    the component HTTPValidationError, where FastAPI's own 422s point; not FastAPI's default 422 body), writes may
    be 401, a cursor may be 400, a JSON body may be 400 (malformed)."""
    base = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is not None:
            return app.openapi_schema
        doc = base()
        schemas = doc.setdefault("components", {}).setdefault("schemas", {})
        schemas["HTTPValidationError"] = ErrorBody.model_json_schema()
        schemas.pop("ValidationError", None)
        for path, item in doc.get("paths", {}).items():
            for method, op in item.items():
                responses = op.setdefault("responses", {})
                if method != "get" and not path.startswith("/v1/internal"):
                    responses.setdefault("401", {"description": "no or a bad bearer token (when the service "
                                                                "has HAIRLOOK_API_TOKEN)"})
                if any(p.get("name") == "cursor" for p in op.get("parameters", ())):
                    responses.setdefault("400", {"description": "a cursor that is not a next_cursor of this "
                                                                "listing"})
                if "application/json" in op.get("requestBody", {}).get("content", {}):
                    responses.setdefault("400", {"description": "a body that is not JSON"})
                for status, r in responses.items():
                    if status.startswith("4"):
                        r.setdefault("content", {"application/json": {
                            "schema": {"$ref": "#/components/schemas/HTTPValidationError"}}})
        app.openapi_schema = doc
        return doc

    app.openapi = openapi


def create_app(settings: Settings | None = None, *, start_workers: bool = True,
               workers: int | None = None) -> FastAPI:
    """The service app. ``start_workers`` False: the API only (no embedded pool); ``workers`` overrides
    settings.workers."""
    settings = settings or Settings()
    if settings.queue == "celery" and settings.tokens() and not settings.worker_tokens():
        raise ValueError("HAIRLOOK_WORKER_TOKEN: the celery queue's workers need a token of their own when the API "
                         "has tokens (HAIRLOOK_API_TOKEN); an API token does not open the internal API")
    service = ServiceState(settings=settings)
    service.metrics = ServiceMetrics(service)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        data_dirs(settings)
        service.store = await anyio.to_thread.run_sync(open_store, settings.store_url())
        service.sheets = SheetBuilder(service.store, settings)
        janitor = Janitor.for_service(service.store, settings).start()   # the retention policy
        service.events = EventHub(service.store, data_dirs(settings)["outputs"],
                                  max_streams=settings.max_event_streams,
                                  max_streams_per_client=settings.max_event_streams_per_client)
        log.info("job store: %s; data: %s", service.store.url, Path(settings.data_dir))
        if settings.queue == "celery":
            # distributed workers (hairlook worker) render; this process dispatches, reaps and publishes
            pool = CeleryDispatcher(service.store, settings)
            pool.on_outcome(service.metrics.observe)
            pool.start()
            service.pool = pool
        elif start_workers:
            pool = WorkerPool(service.store, settings, count=workers)
            pool.on_outcome(service.metrics.observe)
            await anyio.to_thread.run_sync(pool.start)
            service.pool = pool
        try:
            yield
        finally:
            if service.pool is not None:
                log.info("stopping the workers")
                await anyio.to_thread.run_sync(service.pool.stop)
            await anyio.to_thread.run_sync(service.sheets.close)
            await anyio.to_thread.run_sync(janitor.stop)
            store, service.store = service.store, None
            store.close()

    app = FastAPI(title="hairlook render service", version=API_VERSION, lifespan=lifespan,
                  description="Submit hair lookdev jobs (the document `hairlook render` reads), follow them, "
                              "download their EXR, metrics and previews. Writes need a bearer token when the "
                              "service has one.",
                  docs_url=None, redoc_url=None)   # /docs is served from the service (api/web/docs.py), no CDN
    app.state.service = service
    app.add_middleware(SecurityHeaders)
    _install_errors(app)
    app.include_router(system.router)
    app.include_router(jobs.router)
    app.include_router(assets.router)
    app.include_router(batches.router)
    app.include_router(internal.router)
    app.include_router(benchmarks.router)
    app.include_router(dashboard_router)   # the CI performance dashboard (/dashboard) and its SVG plots
    app.include_router(web_router)   # the artist pages (/, /jobs/{id}) and their /v1 previews
    app.include_router(docs_router)  # /docs: the API reference
    _document_errors(app)
    return app
