"""hairlook.renderer's process handling, by fault injection: a stand-in renderer script that crashes, hangs,
reports typed errors or misbehaves. (Everything that renders uses the real hairpt; see test_render.py.)"""

from __future__ import annotations

import json
import os
import signal
import stat
import sys
import threading
import time

import pytest

from hairlook.cli import main
from hairlook.renderer import RenderFailed, list_devices, render_job, run_hairpt

STAND_IN = r'''#!{python}
import json, os, signal, subprocess, sys, time
args = sys.argv[1:]
mode = os.environ.get("FAKE_MODE", "ok")
def event(**kw):
    print(json.dumps(kw), flush=True)
if args[0] == "devices":
    print(json.dumps({{"version": 1, "selected": 0, "devices": [{{
        "index": 0, "uuid": "00112233-4455-6677-8899-aabbccddeeff", "name": "stand-in gpu", "type": "cpu",
        "backend": "lavapipe", "driver": {{"name": "x", "info": "y", "id": 13}}, "api_version": "1.3.0",
        "ray_tracing_pipeline": True, "ray_query": True, "native_lss": False, "can_trace": True,
        "selected": True, "memory": {{}}, "limits": {{}}}}]}}, indent=2))
    sys.exit(0)
scene, out = args[1], args[args.index("--out") + 1]
for i in range(2):
    event(event="progress", batch=i + 1, batches=4, samples=2 * (i + 1), spp=8, elapsed_s=0.1 * i)
if mode == "segv":
    os.kill(os.getpid(), signal.SIGSEGV)
if mode == "hang":
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    open(os.path.join(out, "child.pid"), "w").write(str(child.pid))
    time.sleep(600)
if mode == "device_lost":
    event(event="error", kind="device_lost", message="vkQueueSubmit: VK_ERROR_DEVICE_LOST")
    print("hairpt: error: vkQueueSubmit: VK_ERROR_DEVICE_LOST", file=sys.stderr)
    sys.exit(5)
if mode == "silent_fail":
    print("something went wrong", file=sys.stderr)
    sys.exit(1)
if mode == "no_done":
    sys.exit(0)
'''


@pytest.fixture
def stand_in(tmp_path, monkeypatch):
    exe = tmp_path / "stand-in-hairpt"
    exe.write_text(STAND_IN.format(python=sys.executable))
    exe.chmod(exe.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setenv("HAIRLOOK_HAIRPT", str(exe))
    (tmp_path / "o").mkdir()
    return exe


def _run(tmp_path, mode, monkeypatch, **kw):
    monkeypatch.setenv("FAKE_MODE", mode)
    return run_hairpt(["render", "scene.json", "--out", str(tmp_path / "o")], **kw)


def test_progress_reaches_the_callback_then_a_crash_is_typed(stand_in, tmp_path, monkeypatch):
    seen = []
    with pytest.raises(RenderFailed) as e:
        _run(tmp_path, "segv", monkeypatch, on_progress=seen.append)
    assert [p.samples for p in seen] == [2, 4] and seen[-1].fraction == 0.5
    assert e.value.kind == "signal" and e.value.exit_code == -signal.SIGSEGV and e.value.transient
    assert str(e.value).startswith("renderer terminated by SIGSEGV after ")


def test_time_limit_stops_the_whole_process_group(stand_in, tmp_path, monkeypatch):
    t0 = time.monotonic()
    with pytest.raises(RenderFailed) as e:
        _run(tmp_path, "hang", monkeypatch, timeout_s=1.5)
    assert e.value.kind == "timeout" and "time limit of 1.5 s" in str(e.value)
    assert time.monotonic() - t0 < 10
    child = int((tmp_path / "o" / "child.pid").read_text())
    for _ in range(100):            # the renderer's own children go with it (SIGTERM to the group)
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        pytest.fail(f"child {child} of the stopped renderer is still alive")


def test_cancel(stand_in, tmp_path, monkeypatch):
    cancel = threading.Event()
    threading.Timer(0.5, cancel.set).start()
    with pytest.raises(RenderFailed) as e:
        _run(tmp_path, "hang", monkeypatch, cancel=cancel)
    assert e.value.kind == "cancelled" and not e.value.transient


def test_error_event_gives_the_kind(stand_in, tmp_path, monkeypatch):
    with pytest.raises(RenderFailed) as e:
        _run(tmp_path, "device_lost", monkeypatch)
    assert (e.value.kind, e.value.exit_code, str(e.value)) == ("device_lost", 5,
                                                               "vkQueueSubmit: VK_ERROR_DEVICE_LOST")
    assert e.value.transient


@pytest.mark.parametrize("mode,text", [("silent_fail", "something went wrong (renderer exit code 1, no error "
                                                       "event)"),
                                       ("no_done", "exited 0 without a done event")])
def test_protocol_breaks_are_failures(stand_in, tmp_path, monkeypatch, demo_job_path, mode, text):
    monkeypatch.setenv("FAKE_MODE", mode)
    with pytest.raises(RenderFailed) as e:
        render_job(demo_job_path, tmp_path / "r", previews=False)
    assert e.value.kind == "protocol" and text in str(e.value)


def test_cli_exit_codes_and_messages(stand_in, demo_job_path, tmp_path, capsys, monkeypatch):
    out = str(tmp_path / "r")
    monkeypatch.setenv("FAKE_MODE", "device_lost")
    assert main(["render", str(demo_job_path), "--out", out, "--quiet"]) == 5
    assert capsys.readouterr().err.strip().splitlines()[0] == "vkQueueSubmit: VK_ERROR_DEVICE_LOST"
    monkeypatch.setenv("FAKE_MODE", "segv")
    assert main(["render", str(demo_job_path), "--out", out, "--quiet"]) == 128 + signal.SIGSEGV
    assert "renderer terminated by SIGSEGV after" in capsys.readouterr().err
    monkeypatch.setenv("FAKE_MODE", "hang")
    assert main(["render", str(demo_job_path), "--out", out, "--quiet", "--time-limit", "1"]) != 0
    assert "time limit of 1 s" in capsys.readouterr().err


def test_devices_document(stand_in, capsys):
    d = list_devices()
    assert d.chosen().uuid == "00112233-4455-6677-8899-aabbccddeeff"
    assert d.find("00112233-4455-6677-8899-AABBCCDDEEFF").index == 0 and d.find(0).name == "stand-in gpu"
    assert main(["devices"]) == 0
    assert "stand-in gpu" in capsys.readouterr().out
    assert main(["devices", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["devices"][0]["name"] == "stand-in gpu"
