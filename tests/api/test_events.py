"""The job event streams fed from one place (hairlook.api.events.EventHub): on a real SQLite store, however many
streams follow a job, the store is read once per poll for all of them; events are what a client saw before
(status, progress, preview, the end after a final status); streams are bounded per client and in all. Then
against a real `hairlook serve`: hundreds of open streams leave the other requests fast, and one too many is 429."""

from __future__ import annotations

import asyncio
import json
import statistics
import time

import httpx
import pytest

from hairlook.api import events
from hairlook.api.events import EventHub, TooManyStreams
from hairlook.store import JobStatus, open_store
from servicekit import Server, tiny_job


def _run(main):
    """``asyncio.run(main())`` in a thread of its own: a session fixture (the browser tests' Playwright) may hold
    an event loop in this one."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as pool:
        return pool.submit(asyncio.run, main()).result()


def _parse(chunks: list[bytes]) -> list[tuple[str, dict]]:
    out = []
    for block in b"".join(chunks).decode().split("\n\n"):
        lines = dict(line.split(": ", 1) for line in block.splitlines() if ": " in line and not line.startswith(":"))
        if "event" in lines:
            out.append((lines["event"], json.loads(lines["data"])))
    return out


@pytest.fixture
def store(tmp_path):
    s = open_store(f"sqlite:///{tmp_path / 'jobs.db'}")
    yield s
    s.close()


def test_one_poller_for_every_stream_and_the_events_of_before(store, tmp_path, monkeypatch):
    monkeypatch.setattr(events, "POLL_S", 0.05)
    job, _ = store.submit({"render": {"spp": 1}})
    other, _ = store.submit({"render": {"spp": 2}})
    reads = []
    real = store.get_many
    store.get_many = lambda ids: (reads.append(list(ids)), real(ids))[1]
    hub = EventHub(store, tmp_path / "outputs", max_streams=500, max_streams_per_client=500)

    async def main():
        async def follow(rec, n):
            got = []
            async for chunk in hub.open(rec, f"c{n}"):
                got.append(chunk)
            return _parse(got)

        tasks = [asyncio.create_task(follow(job, i)) for i in range(200)]
        tasks.append(asyncio.create_task(follow(other, 999)))
        await asyncio.sleep(0.5)
        assert hub.streams == 201
        claimed = store.claim("w1", set(), 30.0)
        assert claimed.id == job.id
        store.heartbeat(job.id, "w1", 30.0, progress=0.5)
        await asyncio.sleep(0.3)
        store.request_cancel(job.id)
        store.canceled(job.id, "w1")
        store.request_cancel(other.id)
        return await asyncio.wait_for(asyncio.gather(*tasks), 10)

    t0 = time.monotonic()
    results = _run(main)
    elapsed = time.monotonic() - t0
    assert hub.streams == 0
    for got in results[:200]:
        assert [e for e, _ in got] == ["status", "status", "progress", "status"], got
        assert [d["status"] for e, d in got if e == "status"] == ["queued", "running", "canceled"]
        assert got[2][1]["progress"] == 0.5
    assert [d["status"] for _, d in results[200]] == ["queued", "canceled"]
    # one read of both jobs per poll, not one per stream: 201 streams over ~1 s of 0.05 s polls
    assert len(reads) <= elapsed / 0.05 + 3, len(reads)
    assert all(sorted(ids) == sorted({job.id, other.id}) for ids in reads[:3])


def test_streams_are_bounded_per_client_and_in_all(store, tmp_path):
    job, _ = store.submit({"render": {"spp": 1}})
    hub = EventHub(store, tmp_path / "outputs", max_streams=5, max_streams_per_client=2)

    async def main():
        held = [hub.open(job, "a"), hub.open(job, "a")]
        with pytest.raises(TooManyStreams, match="this client has 2 event streams open"):
            hub.open(job, "a")
        held += [hub.open(job, "b"), hub.open(job, "b"), hub.open(job, "c")]
        with pytest.raises(TooManyStreams, match="the service has 5 event streams open"):
            hub.open(job, "d")
        assert hub.streams == 5
        first = [await anext(s) for s in held]   # each stream starts with the job's status
        assert all(b"event: status" in c for c in first)
        for s in held:
            await s.aclose()
        assert hub.streams == 0
        hub.open(job, "a")   # room again (never iterated: it holds its place until closed)
        assert hub.streams == 1

    _run(main)


def test_hundreds_of_streams_leave_the_service_fast_and_one_too_many_is_429(tmp_path):
    s = Server(tmp_path / "svc", workers=0, HAIRLOOK_MAX_EVENT_STREAMS="400", HAIRLOOK_MAX_EVENT_STREAMS_PER_CLIENT="400")
    s.start()
    try:
        job = s.submit(tiny_job())
        base = f"http://127.0.0.1:{s.port}"

        async def main():
            limits = httpx.Limits(max_connections=500, max_keepalive_connections=0)
            async with httpx.AsyncClient(base_url=base, timeout=30, limits=limits) as c:
                streams = []
                for _ in range(400):
                    cm = c.stream("GET", f"/v1/jobs/{job['id']}/events")
                    r = await cm.__aenter__()
                    assert r.status_code == 200
                    streams.append(cm)
                r = await c.get(f"/v1/jobs/{job['id']}/events")
                assert r.status_code == 429 and r.headers["retry-after"], r.text
                assert "max_event_streams" in r.json()["detail"]
                lat = []
                for _ in range(20):
                    t0 = time.perf_counter()
                    assert (await c.get("/healthz")).status_code == 200
                    lat.append(time.perf_counter() - t0)
                    await asyncio.sleep(0.05)
                for cm in streams:
                    await cm.__aexit__(None, None, None)
                return lat

        lat = _run(main)
        assert statistics.median(lat) < 0.1, lat
        assert s.client.get(f"/v1/jobs/{job['id']}").json()["status"] == JobStatus.queued.value
    finally:
        s.stop()
