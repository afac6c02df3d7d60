"""The retention policy (hairlook.worker.retention) on a real store (SQLite file and PostgreSQL, as the store
tests) and real files in a temporary data directory: by age, by total bytes, batches, assets, the journal of
files whose rows went, the disk refusal and the Janitor thread."""

from __future__ import annotations

import logging
import os
import re
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest

from hairlook.config import Settings
from hairlook.store import InvalidArgument, JobStatus, NotFound, content_id, open_store
from hairlook.worker import retention
from hairlook.worker.retention import GRACE_S, Janitor, Report, RetentionPolicy, disk_refusal, tree_bytes
from storekit import FakeClock, backend, db_url, pg_server  # noqa: F401 - fixtures

T0 = datetime(2030, 1, 1, tzinfo=UTC)
DAY = timedelta(days=1)
DOC = {"scene": {"grooms": [{"source": "builtin:wavy?strands=50"}]}, "render": {"width": 8, "height": 8}}


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock(T0, step_s=1e-6)   # each reading 1 µs after the last: creation order is strict


@pytest.fixture
def store(db_url, clock):  # noqa: F811 - the fixture imported from storekit
    s = open_store(db_url, clock=clock)
    yield s
    s.close()


def settings_for(tmp_path: Path, **kw) -> Settings:
    return Settings(data_dir=tmp_path / "data", **{"retention_days": 30, "max_data_bytes": None, **kw})


def write(path: Path, n: int) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(os.urandom(n))
    return path


def succeeded(store, settings, clock, when: datetime, size: int = 1000, doc=DOC, **submit) -> str:
    """A job submitted, claimed and succeeded at ``when``, its result (``size`` bytes) in outputs/<id>/1/."""
    clock.set(when)
    job, _ = store.submit(doc, **submit)
    assert store.claim_job(job.id, "w1", set(), 600) is not None
    result = Path(settings.data_dir) / "outputs" / job.id / "1"
    write(result / "render.exr", size)
    assert store.succeed(job.id, "w1", str(result))
    return job.id


def failed(store, clock, when: datetime, **submit) -> str:
    clock.set(when)
    job, _ = store.submit(DOC, **submit)
    store.claim_job(job.id, "w1", set(), 600)
    assert store.fail(job.id, "w1", "bad input", "job_error", transient=False) is JobStatus.failed
    return job.id


def canceled(store, clock, when: datetime) -> str:
    clock.set(when)
    job, _ = store.submit(DOC)
    assert store.request_cancel(job.id).status is JobStatus.canceled
    return job.id


def gone(store, job_id: str) -> bool:
    try:
        store.get(job_id)
    except NotFound:
        return True
    return False


# ------------------------------------------------------------------------------------------------ by age

def test_by_age_old_finished_jobs_and_outputs_go_young_and_unfinished_stay(store, clock, tmp_path):
    settings = settings_for(tmp_path)
    policy = RetentionPolicy(store, settings)
    outputs = Path(settings.data_dir) / "outputs"
    old = succeeded(store, settings, clock, T0, idempotency_key="client:old")
    old_failed, old_canceled = failed(store, clock, T0), canceled(store, clock, T0)
    clock.set(T0)
    queued, _ = store.submit(DOC, priority=-5)                         # queued since T0: any age stays
    running, _ = store.submit(DOC)
    assert store.claim_job(running.id, "w2", set(), 10 * 86400) is not None
    write(outputs / running.id / "progress" / "beauty.png", 10)        # a running job's preview stays too
    store.upsert_worker("w1", name="w1")
    store.worker_heartbeat("w1", old)                                  # a stale current_job does not stop it
    young = succeeded(store, settings, clock, T0 + 29 * DAY)

    report = policy.run_once(T0 + 31 * DAY)

    assert sorted(report.jobs) == sorted([old, old_failed, old_canceled])
    assert report.bytes_freed == 1000 and report.errors == [] and report.removed
    assert all(gone(store, j) for j in report.jobs)
    assert not (outputs / old).exists()
    assert (outputs / young / "1" / "render.exr").is_file() and store.get(young).status is JobStatus.succeeded
    assert store.get(queued.id).status is JobStatus.queued
    assert store.get(running.id).status is JobStatus.running
    assert (outputs / running.id / "progress" / "beauty.png").is_file()
    listed = {j.id for j in store.list_jobs(limit=100)[0]}
    assert listed == {young, queued.id, running.id}
    assert store.get_worker("w1").current_job is None
    again, created = store.submit(DOC, idempotency_key="client:old")   # the key went with its job
    assert created and again.id != old
    assert policy.run_once(T0 + 31 * DAY).removed is False             # nothing more to do

    # years later the young job goes too; the queued and running ones never do
    report = policy.run_once(T0 + 3650 * DAY)
    assert set(report.jobs) == {young} and not (outputs / young).exists()
    assert not gone(store, queued.id) and not gone(store, running.id)


def test_retention_days_zero_keeps_everything(store, clock, tmp_path):
    settings = settings_for(tmp_path, retention_days=0)
    job = succeeded(store, settings, clock, T0)
    report = RetentionPolicy(store, settings).run_once(T0 + 100_000 * DAY)
    assert report == Report() and not gone(store, job)


def test_a_row_the_store_keeps_keeps_its_files(store, clock, tmp_path, monkeypatch):
    """The rows go first and the files only of the rows that went: a job retried between the listing and the
    delete (delete_jobs skips it) keeps its folder."""
    settings = settings_for(tmp_path)
    job = succeeded(store, settings, clock, T0)
    folder = Path(settings.data_dir) / "outputs" / job
    monkeypatch.setattr(store, "delete_jobs", lambda ids, **kw: [])
    report = RetentionPolicy(store, settings).run_once(T0 + 31 * DAY)
    assert report.jobs == [] and folder.is_dir() and not gone(store, job)


def test_files_a_run_could_not_remove_are_removed_by_the_next(store, clock, tmp_path, monkeypatch):
    settings = settings_for(tmp_path)
    job = succeeded(store, settings, clock, T0)
    folder = Path(settings.data_dir) / "outputs" / job

    def refuse(path):
        raise PermissionError(13, "Permission denied", str(path))

    with monkeypatch.context() as m:
        m.setattr(retention, "remove_tree", refuse)
        report = RetentionPolicy(store, settings).run_once(T0 + 31 * DAY)
    assert report.jobs == [job] and gone(store, job) and folder.is_dir()
    assert len(report.errors) == 1 and "Permission denied" in report.errors[0]
    journals = list((Path(settings.data_dir) / "tmp").glob("retention-*.json"))
    assert len(journals) == 1

    report = RetentionPolicy(store, settings).run_once(T0 + 31 * DAY)   # a new process would do the same
    assert report.recovered == [str(folder)] and report.bytes_freed == 1000 and not folder.exists()
    assert list((Path(settings.data_dir) / "tmp").glob("retention-*.json")) == []


# ------------------------------------------------------------------------------------------------ by bytes

def test_by_bytes_the_oldest_finished_jobs_go_until_under(store, clock, tmp_path):
    settings = settings_for(tmp_path, retention_days=0, max_data_bytes=2000)
    jobs = [succeeded(store, settings, clock, T0 + i * timedelta(hours=1)) for i in range(3)]
    clock.set(T0)
    running, _ = store.submit(DOC)
    store.claim_job(running.id, "w2", set(), 600)
    outputs = Path(settings.data_dir) / "outputs"
    write(outputs / running.id / "progress" / "beauty.png", 500)
    policy = RetentionPolicy(store, settings)
    assert policy.data_bytes() == 3500

    report = policy.run_once(T0 + DAY)
    assert report.jobs == jobs[:2] and report.bytes_freed == 2000
    assert report.data_bytes == 1500 == policy.data_bytes() and not report.over_limit
    assert all(gone(store, j) for j in jobs[:2]) and (outputs / jobs[2]).is_dir()

    # under a limit the running job's files alone exceed, every finished job goes and the run says it is over
    policy = RetentionPolicy(store, settings.model_copy(update={"max_data_bytes": 100}))
    report = policy.run_once(T0 + DAY)
    assert report.jobs == [jobs[2]] and report.over_limit and report.data_bytes == 500
    assert store.get(running.id).status is JobStatus.running


def test_reused_results_share_their_bytes(store, clock, tmp_path):
    """A result answered by reuse is hard-linked to its source: counted once, and removing the source frees
    nothing of what the other still links."""
    settings = settings_for(tmp_path)
    src = succeeded(store, settings, clock, T0, size=1000)
    clock.set(T0 + 20 * DAY)
    job, _ = store.submit(DOC)
    store.claim_job(job.id, "w1", set(), 600)
    outputs = Path(settings.data_dir) / "outputs"
    (outputs / job.id / "1").mkdir(parents=True)
    os.link(outputs / src / "1" / "render.exr", outputs / job.id / "1" / "render.exr")
    write(outputs / job.id / "1" / "metrics.json", 800)
    store.succeed(job.id, "w1", str(outputs / job.id / "1"), reused_from=src)
    policy = RetentionPolicy(store, settings)
    assert policy.data_bytes() == 1800 == tree_bytes(outputs, outputs)

    report = policy.run_once(T0 + 31 * DAY)
    assert report.jobs == [src] and report.bytes_freed == 0
    assert (outputs / job.id / "1" / "render.exr").stat().st_size == 1000 and policy.data_bytes() == 1800
    report = policy.run_once(T0 + 51 * DAY)
    assert report.jobs == [job.id] and report.bytes_freed == 1800 and policy.data_bytes() == 0


# ------------------------------------------------------------------------------------------------ batches

def test_batches_go_with_their_last_job_and_sheet_folder(store, clock, tmp_path):
    settings = settings_for(tmp_path)
    batches = Path(settings.data_dir) / "batches"
    clock.set(T0)
    done = store.create_batch("wedge", {"job": DOC})
    half = store.create_batch("turntable", {"job": DOC})
    for b in (done, half):
        store.set_contact_sheet(b.id, str(write(batches / b.id / "contact_sheet.png", 300)))
    a = succeeded(store, settings, clock, T0, batch_id=done.id)
    b = failed(store, clock, T0, batch_id=done.id)
    c = succeeded(store, settings, clock, T0, batch_id=half.id)
    young = succeeded(store, settings, clock, T0 + 20 * DAY, batch_id=half.id)
    clock.set(T0 + 31 * DAY - timedelta(seconds=60))
    fresh = store.create_batch("wedge", {"job": DOC})        # being submitted: no job yet, within the grace

    report = RetentionPolicy(store, settings).run_once(T0 + 31 * DAY)
    assert sorted(report.jobs) == sorted([a, b, c])
    assert report.batches == [done.id] and report.bytes_freed == 2000 + 300
    with pytest.raises(NotFound):
        store.get_batch(done.id)
    assert not (batches / done.id).exists()
    assert store.get_batch(half.id).contact_sheet and (batches / half.id / "contact_sheet.png").is_file()
    assert store.get_batch(fresh.id) and not gone(store, young)

    report = RetentionPolicy(store, settings).run_once(T0 + 31 * DAY + timedelta(seconds=GRACE_S))
    assert report.batches == [fresh.id] and report.jobs == []


# ------------------------------------------------------------------------------------------------ assets

def add_asset(store, settings, clock, when: datetime, name: str, size: int = 100) -> tuple[str, Path]:
    clock.set(when)
    data = os.urandom(size)
    ident = content_id(data)
    path = Path(settings.data_dir) / "assets" / f"{ident}{Path(name).suffix.lower()}"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    store.add_asset(ident, name, "hair", size)
    return ident, path


def naming(path: Path, query: str = "") -> dict:
    return {"scene": {"grooms": [{"source": f"file:{path}{query}"}],
                      "meshes": [{"source": "builtin:sphere"}]}, "render": {"width": 8, "height": 8}}


def test_assets_named_by_a_remaining_job_or_batch_stay_unreferenced_old_ones_go(store, clock, tmp_path):
    settings = settings_for(tmp_path)
    kept, kept_path = add_asset(store, settings, clock, T0, "kept.hair")
    by_batch, by_batch_path = add_asset(store, settings, clock, T0, "batch.HAIR")
    orphan, orphan_path = add_asset(store, settings, clock, T0, "orphan.hair")
    with_old_job, with_old_job_path = add_asset(store, settings, clock, T0, "old.obj")
    recent, recent_path = add_asset(store, settings, clock, T0 + 30 * DAY, "recent.hair")
    succeeded(store, settings, clock, T0 + 20 * DAY, doc=naming(kept_path, "?max_points=100"))
    old_job = succeeded(store, settings, clock, T0, doc=naming(with_old_job_path))
    clock.set(T0 + 20 * DAY)
    batch = store.create_batch("wedge", {"job": naming(by_batch_path)})   # its spec names the asset
    store.submit(DOC, batch_id=batch.id)
    assert {a.id for a in store.unreferenced_assets(T0 + DAY)} == {orphan}

    report = RetentionPolicy(store, settings).run_once(T0 + 31 * DAY)
    assert report.jobs == [old_job]
    assert sorted(report.assets) == sorted([orphan, with_old_job])   # the job that named it went first
    assert not orphan_path.exists() and not with_old_job_path.exists()
    assert kept_path.is_file() and by_batch_path.is_file() and recent_path.is_file()
    for ident in (kept, by_batch, recent):
        assert store.get_asset(ident).id == ident
    for ident in (orphan, with_old_job):
        with pytest.raises(NotFound):
            store.get_asset(ident)


def test_by_bytes_unreferenced_assets_go_after_the_jobs(store, clock, tmp_path):
    settings = settings_for(tmp_path, retention_days=0, max_data_bytes=450)
    first, first_path = add_asset(store, settings, clock, T0, "a.hair", 200)
    second, second_path = add_asset(store, settings, clock, T0 + timedelta(hours=1), "b.hair", 200)
    named, named_path = add_asset(store, settings, clock, T0, "c.hair", 200)
    clock.set(T0)
    store.submit(naming(named_path))                                  # queued: names its asset
    new, new_path = add_asset(store, settings, clock, T0 + DAY - timedelta(seconds=10), "d.hair", 1)
    job = succeeded(store, settings, clock, T0, size=100)

    report = RetentionPolicy(store, settings).run_once(T0 + DAY)
    # 701 bytes: the job's 100 go first (601), then the oldest unreferenced asset (401 <= 450); the newest
    # upload is within the grace, the named one is named
    assert report.jobs == [job] and report.assets == [first]
    assert report.data_bytes == 401 and report.bytes_freed == 300 and not report.over_limit
    assert not first_path.exists() and second_path.is_file() and named_path.is_file() and new_path.is_file()


# ------------------------------------------------------------------------------------------------ store

def test_store_deletes_only_final_jobs_and_checks_its_arguments(store, clock, tmp_path):
    clock.set(T0)
    queued, _ = store.submit(DOC)
    running, _ = store.submit(DOC)
    store.claim_job(running.id, "w", set(), 60)
    done = canceled(store, clock, T0 + DAY)
    assert store.delete_jobs([queued.id, running.id, "nope"]) == []
    assert store.delete_jobs([done], finished_before=T0 + DAY) == []            # not before: kept
    assert [j.id for j in store.finished_jobs()] == [done]
    assert store.finished_jobs(before=T0 + DAY) == []
    assert [j.id for j in store.delete_jobs([done, queued.id])] == [done]
    assert store.delete_jobs([]) == []
    for call, message in [
        (lambda: store.delete_jobs("abc"), "job_ids must be a collection of ids"),
        (lambda: store.delete_jobs([""]), "job_ids item must be a non-empty string"),
        (lambda: store.delete_jobs(["x"] * 2 + [str(i) for i in range(1001)]), "at most 1000 ids"),
        (lambda: store.finished_jobs(before=datetime(2030, 1, 1)), "before must be a timezone-aware datetime"),
        (lambda: store.finished_jobs(limit=0), "limit must be >= 1"),
        (lambda: store.finished_jobs(after=("x", "y")), "after[0] must be a timezone-aware datetime"),
        (lambda: store.empty_batches(None), "created_before must be a timezone-aware datetime"),
        (lambda: store.unreferenced_assets("2030"), "created_before must be a timezone-aware datetime"),
        (lambda: store.delete_asset("xyz"), "asset id must be the 64-character"),
        (lambda: store.delete_batch(""), "batch_id must be a non-empty string"),
    ]:
        with pytest.raises(InvalidArgument, match=re.escape(message)):
            call()


def test_store_delete_batch_and_asset_are_guarded(store, clock):
    clock.set(T0)
    batch = store.create_batch("wedge", {"job": DOC})
    job, _ = store.submit(DOC, batch_id=batch.id)
    assert store.empty_batches(T0 + DAY) == [] and store.delete_batch(batch.id) is None
    assert store.delete_batch("0" * 32) is None
    store.request_cancel(job.id)
    store.delete_jobs([job.id])
    assert [b.id for b in store.empty_batches(T0 + DAY)] == [batch.id]
    assert store.delete_batch(batch.id).id == batch.id and store.delete_batch(batch.id) is None
    ident = "ab" * 32
    store.add_asset(ident, "x.hair", "hair", 1)
    store.submit({"scene": {"grooms": [{"source": f"file:/data/assets/{ident}.hair"}]}})
    assert store.unreferenced_assets(T0 + DAY) == [] and store.delete_asset(ident) is None
    assert store.delete_asset("cd" * 32) is None


# ------------------------------------------------------------------------------------------------ disk

def test_disk_refusal(tmp_path):
    free = os.statvfs(tmp_path).f_bavail * os.statvfs(tmp_path).f_frsize
    line = disk_refusal(Settings(data_dir=tmp_path / "not" / "yet", min_free_bytes=free + (1 << 40)))
    assert line is not None and "\n" not in line
    assert "HAIRLOOK_MIN_FREE_BYTES" in line and "free" in line and f"{free + (1 << 40)} bytes" in line
    assert disk_refusal(Settings(data_dir=tmp_path, min_free_bytes=0)) is None
    assert disk_refusal(Settings(data_dir=tmp_path, min_free_bytes=1)) is None


def test_settings_ranges():
    s = Settings()
    assert (s.retention_days, s.max_data_bytes, s.min_free_bytes, s.retention_interval_s) == (30, None, 2 << 30,
                                                                                             600)
    for bad in ({"retention_days": -1}, {"max_data_bytes": 0}, {"min_free_bytes": -1},
                {"retention_interval_s": 0}):
        with pytest.raises(ValueError):
            Settings(**bad)


# ------------------------------------------------------------------------------------------------ janitor

class FlakyPolicy:
    """A policy whose first run raises; later runs remove one job."""

    def __init__(self, settings):
        self.settings = settings
        self.calls = 0

    def run_once(self, now=None):
        self.calls += 1
        if self.calls == 1:
            raise RuntimeError("database went away")
        return Report(jobs=["j"], bytes_freed=10)


def test_the_janitor_survives_an_exception_and_logs_runs_that_removed_something(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="hairlook.worker.retention")
    policy = FlakyPolicy(settings_for(tmp_path))
    janitor = Janitor(policy, interval_s=0.02).start()
    deadline = time.monotonic() + 20
    while policy.calls < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert janitor.alive and policy.calls >= 3 and janitor.failures == 1
    janitor.stop()
    assert not janitor.alive and janitor.last_report.jobs == ["j"]
    messages = [r.getMessage() for r in caplog.records]
    assert any("the run failed" in m for m in messages)
    assert any(m.startswith("retention: removed 1 job(s), 0 batch(es), 0 asset(s), 10 bytes freed") for m in messages)


def test_the_janitor_runs_the_policy(store, clock, tmp_path):
    settings = settings_for(tmp_path, retention_days=1 / 86400)    # a second
    job = succeeded(store, settings, clock, datetime.now(UTC) - timedelta(minutes=5))
    janitor = Janitor.for_service(store, settings).start()
    deadline = time.monotonic() + 20
    while not gone(store, job) and time.monotonic() < deadline:
        time.sleep(0.05)
    janitor.stop()
    assert gone(store, job) and not (Path(settings.data_dir) / "outputs" / job).exists()
