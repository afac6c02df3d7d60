"""What the routes share: the service state on ``app.state``, the bearer-token checks, and the one reader of JSON
bodies.

Every JSON body, whether a route reads it itself (a job, a batch, a benchmark run) or FastAPI validates it against a
pydantic model (the /v1/internal routes), is read by ``read_json``: ``application/json`` only (charset UTF-8 when
one is named; 415 otherwise), at most a limit of bytes (413, from Content-Length before anything is read, or while
reading), and parsed by the job schema's strict parser (``hairlook.schema.job.parse_job_json``: no duplicate keys,
NaN, Infinity, integers of more than 64 digits or nesting deeper than the schema allows; 400 naming the problem).
So a body the CLI's ``hairlook job validate`` refuses is refused over HTTP for the same reason."""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import anyio
from fastapi import HTTPException, Request
from fastapi.routing import APIRoute

from hairlook.config import Settings
from hairlook.schema.job import JobError, parse_job_json
from hairlook.store import Store
from hairlook.worker import WorkerPool
from hairlook.worker.dispatch import CeleryDispatcher
from hairlook.worker.retention import disk_refusal

T = TypeVar("T")


@dataclass
class ServiceState:
    settings: Settings
    store: Store | None = None
    pool: WorkerPool | CeleryDispatcher | None = None   # who renders: embedded threads, or Celery workers
    metrics: Any = None
    sheets: Any = None        # hairlook.batches.sheets.SheetBuilder: batch sheets made in the background
    events: Any = None        # hairlook.api.events.EventHub: every job event stream fed from one poller
    extra: dict[str, Any] = field(default_factory=dict)


def state(request: Request) -> ServiceState:
    return request.app.state.service


def get_store(request: Request) -> Store:
    st = state(request).store
    if st is None:
        raise HTTPException(503, "the job store is not open (the service is starting or stopping)")
    return st


async def read_store(store: Store, fn: Callable[..., T], *args: Any) -> T:
    """Run a store read for a route. On SQLite it runs right here: a read of the local file in WAL mode never waits
    for a writer and takes well under a millisecond, less than the hop to a worker thread and back, which was most
    of a read route's time. On PostgreSQL (a network round trip) it runs in a worker thread. Writes always go to a
    thread (anyio.to_thread), whatever the backend: a SQLite writer may wait for the lock."""
    if store.backend == "sqlite":
        return fn(*args)
    return await anyio.to_thread.run_sync(lambda: fn(*args))


def require_writer(request: Request) -> None:
    """Writes need 'Authorization: Bearer <token>' when api_token is set (401 otherwise). The token is
    compared in constant time and never echoed or logged."""
    tokens = state(request).settings.tokens()
    if not tokens:
        return
    header = request.headers.get("authorization", "")
    scheme, _, given = header.partition(" ")
    given = given.strip()
    if scheme.lower() == "bearer" and given:
        ok = False
        for t in tokens:
            ok |= hmac.compare_digest(given.encode(), t.encode())
        if ok:
            return
    detail = ("a bearer token is required for this request (Authorization: Bearer <token>)" if not header
              else "the bearer token is not valid")
    raise HTTPException(401, detail, headers={"WWW-Authenticate": "Bearer"})


def require_disk_space(request: Request) -> None:
    """New work (a job, a batch, an upload) needs room: 507 with the reason while the data directory's disk has
    less than min_free_bytes free (hairlook.worker.retention.disk_refusal; one statvfs)."""
    line = disk_refusal(state(request).settings)
    if line is not None:
        raise HTTPException(507, line)


def client_namespace(request: Request) -> str:
    """Who is writing, for namespacing Idempotency-Keys: a digest of the bearer token when the service has
    tokens (two clients' equal keys never meet), else "public". Call after require_writer."""
    if not state(request).settings.tokens():
        return "public"
    given = request.headers.get("authorization", "").partition(" ")[2].strip()
    return "t" + hashlib.sha256(given.encode()).hexdigest()[:16]


def stream_client(request: Request) -> str:
    """Who holds a long-lived stream, for its per-client bound: the bearer token's namespace when the request
    carries one, else the peer address (a proxy in front makes every client one: bound it there)."""
    given = request.headers.get("authorization", "").partition(" ")[2].strip()
    if given:
        return "t" + hashlib.sha256(given.encode()).hexdigest()[:16]
    return "ip:" + (request.client.host if request.client else "?")


def require_worker(request: Request) -> None:
    """The /v1/internal routes exist on the celery queue only (404 on the embedded one: its workers are threads
    of the service) and need a worker token (worker_token; never an API token) when the service has one: 401
    otherwise. Compared in constant time, never echoed or logged."""
    settings = state(request).settings
    if settings.queue != "celery":
        raise HTTPException(404, "the internal API is off: this service renders with its embedded workers "
                                 "(HAIRLOOK_QUEUE=embedded)")
    tokens = settings.worker_tokens()
    if not tokens:
        return
    scheme, _, given = request.headers.get("authorization", "").partition(" ")
    given = given.strip()
    ok = False
    if scheme.lower() == "bearer" and given:
        for t in tokens:
            ok |= hmac.compare_digest(given.encode(), t.encode())
    if not ok:
        raise HTTPException(401, "a worker token is required for this request (Authorization: Bearer <token>)",
                            headers={"WWW-Authenticate": "Bearer"})


class Invalid(Exception):
    """A request the service refuses as invalid (422): ``detail`` one line, ``errors`` one line per problem
    (field, value, what is allowed). The app's handler answers it; routes raise it instead of building 422s."""

    def __init__(self, detail: str, errors: list[str] | None = None):
        super().__init__(detail)
        self.detail = detail
        self.errors = list(errors) if errors is not None else [detail]


# ---------------------------------------------------------------------------------------------------- JSON bodies
JSON_MEDIA = "application/json"


def json_media_error(content_type: str | None, what: str) -> str | None:
    """Why a Content-Type is not accepted for a JSON body (None: it is): application/json, with at most a
    charset parameter naming UTF-8."""
    text = (content_type or "").strip()
    media, _, params = text.partition(";")
    if media.strip().lower() != JSON_MEDIA:
        return f"{what} must be sent as {JSON_MEDIA}, not {text or 'no content type'!r}"
    for param in params.split(";"):
        name, _, value = param.partition("=")
        name, value = name.strip().lower(), value.strip().strip('"').lower()
        if not name:
            continue
        if name != "charset" or value not in ("utf-8", "utf8"):
            return f"{what} must be sent as {JSON_MEDIA} (UTF-8), not {text!r}"
    return None


async def read_body(request: Request, limit: int, what: str = "the request body") -> bytes:
    """The body, at most ``limit`` bytes: 413 from a larger Content-Length before anything is read, or as soon
    as the stream passes the limit; 400 for a Content-Length that is not a number."""
    declared = request.headers.get("content-length")
    if declared is not None:
        if not declared.strip().isdigit():
            raise HTTPException(400, f"Content-Length {declared[:40]!r} is not a number")
        if int(declared) > limit:
            raise HTTPException(413, f"{what} is {int(declared)} bytes; at most {limit} are accepted")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise HTTPException(413, f"{what} is over {limit} bytes; at most {limit} are accepted")
        chunks.append(chunk)
    return b"".join(chunks)


def parse_json_body(body: bytes, what: str = "the request body") -> Any:
    """``body`` parsed by the job schema's strict parser; 400 with the one line it refuses with."""
    if not body.strip():
        raise HTTPException(400, f"{what} is empty; send a JSON object")
    try:
        return parse_job_json(body, max_bytes=len(body))
    except JobError as e:
        line = e.errors[0] if e.errors else "not JSON"
        for prefix in ("<json>: ", "<file>: "):
            line = line.removeprefix(prefix)
        raise HTTPException(400, f"malformed JSON: {line}") from None


def body_limit(request: Request) -> int:
    """The largest JSON body the service reads (max_job_bytes: a job is the largest body there is)."""
    return state(request).settings.max_job_bytes


async def read_json(request: Request, *, limit: int | None = None, what: str = "the request body") -> Any:
    """A JSON body, read and parsed strictly (the module's docstring): 415, 413 or 400 with the reason."""
    refused = json_media_error(request.headers.get("content-type"), what)
    if refused:
        raise HTTPException(415, refused)
    return parse_json_body(await read_body(request, body_limit(request) if limit is None else limit, what), what)


class StrictJSONRequest(Request):
    """A request whose ``json()`` is ``read_json``: FastAPI's body parsing of pydantic-model bodies goes through
    the same reader as the routes that read their body themselves."""

    async def json(self) -> Any:
        if not hasattr(self, "_json"):
            self._json = await read_json(self)
        return self._json


class StrictJSONRoute(APIRoute):
    """The route class of every router: its requests are StrictJSONRequests."""

    def get_route_handler(self):
        handler = super().get_route_handler()

        async def strict(request: Request):
            return await handler(StrictJSONRequest(request.scope, request.receive))

        return strict
