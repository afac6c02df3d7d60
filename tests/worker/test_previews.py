"""Progressive previews from the workers: the embedded pool on a real SQLite store and the real hairpt (lavapipe),
warm renderer and a process per job; the publisher's ordering and its close.

While a job renders its worker keeps ``<outputs>/<job>/progress/`` (beauty.png, state.json) up to date with more and
more samples; the result never contains a preview, and when the attempt ends (succeeded, canceled) the progress
preview is gone.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from hairlook.config import Settings
from hairlook.images.io import tonemap_preview
from hairlook.renderer import Preview
from hairlook.store import JobStatus, open_store
from hairlook.worker import WorkerPool
from hairlook.worker.previews import (
    PreviewPublisher,
    clear_progress,
    current_for,
    progress_dir,
    progress_png,
    read_progress,
    write_progress,
)
from support import build_job, wait_for_job

# 24 two-sample batches of 144 x 112: a second or more on lavapipe, several previews at >= 250 ms
SLOW = {"width": 144, "height": 112, "spp": 48, "spp_per_batch": 2, "reuse": False}


def _png(path: Path) -> np.ndarray:
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    try:
        spec = inp.spec()
        px = inp.read_image(0, 0, 0, spec.nchannels, "uint8")
    finally:
        inp.close()
    return np.asarray(px).reshape(spec.height, spec.width, spec.nchannels)


class Watcher:
    """Polls a job's progress preview every 10 ms: every new state seen, with the PNG read at that moment."""

    def __init__(self, outputs: Path, job_id: str):
        self.outputs, self.job_id = outputs, job_id
        self.states: list[dict] = []
        self.pngs: list[bytes] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            st = read_progress(self.outputs, self.job_id)
            if st is not None and (not self.states or st["seq"] != self.states[-1]["seq"]):
                try:
                    png = progress_png(self.outputs, self.job_id).read_bytes()
                except OSError:
                    png = b""
                self.states.append(st)
                self.pngs.append(png)
            self._stop.wait(0.01)

    def stop(self) -> list[dict]:
        self._stop.set()
        self._thread.join(5)
        return self.states


@pytest.fixture
def pool_of(tmp_path, monkeypatch):
    for k in ("HAIRLOOK_DATABASE_URL", "HAIRLOOK_WORKERS", "HAIRLOOK_ASSET_ROOTS", "HAIRLOOK_API_TOKEN",
              "HAIRLOOK_PROGRESS_PREVIEWS", "HAIRLOOK_WARM_RENDERER"):
        monkeypatch.delenv(k, raising=False)
    made: list[tuple[WorkerPool, object]] = []

    def make(**settings) -> tuple[Settings, object, WorkerPool]:
        s = Settings(data_dir=tmp_path / f"data{len(made)}", lease_s=5, **settings)
        store = open_store(s.store_url())
        pool = WorkerPool(store, s, count=1)
        pool.start()
        made.append((pool, store))
        return s, store, pool

    yield make
    for pool, store in made:
        pool.stop()
        store.close()


def soon(check, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not check():
        assert time.monotonic() < deadline, "not within 5 s"
        time.sleep(0.01)


def wait(store, job_id, until=None, timeout=120.0):
    return wait_for_job(store, job_id, until, timeout)


@pytest.mark.parametrize("warm", [True, False], ids=["warm", "one_shot"])
def test_the_embedded_worker_publishes_growing_previews_and_the_result_is_none(pool_of, warm):
    settings, store, pool = pool_of(warm_renderer=warm)
    outputs = settings.data_dir / "outputs"
    job, _ = store.submit(build_job(render=SLOW))
    watcher = Watcher(outputs, job.id)
    pool.wake()
    done = wait(store, job.id)
    states = watcher.stop()
    assert done.status is JobStatus.succeeded, done
    assert len(states) >= 2, f"{len(states)} preview(s) seen"
    samples = [s["samples"] for s in states]
    assert samples == sorted(set(samples)) and 0 < samples[0] and samples[-1] < SLOW["spp"], samples
    assert [s["seq"] for s in states] == sorted(set(s["seq"] for s in states))
    for s in states:
        assert s["attempt"] == 1 and s["worker_id"] == pool.workers[0].id and s["spp"] == SLOW["spp"]
        assert (s["width"], s["height"]) == (SLOW["width"], SLOW["height"])
    png = next(p for p in watcher.pngs if p)
    tmp = settings.data_dir / "seen.png"
    tmp.write_bytes(png)
    assert _png(tmp).shape == (SLOW["height"], SLOW["width"], 3)
    # the result: no preview in it, and the progress preview is gone
    result = Path(done.result_dir)
    assert sorted(p.name for p in result.iterdir()) == ["metrics.json", "render.exr", "render.png"]
    # (removed right after the result is recorded; until then the service answers with the result, not it)
    soon(lambda: sorted(p.name for p in result.parent.iterdir()) == ["1"])
    assert read_progress(outputs, job.id) is None
    assert not any((settings.data_dir / "tmp").iterdir())


def test_previews_are_tone_mapped_as_the_result_is(pool_of):
    """The last preview and the result differ only by their noise: the same sRGB mapping at exposure 0."""
    settings, store, pool = pool_of()
    outputs = settings.data_dir / "outputs"
    job, _ = store.submit(build_job(render=SLOW))
    watcher = Watcher(outputs, job.id)
    pool.wake()
    done = wait(store, job.id)
    watcher.stop()
    assert done.status is JobStatus.succeeded and watcher.pngs
    tmp = settings.data_dir / "last.png"
    tmp.write_bytes(watcher.pngs[-1])
    last = _png(tmp).astype(float)
    final = _png(Path(done.result_dir) / "render.png").astype(float)
    assert abs(last.mean() - final.mean()) < 4.0, (last.mean(), final.mean())   # not exposed differently
    assert np.abs(last - final).mean() < 6.0


def test_no_previews_when_switched_off(pool_of):
    settings, store, pool = pool_of(progress_previews=False)
    outputs = settings.data_dir / "outputs"
    job, _ = store.submit(build_job(render=SLOW))
    watcher = Watcher(outputs, job.id)
    pool.wake()
    done = wait(store, job.id)
    assert done.status is JobStatus.succeeded
    assert watcher.stop() == []
    metrics = json.loads((Path(done.result_dir) / "metrics.json").read_text())
    assert "previews" not in metrics["counts"]      # the renderer was not asked for any


def test_a_canceled_job_leaves_no_preview(pool_of):
    settings, store, pool = pool_of()
    outputs = settings.data_dir / "outputs"
    job, _ = store.submit(build_job(render={**SLOW, "spp": 2000}))
    pool.wake()
    wait(store, job.id, until=lambda j: read_progress(outputs, j.id) is not None)
    st = read_progress(outputs, job.id)
    rec = store.get(job.id)
    assert current_for(st, rec.status.value, rec.attempts, rec.lease_owner)
    store.request_cancel(job.id)
    done = wait(store, job.id)
    assert done.status is JobStatus.canceled
    assert not progress_dir(outputs, job.id).exists()


def _frame(tmp: Path, samples: int, value: float) -> Preview:
    path = tmp / f"f{samples}.rgba"
    path.write_bytes(np.full((4, 6, 4), value, "<f4").tobytes())
    return Preview(path, samples=samples, batch=samples, width=6, height=4)


def test_the_publisher_sends_the_newest_frame_in_order_and_never_after_close(tmp_path):
    sent: list[tuple[dict, bytes]] = []
    gate = threading.Event()

    def send(png: bytes, info: dict) -> None:
        gate.wait(5)             # a slow client: frames pile up meanwhile
        sent.append((info, png))

    pub = PreviewPublisher(send, attempt=2, worker_id="w-1", spp=64)
    pub.on_preview(_frame(tmp_path, 1, 0.1))
    time.sleep(0.2)              # the first one is being sent
    for n in range(2, 9):
        pub.on_preview(_frame(tmp_path, n, n / 10))
    gate.set()
    deadline = time.monotonic() + 10
    while len(sent) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    # the one in flight, then only the newest of those that waited
    assert [i["samples"] for i, _ in sent] == [1, 8]
    assert sent[1][0] == {"attempt": 2, "worker_id": "w-1", "spp": 64, "samples": 8, "batch": 8, "width": 6,
                          "height": 4, "seq": 2}
    png = tmp_path / "sent.png"
    png.write_bytes(sent[1][1])
    assert np.array_equal(_png(png), tonemap_preview(np.full((4, 6, 3), 0.8, np.float32)))
    # an older frame never replaces a newer one that waits; after close nothing more is sent
    gate.clear()
    pub.on_preview(_frame(tmp_path, 9, 0.9))
    time.sleep(0.2)
    pub.on_preview(_frame(tmp_path, 11, 0.5))
    pub.on_preview(_frame(tmp_path, 10, 0.5))
    closer = threading.Thread(target=pub.close)
    closer.start()
    time.sleep(0.2)
    assert closer.is_alive()     # close waits for the send in flight ...
    gate.set()
    closer.join(5)
    assert [i["samples"] for i, _ in sent] == [1, 8, 9]   # ... and drops the one that waited
    pub.on_preview(_frame(tmp_path, 12, 0.5))
    time.sleep(0.1)
    assert len(sent) == 3


def test_the_publisher_survives_a_failing_send_and_an_unreadable_frame(tmp_path):
    calls = []

    def send(png: bytes, info: dict) -> None:
        calls.append(info["samples"])
        if info["samples"] == 1:
            raise ConnectionError("the API is away")

    pub = PreviewPublisher(send, attempt=1, worker_id="w", spp=8)
    pub.on_preview(_frame(tmp_path, 1, 0.2))
    time.sleep(0.3)
    pub.on_preview(Preview(tmp_path / "missing.rgba", samples=2, batch=2, width=6, height=4))   # not raised
    pub.on_preview(_frame(tmp_path, 3, 0.2))
    time.sleep(0.3)
    pub.close()
    assert calls == [1, 3] and [i["samples"] for i in pub.published] == [3]


def test_progress_store_round_trip(tmp_path):
    outputs = tmp_path / "outputs"
    assert read_progress(outputs, "j1") is None
    st = write_progress(outputs, "j1", b"\x89PNG\r\n\x1a\nfake", {"attempt": 1, "worker_id": "w", "samples": 4})
    assert read_progress(outputs, "j1") == st and st["published_at"] > 0
    assert progress_png(outputs, "j1").read_bytes().endswith(b"fake")
    assert sorted(p.name for p in progress_dir(outputs, "j1").iterdir()) == ["beauty.png", "state.json"]
    assert current_for(st, "running", 1, "w")
    assert not current_for(st, "running", 2, "w") and not current_for(st, "running", 1, "other")
    assert not current_for(st, "succeeded", 1, "w") and not current_for(None, "running", 1, "w")
    clear_progress(outputs, "j1")
    assert read_progress(outputs, "j1") is None and not progress_dir(outputs, "j1").exists()
