"""The embedded worker pool in-process on a real SQLite store and the real hairpt (lavapipe)."""

from __future__ import annotations

import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest

from hairlook.config import Settings
from hairlook.store import JobStatus, open_store
from hairlook.worker import WorkerPool, discover_devices, service_policy
from support import build_job, wait_for_job


def tiny(**render) -> dict:
    return build_job(render={"width": 24, "height": 24, "spp": 2, "reuse": False, **render})


def rendering(j) -> bool:
    """The job runs and its renderer has reported progress (warm renderer or a process per job alike)."""
    return j.status is JobStatus.running and (j.progress or 0) > 0


def hairpt_of(tmp: Path, job_id: str) -> list[int]:
    marker = str(tmp / f"{job_id}-").encode()
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if marker in (entry / "cmdline").read_bytes():
                    pids.append(int(entry.name))
            except OSError:
                pass
    return pids


@pytest.fixture
def service(tmp_path, monkeypatch):
    for k in ("HAIRLOOK_DATABASE_URL", "HAIRLOOK_WORKERS", "HAIRLOOK_ASSET_ROOTS", "HAIRLOOK_API_TOKEN"):
        monkeypatch.delenv(k, raising=False)
    settings = Settings(data_dir=tmp_path / "data", lease_s=3)
    store = open_store(settings.store_url())
    pools: list[WorkerPool] = []

    def start(count: int = 1) -> WorkerPool:
        pool = WorkerPool(store, settings, count=count)
        pool.start()
        pools.append(pool)
        return pool

    yield settings, store, start
    for p in pools:
        p.stop()
    store.close()


def wait(store, job_id, until=None, timeout=60.0):
    return wait_for_job(store, job_id, until, timeout)


def test_settings_defaults(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    for k in ("HAIRLOOK_DATA_DIR", "HAIRLOOK_DATABASE_URL", "HAIRLOOK_API_TOKEN", "HAIRLOOK_WORKERS"):
        monkeypatch.delenv(k, raising=False)
    s = Settings()
    assert s.data_dir == tmp_path / "xdg" / "hairlook"
    assert s.store_url() == f"sqlite:///{tmp_path / 'xdg' / 'hairlook' / 'jobs.db'}"
    assert s.tokens() == () and s.workers is None and s.lease_s == 60
    monkeypatch.setenv("HAIRLOOK_API_TOKEN", " tok-alpha, tok-beta ,")
    s = Settings()
    assert s.tokens() == ("tok-alpha", "tok-beta")
    assert "tok-alpha" not in repr(s) and "tok-beta" not in str(s.model_dump())
    monkeypatch.delenv("XDG_DATA_HOME")
    assert Settings().data_dir == Path.home() / ".local" / "share" / "hairlook"


def test_devices_are_named_by_uuid():
    slots = discover_devices()
    assert slots and all(len(s.uuid) == 36 for s in slots)


def test_renders_publish_once_into_outputs(service):
    settings, store, start = service
    pool = start()
    job, _ = store.submit(tiny())
    pool.wake()
    done = wait(store, job.id)
    assert done.status is JobStatus.succeeded, done
    out = Path(done.result_dir)
    assert out == settings.data_dir / "outputs" / job.id / "1"
    assert (out / "render.exr").is_file() and (out / "metrics.json").is_file() and (out / "render.png").is_file()
    assert done.device == pool.workers[0].slot.uuid
    ((dev,),) = [w.devices for w in store.list_workers()]     # as `hairpt devices --json` describes it
    assert dev["uuid"] == pool.workers[0].slot.uuid and dev["backend"] == "lavapipe" and dev["can_trace"]
    assert not list((settings.data_dir / "tmp").iterdir())


def test_bad_input_fails_for_good(service, tmp_path):
    settings, store, start = service
    start()
    invalid, _ = store.submit({"scene": {}, "render": {"spp": -4}})
    outside = tmp_path / "elsewhere.obj"
    outside.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    job = tiny()
    job["scene"]["meshes"] = [{"source": f"file:{outside}"}]
    refused, _ = store.submit(job)
    for j in (invalid, refused):
        done = wait(store, j.id)
        assert done.status is JobStatus.failed and done.error_kind == "bad_input" and done.attempts == 1, done
    assert store.get(invalid.id).error.startswith("invalid job: ") and "render.spp" in store.get(invalid.id).error
    assert str(outside) in store.get(refused.id).error and "allowed" in store.get(refused.id).error
    assert service_policy(settings).roots == (str((settings.data_dir / "assets").resolve()),)


def test_time_limit_is_a_typed_failure(service):
    settings, store, start = service
    start()
    job, _ = store.submit(tiny(width=32, height=32, spp=100000), time_limit_s=1.5, max_attempts=3)
    done = wait(store, job.id)
    # final at the first timeout: the same limit would run out again (no 3 x 1.5 s held)
    assert done.status is JobStatus.failed and done.error_kind == "timeout" and done.attempts == 1, done
    assert not hairpt_of(settings.data_dir / "tmp", job.id)


def test_a_lost_lease_stops_the_render_and_discards_it(service):
    settings, store, start = service
    start()
    job, _ = store.submit(tiny(width=32, height=32, spp=1200, spp_per_batch=20))
    wait(store, job.id, until=rendering)
    # the lease "expires" (as if this worker had stalled): requeued, and the worker must notice and stop
    assert store.requeue_expired(now=datetime.now(UTC) + timedelta(hours=1)) == [job.id]
    done = wait(store, job.id)
    assert done.status is JobStatus.succeeded and done.attempts == 2, done
    assert [p.name for p in (settings.data_dir / "outputs" / job.id).iterdir()] == ["2"]


def test_stop_hands_the_running_job_back(service):
    settings, store, start = service
    pool = start()
    job, _ = store.submit(tiny(width=32, height=32, spp=100000))
    tmp = settings.data_dir / "tmp"
    wait(store, job.id, until=rendering)
    t0 = time.monotonic()
    pool.stop()
    assert time.monotonic() - t0 < 10
    j = store.get(job.id)
    assert j.status is JobStatus.queued and j.error_kind == "interrupted" and j.attempts == 1, j
    assert not hairpt_of(tmp, job.id)
    assert not any(w._thread.is_alive() for w in pool.workers)
    assert not any(w.renderer.session is not None and w.renderer.session.alive for w in pool.workers), \
        "a warm renderer outlived its worker"
