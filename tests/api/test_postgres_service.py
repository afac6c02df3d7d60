"""The REST API with its job store on a real PostgreSQL server (tests/pgserver.py): `hairlook serve` with
HAIRLOOK_DATABASE_URL naming a fresh database, the embedded worker and the real hairpt (lavapipe on CI).

The core flows of test_jobs_api.py and test_service_lifecycle.py once more on PostgreSQL: submit and render to
succeeded, listing with cursor pages and status / tag filters, an Idempotency-Key repeated, canceling a queued
job, retrying a failed one, and a restart with queued jobs that then finish exactly once.
"""

from __future__ import annotations

import time

import psycopg
import pytest

from hairlook.assets.grooms import builtin_groom
from hairlook.assets.hairfile import write_groom
from pgserver import PostgresServer, acquire_server, release_server
from support import read_exr

pytestmark = pytest.mark.slow


@pytest.fixture(scope="session")
def pg():
    """The session's PostgreSQL server (the one the store tests use when they run in the same session)."""
    server = acquire_server()
    try:
        yield server
    finally:
        release_server()


def _database(pg: PostgresServer) -> tuple[str, str]:
    name = pg.create_database()
    return name, pg.url(name)


def _job_rows(pg: PostgresServer, name: str) -> list[tuple[str, str]]:
    """(id, status) of every job row, read from PostgreSQL itself."""
    with psycopg.connect(pg.dsn(name)) as conn:
        return [(r[0], r[1]) for r in conn.execute("SELECT id, status FROM jobs ORDER BY id").fetchall()]


@pytest.fixture(scope="module")
def pg_service(pg, kit, tmp_path_factory):
    """One service on a fresh PostgreSQL database for this module: 1 worker, lease 3 s, file sources allowed
    under its own asset folder."""
    root = tmp_path_factory.mktemp("api-pg")
    assets = root / "assets"
    assets.mkdir()
    name, url = _database(pg)
    s = kit.Server(root / "svc", workers=1, HAIRLOOK_DATABASE_URL=url, HAIRLOOK_LEASE_S="3",
                   HAIRLOOK_ASSET_ROOTS=str(assets))
    s.start()
    s.assets, s.db_name = assets, name
    yield s
    code = s.stop()
    pg.drop_database(name)
    assert code == 0, f"hairlook serve exited with {code} on SIGINT:\n{s.log[-3000:]}"


def _occupy_the_worker(s, kit) -> dict:
    """A long render that holds the one worker (its job is canceled by the caller)."""
    job = s.submit(kit.tiny_job(width=32, height=32, spp=100000), tag=["pg-blocker"])
    s.wait(job["id"], until=lambda j: j["status"] == "running", timeout=60)
    return job


def test_health_names_the_postgresql_store(pg_service):
    assert pg_service.client.get("/healthz").json() == {"status": "ok", "store": "postgresql", "workers": 1}
    assert not (pg_service.data_dir / "jobs.db").exists()


def test_submit_renders_to_succeeded_and_the_outputs_download(pg_service, pg, kit, tmp_path):
    s = pg_service
    job = s.submit(kit.tiny_job(), tag=["pg", "lookdev"], priority=2)
    assert job["status"] == "queued" and job["tags"] == ["pg", "lookdev"] and job["priority"] == 2
    done = s.wait(job["id"])
    assert done["status"] == "succeeded", done
    assert done["attempts"] == 1 and done["progress"] == 1.0 and done["error"] is None and done["device"]
    assert {"render.exr", "metrics.json", "render.png"} <= set(done["outputs"])
    r = s.client.get(f"/v1/jobs/{job['id']}/outputs/render.exr")
    assert r.status_code == 200
    (tmp_path / "render.exr").write_bytes(r.content)
    channels, _ = read_exr(tmp_path / "render.exr")
    assert channels["R"].shape == (24, 24) and float(channels["R"].max()) > 0
    assert [p.name for p in (s.data_dir / "outputs" / job["id"]).iterdir()] == ["1"]
    assert (job["id"], "succeeded") in _job_rows(pg, s.db_name)      # the record lives in PostgreSQL


def test_idempotency_key_returns_the_first_job(pg_service, kit):
    c = pg_service.client
    job = kit.tiny_job(seed=11)
    h = {"Idempotency-Key": "pg-idem-1"}
    first = c.post("/v1/jobs", json=job, headers=h)
    assert first.status_code == 201
    again = c.post("/v1/jobs", json=job, headers=h)
    assert again.status_code == 200 and again.json()["id"] == first.json()["id"]
    assert again.headers["idempotent-replayed"] == "true"
    other = c.post("/v1/jobs", json=job, headers=h, params={"priority": 4})
    assert other.status_code == 409 and "pg-idem-1" in other.json()["detail"]
    assert pg_service.wait(first.json()["id"])["status"] == "succeeded"
    tagged = c.get("/v1/jobs", params={"limit": 500}).json()["jobs"]
    assert [j["id"] for j in tagged].count(first.json()["id"]) == 1


def test_cancel_queued_jobs_and_list_them_by_pages_status_and_tag(pg_service, kit):
    s, c = pg_service, pg_service.client
    blocker = _occupy_the_worker(s, kit)
    ids = [s.submit(kit.tiny_job(), tag=["pg-page"])["id"] for _ in range(3)]
    assert all(c.get(f"/v1/jobs/{i}").json()["status"] == "queued" for i in ids)

    r = c.post(f"/v1/jobs/{ids[0]}/cancel")                   # queued -> canceled at once
    assert r.status_code == 200 and r.json()["status"] == "canceled" and r.json()["attempts"] == 0

    got, cursor, pages = [], None, 0
    while True:
        params = {"tag": "pg-page", "limit": 2, **({"cursor": cursor} if cursor else {})}
        page = c.get("/v1/jobs", params=params).json()
        got += [j["id"] for j in page["jobs"]]
        pages += 1
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert got == ids[::-1] and pages == 2                     # newest first, 2 + 1
    queued = c.get("/v1/jobs", params={"status": "queued", "tag": "pg-page"}).json()["jobs"]
    assert [j["id"] for j in queued] == ids[:0:-1]
    canceled = c.get("/v1/jobs", params={"status": "canceled", "tag": "pg-page"}).json()["jobs"]
    assert [j["id"] for j in canceled] == [ids[0]]
    running = c.get("/v1/jobs", params={"status": "running"}).json()["jobs"]
    assert [j["id"] for j in running] == [blocker["id"]]
    assert c.get("/v1/jobs", params={"tag": "no-such-tag"}).json() == {"jobs": [], "next_cursor": None}
    r = c.get("/v1/jobs", params={"cursor": "garbage"})
    assert r.status_code == 400 and "cursor" in r.json()["detail"]

    for i in [*ids[1:], blocker["id"]]:
        assert c.post(f"/v1/jobs/{i}/cancel").status_code == 200
    for i in [*ids, blocker["id"]]:
        assert s.wait(i, timeout=60)["status"] == "canceled"
    assert c.post(f"/v1/jobs/{ids[0]}/cancel").status_code == 200   # canceling again changes nothing


def test_retry_a_failed_job_once_its_file_is_whole(pg_service, kit):
    s, c = pg_service, pg_service.client
    hair = s.assets / "arrives-later.hair"
    hair.write_bytes(b"HAIR" + b"\0" * 12)       # there at submission (checked then), but cut short
    job = kit.tiny_job()
    job["scene"]["grooms"][0]["source"] = f"file:{hair}"
    rec = s.submit(job)
    failed = s.wait(rec["id"])
    assert failed["status"] == "failed" and failed["error_kind"] == "bad_input", failed
    assert str(hair) in failed["error"] and failed["attempts"] == 1
    r = c.post(f"/v1/jobs/{rec['id']}/cancel")
    assert r.status_code == 409                                 # failed is final for cancel

    write_groom(hair, builtin_groom("wavy", strands=200, segments=8, seed=2))
    r = c.post(f"/v1/jobs/{rec['id']}/retry")
    assert r.status_code == 200 and r.json()["status"] in ("queued", "running") and r.json()["attempts"] <= 1
    assert r.json()["error"] is None
    done = s.wait(rec["id"])
    assert done["status"] == "succeeded" and done["attempts"] == 1, done
    assert c.post(f"/v1/jobs/{rec['id']}/retry").status_code == 409


def test_restart_with_queued_jobs_finishes_each_once(pg, kit, tmp_path):
    name, url = _database(pg)
    s = kit.Server(tmp_path / "svc", workers=1, HAIRLOOK_DATABASE_URL=url, HAIRLOOK_LEASE_S="3")
    try:
        s.start()
        # long enough (~5 s in batches of 8 spp) that the stop below always finds it rendering
        first = s.submit(kit.tiny_job(width=32, height=32, spp=4000, spp_per_batch=8))
        s.wait(first["id"], until=kit.rendering, timeout=60)
        rest = [s.submit(kit.tiny_job(seed=20 + k), tag=["pg-restart"])["id"] for k in range(3)]
        assert {s.client.get(f"/v1/jobs/{i}").json()["status"] for i in rest} == {"queued"}
        t0 = time.monotonic()
        assert s.stop() == 0                                    # Ctrl-C mid-render: the job goes back
        print(f"stopped in {time.monotonic() - t0:.2f} s")
        assert not kit.renderer_processes(s.data_dir), "hairpt outlived the service"
        ids = [first["id"], *rest]
        assert {st for i, st in _job_rows(pg, name) if i in ids} <= {"queued", "running"}

        s.start()                                               # the same database, a new process
        assert s.client.get("/healthz").json()["store"] == "postgresql"
        for i in ids:
            done = s.wait(i, timeout=120)
            assert done["status"] == "succeeded", done
            # one published result per job: the attempt that succeeded
            assert [p.name for p in (s.data_dir / "outputs" / i).iterdir()] == [str(done["attempts"])]
            assert not list((s.data_dir / "tmp").glob(f"{i}-*"))
        assert 1 <= s.client.get(f"/v1/jobs/{first['id']}").json()["attempts"] <= 2
        rows = _job_rows(pg, name)
        assert sorted(i for i, _ in rows) == sorted(ids) and {st for _, st in rows} == {"succeeded"}
        listed = s.client.get("/v1/jobs", params={"tag": "pg-restart"}).json()["jobs"]
        assert [j["id"] for j in listed] == rest[::-1]
    finally:
        code = s.stop()
        pg.drop_database(name)
    assert code in (0, None), s.log[-3000:]
