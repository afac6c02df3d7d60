"""The pieces of the distributed queue that need no broker: routing, priorities, the Celery settings the
delivery guarantees rest on, the store's dispatch bookkeeping, and publishing after a crashed attempt."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import pytest

from hairlook.config import Settings
from hairlook.store import JobStatus, open_store
from hairlook.worker.attempt import publish_outputs
from hairlook.worker.celery_worker import pick_device
from hairlook.worker.distributed import (
    ANY_QUEUE,
    broker_priority,
    make_celery,
    queue_for,
    queues_for,
    visibility_timeout_s,
)
from hairlook.worker.embedded import DeviceSlot


def test_routing_by_capability():
    assert queue_for(None) == ANY_QUEUE == "hairlook.any"
    assert queue_for("native_lss") == "hairlook.native_lss"
    assert queues_for(frozenset({"lavapipe", "cpu"})) == ["hairlook.any", "hairlook.cpu", "hairlook.lavapipe"]


def test_priorities_keep_their_order_within_the_broker_levels():
    prios = [-1_000_000, -1000, -10, -1, 0, 1, 9, 10, 1000, 1_000_000]
    levels = [broker_priority(p) for p in prios]
    assert levels == sorted(levels, reverse=True)          # higher job priority -> lower (earlier) level
    assert all(0 <= lv <= 9 for lv in levels) and broker_priority(0) == 5
    assert broker_priority(1) < broker_priority(0) < broker_priority(-1)


def test_celery_settings_that_make_delivery_at_least_once():
    s = Settings(lease_s=30, max_time_limit_s=7200, broker_url="redis://127.0.0.1:1/0")
    conf = make_celery(s).conf
    assert conf.task_acks_late is True and conf.task_reject_on_worker_lost is True
    assert conf.worker_prefetch_multiplier == 1
    assert conf.broker_transport_options["visibility_timeout"] == visibility_timeout_s(s) > 7200 + 3 * 30
    assert conf.accept_content == ["json"]


def test_pick_device_by_index_or_uuid():
    a = DeviceSlot("u-a", "gpu a", frozenset({"gpu"}), {"index": 0, "uuid": "u-a"})
    b = DeviceSlot("u-b", "gpu b", frozenset({"gpu"}), {"index": 2, "uuid": "u-b"})
    assert pick_device([a, b], None) is a
    assert pick_device([a, b], "2") is b and pick_device([a, b], "u-a") is a
    with pytest.raises(ValueError, match=r"--device '1'.*0: u-a \(gpu a\), 2: u-b"):
        pick_device([a, b], "1")


@pytest.fixture
def store(tmp_path):
    st = open_store(f"sqlite:///{tmp_path / 'jobs.db'}")
    yield st
    st.close()


def test_dispatch_bookkeeping_follows_the_job_back_to_the_queue(store):
    rec, _ = store.submit({"k": 1}, max_attempts=3)
    now = datetime.now(UTC)
    assert [j.id for j in store.undispatched(now)] == [rec.id]           # never sent
    assert store.mark_dispatched(rec.id)
    assert store.undispatched(now - timedelta(seconds=60)) == []          # sent recently: not again
    assert [j.id for j in store.undispatched(now + timedelta(seconds=60))] == [rec.id]   # sent long ago: lost?
    job = store.claim_job(rec.id, "w1", ["lavapipe"], lease_s=30)
    assert job is not None and job.status is JobStatus.running and job.attempts == 1
    assert store.claim_job(rec.id, "w2", [], lease_s=30) is None         # a duplicate message: refused
    assert not store.mark_dispatched(rec.id)                              # running: not a queued message
    assert store.fail(rec.id, "w1", "device lost", kind="device_lost", transient=True) is JobStatus.queued
    assert [j.id for j in store.undispatched(now - timedelta(seconds=60))] == [rec.id]   # requeued: send now


def test_claim_job_honours_the_required_capability(store):
    rec, _ = store.submit({"k": 2}, requires="native_lss")
    assert store.claim_job(rec.id, "w1", ["lavapipe", "cpu"], lease_s=30) is None
    assert store.claim_job(rec.id, "w2", ["native_lss"], lease_s=30).lease_owner == "w2"


def test_publish_removes_the_folder_of_an_attempt_that_died_before_its_succeed(store, tmp_path):
    rec, _ = store.submit({"k": 3}, max_attempts=3)
    outputs = tmp_path / "outputs"
    orphan = outputs / rec.id / "1"
    orphan.mkdir(parents=True)
    (orphan / "render.exr").write_bytes(b"half")            # attempt 1 renamed, then its process was killed
    store.claim_job(rec.id, "w1", [], lease_s=30)
    store.requeue_expired(now=datetime.now(UTC) + timedelta(seconds=60))
    job = store.claim_job(rec.id, "w2", [], lease_s=30)
    work = tmp_path / "work"
    (work / "prepared").mkdir(parents=True)
    (work / "render.exr").write_bytes(b"whole")
    assert publish_outputs(store, outputs, rec.id, job.attempts, "w2", work, {}, None) is JobStatus.succeeded
    assert [p.name for p in (outputs / rec.id).iterdir()] == ["2"]
    assert (outputs / rec.id / "2" / "render.exr").read_bytes() == b"whole"
    assert not (outputs / rec.id / "2" / "prepared").exists()
    assert store.get(rec.id).result_dir == str(outputs / rec.id / "2")


def test_a_stale_worker_publishes_nothing(store, tmp_path):
    rec, _ = store.submit({"k": 4})
    store.claim_job(rec.id, "w1", [], lease_s=30)
    store.requeue_expired(now=datetime.now(UTC) + timedelta(seconds=60))
    work = tmp_path / "work"
    work.mkdir()
    (work / "render.exr").write_bytes(b"late")
    assert publish_outputs(store, tmp_path / "outputs", rec.id, 1, "w1", work, {}, None) is None
    assert list((tmp_path / "outputs" / rec.id).iterdir()) == []
    assert store.get(rec.id).status is JobStatus.queued


def test_idle_queues_are_those_of_live_workers_without_recent_work(store):
    now = datetime.now(UTC)
    store.upsert_worker("idle", name="a", queues=["hairlook.any", "hairlook.lavapipe"])
    store.upsert_worker("busy", name="b", queues=["hairlook.any", "hairlook.gpu"])
    store.upsert_worker("recent", name="c", queues=["hairlook.native_lss"])
    rec, _ = store.submit({"k": 5})
    store.claim_job(rec.id, "busy", [], lease_s=30)
    store.worker_heartbeat("busy", rec.id)
    other, _ = store.submit({"k": 6})
    store.claim_job(other.id, "recent", [], lease_s=30)              # just started a job (and is idle again)
    store.fail(other.id, "recent", "x", kind="bad_input", transient=False)
    queues = store.idle_queues(seen_since=now - timedelta(seconds=30), idle_since=now - timedelta(seconds=10))
    assert queues == {"hairlook.any", "hairlook.lavapipe"}
    assert store.idle_queues(seen_since=now + timedelta(seconds=60), idle_since=now) == set()   # none alive
