"""Many claimers at once, on each backend: every job is claimed exactly once, none lost, none twice."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

from hairlook.store import InvalidTransition, JobStatus, open_store

N_JOBS = 200
N_THREADS = 8
N_PROCESSES = 3
REPO = Path(__file__).resolve().parents[2]

CLAIMER = """
import json, os, sys, time
from hairlook.store import open_store
store = open_store(sys.argv[1], migrate=False)
open(sys.argv[3] + "." + sys.argv[2], "w").close()          # ready
while not os.path.exists(sys.argv[3]):                      # all start claiming together
    time.sleep(0.01)
ids = []
while (job := store.claim(sys.argv[2], set(), 60)) is not None:
    ids.append(job.id)
    assert store.succeed(job.id, sys.argv[2], "/results/" + job.id, {}, "cpu")
print(json.dumps(ids))
"""


def _run_threads(target, n):
    errors: list[BaseException] = []

    def guarded(i):
        try:
            target(i)
        except BaseException as e:  # re-raised in the test thread below
            errors.append(e)

    threads = [threading.Thread(target=guarded, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    assert not any(t.is_alive() for t in threads), "a claimer hung"
    if errors:
        raise errors[0]


def test_threads_claim_every_job_exactly_once(db_url):
    with open_store(db_url) as store:
        submitted = {store.submit({"n": i}, priority=i % 4)[0].id for i in range(N_JOBS)}
        claims: list[tuple[int, str]] = []
        lock = threading.Lock()

        def claimer(i):
            worker = f"t{i}"
            while (job := store.claim(worker, {"gpu"}, 60)) is not None:
                with lock:
                    claims.append((i, job.id))
                assert store.heartbeat(job.id, worker, 60, progress=0.5)
                assert store.succeed(job.id, worker, "/results/" + job.id, {"i": i}, "cpu")

        _run_threads(claimer, N_THREADS)
        counts = Counter(job_id for _, job_id in claims)
        assert set(counts) == submitted and set(counts.values()) == {1}
        assert len({i for i, _ in claims}) > 1                    # the work was really shared
        jobs, cursor = store.list_jobs(limit=1000)
        assert cursor is None and len(jobs) == N_JOBS
        assert all(j.status is JobStatus.succeeded and j.attempts == 1 for j in jobs)
        owner = {job_id: f"t{i}" for i, job_id in claims}
        assert all(j.worker == owner[j.id] and j.result_dir == "/results/" + j.id for j in jobs)
        assert store.claim("late", {"gpu"}, 60) is None


def test_processes_claim_every_job_exactly_once(db_url, tmp_path):
    with open_store(db_url) as store:
        submitted = {store.submit({"n": i})[0].id for i in range(N_JOBS)}
    go = tmp_path / "go"
    procs = [subprocess.Popen([sys.executable, "-c", CLAIMER, db_url, f"p{i}", str(go)], cwd=REPO,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(N_PROCESSES)]
    deadline = time.monotonic() + 120
    while not all((tmp_path / f"go.p{i}").exists() for i in range(N_PROCESSES)):
        assert time.monotonic() < deadline and all(p.poll() is None for p in procs), "a claimer did not start"
        time.sleep(0.02)
    go.touch()
    results = []
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
        results.append(json.loads(out))
    counts = Counter(job_id for ids in results for job_id in ids)
    assert set(counts) == submitted and set(counts.values()) == {1}
    assert sum(1 for ids in results if ids) > 1                  # the processes really competed
    with open_store(db_url) as store:
        assert store.counts()[JobStatus.succeeded] == N_JOBS


def test_concurrent_submissions_with_one_idempotency_key(db_url):
    with open_store(db_url) as store:
        results = []
        lock = threading.Lock()
        barrier = threading.Barrier(N_THREADS)

        def submitter(i):
            barrier.wait()
            rec, created = store.submit({"same": True}, idempotency_key="retry-storm")
            with lock:
                results.append((rec.id, created))

        _run_threads(submitter, N_THREADS)
        assert len({job_id for job_id, _ in results}) == 1
        assert sum(created for _, created in results) == 1
        assert len(store.list_jobs()[0]) == 1


def test_claims_racing_with_cancels_and_lease_expiry(db_url):
    """Claimers, a canceler and the lease reaper at once: every job ends succeeded or canceled, exactly one
    result per succeeded job, nothing left running or queued."""
    with open_store(db_url) as store:
        ids = [store.submit({"n": i})[0].id for i in range(120)]
        done = threading.Event()
        results: list[str] = []
        refused: list[str] = []
        lock = threading.Lock()

        def worker(i):
            name = f"w{i}"
            while (job := store.claim(name, set(), 30)) is not None:
                hb = store.heartbeat(job.id, name, 30)
                if hb.cancel_requested:
                    assert store.canceled(job.id, name)
                elif hb and store.succeed(job.id, name, f"/results/{job.id}", {}, "cpu"):
                    with lock:
                        results.append(job.id)

        def canceler(_):
            for job_id in ids[::5]:
                try:
                    store.request_cancel(job_id)
                except InvalidTransition as e:     # it finished first: cancel refused, result kept
                    assert e.old is JobStatus.succeeded
                    refused.append(job_id)

        def reaper(_):
            while not done.is_set():
                assert store.requeue_expired() == []       # every lease is live: nothing may be requeued
                done.wait(0.01)

        reap = threading.Thread(target=reaper, args=(0,))
        reap.start()
        try:
            _run_threads(lambda i: canceler(i) if i == 0 else worker(i), 5)
        finally:
            done.set()
            reap.join()
        final = {j.id: j for j in store.list_jobs(limit=1000)[0]}
        assert len(results) == len(set(results))
        assert {j.status for j in final.values()} <= {JobStatus.succeeded, JobStatus.canceled}
        assert {i for i, j in final.items() if j.status is JobStatus.succeeded} == set(results)
        assert all(final[i].status is JobStatus.canceled for i in ids[::5] if i not in results)
        assert set(refused) <= set(results)
