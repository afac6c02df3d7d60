"""hairlook submit / jobs / job show / job cancel against a real `hairlook serve` (subprocesses, real HTTP)."""

from __future__ import annotations

import json
import subprocess
import time

from support import VENV_PYTHON, read_exr

EXIT_JOB_FAILED, EXIT_REFUSED, EXIT_UNREACHABLE = 1, 2, 3


def _write(path, data) -> str:
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return str(path)


def _submit_id(proc) -> str:
    assert proc.returncode == 0, proc.stderr
    job_id = proc.stdout.splitlines()[0].strip()
    assert job_id and " " not in job_id, proc.stdout
    return job_id


# ------------------------------------------------------------------------------------------------ one worker, tokens
def test_submit_wait_downloads_outputs_and_the_job_is_listed(ck, auth_server, url, tmp_path):
    job = _write(tmp_path / "job.json", ck.tiny_job())
    env = ck.env(HAIRLOOK_API_TOKEN=f"{ck.TOKEN},ignored-second")   # the first token is the one sent
    p = ck.run("submit", job, "--server", url(auth_server), "--wait", "--tag", "client", "--tag", "lookdev",
               "--priority", "7", cwd=tmp_path, env=env)
    job_id = _submit_id(p)
    # default --out: ./<job id>/ of the working directory
    out = tmp_path / job_id
    exr, metrics = out / "render.exr", out / "metrics.json"
    assert exr.is_file() and metrics.is_file(), (p.stdout, p.stderr, sorted(out.iterdir()) if out.exists() else None)
    assert (out / "render.png").is_file()
    assert f"render.exr: {exr.relative_to(tmp_path)}" in p.stdout
    channels, _ = read_exr(exr)
    assert channels and next(iter(channels.values())).shape == (24, 24)
    assert isinstance(json.loads(metrics.read_text()), dict)
    assert "100%" in p.stderr   # the progress bar reached the end
    assert not list(out.glob(".*.part"))

    # jobs: the table lists it (HAIRLOOK_SERVER instead of --server), filtered by tag
    p = ck.run("jobs", "--tag", "client", env=ck.env(HAIRLOOK_SERVER=url(auth_server)))
    assert p.returncode == 0, p.stderr
    header, *rows = p.stdout.splitlines()
    assert header.split() == ["id", "status", "progress", "tags", "created", "device", "error"]
    row = next(r for r in rows if r.startswith(job_id))
    assert "succeeded" in row and "100%" in row and "client,lookdev" in row
    p = ck.run("jobs", "--server", url(auth_server), "--status", "succeeded", "--json")
    assert p.returncode == 0, p.stderr
    listed = json.loads(p.stdout)
    assert job_id in [j["id"] for j in listed] and all(j["status"] == "succeeded" for j in listed)
    p = ck.run("jobs", "--server", url(auth_server), "--status", "failed")
    assert p.returncode == 0 and job_id not in p.stdout

    # job show: human and JSON
    p = ck.run("job", "show", job_id, "--server", url(auth_server))
    assert p.returncode == 0, p.stderr
    assert "status:" in p.stdout and "succeeded" in p.stdout and "render.exr" in p.stdout
    p = ck.run("job", "show", job_id, "--server", url(auth_server), "--json")
    shown = json.loads(p.stdout)
    assert shown["status"] == "succeeded" and shown["priority"] == 7 and shown["tags"] == ["client", "lookdev"]
    assert shown["document"] == json.loads((tmp_path / "job.json").read_text())

    # cancel of a succeeded job: the service's 409 detail, exit 2 (the token is valid: first of the list)
    p = ck.run("job", "cancel", job_id, "--server", url(auth_server), env=env)
    assert p.returncode == EXIT_REFUSED, (p.stdout, p.stderr)
    assert "succeeded" in p.stderr and "token" not in p.stderr.lower()


def test_submit_with_out_and_a_failing_job(ck, auth_server, url, tmp_path):
    job = _write(tmp_path / "job.json", ck.tiny_job(width=32, height=32, spp=100000))
    out = tmp_path / "here"
    p = ck.run("submit", job, "--server", url(auth_server), "--token", ck.TOKEN, "--time-limit", "1.5",
               "--max-attempts", "1", "--wait", "--quiet", "--out", str(out))
    assert p.returncode == EXIT_JOB_FAILED, (p.stdout, p.stderr)
    job_id = p.stdout.splitlines()[0]
    assert f"job {job_id} failed" in p.stderr and "time limit" in p.stderr.lower(), p.stderr
    assert not out.exists()
    shown = json.loads(ck.run("job", "show", job_id, "--server", url(auth_server), "--json").stdout)
    assert shown["status"] == "failed" and shown["time_limit_s"] == 1.5 and shown["max_attempts"] == 1


def test_bad_job_file_prints_the_field_error(ck, auth_server, url, tmp_path):
    bad = _write(tmp_path / "bad.json", ck.tiny_job(spp=0))
    p = ck.run("submit", bad, "--server", url(auth_server), "--token", ck.TOKEN)
    assert p.returncode == EXIT_REFUSED, (p.stdout, p.stderr)
    assert p.stdout == ""
    assert "invalid job" in p.stderr and "render.spp" in p.stderr, p.stderr
    p = ck.run("submit", _write(tmp_path / "broken.json", '{"scene": '), "--server", url(auth_server),
               "--token", ck.TOKEN)
    assert p.returncode == EXIT_REFUSED and "malformed JSON" in p.stderr, p.stderr
    p = ck.run("submit", str(tmp_path / "missing.json"), "--server", url(auth_server))
    assert p.returncode == EXIT_REFUSED and "cannot read" in p.stderr, p.stderr
    p = ck.run("job", "show", "no-such-job", "--server", url(auth_server))
    assert p.returncode == EXIT_REFUSED and "no-such-job" in p.stderr, p.stderr


def test_wrong_or_missing_token(ck, auth_server, url, tmp_path):
    job = _write(tmp_path / "job.json", ck.tiny_job())
    p = ck.run("submit", job, "--server", url(auth_server), "--token", "not-the-token")
    assert p.returncode == EXIT_REFUSED, (p.stdout, p.stderr)
    assert "needs a valid API token" in p.stderr and "--token" in p.stderr and "not-the-token" not in p.stderr
    # HAIRLOOK_API_TOKEN's first token is the one sent: a valid second one does not help
    p = ck.run("submit", job, "--server", url(auth_server), env=ck.env(HAIRLOOK_API_TOKEN=f"wrong,{ck.TOKEN}"))
    assert p.returncode == EXIT_REFUSED and "needs a valid API token" in p.stderr, p.stderr
    p = ck.run("submit", job, "--server", url(auth_server))
    assert p.returncode == EXIT_REFUSED and "needs an API token" in p.stderr and "HAIRLOOK_API_TOKEN" in p.stderr
    assert p.stdout == ""


def test_unreachable_server(ck, tmp_path):
    job = _write(tmp_path / "job.json", ck.tiny_job())
    server = f"http://127.0.0.1:{ck.free_port()}"
    for args in (("submit", job, "--wait"), ("jobs",), ("job", "show", "x"), ("job", "cancel", "x")):
        p = ck.run(*args, "--server", server)
        assert p.returncode == EXIT_UNREACHABLE, (args, p.stdout, p.stderr)
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and server in lines[0] and "refused" in lines[0], p.stderr
    # the default server comes from HAIRLOOK_SERVER
    p = ck.run("jobs", env=ck.env(HAIRLOOK_SERVER=server))
    assert p.returncode == EXIT_UNREACHABLE and server in p.stderr


def test_client_imports_no_service_internals():
    # the API's models (hairlook.contract, on the store's JobStatus) are the client's too; the service is not
    code = ("import sys, hairlook.client.commands, hairlook.client.http; "
            "bad = [m for m in sys.modules if m.split('.')[:2] in (['hairlook', 'api'], ['hairlook', 'worker'])]; "
            "print(bad); sys.exit(1 if bad or 'hairlook.contract' not in sys.modules else 0)")
    p = subprocess.run([str(VENV_PYTHON), "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stdout + p.stderr


# ------------------------------------------------------------------------------------------------ no workers
def test_cancel_a_queued_job_ends_a_waiting_submit(ck, queue_server, url, tmp_path):
    job = _write(tmp_path / "job.json", ck.tiny_job())
    waiting = ck.start("submit", job, "--server", url(queue_server), "--wait", "--out", str(tmp_path / "o"),
                       cwd=tmp_path)
    try:
        job_id = waiting.stdout.readline().strip()
        assert job_id, waiting.stderr.read() if waiting.poll() is not None else "no job id"
        time.sleep(0.5)
        assert waiting.poll() is None   # queued: still waiting
        shown = json.loads(ck.run("job", "show", job_id, "--server", url(queue_server), "--json").stdout)
        assert shown["status"] == "queued"
        p = ck.run("job", "cancel", job_id, "--server", url(queue_server))
        assert p.returncode == 0, p.stderr
        assert p.stdout.strip() == f"{job_id}: canceled"
        _, err = waiting.communicate(timeout=60)
    finally:
        if waiting.poll() is None:
            waiting.kill()
            waiting.wait()
    assert waiting.returncode == EXIT_JOB_FAILED, err
    assert f"job {job_id} was canceled" in err
    assert not (tmp_path / "o").exists()
    p = ck.run("job", "show", job_id, "--server", url(queue_server))
    assert "canceled" in p.stdout


def test_submit_options_idempotency_and_pagination(ck, queue_server, url, tmp_path):
    job = _write(tmp_path / "job.json", ck.tiny_job())
    ids = [_submit_id(ck.run("submit", job, "--server", url(queue_server), "--tag", "page")) for _ in range(5)]
    assert len(set(ids)) == 5
    p = ck.run("jobs", "--server", url(queue_server), "--tag", "page", "--page-size", "2", "--limit", "0",
               "--json")
    assert p.returncode == 0, p.stderr
    assert [j["id"] for j in json.loads(p.stdout)] == ids[::-1]   # newest first, across three pages
    p = ck.run("jobs", "--server", url(queue_server), "--tag", "page", "--page-size", "2", "--limit", "3",
               "--json")
    assert [j["id"] for j in json.loads(p.stdout)] == ids[::-1][:3]
    p = ck.run("jobs", "--server", url(queue_server), "--tag", "page", "--page-size", "2", "--limit", "4")
    assert len(p.stdout.splitlines()) == 5 and all(i in p.stdout for i in ids[1:])

    args = ("submit", job, "--server", url(queue_server), "--priority", "-3", "--requires", "native_lss",
            "--time-limit", "12.5", "--tag", "opts", "--idempotency-key", "key-1")
    first = _submit_id(ck.run(*args))
    again = ck.run(*args)
    assert _submit_id(again) == first and "Idempotency-Key" in again.stderr
    shown = json.loads(ck.run("job", "show", first, "--server", url(queue_server), "--json").stdout)
    assert (shown["priority"], shown["requires"], shown["time_limit_s"], shown["tags"]) == \
        (-3, "native_lss", 12.5, ["opts"])
    p = ck.run("jobs", "--server", url(queue_server), "--tag", "no-such-tag")
    assert p.returncode == 0 and p.stdout.strip() == "no jobs"


def test_wait_falls_back_to_polling_when_the_stream_drops(ck, tmp_path, url, monkeypatch):
    """The service dies (kill -9) under a waiting submit and comes back on the same port and data: the client
    polls the job until it is final."""
    data = tmp_path / "svc"
    first = ck.Server(data, workers=0).start()
    port = first.port
    job = _write(tmp_path / "job.json", ck.tiny_job())
    waiting = ck.start("submit", job, "--server", url(first), "--wait", cwd=tmp_path)
    second = None
    try:
        job_id = waiting.stdout.readline().strip()
        deadline = time.monotonic() + 30
        while f"/v1/jobs/{job_id}/events" not in first.log:   # the client follows the event stream
            assert time.monotonic() < deadline and waiting.poll() is None, first.log[-2000:]
            time.sleep(0.1)
        first.kill9()
        time.sleep(1.0)
        assert waiting.poll() is None, waiting.stderr.read()   # still waiting: polling an absent service
        monkeypatch.setattr(ck.api, "free_port", lambda: port)
        second = ck.Server(data, workers=0).start()
        assert second.port == port
        p = ck.run("job", "cancel", job_id, "--server", url(second))
        assert p.returncode == 0, p.stderr
        _, err = waiting.communicate(timeout=60)
    finally:
        if waiting.poll() is None:
            waiting.kill()
            waiting.wait()
        if second is not None:
            second.stop()
    assert waiting.returncode == EXIT_JOB_FAILED, err
    assert f"job {job_id} was canceled" in err


def test_parse_sse():
    from hairlook.client.http import parse_sse

    lines = [": keep-alive", "", "event: status", 'data: {"a":1}', "", "data: x", "data: y", "", "event: e",
             "data:z"]
    assert list(parse_sse(iter(lines))) == [("status", '{"a":1}'), ("message", "x\ny"), ("e", "z")]
