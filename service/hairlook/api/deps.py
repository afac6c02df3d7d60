"""What the routes share: the service state on ``app.state`` and the bearer-token check of writes."""

from __future__ import annotations

import hashlib
import hmac
from dataclasses import dataclass, field
from typing import Any

from fastapi import HTTPException, Request

from hairlook.config import Settings
from hairlook.store import Store
from hairlook.worker import WorkerPool
from hairlook.worker.dispatch import CeleryDispatcher


@dataclass
class ServiceState:
    settings: Settings
    store: Store | None = None
    pool: WorkerPool | CeleryDispatcher | None = None   # who renders: embedded threads, or Celery workers
    metrics: Any = None
    extra: dict[str, Any] = field(default_factory=dict)


def state(request: Request) -> ServiceState:
    return request.app.state.service


def get_store(request: Request) -> Store:
    st = state(request).store
    if st is None:
        raise HTTPException(503, "the job store is not open (the service is starting or stopping)")
    return st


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


def client_namespace(request: Request) -> str:
    """Who is writing, for namespacing Idempotency-Keys: a digest of the bearer token when the service has
    tokens (two clients' equal keys never meet), else "public". Call after require_writer."""
    if not state(request).settings.tokens():
        return "public"
    given = request.headers.get("authorization", "").partition(" ")[2].strip()
    return "t" + hashlib.sha256(given.encode()).hexdigest()[:16]


def require_worker(request: Request) -> None:
    """The /v1/internal routes need a worker token (worker_token, else an api_token) when the service has
    one: 401 otherwise. Compared in constant time, never echoed or logged."""
    tokens = state(request).settings.worker_tokens()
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
