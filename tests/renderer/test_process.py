"""hairlook.renderer's process handling, by fault injection: the stand-in renderer (tests/standin/hairpt) told
to crash, hang, report typed errors or misbehave. (Everything that renders uses the real hairpt; see
test_render.py.)"""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import pytest

from hairlook.cli import main
from hairlook.renderer import RenderFailed, list_devices, render_job, run_hairpt
from support import STANDIN


@pytest.fixture
def stand_in(tmp_path, monkeypatch):
    """The stand-in renderer (tests/standin/hairpt) as HAIRLOOK_HAIRPT; tmp_path/scene.json a small prepared
    scene of 8 spp in batches of 2 for the run_hairpt calls."""
    monkeypatch.setenv("HAIRLOOK_HAIRPT", str(STANDIN))
    (tmp_path / "o").mkdir()
    (tmp_path / "scene.json").write_text(json.dumps({"format": "hairlook-prepared", "render": {
        "width": 4, "height": 4, "spp": 8, "spp_per_batch": 2, "seed": 1}}))
    return STANDIN


def _run(tmp_path, mode, monkeypatch, **kw):
    monkeypatch.setenv("HAIRPT_STANDIN_MODE", mode)
    return run_hairpt(["render", str(tmp_path / "scene.json"), "--out", str(tmp_path / "o")], **kw)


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
    assert e.value.kind == "canceled" and not e.value.transient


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
    monkeypatch.setenv("HAIRPT_STANDIN_MODE", mode)
    with pytest.raises(RenderFailed) as e:
        render_job(demo_job_path, tmp_path / "r", previews=False)
    assert e.value.kind == "protocol" and text in str(e.value)


def test_cli_exit_codes_and_messages(stand_in, demo_job_path, tmp_path, capsys, monkeypatch):
    out = str(tmp_path / "r")
    monkeypatch.setenv("HAIRPT_STANDIN_MODE", "device_lost")
    assert main(["render", str(demo_job_path), "--out", out, "--quiet"]) == 5
    assert capsys.readouterr().err.strip().splitlines()[0] == "vkQueueSubmit: VK_ERROR_DEVICE_LOST"
    monkeypatch.setenv("HAIRPT_STANDIN_MODE", "segv")
    assert main(["render", str(demo_job_path), "--out", out, "--quiet"]) == 128 + signal.SIGSEGV
    assert "renderer terminated by SIGSEGV after" in capsys.readouterr().err
    monkeypatch.setenv("HAIRPT_STANDIN_MODE", "hang")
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
