"""A small synchronous HTTP client of the render service's /v1 API (httpx), for the command line and scripts.

It talks HTTP only, and reads every answer with the service's own models (hairlook.contract: a ``Job``, a
``JobDetail``, a ``JobList`` page, the events' ``JobEvent``), so the statuses and keys it knows are the service's.
Every failure is one of two exceptions that carry a one-line message: ``Unreachable`` (no connection, or the
connection broke) and ``ApiError`` (the service answered with a 4xx / 5xx, its ``detail`` and ``errors`` kept; or
with a body that does not fit the contract). The bearer token is sent in a header and appears in no message or
repr.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar
from urllib.parse import quote

import httpx
from pydantic import BaseModel, ValidationError

from hairlook.contract import (
    FINAL_STATES,
    ErrorBody,
    Job,
    JobDetail,
    JobEvent,
    JobList,
    JobStatus,
    PreviewEvent,
    parse,
)

M = TypeVar("M", bound=BaseModel)
DEFAULT_TIMEOUT_S = 30.0
# The service sends a keep-alive comment every 15 s on an idle event stream; a stream silent for this long
# has dropped.
EVENTS_READ_TIMEOUT_S = 60.0


class ClientError(Exception):
    """A request that did not succeed (the message is one line, without the token)."""


class Unreachable(ClientError):
    """No connection to the service, or it broke before the answer was complete."""

    def __init__(self, url: str, reason: str):
        self.url, self.reason = url, reason
        super().__init__(f"cannot reach the hairlook service at {url}: {reason}")


class ApiError(ClientError):
    """The service answered ``status`` (4xx / 5xx) with ``detail`` and, for an invalid job, ``errors``."""

    def __init__(self, status: int, detail: str, errors: list[str] | None = None, *, method: str = "",
                 url: str = ""):
        self.status, self.detail, self.errors = status, detail, list(errors or [])
        self.method, self.url = method, url
        super().__init__(f"{status}: {detail}")


def _reason(e: httpx.TransportError) -> str:
    if isinstance(e, httpx.ConnectError):
        text = str(e)
        if "refused" in text.lower():
            return "connection refused (is `hairlook serve` running there?)"
        return f"cannot connect ({text or type(e).__name__})"
    if isinstance(e, httpx.TimeoutException):
        return f"no answer in time ({type(e).__name__})"
    return f"{type(e).__name__}: {e}" if str(e) else type(e).__name__


def _api_error(r: httpx.Response) -> ApiError:
    detail: str = r.reason_phrase or f"HTTP {r.status_code}"
    errors: list[str] = []
    try:   # the service's error body
        known = parse(ErrorBody, r.content)
        return ApiError(r.status_code, known.detail, known.errors or [], method=r.request.method,
                        url=str(r.request.url))
    except ValidationError:
        pass   # a proxy's or another server's answer: whatever it says
    try:
        body = r.json()
    except (ValueError, UnicodeDecodeError):
        body = None
        text = r.text.strip()
        if text:
            detail = text.splitlines()[0][:500]
    if isinstance(body, dict):
        d = body.get("detail")
        if isinstance(d, str):
            detail = d
        elif d is not None:
            detail = json.dumps(d)
        if isinstance(body.get("errors"), list):
            errors = [str(x) for x in body["errors"]]
    return ApiError(r.status_code, detail, errors, method=r.request.method, url=str(r.request.url))


def parse_sse(lines: Iterator[str]) -> Iterator[tuple[str, str]]:
    """(event, data) of each server-sent event in ``lines`` (comments and keep-alives skipped)."""
    event, data = "message", []
    for line in lines:
        if line == "":
            if data:
                yield event, "\n".join(data)
            event, data = "message", []
            continue
        if line.startswith(":"):
            continue
        name, _, value = line.partition(":")
        value = value[1:] if value.startswith(" ") else value
        if name == "event":
            event = value
        elif name == "data":
            data.append(value)
    if data:
        yield event, "\n".join(data)


class HairlookClient:
    """The /v1 API of one service at ``server`` (``http://host:port``), optionally with a bearer token."""

    def __init__(self, server: str, token: str | None = None, *, timeout: float = DEFAULT_TIMEOUT_S):
        self.server = server.rstrip("/")
        headers = {"Accept": "application/json"}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        self._http = httpx.Client(base_url=self.server, headers=headers, timeout=timeout)

    def __repr__(self) -> str:
        return f"HairlookClient({self.server!r})"

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> HairlookClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------ plumbing
    def _request(self, method: str, path: str, **kw) -> httpx.Response:
        try:
            r = self._http.request(method, path, **kw)
        except httpx.TransportError as e:
            raise Unreachable(self.server, _reason(e)) from None
        if r.status_code >= 400:
            raise _api_error(r)
        return r

    def _answer(self, model: type[M], method: str, path: str, **kw) -> M:
        return _parse_answer(model, self._request(method, path, **kw))

    # ------------------------------------------------------------------------------------------ jobs
    def submit(self, body: bytes, *, priority: int | None = None, tags: list[str] | tuple[str, ...] = (),
               requires: str | None = None, time_limit_s: float | None = None, max_attempts: int | None = None,
               idempotency_key: str | None = None) -> tuple[Job, bool]:
        """POST /v1/jobs with ``body`` (a job document's bytes, sent as they are). Returns (the job, created):
        created is False for an Idempotency-Key replay (the job first submitted with the key)."""
        params: list[tuple[str, str]] = []
        if priority is not None:
            params.append(("priority", str(priority)))
        params += [("tag", t) for t in tags]
        if requires is not None:
            params.append(("requires", requires))
        if time_limit_s is not None:
            params.append(("time_limit_s", repr(float(time_limit_s))))
        if max_attempts is not None:
            params.append(("max_attempts", str(max_attempts)))
        headers = {"Content-Type": "application/json"}
        if idempotency_key is not None:
            headers["Idempotency-Key"] = idempotency_key
        r = self._request("POST", "/v1/jobs", content=body, params=params, headers=headers)
        return _parse_answer(Job, r), r.status_code == 201

    def get_job(self, job_id: str) -> JobDetail:
        return self._answer(JobDetail, "GET", f"/v1/jobs/{_seg(job_id)}")

    def cancel_job(self, job_id: str) -> Job:
        return self._answer(Job, "POST", f"/v1/jobs/{_seg(job_id)}/cancel")

    def list_page(self, *, status: JobStatus | None = None, tag: str | None = None, batch: str | None = None,
                  cursor: str | None = None, limit: int = 50) -> tuple[list[Job], str | None]:
        """One page of GET /v1/jobs: (jobs, next cursor or None)."""
        params = {k: v for k, v in (("status", status), ("tag", tag), ("batch", batch), ("cursor", cursor))
                  if v is not None}
        page = self._answer(JobList, "GET", "/v1/jobs", params={**params, "limit": str(limit)})
        return page.jobs, page.next_cursor

    def iter_jobs(self, *, status: JobStatus | None = None, tag: str | None = None, batch: str | None = None,
                  limit: int | None = 50, page_size: int = 100) -> Iterator[Job]:
        """Jobs newest first across pages (following next_cursor), at most ``limit`` of them (None: all)."""
        cursor, seen = None, 0
        while True:
            want = page_size if limit is None else min(page_size, limit - seen)
            if want <= 0:
                return
            jobs, cursor = self.list_page(status=status, tag=tag, batch=batch, cursor=cursor, limit=want)
            for j in jobs:
                yield j
                seen += 1
            if not cursor or not jobs:
                return

    def events(self, job_id: str) -> Iterator[tuple[str, JobEvent | PreviewEvent]]:
        """The job's server-sent events as (event, data) until the stream ends (after a final status): ``status``
        and ``progress`` events as JobEvents, ``preview`` events as PreviewEvents (others, and data that does not
        fit, are skipped). A dropped stream raises Unreachable; a 404 raises ApiError before the first event."""
        timeout = httpx.Timeout(DEFAULT_TIMEOUT_S, read=EVENTS_READ_TIMEOUT_S)
        try:
            with self._http.stream("GET", f"/v1/jobs/{_seg(job_id)}/events", timeout=timeout,
                                   headers={"Accept": "text/event-stream"}) as r:
                if r.status_code >= 400:
                    r.read()
                    raise _api_error(r)
                for event, data in parse_sse(r.iter_lines()):
                    model = _EVENTS.get(event)
                    if model is None:
                        continue
                    try:
                        yield event, parse(model, data)
                    except ValidationError:
                        continue
        except httpx.TransportError as e:
            raise Unreachable(self.server, _reason(e)) from None

    def download(self, path: str, dest: Path) -> Path:
        """GET ``path`` (a job's output URL path) into ``dest``, through a temporary name in its folder."""
        dest = Path(dest)
        dest.parent.mkdir(parents=True, exist_ok=True)
        part = dest.with_name(f".{dest.name}.part")
        try:
            with self._http.stream("GET", path) as r:
                if r.status_code >= 400:
                    r.read()
                    raise _api_error(r)
                with open(part, "wb") as f:
                    for chunk in r.iter_bytes(1 << 20):
                        f.write(chunk)
            os.replace(part, dest)
        except httpx.TransportError as e:
            raise Unreachable(self.server, _reason(e)) from None
        finally:
            part.unlink(missing_ok=True)
        return dest

    def wait(self, job_id: str, on_update: Callable[[JobEvent | JobDetail], None] | None = None, *,
             poll_s: float = 0.5, reconnect_s: float = 30.0) -> JobDetail:
        """Follow the job until it is final and return it as GET /v1/jobs/{id} shows it then. Updates (the
        status and progress events, or the polled job) come from the event stream; once it drops, from polling
        the job (a service that stays unreachable for ``reconnect_s`` seconds raises Unreachable)."""
        notify = on_update or (lambda _job: None)
        try:
            for _event, data in self.events(job_id):
                if not isinstance(data, JobEvent):
                    continue
                notify(data)
                if data.status in FINAL_STATES:
                    return self.get_job(job_id)
        except Unreachable:
            pass
        down_since: float | None = None
        while True:
            try:
                job = self.get_job(job_id)
            except Unreachable:
                now = time.monotonic()
                down_since = now if down_since is None else down_since
                if now - down_since > reconnect_s:
                    raise
                time.sleep(min(2.0, max(poll_s, 0.1)))
                continue
            down_since = None
            notify(job)
            if job.status in FINAL_STATES:
                return job
            time.sleep(poll_s)


_EVENTS: dict[str, type[JobEvent] | type[PreviewEvent]] = {"status": JobEvent, "progress": JobEvent,
                                                           "preview": PreviewEvent}


def _parse_answer(model: type[M], r: httpx.Response) -> M:
    """A 2xx answer as ``model`` (ApiError when it is not JSON or does not fit: not this service, or another
    version of its contract)."""
    try:
        return parse(model, r.content)
    except ValidationError as e:
        first = e.errors()[0] if e.error_count() else {}
        where = ".".join(str(p) for p in first.get("loc", ())) or "the body"
        raise ApiError(r.status_code, f"the answer to {r.request.method} {r.request.url.path} is not a "
                                      f"{model.__name__} of this service's API ({where}: {first.get('msg', e)})",
                       method=r.request.method, url=str(r.request.url)) from None


def _seg(text: str) -> str:
    """One URL path segment (a job id typed by a user may hold anything)."""
    return quote(text, safe="")
