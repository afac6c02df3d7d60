"""The job event streams (GET /v1/jobs/{id}/events) fed from one place.

Every open stream used to poll the store four times a second on its own: a thousand streams on one running job
made a thousand queries a quarter second and the service's other requests waited behind them. Now one ``EventHub``
per app looks at the jobs somebody follows: the store once per ``POLL_S`` for all of them together
(``Store.get_many``), each followed job's progress preview (one stat) every ``PREVIEW_POLL_S``, and it hands each
stream the job as it now is; a stream turns that into its ``status``, ``progress`` and ``preview`` events, so what
a client sees is what it saw before, whatever the number of streams.

Streams are bounded: at most ``max_streams`` in all and ``max_streams_per_client`` per client (the bearer token's
namespace, else the peer address); one more is answered 429 with Retry-After. A stream sends a keep-alive comment
every KEEPALIVE_S and ends after the job's final status, when the job is gone, or when the client leaves.
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import anyio

from hairlook.store import FINAL_STATES, JobRecord, JobStatus, Store
from hairlook.worker.previews import current_for, progress_stamp, read_progress

log = logging.getLogger("hairlook.api.events")

POLL_S = 0.25            # the store, for every followed job at once
PREVIEW_POLL_S = 0.05    # each followed running job's progress preview (one stat)
KEEPALIVE_S = 15.0


class TooManyStreams(Exception):
    """A stream over the hub's bounds (REST: 429)."""

    def __init__(self, message: str, retry_after_s: int = 5):
        super().__init__(message)
        self.message = message
        self.retry_after_s = retry_after_s


def sse(event: str, data: dict[str, Any]) -> bytes:
    return f"event: {event}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n".encode()


def event_data(rec: JobRecord) -> dict[str, Any]:
    return {"id": rec.id, "status": rec.status.value, "progress": rec.progress, "attempts": rec.attempts,
            "error": rec.error, "error_kind": rec.error_kind}


def preview_data(rec: JobRecord, state: dict[str, Any]) -> dict[str, Any]:
    samples = int(state.get("samples", 0))
    return {"id": rec.id, "url": f"/v1/jobs/{rec.id}/progress.png?attempt={rec.attempts}&spp={samples}",
            "spp": samples, "spp_total": int(state.get("spp", 0)), "batch": int(state.get("batch", 0)),
            "attempt": rec.attempts, "width": int(state.get("width", 0)), "height": int(state.get("height", 0)),
            "published_at": state.get("published_at")}


@dataclass
class _Followed:
    """One followed job: its latest record, its progress preview if current, and who follows it."""
    rec: JobRecord | None
    preview: dict[str, Any] | None = None
    stamp: int | None = None
    looked_again: int | None = None   # the preview stamp the record was last read again for
    version: int = 0
    streams: set[_Stream] = field(default_factory=set)


class _Stream:
    def __init__(self, job_id: str, client: str):
        self.job_id, self.client = job_id, client
        self.changed = asyncio.Event()


class EventHub:
    def __init__(self, store: Store, outputs: Path, *, max_streams: int, max_streams_per_client: int):
        self.store, self.outputs = store, outputs
        self.max_streams, self.max_per_client = max_streams, max_streams_per_client
        self._jobs: dict[str, _Followed] = {}
        self._clients: dict[str, int] = {}
        self._count = 0
        self._task: asyncio.Task | None = None

    @property
    def streams(self) -> int:
        return self._count

    # ---- the one poller
    def _publish(self, f: _Followed) -> None:
        f.version += 1
        for s in f.streams:
            s.changed.set()

    def _look_at_preview(self, job_id: str, f: _Followed) -> bool | None:
        """Whether the job's progress preview changed (True: a new one of its running attempt); None: a new
        preview the record does not explain yet (it was claimed since the last read): read the store now."""
        stamp = progress_stamp(self.outputs, job_id)
        if stamp == f.stamp or f.rec is None:
            return False
        state = read_progress(self.outputs, job_id) if stamp is not None else None
        rec = f.rec
        if state is not None and not current_for(state, rec.status.value, rec.attempts, rec.lease_owner):
            if f.looked_again == stamp:
                return False   # of another attempt: the record was read again since
            f.looked_again = stamp
            return None
        f.stamp, f.preview = stamp, state
        return state is not None

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        next_db = 0.0
        while self._jobs:
            if loop.time() >= next_db:
                next_db = loop.time() + POLL_S
                ids = list(self._jobs)
                recs: dict[str, JobRecord] | None = {}
                try:
                    for at in range(0, len(ids), 1000):   # get_many takes at most 1000 ids a call
                        recs.update(await anyio.to_thread.run_sync(self.store.get_many, ids[at:at + 1000]))
                except Exception:   # the store is away for a moment: the streams wait, then go on
                    log.exception("event streams: the store could not be read")
                    recs = None
                if recs is not None:
                    for jid in ids:
                        f = self._jobs.get(jid)
                        if f is None:
                            continue
                        rec = recs.get(jid)
                        if rec != f.rec:   # changed, or gone (None: its streams end)
                            f.rec = rec
                            self._publish(f)
            for jid, f in list(self._jobs.items()):
                if f.rec is None or f.rec.status in FINAL_STATES:
                    continue
                seen = self._look_at_preview(jid, f)
                if seen:
                    self._publish(f)
                elif seen is None:
                    next_db = 0.0   # read the store at once: the job moved on since the last read
            if next_db == 0.0:
                continue
            await asyncio.sleep(PREVIEW_POLL_S)
        self._task = None

    # ---- streams
    def _open(self, rec: JobRecord, client: str) -> _Stream:
        if self._count >= self.max_streams:
            raise TooManyStreams(f"the service has {self._count} event streams open, its limit "
                                 f"(max_event_streams); poll GET /v1/jobs/{rec.id} or retry later")
        if self._clients.get(client, 0) >= self.max_per_client:
            raise TooManyStreams(f"this client has {self.max_per_client} event streams open, its limit "
                                 "(max_event_streams_per_client); close one first")
        s = _Stream(rec.id, client)
        f = self._jobs.get(rec.id)
        if f is None:
            f = self._jobs[rec.id] = _Followed(rec)
        f.streams.add(s)
        self._count += 1
        self._clients[client] = self._clients.get(client, 0) + 1
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self._run())
        return s

    def _close(self, s: _Stream) -> None:
        f = self._jobs.get(s.job_id)
        if f is not None:
            f.streams.discard(s)
            if not f.streams:
                del self._jobs[s.job_id]
        self._count -= 1
        left = self._clients.get(s.client, 1) - 1
        if left > 0:
            self._clients[s.client] = left
        else:
            self._clients.pop(s.client, None)

    def open(self, rec: JobRecord, client: str) -> AsyncIterator[bytes]:
        """The event stream of ``rec``'s job for ``client``; TooManyStreams over the bounds (checked now, before
        the response starts)."""
        s = self._open(rec, client)
        return self._events(s, rec)

    async def _events(self, s: _Stream, first: JobRecord) -> AsyncIterator[bytes]:
        last_status = last_progress = None
        sent_preview: tuple[int, int] | None = None
        seen = -1
        rec: JobRecord | None = first
        try:
            while True:
                f = self._jobs.get(s.job_id)
                if f is not None and f.version != seen:
                    seen, rec, preview = f.version, f.rec, f.preview
                else:
                    preview = None
                if rec is None:
                    return
                if rec.status != last_status:
                    yield sse("status", event_data(rec))
                    last_status = rec.status
                if rec.status is JobStatus.running and rec.progress != last_progress:
                    yield sse("progress", event_data(rec))
                    last_progress = rec.progress
                if rec.status in FINAL_STATES:
                    return
                if preview is not None and current_for(preview, rec.status.value, rec.attempts, rec.lease_owner):
                    key = (rec.attempts, int(preview.get("samples", 0)))
                    if key != sent_preview:
                        sent_preview = key
                        yield sse("preview", preview_data(rec, preview))
                s.changed.clear()
                try:
                    await asyncio.wait_for(s.changed.wait(), KEEPALIVE_S)
                except TimeoutError:
                    yield b": keep-alive\n\n"
        finally:
            self._close(s)
