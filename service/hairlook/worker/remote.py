"""A distributed worker's view of the service: the API's /v1/internal routes over HTTP (httpx), with the worker
token. ``ApiPort`` is the JobPort of hairlook.worker.attempt for a job claimed this way; outputs are uploaded
(multipart) and published by the API, so a worker needs no database and no shared output folder.

Calls that report an outcome are retried for a while when the API does not answer (it may be restarting);
a heartbeat is not (the next one follows soon, and a lease outlives several missed beats). Every answer is read
with the API's own models (hairlook.contract): a body that does not fit them is an ApiMismatch, never a guess.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import httpx
from pydantic import BaseModel, ValidationError

from hairlook.contract import (
    AttemptOutcome,
    ClaimAnswer,
    ClaimAsset,
    ErrorBody,
    JobStatus,
    LeaseAnswer,
    ReuseAnswer,
    WorkerKnown,
    WorkerRegistered,
    parse,
)
from hairlook.schema.sources import ASSET_PREFIX
from hairlook.store import Heartbeat
from hairlook.worker.attempt import strip_non_outputs
from hairlook.worker.reuse import Reused

log = logging.getLogger("hairlook.worker.remote")
M = TypeVar("M", bound=BaseModel)

REPORT_RETRY_S = 120.0        # how long an outcome report keeps trying to reach the API
PREVIEW_TIMEOUT_S = 10.0      # a progress preview is sent once, never retried: the next one follows


class ApiUnavailable(RuntimeError):
    """The API did not answer (or answered 5xx) for longer than the call may wait."""


class ApiMismatch(RuntimeError):
    """The API answered with a body that is not its contract's (another version of the service?)."""


def _answer(model: type[M], r: httpx.Response, what: str) -> M:
    try:
        return parse(model, r.content)
    except ValidationError as e:
        raise ApiMismatch(f"{what}: the API's answer is not a {model.__name__} ({e.error_count()} error(s): "
                          f"{e.errors()[0].get('msg') if e.error_count() else e})") from None


@dataclass(frozen=True)
class ClaimedJob:
    """What a worker knows of the job it claimed (the API's claim answer)."""

    id: str
    document: Any
    attempts: int
    max_attempts: int
    time_limit_s: float | None
    lease_s: float
    assets: tuple[ClaimAsset, ...]


class ApiClient:
    def __init__(self, server: str, token: str | None, *, timeout: float = 30.0):
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.server = server.rstrip("/")
        self.http = httpx.Client(base_url=self.server, headers=headers, timeout=timeout)

    def close(self) -> None:
        self.http.close()

    # ---- transport
    def _call(self, method: str, url: str, *, retry_s: float = 0.0, ok=(200,), **kw) -> httpx.Response:
        deadline = time.monotonic() + retry_s
        delay = 0.2
        while True:
            try:
                r = self.http.request(method, url, **kw)
                if r.status_code < 500 or time.monotonic() >= deadline:
                    if r.status_code >= 500:
                        raise ApiUnavailable(f"{method} {url}: {r.status_code} {r.text[:300]}")
                    return r
            except httpx.TransportError as e:
                if time.monotonic() >= deadline:
                    raise ApiUnavailable(f"{method} {self.server}{url}: {type(e).__name__}: {e}") from e
            time.sleep(delay)
            delay = min(2.0, delay * 2)

    @staticmethod
    def _detail(r: httpx.Response) -> str:
        try:
            return parse(ErrorBody, r.content).detail
        except ValidationError:
            return r.text[:300]

    # ---- workers
    def register(self, worker_id: str, *, name: str, devices: list[dict[str, Any]],
                 queues: list[str]) -> WorkerRegistered:
        r = self._call("POST", f"/v1/internal/workers/{worker_id}",
                       json={"name": name, "devices": devices, "queues": queues})
        if r.status_code != 200:
            raise RuntimeError(f"the API refused this worker's registration: {r.status_code} {self._detail(r)}")
        return _answer(WorkerRegistered, r, f"registration of {worker_id}")

    def worker_heartbeat(self, worker_id: str, current_job: str | None) -> bool:
        r = self._call("POST", f"/v1/internal/workers/{worker_id}/heartbeat", json={"current_job": current_job})
        return r.status_code == 200 and _answer(WorkerKnown, r, f"heartbeat of {worker_id}").known

    # ---- jobs
    def claim(self, job_id: str, worker_id: str, capabilities: list[str]) -> ClaimedJob | None:
        """The job, leased to ``worker_id``; None when it cannot be claimed (a stale or duplicate message)."""
        r = self._call("POST", f"/v1/internal/jobs/{job_id}/claim", retry_s=REPORT_RETRY_S,
                       json={"worker_id": worker_id, "capabilities": capabilities})
        if r.status_code in (404, 409):
            log.info("job %s not claimed: %s", job_id, self._detail(r))
            return None
        if r.status_code != 200:
            raise RuntimeError(f"claim of job {job_id}: {r.status_code} {self._detail(r)}")
        body = _answer(ClaimAnswer, r, f"claim of job {job_id}")
        j = body.job
        return ClaimedJob(j.id, j.document, j.attempts, j.max_attempts, j.time_limit_s, float(body.lease_s),
                          tuple(body.assets))

    def heartbeat(self, job_id: str, worker_id: str, lease_s: float, progress: float | None = None) -> Heartbeat:
        r = self._call("POST", f"/v1/internal/jobs/{job_id}/heartbeat",
                       json={"worker_id": worker_id, "progress": progress})
        if r.status_code != 200:
            raise ApiUnavailable(f"heartbeat of job {job_id}: {r.status_code} {self._detail(r)}")
        body = _answer(LeaseAnswer, r, f"heartbeat of job {job_id}")
        return Heartbeat(held=body.held, cancel_requested=body.cancel_requested)

    def _status(self, r: httpx.Response, what: str) -> JobStatus | None:
        if r.status_code != 200:
            raise RuntimeError(f"{what}: {r.status_code} {self._detail(r)}")
        return _answer(AttemptOutcome, r, what).status

    def fail(self, job_id: str, worker_id: str, error: str, kind: str, transient: bool,
             seconds: float = 0.0) -> JobStatus | None:
        r = self._call("POST", f"/v1/internal/jobs/{job_id}/fail", retry_s=REPORT_RETRY_S,
                       json={"worker_id": worker_id, "error": error, "kind": kind, "transient": transient,
                             "seconds": seconds})
        return self._status(r, f"failure report of job {job_id}")

    def canceled(self, job_id: str, worker_id: str, seconds: float = 0.0) -> bool:
        r = self._call("POST", f"/v1/internal/jobs/{job_id}/canceled", retry_s=REPORT_RETRY_S,
                       json={"worker_id": worker_id, "seconds": seconds})
        return self._status(r, f"cancel report of job {job_id}") is JobStatus.canceled

    def upload_result(self, job_id: str, attempt: int, worker_id: str, work: Path, timings: dict[str, Any],
                      device: str | None, seconds: float) -> JobStatus | None:
        """Upload every file under ``work`` and publish them as the job's result."""
        files = sorted(p for p in work.rglob("*") if p.is_file())
        names = [p.relative_to(work).as_posix() for p in files]
        data = {"worker_id": worker_id, "attempt": str(attempt), "timings": json.dumps(timings),
                "manifest": json.dumps(names), "seconds": repr(float(seconds))}
        if device:
            data["device"] = device
        deadline = time.monotonic() + REPORT_RETRY_S
        while True:
            handles = [open(p, "rb") for p in files]
            try:
                r = self._call("POST", f"/v1/internal/jobs/{job_id}/result", data=data,
                               files=[("files", (n, h, "application/octet-stream"))
                                      for n, h in zip(names, handles, strict=True)])
            except ApiUnavailable:
                if time.monotonic() >= deadline:
                    raise
                time.sleep(1.0)
                continue
            finally:
                for h in handles:
                    h.close()
            return self._status(r, f"result of job {job_id}")

    def upload_preview(self, job_id: str, attempt: int, worker_id: str, png: bytes, info: dict[str, Any]) -> bool:
        """Send a progress preview of the running attempt (PNG bytes; info: samples, spp, batch, width, height,
        seq). False when the API refused it (the lease is gone, the job ended); an unreachable API raises."""
        params = {"worker_id": worker_id, "attempt": attempt,
                  **{k: int(info[k]) for k in ("samples", "spp", "batch", "width", "height", "seq") if k in info}}
        try:
            r = self.http.post(f"/v1/internal/jobs/{job_id}/preview", params=params, content=png,
                               headers={"Content-Type": "image/png"}, timeout=PREVIEW_TIMEOUT_S)
        except httpx.TransportError as e:
            raise ApiUnavailable(f"preview of job {job_id}: {type(e).__name__}: {e}") from e
        if r.status_code != 200:
            log.info("preview of job %s not taken: %s %s", job_id, r.status_code, self._detail(r))
            return False
        return True

    def reuse(self, job_id: str, attempt: int, worker_id: str, key: str, seconds: float) -> Reused | None:
        """Ask the API to answer the job from an earlier result with reuse key ``key`` (hairlook.worker.reuse).
        None: there is none (render it); else the job's new status and the job whose result it got."""
        r = self._call("POST", f"/v1/internal/jobs/{job_id}/reuse", retry_s=REPORT_RETRY_S,
                       json={"worker_id": worker_id, "attempt": attempt, "reuse_key": key, "seconds": seconds})
        if r.status_code == 409:        # the lease is lost: whatever this worker does is discarded
            return Reused(None, "")
        if r.status_code != 200:
            raise RuntimeError(f"reuse lookup of job {job_id}: {r.status_code} {self._detail(r)}")
        body = _answer(ReuseAnswer, r, f"reuse lookup of job {job_id}")
        if not body.reused_from:
            return None
        return Reused(body.status, body.reused_from)

    def fetch_asset(self, asset: ClaimAsset, cache: Path) -> Path:
        """The uploaded asset in the worker's cache (downloaded once; its SHA-256 is its id)."""
        ident, filename = asset.id, asset.file
        if "/" in filename or filename.startswith(".") or not filename.startswith(ident):
            raise RuntimeError(f"asset {ident}: unexpected file name {filename!r}")
        dest = cache / filename
        if dest.is_file():
            return dest
        cache.mkdir(parents=True, exist_ok=True)
        part = cache / f".{filename}.{os.getpid()}.part"
        digest = hashlib.sha256()
        with self.http.stream("GET", f"/v1/assets/{ident}/content") as r:
            if r.status_code != 200:
                raise RuntimeError(f"asset {ident}: {r.status_code} {r.read()[:300]!r}")
            with open(part, "wb") as f:
                for chunk in r.iter_bytes(1 << 20):
                    digest.update(chunk)
                    f.write(chunk)
        if digest.hexdigest() != ident:
            part.unlink(missing_ok=True)
            raise RuntimeError(f"asset {ident}: the download's SHA-256 is {digest.hexdigest()}")
        os.replace(part, dest)
        return dest


def localize_assets(document: Any, files: dict[str, Path]) -> Any:
    """``asset:ID[?query]`` groom and mesh sources -> ``file:<cached file>[?query]``."""
    if not isinstance(document, dict) or not isinstance(document.get("scene"), dict):
        return document
    out = json.loads(json.dumps(document))
    for key in ("grooms", "meshes"):
        for item in out["scene"].get(key) or []:
            src = item.get("source") if isinstance(item, dict) else None
            if isinstance(src, str) and src.startswith(ASSET_PREFIX):
                ident, sep, query = src[len(ASSET_PREFIX):].partition("?")
                if ident in files:
                    item["source"] = f"file:{files[ident]}{sep}{query}"
    return out


class ApiPort:
    """hairlook.worker.attempt.JobPort over the API, for one claimed job."""

    def __init__(self, client: ApiClient, started: float):
        self.client, self.started = client, started

    def _seconds(self) -> float:
        return time.perf_counter() - self.started

    def heartbeat(self, job_id, worker_id, lease_s, progress=None):
        return self.client.heartbeat(job_id, worker_id, lease_s, progress)

    def worker_heartbeat(self, worker_id, current_job):
        return self.client.worker_heartbeat(worker_id, current_job)

    def fail(self, job_id, worker_id, error, kind, transient):
        return self.client.fail(job_id, worker_id, error, kind, transient, self._seconds())

    def canceled(self, job_id, worker_id):
        return self.client.canceled(job_id, worker_id, self._seconds())

    def reuse(self, job, worker_id, key, work):
        return self.client.reuse(job.id, job.attempts, worker_id, key, self._seconds())

    def publish(self, job, worker_id, work, timings, device):
        strip_non_outputs(work)
        return self.client.upload_result(job.id, job.attempts, worker_id, work, timings, device, self._seconds())

    def preview(self, job, worker_id, png, info):
        return self.client.upload_preview(job.id, job.attempts, worker_id, png, info)
