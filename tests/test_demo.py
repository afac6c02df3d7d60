"""`make demo`: the service demo (scripts/demo.py) end to end on lavapipe, and its port and data-folder rules."""

from __future__ import annotations

import fcntl
import importlib.util
import json
import re
import socket
import subprocess
import time

import httpx
import pytest

from support import REPO_ROOT, VENV_PYTHON, free_port, hairpt_env

SCRIPT = REPO_ROOT / "scripts" / "demo.py"


def _demo_module():
    spec = importlib.util.spec_from_file_location("hairlook_demo_script", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_make_demo_runs_the_script_with_the_port_and_exit_flag():
    port = free_port()
    # -o build: the recipe only, without the set-up that `make demo` does first
    out = subprocess.run(["make", "-n", "-o", "build", "demo", "DEMO_EXIT=1", f"DEMO_PORT={port}"], cwd=REPO_ROOT,
                         capture_output=True, text=True, timeout=60, check=True).stdout
    assert re.search(rf"scripts/demo\.py --port {port} --exit\s*$", out, re.M), out
    out = subprocess.run(["make", "-n", "-o", "build", "demo"], cwd=REPO_ROOT, capture_output=True, text=True,
                         timeout=60, check=True).stdout
    assert "scripts/demo.py --port 8000" in out and "--exit" not in out, out


def test_a_busy_port_falls_back_to_a_free_one(capsys):
    demo = _demo_module()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = s.getsockname()[1]
        port = demo.choose_port("127.0.0.1", busy)
    assert port != busy and 0 < port < 65536
    msg = capsys.readouterr().out
    assert f"port {busy} on 127.0.0.1 is busy" in msg and f"serving on port {port} instead" in msg
    free = free_port()
    assert demo.choose_port("127.0.0.1", free) == free


def test_one_demo_per_data_folder(tmp_path):
    data = tmp_path / "demo-service"
    with open(tmp_path / "demo-service.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        f.write("4242")
        f.flush()
        proc = subprocess.run([str(VENV_PYTHON), str(SCRIPT), "--data-dir", str(data), "--exit"],
                              capture_output=True, text=True, timeout=60, env=hairpt_env())
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "another demo (pid 4242)" in proc.stdout and not data.exists()


@pytest.mark.slow
def test_demo_exit_renders_every_job_and_stops_the_service(tmp_path):
    port = free_port()
    data = tmp_path / "demo-service"
    (data / "outputs" / "stale").mkdir(parents=True)      # an earlier run's folder: the demo starts afresh
    t0 = time.monotonic()
    proc = subprocess.run([str(VENV_PYTHON), str(SCRIPT), "--port", str(port), "--exit", "--data-dir", str(data),
                           "--timeout", "900"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=1200,
                          env=hairpt_env())
    print(f"demo took {time.monotonic() - t0:.1f} s\n{proc.stdout}")
    assert proc.returncode == 0, f"{proc.stdout}\n{proc.stderr}\n{(data / 'serve.log').read_text()[-3000:]}"
    out = proc.stdout
    url = f"http://127.0.0.1:{port}"
    assert f"open the artist page: {url}/ " in out and f"{url}/docs" in out and "not built yet" not in out
    assert "5 jobs ended" in out and "5 succeeded" in out and "service stopped" in out

    job_urls = re.findall(rf"{re.escape(url)}/v1/jobs/(\w+)/outputs/render\.png", out)
    assert len(job_urls) == 5
    folders = [REPO_ROOT / f for f in re.findall(r"files: (\S+)/$", out, re.M)]   # absolute here (tmp_path)
    assert len(folders) == 5
    for folder, job_id in zip(folders, job_urls, strict=True):
        assert folder.parent == data / "outputs" / job_id
        for name in ("render.exr", "render.png", "metrics.json"):
            assert (folder / name).is_file() and (folder / name).stat().st_size > 0, folder / name
        assert "timings_ms" in json.loads((folder / "metrics.json").read_text())
    assert not (data / "outputs" / "stale").exists()
    sheets = list((data / "batches").glob("*/contact_sheet.png"))
    assert len(sheets) == 1 and sheets[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "/contact-sheet.png" in out
    # the service has stopped: nothing answers on its port
    with pytest.raises(httpx.TransportError):
        httpx.get(f"{url}/healthz", timeout=2)
