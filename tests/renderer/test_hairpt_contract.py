"""hairpt's command-line contract (docs/RENDERER.md) on the real binary and device: it renders prepared scenes
only, checks scene.json's version and fields, reports every failure as one JSON error event with a kind and that
kind's exit code, and describes the devices in one document."""

from __future__ import annotations

import json

import pytest

from hairlook.renderer.devices import parse_devices
from support import hairpt_env, prepare_scene, run_hairpt, write_job_file

NO_DEVICE = {"VK_DRIVER_FILES": "/nonexistent.json", "VK_ICD_FILENAMES": "/nonexistent.json"}
EXIT = {"usage": 2, "bad_scene": 3, "no_device": 4, "device_lost": 5, "out_of_memory": 6, "internal": 1}
TINY = {"width": 16, "height": 16, "spp": 1}


def _error(proc) -> dict:
    """The one error event of a failed run (asserting the shape of the failure)."""
    events = [json.loads(line) for line in proc.stdout.splitlines() if line.strip()]
    errors = [e for e in events if e.get("event") == "error"]
    assert len(errors) == 1 and events[-1] is errors[0], proc.stdout
    err = errors[0]
    assert set(err) == {"event", "kind", "message"} and err["kind"] in EXIT
    assert proc.returncode == EXIT[err["kind"]], (proc.returncode, err)
    assert proc.stderr.strip().splitlines()[-1] == f"hairpt: error: {err['message']}"
    assert "Traceback" not in proc.stderr and "terminate called" not in proc.stderr
    return err


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("contract")
    return json.loads(prepare_scene(write_job_file(d, render=TINY), d).read_text()), d


def _variant(scene, tmp_path, edit) -> str:
    data, src = scene
    data = json.loads(json.dumps(data))
    edit(data)
    for f in src.glob("prepared/*"):          # the arrays beside it
        if f.name != "scene.json":
            (tmp_path / f.name).write_bytes(f.read_bytes())
    p = tmp_path / "scene.json"
    p.write_text(json.dumps(data))
    return str(p)


def test_prepared_scene_renders(scene, tmp_path):
    proc = run_hairpt("render", scene[1] / "prepared" / "scene.json", "--out", tmp_path / "o", check=True)
    events = [json.loads(line) for line in proc.stdout.splitlines()]
    assert events[-1] == {"event": "done", "exr": str(tmp_path / "o" / "render.exr"),
                          "metrics": str(tmp_path / "o" / "metrics.json")}
    assert all(e["event"] == "progress" for e in events[:-1]) and events[:-1]


def test_a_raw_job_is_refused(tmp_path):
    proc = run_hairpt("render", write_job_file(tmp_path, render=TINY), "--out", tmp_path / "o")
    err = _error(proc)
    assert err["kind"] == "bad_scene" and "is not a prepared scene" in err["message"]
    assert "hairlook prepare" in err["message"] and not (tmp_path / "o" / "render.exr").exists()


@pytest.mark.parametrize("edit,text", [
    (lambda d: d.update(version=999), "version 999"),
    (lambda d: d.pop("version"), "version"),
    (lambda d: d["render"].pop("spp"), '"render.spp"'),
    (lambda d: d["render"].update(spp="many"), '"render.spp"'),
    (lambda d: d["camera"].pop("forward"), '"camera.forward"'),
    (lambda d: d["grooms"][0].pop("vertices_file"), "vertices_file"),
    (lambda d: d["grooms"][0].update(vertices_file="missing.f32"), "missing.f32"),
    (lambda d: d["meshes"][0]["albedo"].pop(), "albedo"),
    (lambda d: d["geometry"].update(mode="triangles"), "triangles"),
], ids=["version", "no-version", "no-spp", "spp-type", "no-forward", "no-vertices-file", "missing-array",
        "short-albedo", "bad-mode"])
def test_scene_contract_violations_are_bad_scene(scene, tmp_path, edit, text):
    proc = run_hairpt("render", _variant(scene, tmp_path, edit), "--out", tmp_path / "o")
    err = _error(proc)
    assert err["kind"] == "bad_scene" and text in err["message"], err


def test_usage_errors(scene, tmp_path):
    p = scene[1] / "prepared" / "scene.json"
    for args in (["render", p, "--out", tmp_path / "o", "--bogus"], ["frobnicate"], ["render", p]):
        assert _error(run_hairpt(*args))["kind"] == "usage"


def test_no_device_kinds(scene, tmp_path, device_list):
    p = scene[1] / "prepared" / "scene.json"
    err = _error(run_hairpt("render", p, "--out", tmp_path / "o", env=hairpt_env(**NO_DEVICE)))
    assert err["kind"] == "no_device" and "vulkan" in err["message"].lower()
    err = _error(run_hairpt("render", p, "--out", tmp_path / "o", "--device", len(device_list)))
    assert err["kind"] == "no_device" and "out of range" in err["message"]
    bogus = "01234567-89ab-cdef-0123-456789abcdef"
    err = _error(run_hairpt("render", p, "--out", tmp_path / "o", "--device", bogus))
    assert err["kind"] == "no_device" and bogus in err["message"]


def test_devices_document(device_list):
    doc = parse_devices(run_hairpt("devices", "--json", check=True).stdout)
    assert doc.version == 1 and doc.devices and sum(d.selected for d in doc.devices) == 1
    assert doc.selected == doc.chosen().index
    assert len({d.uuid for d in doc.devices}) == len(doc.devices), "UUIDs tell devices apart"
    for d in doc.devices:
        assert len(d.uuid) == 36 and d.uuid.count("-") == 4 and d.uuid == d.uuid.lower()
        assert {"max_storage_buffer_range", "max_memory_allocation_size"} <= set(d.limits)
    lvp = [d for d in doc.devices if d.backend == "lavapipe"]
    if lvp:  # this machine's device: ray tracing without native LSS
        assert lvp[0].ray_tracing_pipeline and not lvp[0].native_lss
    # --device by UUID selects that device in the document too
    last = doc.devices[-1]
    again = parse_devices(run_hairpt("devices", "--json", "--device", last.uuid, check=True).stdout)
    assert again.chosen().uuid == last.uuid
