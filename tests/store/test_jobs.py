"""The job store's behaviour, each test on SQLite and on PostgreSQL (the ``store`` fixture is parametrised)."""

from __future__ import annotations

import copy
import dataclasses
import json
from datetime import timedelta

import pytest

from hairlook.store import (
    LEASE_LOST_ERROR,
    IdempotencyConflict,
    InvalidArgument,
    InvalidCursor,
    InvalidTransition,
    JobStatus,
    NotFound,
)

Q, R, OK, FAIL, CANCEL = (JobStatus.queued, JobStatus.running, JobStatus.succeeded, JobStatus.failed,
                          JobStatus.canceled)
DOC = {"scene": {"grooms": [{"source": "builtin:wavy?strands=500&segments=10&seed=3",
                             "material": {"melanin": 0.4, "z": [1, 2.5, None, True]}}]},
       "render": {"width": 64, "height": 64, "spp": 8}, "b": "ünïcode \u0000 nul", "a": 1e-300}


def _running(store, worker="w1", lease_s=30.0, **submit):
    """Submit a job and claim it (a high priority, so it is the one claimed even when others are queued)."""
    submit.setdefault("priority", 100)
    job, _ = store.submit(DOC, **submit)
    claimed = store.claim(worker, set(), lease_s)
    assert claimed is not None and claimed.id == job.id and claimed.status is R
    return claimed


def _refused(fn, message):
    with pytest.raises(InvalidTransition) as ei:
        fn()
    assert str(ei.value) == message
    return ei.value


# ------------------------------------------------------------------------------------------------ submit

def test_submit_stores_the_document_exactly(store, clock):
    doc = copy.deepcopy(DOC)
    job, created = store.submit(doc, priority=3, tags=["lookdev", "hero", "lookdev"], requires="gpu",
                                time_limit_s=90, max_attempts=5)
    assert created and doc == DOC
    got = store.get(job.id)
    assert got == job
    assert got.document == DOC and list(got.document) == list(DOC)              # values and key order
    assert list(got.document["scene"]["grooms"][0]["material"]) == ["melanin", "z"]
    assert len(got.id) == 32 and int(got.id, 16) >= 0
    assert (got.status, got.priority, got.tags, got.requires, got.time_limit_s, got.max_attempts) == \
        (Q, 3, ("lookdev", "hero"), "gpu", 90.0, 5)
    assert (got.attempts, got.progress, got.cancel_requested, got.lease_owner, got.result_dir) == \
        (0, 0.0, False, None, None)
    assert got.created_at.tzinfo is not None and got.created_at.utcoffset() == timedelta(0)
    assert got.started_at is None and got.finished_at is None
    assert got.to_json()["status"] == "queued" and got.to_json()["created_at"].endswith("+00:00")
    assert json.loads(json.dumps(got.to_json()))["document"] == DOC
    with pytest.raises(dataclasses.FrozenInstanceError):
        got.status = R                                                     # records are plain frozen values


@pytest.mark.parametrize("kwargs,message", [
    ({"document": [1]}, "document must be a JSON object (a mapping), got list"),
    ({"document": {"x": float("nan")}}, "document: not strict JSON (Out of range float values are not JSON "
                                        "compliant*"),
    ({"priority": 1.5}, "priority must be an int, got 1.5"),
    ({"max_attempts": 0}, "max_attempts must be >= 1, got 0"),
    ({"time_limit_s": -1}, "time_limit_s must be a finite number of seconds > 0, got -1.0"),
    ({"tags": "abc"}, "tags must be a list of strings, not the string 'abc'"),
    ({"requires": ""}, "requires must be a non-empty string of at most 64 characters, got ''"),
])
def test_submit_refuses_bad_arguments(store, kwargs, message):
    kwargs = {"document": DOC, **kwargs}
    with pytest.raises((TypeError, ValueError)) as ei:
        store.submit(kwargs.pop("document"), **kwargs)
    if message.endswith("*"):                   # the JSON encoder's own words differ between Python versions
        assert str(ei.value).startswith(message[:-1])
    else:
        assert str(ei.value) == message
    assert store.list_jobs() == ([], None)


def test_idempotency_key_returns_the_first_job(store):
    first, created = store.submit(DOC, idempotency_key="req-1", tags=["a"])
    again, created_again = store.submit(copy.deepcopy(DOC), idempotency_key="req-1", tags=["a"])
    assert created and not created_again and again == first
    other, created_other = store.submit(DOC, idempotency_key="req-2", tags=["a"])
    assert created_other and other.id != first.id
    plain1, _ = store.submit(DOC)
    plain2, _ = store.submit(DOC)
    assert plain1.id != plain2.id                    # no key: every submission is a job
    assert store.find_by_idempotency_key("req-1") == first
    assert store.find_by_idempotency_key("nope") is None
    assert len(store.list_jobs()[0]) == 4
    # still the first job after it moved on
    store.claim("w", set(), 10)
    assert store.submit(DOC, idempotency_key="req-1", tags=["a"])[0].id == first.id


def test_idempotency_key_with_a_different_submission_conflicts(store):
    first, _ = store.submit(DOC, idempotency_key="k", priority=1)
    changed = copy.deepcopy(DOC)
    changed["render"]["spp"] = 9
    with pytest.raises(IdempotencyConflict) as ei:
        store.submit(changed, idempotency_key="k", priority=1)
    assert str(ei.value) == (f"Idempotency-Key 'k' was first used for job {first.id} with a different "
                             "submission (differs in: document)")
    with pytest.raises(IdempotencyConflict, match=r"differs in: priority, tags\)$"):
        store.submit(DOC, idempotency_key="k", priority=2, tags=["x"])
    assert ei.value.job_id == first.id and len(store.list_jobs()[0]) == 1


def test_submit_into_a_missing_batch(store):
    with pytest.raises(NotFound, match=r"^batch 'f+' not found$"):
        store.submit(DOC, batch_id="f" * 32)


# ------------------------------------------------------------------------------------------------- claim

def test_claim_order_priority_then_age(store):
    ids = {}
    for name, prio in [("old-low", 0), ("old-high", 5), ("mid-low", 0), ("new-high", 5), ("newest-mid", 2),
                       ("neg", -1)]:
        ids[store.submit(DOC, priority=prio)[0].id] = name
    order = []
    while (job := store.claim("w", set(), 30)) is not None:
        order.append(ids[job.id])
    assert order == ["old-high", "new-high", "newest-mid", "old-low", "mid-low", "neg"]
    assert store.claim("w", set(), 30) is None


def test_claim_prefers_the_workers_batches_within_a_priority(store):
    a = store.create_batch("wedge", {"n": 1})
    b = store.create_batch("wedge", {"n": 2})
    names = {}
    # interleaved: a, b, a, b; one b job of higher priority; one job of no batch
    for name, batch, prio in [("a1", a.id, 0), ("b1", b.id, 0), ("a2", a.id, 0), ("b2", b.id, 0),
                              ("b-urgent", b.id, 5), ("loose", None, 0)]:
        names[store.submit(DOC, batch_id=batch, priority=prio)[0].id] = name
    order = []
    while (job := store.claim("w", set(), 30, prefer_batches=[a.id])) is not None:
        order.append(names[job.id])
    # priority first, then the preferred batch, then age
    assert order == ["b-urgent", "a1", "a2", "b1", "b2", "loose"]
    with pytest.raises(ValueError):
        store.claim("w", set(), 30, prefer_batches=["x" * 65])


def test_claim_sets_the_lease_and_counts_the_attempt(store, clock):
    job, _ = store.submit(DOC)
    before = clock.peek()
    got = store.claim("w1", {"gpu"}, 45)
    assert got.id == job.id and got.status is R and got.attempts == 1
    assert got.lease_owner == got.worker == "w1"
    assert got.started_at >= before and got.heartbeat_at == got.started_at
    assert got.lease_expires_at == got.started_at + timedelta(seconds=45)
    assert store.get(job.id) == got


def test_capability_routing(store):
    lss, _ = store.submit(DOC, requires="native_lss", priority=9)
    gpu, _ = store.submit(DOC, requires="gpu", priority=5)
    anyone, _ = store.submit(DOC)
    # a CPU worker (lavapipe) never gets the GPU jobs, even though they have a higher priority
    assert store.claim("cpu", {"lavapipe"}, 30).id == anyone.id
    assert store.claim("cpu", {"lavapipe"}, 30) is None
    assert store.claim("plain", set(), 30) is None
    assert store.claim("gpu-no-lss", {"gpu", "lavapipe"}, 30).id == gpu.id
    assert store.claim("gpu-no-lss", {"gpu"}, 30) is None
    assert store.claim("rtx", {"gpu", "native_lss"}, 30).id == lss.id
    assert store.get(lss.id).worker == "rtx" and store.get(gpu.id).worker == "gpu-no-lss"


# ---------------------------------------------------------------------------------------- worker reports

def test_heartbeat_renews_and_reports_progress(store, clock):
    job = _running(store)
    clock.advance(10)
    hb = store.heartbeat(job.id, "w1", 30, progress=0.25)
    assert hb and hb.held and not hb.cancel_requested
    got = store.get(job.id)
    assert got.progress == 0.25 and got.lease_expires_at == got.heartbeat_at + timedelta(seconds=30)
    assert got.heartbeat_at > job.heartbeat_at
    assert not store.heartbeat(job.id, "intruder", 30)                      # not the owner
    assert not store.heartbeat("0" * 32, "w1", 30)                          # no such job
    with pytest.raises(ValueError, match=r"^progress must be a number in \[0, 1\], got 1.5$"):
        store.heartbeat(job.id, "w1", 30, progress=1.5)


def test_succeed_publishes_once(store, clock):
    job = _running(store)
    assert store.succeed(job.id, "w1", "/results/" + job.id, {"total_ms": 12.5}, "lavapipe")
    got = store.get(job.id)
    assert (got.status, got.result_dir, got.timings, got.device, got.progress) == \
        (OK, "/results/" + job.id, {"total_ms": 12.5}, "lavapipe", 1.0)
    assert got.lease_owner is None and got.lease_expires_at is None and got.finished_at > got.started_at
    assert got.worker == "w1"
    # a second report, from anyone, changes nothing
    assert not store.succeed(job.id, "w1", "/elsewhere", {}, "gpu")
    assert not store.fail(job.id, "w1", "late", "internal", transient=True)
    assert not store.canceled(job.id, "w1")
    assert not store.heartbeat(job.id, "w1", 30)
    assert store.get(job.id) == got


def test_report_for_a_queued_job_is_refused(store):
    job, _ = store.submit(DOC)
    assert not store.succeed(job.id, "w1", "/r", {}, "d")
    assert store.fail(job.id, "w1", "x", "internal", transient=False) is None
    assert not store.canceled(job.id, "w1")
    assert store.get(job.id) == job


def test_permanent_failure(store):
    job = _running(store, max_attempts=3)
    assert store.fail(job.id, "w1", "bad_scene: unknown field", "bad_scene", transient=False) is FAIL
    got = store.get(job.id)
    assert (got.status, got.error, got.error_kind, got.attempts) == (FAIL, "bad_scene: unknown field",
                                                                     "bad_scene", 1)
    assert got.finished_at is not None and got.lease_owner is None
    assert store.claim("w2", set(), 30) is None


def test_transient_failures_until_attempts_are_exhausted(store):
    job, _ = store.submit(DOC, max_attempts=3)
    for attempt in (1, 2):
        got = store.claim(f"w{attempt}", set(), 30)
        assert got.id == job.id and got.attempts == attempt
        assert store.fail(job.id, f"w{attempt}", "device lost", "device_lost", transient=True) is Q
        requeued = store.get(job.id)
        assert (requeued.status, requeued.attempts, requeued.error_kind) == (Q, attempt, "device_lost")
        assert requeued.lease_owner is None and requeued.started_at is None and requeued.finished_at is None
    got = store.claim("w3", set(), 30)
    assert got.attempts == 3
    assert store.fail(job.id, "w3", "device lost again", "device_lost", transient=True) is FAIL
    final = store.get(job.id)
    assert (final.status, final.attempts, final.error) == (FAIL, 3, "device lost again")
    assert store.claim("w4", set(), 30) is None


# ---------------------------------------------------------------------------------------------- leases

def test_lost_lease_requeues_and_the_late_result_is_refused(store, clock):
    job = _running(store, worker="w1", lease_s=30, max_attempts=3)
    clock.advance(10)
    assert store.heartbeat(job.id, "w1", 30)                        # renewed: expires 40 s after the claim
    clock.advance(25)
    assert store.requeue_expired() == []                           # 35 s: still within the renewed lease
    # w1 is killed: no more heartbeats
    clock.advance(10)
    assert store.requeue_expired() == [job.id]
    got = store.get(job.id)
    assert (got.status, got.attempts, got.error, got.error_kind) == (Q, 1, LEASE_LOST_ERROR, "lease_expired")
    assert got.lease_owner is None and got.lease_expires_at is None
    assert store.requeue_expired() == []
    # another worker takes it over
    again = store.claim("w2", set(), 30)
    assert again.id == job.id and again.attempts == 2 and again.lease_owner == "w2"
    # the lost worker wakes up: every report of it is refused, no second result can appear
    assert not store.heartbeat(job.id, "w1", 30)
    assert not store.succeed(job.id, "w1", "/results/w1", {}, "gpu0")
    assert store.fail(job.id, "w1", "x", "internal", transient=True) is None
    assert not store.canceled(job.id, "w1")
    assert store.succeed(job.id, "w2", "/results/w2", {"ms": 1}, "gpu1")
    final = store.get(job.id)
    assert (final.status, final.result_dir, final.worker, final.attempts) == (OK, "/results/w2", "w2", 2)


def test_lost_lease_with_no_attempt_left_fails(store, clock):
    job = _running(store, max_attempts=1)
    assert store.requeue_expired(now=clock.peek() + timedelta(seconds=31)) == [job.id]
    got = store.get(job.id)
    assert (got.status, got.attempts, got.error, got.error_kind) == (FAIL, 1, LEASE_LOST_ERROR, "lease_expired")
    assert got.finished_at is not None


def test_requeue_expired_leaves_live_leases_and_other_states(store, clock):
    short = _running(store, worker="a", lease_s=5)
    long = _running(store, worker="b", lease_s=500)
    done = _running(store, worker="c", lease_s=5)
    assert store.succeed(done.id, "c", "/r", {}, "d")
    queued, _ = store.submit(DOC)
    clock.advance(60)
    assert store.requeue_expired() == [short.id]
    assert store.get(long.id).status is R and store.get(queued.id).status is Q and store.get(done.id).status is OK
    with pytest.raises(ValueError):
        store.requeue_expired(now=clock.peek().replace(tzinfo=None))


def test_real_time_lease_expiry(db_url):
    """The same with the system clock and a real 0.2 s lease."""
    import time

    from hairlook.store import open_store

    with open_store(db_url) as store:
        job, _ = store.submit(DOC)
        assert store.claim("w1", set(), 0.2).id == job.id
        assert store.requeue_expired() == []
        time.sleep(0.3)
        assert store.requeue_expired() == [job.id]
        assert not store.succeed(job.id, "w1", "/late", {}, "d")
        assert store.get(job.id).status is Q


# ---------------------------------------------------------------------------------------------- cancel

def test_cancel_a_queued_job(store):
    job, _ = store.submit(DOC)
    got = store.request_cancel(job.id)
    assert got.status is CANCEL and got.finished_at is not None and got.attempts == 0
    assert store.claim("w", set(), 30) is None
    assert store.request_cancel(job.id) == got                      # canceling again: no change


def test_cancel_a_running_job(store):
    job = _running(store)
    got = store.request_cancel(job.id)
    assert got.status is R and got.cancel_requested
    assert store.request_cancel(job.id) == got
    hb = store.heartbeat(job.id, "w1", 30)
    assert hb.held and hb.cancel_requested
    assert not store.canceled(job.id, "intruder")
    assert store.canceled(job.id, "w1")
    final = store.get(job.id)
    assert final.status is CANCEL and final.lease_owner is None and final.finished_at is not None
    assert not store.heartbeat(job.id, "w1", 30)


def test_cancel_requested_then_worker_lost_is_canceled(store, clock):
    job = _running(store)
    store.request_cancel(job.id)
    clock.advance(60)
    assert store.requeue_expired() == [job.id]
    got = store.get(job.id)
    assert got.status is CANCEL and got.error is None


def test_a_canceled_job_keeps_no_error_of_an_earlier_attempt(store, clock):
    """A timeout (transient, requeued), then a cancel: every way to canceled clears error and error_kind."""
    paths = {
        "queued": lambda j: store.request_cancel(j.id),
        "acknowledged": lambda j: (store.request_cancel(j.id), store.canceled(j.id, "w1")),
        "transient_failure": lambda j: (store.request_cancel(j.id),
                                        store.fail(j.id, "w1", "timeout again", kind="timeout", transient=True)),
        "lease_lost": lambda j: (store.request_cancel(j.id), clock.advance(60), store.requeue_expired()),
    }
    for name, cancel in paths.items():
        job = _running(store, max_attempts=3)
        assert store.fail(job.id, "w1", "time limit of 1 s", kind="timeout", transient=True) is Q
        assert store.get(job.id).error_kind == "timeout"
        if name != "queued":
            assert store.claim("w1", set(), 30.0).id == job.id
        cancel(job)
        got = store.get(job.id)
        assert got.status is CANCEL and got.error is None and got.error_kind is None, (name, got)


def test_cancel_requested_then_transient_failure_is_canceled(store):
    job = _running(store)
    store.request_cancel(job.id)
    assert store.fail(job.id, "w1", "killed", "canceled", transient=True) is CANCEL


def test_cancel_requested_but_the_render_finished(store):
    job = _running(store)
    store.request_cancel(job.id)
    assert store.succeed(job.id, "w1", "/r", {}, "d")
    assert store.get(job.id).status is OK


def test_cancel_refused_for_final_jobs(store):
    ok = _running(store)
    store.succeed(ok.id, "w1", "/r", {}, "d")
    _refused(lambda: store.request_cancel(ok.id),
             "a succeeded job cannot become canceled (allowed from succeeded: none, it is final)")
    bad = _running(store)
    store.fail(bad.id, "w1", "e", "internal", transient=False)
    err = _refused(lambda: store.request_cancel(bad.id),
                   "a failed job cannot become canceled (allowed from failed: queued)")
    assert err.job_id == bad.id
    with pytest.raises(NotFound, match=r"^job '0+' not found$"):
        store.request_cancel("0" * 32)


# ----------------------------------------------------------------------------------------------- retry

def test_retry_a_failed_job_resets_attempts(store):
    job = _running(store, max_attempts=1)
    store.fail(job.id, "w1", "device lost", "device_lost", transient=True)
    assert store.get(job.id).status is FAIL
    got = store.retry(job.id)
    assert (got.status, got.attempts, got.error, got.error_kind, got.progress) == (Q, 0, None, None, 0.0)
    assert got.finished_at is None and got.started_at is None and got.created_at == job.created_at
    again = store.claim("w2", set(), 30)
    assert again.id == job.id and again.attempts == 1
    assert store.succeed(job.id, "w2", "/r", {}, "d")


def test_retry_a_canceled_job(store):
    job = _running(store)
    store.request_cancel(job.id)
    store.canceled(job.id, "w1")
    got = store.retry(job.id)
    assert got.status is Q and not got.cancel_requested and got.attempts == 0
    assert store.claim("w2", set(), 30).id == job.id


def test_retry_refused_for_other_states(store):
    queued, _ = store.submit(DOC)
    _refused(lambda: store.retry(queued.id),
             "a queued job cannot become queued (allowed from queued: running, canceled)")
    running = _running(store)
    _refused(lambda: store.retry(running.id), "a running job cannot be retried (only failed or canceled jobs can)")
    store.succeed(running.id, "w1", "/r", {}, "d")
    _refused(lambda: store.retry(running.id),
             "a succeeded job cannot become queued (allowed from succeeded: none, it is final)")
    assert store.get(running.id).status is OK and store.get(queued.id).status is Q
    with pytest.raises(NotFound):
        store.retry("0" * 32)


def test_every_allowed_transition_happens_through_the_store(store, clock):
    """Each edge of the table is taken by some store call (the table has no dead entries)."""
    seen = set()

    def note(before, after):
        seen.add((before, after))

    a, _ = store.submit(DOC)
    store.request_cancel(a.id)
    note(Q, CANCEL)
    store.retry(a.id)
    note(CANCEL, Q)
    b = store.claim("w", set(), 30)
    note(Q, R)
    store.fail(b.id, "w", "t", "timeout", transient=True)
    note(R, Q)
    store.claim("w", set(), 30)
    store.fail(b.id, "w", "p", "bad_scene", transient=False)
    note(R, FAIL)
    store.retry(b.id)
    note(FAIL, Q)
    c = store.claim("w", set(), 30)
    store.request_cancel(c.id)
    store.canceled(c.id, "w")
    note(R, CANCEL)
    store.retry(c.id)
    d = store.claim("w", set(), 30)
    store.succeed(d.id, "w", "/r", {}, "x")
    note(R, OK)
    from hairlook.store import TRANSITIONS
    assert seen == {(s, t) for s, targets in TRANSITIONS.items() for t in targets}


# ------------------------------------------------------------------------------------------------ list

def test_cursor_pagination_with_submissions_between_pages(store):
    original = [store.submit(DOC, tags=["t"] if i % 3 == 0 else [])[0].id for i in range(120)]
    seen: list[str] = []
    added: list[str] = []
    cursor = None
    pages = 0
    while True:
        records, cursor = store.list_jobs(limit=17, cursor=cursor)
        pages += 1
        seen += [r.id for r in records]
        if cursor is None:
            break
        # new submissions between pages: they are newer than the cursor, so they neither repeat nor shift
        added += [store.submit(DOC)[0].id for _ in range(3)]
    assert pages == 8                                                      # ceil(120 / 17)
    assert len(seen) == len(set(seen)) == 120
    assert seen == list(reversed(original))                               # newest first, no gaps
    assert not set(added) & set(seen)
    # a fresh listing shows everything
    everything, cur = store.list_jobs(limit=1000)
    assert cur is None and len(everything) == 120 + len(added)


def test_list_filters(store):
    batch = store.create_batch("wedge", {"set": ["render.spp=1,2"]})
    in_batch = [store.submit(DOC, batch_id=batch.id, tags=["wedge", "a b"])[0].id for _ in range(3)]
    tagged = store.submit(DOC, tags=["hero"])[0].id
    running = _running(store)
    assert [r.id for r in store.list_jobs(batch_id=batch.id)[0]] == in_batch[::-1]
    assert [r.id for r in store.list_jobs(tag="hero")[0]] == [tagged]
    assert [r.id for r in store.list_jobs(tag="a b")[0]] == in_batch[::-1]
    assert store.list_jobs(tag="her")[0] == []
    assert [r.id for r in store.list_jobs(status="running")[0]] == [running.id]
    assert len(store.list_jobs(status=JobStatus.queued)[0]) == 4
    page, cur = store.list_jobs(status="queued", limit=3)
    rest, end = store.list_jobs(status="queued", limit=3, cursor=cur)
    assert len(page) == 3 and len(rest) == 1 and end is None
    assert store.counts() == {Q: 4, R: 1, OK: 0, FAIL: 0, CANCEL: 0}
    with pytest.raises(ValueError, match="unknown job status 'paused'"):
        store.list_jobs(status="paused")
    with pytest.raises(ValueError, match=r"^limit must be at most 1000, got 1001$"):
        store.list_jobs(limit=1001)


# the last two: instants that parse but lie outside the UTC range (0001-01-01T00:00:00+23:59, 9999-12-31T23:59:59-23:59)
@pytest.mark.parametrize("cursor", ["", "nonsense!", "WyJ4Il0", "WzEsMl0", "x" * 600, "WyIwMDAxLTAxLTAxVDAwOjAwOjAwKzIzOjU5IiwgIngiXQ", "WyI5OTk5LTEyLTMxVDIzOjU5OjU5LTIzOjU5IiwgIngiXQ"])
def test_invalid_cursor(store, cursor):
    with pytest.raises(InvalidCursor, match="^invalid cursor"):
        store.list_jobs(cursor=cursor)


def test_same_created_at_is_ordered_by_id(db_url):
    """Equal timestamps (a coarse clock) still page without duplicates or gaps: the id breaks ties."""
    from datetime import UTC, datetime

    from hairlook.store import open_store

    fixed = datetime(2031, 5, 5, tzinfo=UTC)
    with open_store(db_url, clock=lambda: fixed) as store:
        ids = sorted((store.submit(DOC)[0].id for _ in range(25)), reverse=True)
        seen, cursor = [], None
        while True:
            records, cursor = store.list_jobs(limit=4, cursor=cursor)
            seen += [r.id for r in records]
            if cursor is None:
                break
        assert seen == ids


# ----------------------------------------------------------------------------- batches, assets, workers

def test_batches(store):
    wedge = store.create_batch("wedge", {"set": {"render.max_bounces": [0, 1, 2]}})
    turn = store.create_batch("turntable", {"frames": 36})
    assert store.get_batch(wedge.id) == wedge and wedge.contact_sheet is None
    sheet = store.set_contact_sheet(wedge.id, "/results/batches/x/contact_sheet.png")
    assert sheet.contact_sheet == "/results/batches/x/contact_sheet.png"
    assert [b.id for b in store.list_batches()[0]] == [turn.id, wedge.id]
    assert [b.id for b in store.list_batches(kind="wedge")[0]] == [wedge.id]
    page, cur = store.list_batches(limit=1)
    assert [b.id for b in page] == [turn.id] and store.list_batches(limit=1, cursor=cur) == ([sheet], None)
    with pytest.raises(ValueError, match=r"^batch kind must be one of wedge, turntable, got 'sweep'$"):
        store.create_batch("sweep", {})
    with pytest.raises(NotFound, match=r"^batch 'nope' not found$"):
        store.get_batch("nope")
    with pytest.raises(NotFound):
        store.set_contact_sheet("nope", "/x")


def test_assets(store):
    from hairlook.store import content_id

    data = b"HAIR" + bytes(100)
    aid = content_id(data)
    asset, created = store.add_asset(aid, "head.hair", "hair", len(data))
    assert created and asset.id == aid and asset.size == 104
    again, created_again = store.add_asset(aid, "renamed.hair", "hair", len(data))
    assert not created_again and again == asset                      # the same content is stored once
    other, _ = store.add_asset(content_id(b"o"), "head.obj", "obj", 1)
    assert store.get_asset(aid) == asset
    assert [a.id for a in store.list_assets()[0]] == [other.id, aid]
    assert [a.id for a in store.list_assets(kind="hair")[0]] == [aid]
    with pytest.raises(ValueError, match="SHA-256"):
        store.add_asset("abc", "x", "hair", 1)
    with pytest.raises(NotFound, match=r"^asset 'f+' not found$"):
        store.get_asset("f" * 64)


def test_workers(store, clock):
    w = store.upsert_worker("host-1:123", name="host-1", devices=[{"name": "lavapipe", "native_lss": False}],
                            queues=["lavapipe"])
    assert (w.id, w.name, w.devices, w.queues, w.current_job) == \
        ("host-1:123", "host-1", [{"name": "lavapipe", "native_lss": False}], ["lavapipe"], None)
    job = _running(store, worker="host-1:123")
    clock.advance(5)
    assert store.worker_heartbeat("host-1:123", current_job=job.id)
    got = store.get_worker("host-1:123")
    assert got.current_job == job.id and got.heartbeat_at > w.heartbeat_at
    assert not store.worker_heartbeat("unknown")
    with pytest.raises(NotFound, match=r"^job '0+' not found$"):
        store.worker_heartbeat("host-1:123", current_job="0" * 32)
    # a restart re-registers: new devices, no current job
    clock.advance(5)
    again = store.upsert_worker("host-1:123", name="host-1", devices=[], queues=["gpu", "native_lss"])
    assert again.queues == ["gpu", "native_lss"] and again.current_job is None
    store.upsert_worker("host-2:7", name="host-2")
    assert [x.id for x in store.list_workers()] == ["host-1:123", "host-2:7"]
    assert [x.id for x in store.list_workers(seen_since=again.heartbeat_at + timedelta(microseconds=1))] == \
        ["host-2:7"]
    with pytest.raises(NotFound, match=r"^worker 'nope' not found$"):
        store.get_worker("nope")


def test_a_succeeded_result_is_found_by_its_reuse_key(store, clock):
    key, other = "a" * 64, "b" * 64
    assert store.find_reusable(key) is None
    first = _running(store)
    assert store.succeed(first.id, "w1", "/results/1", {"seconds": {}}, "gpu", reuse_key=key)
    assert store.find_reusable(key).id == first.id and store.find_reusable(other) is None
    assert store.find_reusable(key, exclude=first.id) is None
    # a job answered from it is not a source itself; a later render with the key is preferred
    second = _running(store)
    assert store.succeed(second.id, "w1", "/results/2", {}, "gpu", reuse_key=key, reused_from=first.id)
    got = store.get(second.id)
    assert (got.reuse_key, got.reused_from) == (key, first.id)
    assert store.find_reusable(key).id == first.id
    third = _running(store)
    assert store.succeed(third.id, "w1", "/results/3", {}, "gpu", reuse_key=key)
    assert store.find_reusable(key).id == third.id
    # a running or failed job with the key is no result
    fourth = _running(store)
    assert store.fail(fourth.id, "w1", "boom", "internal", transient=False) is JobStatus.failed
    assert store.find_reusable(key).id == third.id
    with pytest.raises(ValueError, match="reuse_key"):
        store.find_reusable("not-a-key")
    with pytest.raises(ValueError, match="reuse_key"):
        store.succeed(fourth.id, "w1", "/r", {}, None, reuse_key="A" * 64)


def test_get_many_and_listings_without_documents(store):
    a, _ = store.submit(DOC)
    b, _ = store.submit({**DOC, "render": {"spp": 3}})
    got = store.get_many([a.id, b.id, a.id, "0" * 32])
    assert set(got) == {a.id, b.id} and got[b.id].document == {**DOC, "render": {"spp": 3}}
    assert store.get_many([]) == {}
    with pytest.raises(InvalidArgument, match="at most 1000 ids"):
        store.get_many(str(i) for i in range(1001))
    page, _ = store.list_jobs(documents=False)
    full, _ = store.list_jobs()
    assert [r.id for r in page] == [r.id for r in full] and all(r.document is None for r in page)
    assert [r for r in full if r.id == a.id][0].document == DOC
    from dataclasses import replace
    assert [replace(r, document=None) for r in full] == page   # nothing else differs
    store.ping()


def test_a_retry_unrecords_the_batchs_contact_sheet(store):
    batch = store.create_batch("wedge", {"combinations": []})
    job, _ = store.submit(DOC, batch_id=batch.id)
    other, _ = store.submit(DOC)
    store.request_cancel(job.id)
    store.request_cancel(other.id)
    store.set_contact_sheet(batch.id, "/x/contact_sheet.png")
    store.retry(other.id)   # not of the batch: the sheet stays
    assert store.get_batch(batch.id).contact_sheet == "/x/contact_sheet.png"
    store.retry(job.id)
    assert store.get_batch(batch.id).contact_sheet is None
