"""The GPU memory model: device-local scene buffers filled by batched staging copies (VMA), one BLAS build scratch
shared by every build, the memory peaks metrics.json reports, and the pipeline cache (--pipeline-cache /
HAIRPT_PIPELINE_CACHE). On lavapipe every buffer is host memory, so the images must not change with any of it."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from support import build_job, hairpt_env, prepare_scene, read_exr, run_hairpt

RENDER = {"width": 32, "height": 24, "spp": 2, "spp_per_batch": 1, "aovs": ["albedo", "N", "Z", "hair.primitive_id"]}
CHANNELS = ("R", "G", "B", "A", "albedo.R", "N.X", "Z", "hair.primitive_id")


def _scene(tmp_path: Path, name: str = "job", **overrides) -> Path:
    d = tmp_path / name
    d.mkdir(parents=True, exist_ok=True)
    job = d / "job.json"
    job.write_text(json.dumps(build_job(render=RENDER, **overrides)))
    return prepare_scene(job, d)


def _render(scene: Path, out: Path, *extra, env: dict | None = None) -> tuple[dict, dict, str]:
    """(channels, metrics, stderr) of a successful render."""
    proc = run_hairpt("render", scene, "--out", out, *extra, env=env or hairpt_env(HAIRPT_PIPELINE_CACHE=""),
                      check=True)
    return read_exr(out / "render.exr")[0], json.loads((out / "metrics.json").read_text()), proc.stderr


def _same(a: dict, b: dict) -> None:
    for c in CHANNELS:
        assert np.array_equal(a[c].view(np.uint32), b[c].view(np.uint32)), f"channel {c} differs"


@pytest.fixture(scope="module")
def device() -> dict:
    proc = run_hairpt("devices", "--json", check=True)
    doc = json.loads(proc.stdout)
    return doc["devices"][doc["selected"]]


def test_pipeline_cache_miss_then_hit(tmp_path, device):
    scene = _scene(tmp_path)
    ref, m0, _ = _render(scene, tmp_path / "nocache")
    assert m0["pipeline_cache"]["status"] == "off" and m0["pipeline_cache"]["path"] is None
    folder = tmp_path / "cache"
    folder.mkdir()
    first, m1, err1 = _render(scene, tmp_path / "first", "--pipeline-cache", folder)
    files = list(folder.iterdir())
    assert [f.name for f in files] == [f"hairpt-{device['uuid']}.vkpipelinecache"], "one file, named by device UUID"
    pc = m1["pipeline_cache"]
    assert pc["status"] == "miss" and pc["written"] and pc["warning"] is None and "warning" not in err1
    assert pc["path"] == str(files[0]) and pc["saved_bytes"] == files[0].stat().st_size >= 32
    # the file is a pipeline cache of this device: VkPipelineCacheHeaderVersionOne
    size, version, vendor, dev = struct.unpack_from("<4I", files[0].read_bytes())
    assert (size, version, vendor, dev) == (32, 1, device["vendor_id"], device["device_id"])
    assert not [f for f in folder.iterdir() if f.name.startswith(".")], "no temporary file left behind"

    second, m2, err2 = _render(scene, tmp_path / "second", "--pipeline-cache", folder)
    pc = m2["pipeline_cache"]
    assert pc["status"] == "hit" and pc["loaded_bytes"] == files[0].stat().st_size and "warning" not in err2
    for m in (m0, m1, m2):
        assert m["timings_ms"]["pipeline_create"] > 0 and "compute_pipeline_create" in m["timings_ms"]
    _same(ref, first)
    _same(ref, second)


def test_pipeline_cache_from_the_environment(tmp_path):
    scene = _scene(tmp_path)
    path = tmp_path / "env.cache"
    _, m, _ = _render(scene, tmp_path / "o", env=hairpt_env(HAIRPT_PIPELINE_CACHE=str(path)))
    assert m["pipeline_cache"]["status"] == "miss" and path.is_file()
    # --pipeline-cache wins over the environment
    other = tmp_path / "option.cache"
    _, m, _ = _render(scene, tmp_path / "o2", "--pipeline-cache", other,
                      env=hairpt_env(HAIRPT_PIPELINE_CACHE=str(path)))
    assert m["pipeline_cache"]["path"] == str(other) and other.is_file()


def _foreign(header: bytes, what: str) -> bytes:
    h = bytearray(header)
    if what == "vendor":
        h[8] ^= 0xFF
    elif what == "uuid":
        h[16] ^= 0xFF
    elif what == "version":
        h[4] = 7
    return bytes(h)


@pytest.mark.parametrize("what", ["short", "garbage", "vendor", "uuid", "version", "empty"])
def test_corrupt_or_foreign_cache_warns_and_renders(tmp_path, what):
    scene = _scene(tmp_path)
    good = tmp_path / "good.cache"
    ref, _, _ = _render(scene, tmp_path / "ref", "--pipeline-cache", good)
    header = good.read_bytes()
    bad = tmp_path / "bad.cache"
    bad.write_bytes({"short": header[:20], "garbage": b"\x00garbage" * 16, "empty": b""}.get(what)
                    if what in ("short", "garbage", "empty") else _foreign(header, what))
    img, m, err = _render(scene, tmp_path / "o", "--pipeline-cache", bad)
    warnings = [line for line in err.splitlines() if "pipeline cache" in line]
    assert len(warnings) == 1 and warnings[0].startswith("hairpt: warning:") and "not used" in warnings[0], err
    pc = m["pipeline_cache"]
    assert pc["status"] == "miss" and pc["loaded_bytes"] == 0 and pc["warning"]
    assert pc["written"] and bad.read_bytes()[:32] == header[:32], "replaced by a cache of this device"
    _same(ref, img)


def test_memory_peaks_and_batched_uploads(tmp_path):
    scene = _scene(tmp_path, geometry={"mode": "lss_emulated"})
    img, m, _ = _render(scene, tmp_path / "o")
    mem, counts = m["memory_bytes"], m["counts"]
    # device-local: at least the acceleration structures, the frame buffers and the hair/mesh arrays (>= 16 B per
    # hair vertex, position + radius) live there at once
    hair_vertices = counts["segments"]
    floor = mem["hair_blas"] + mem["mesh_blas"] + mem["tlas"] + mem["frame_buffers"] + 16 * hair_vertices
    assert mem["device_peak"] >= floor
    # host-visible: the staging of the scene upload, the readback of the frame, the per-batch uniforms: bounded by the
    # staging budget (64 MiB) plus the frame's readback
    pixels = RENDER["width"] * RENDER["height"]
    assert pixels * 16 <= mem["host_visible_peak"] <= (64 << 20) + mem["frame_buffers"]
    assert mem["host_visible_peak"] < mem["device_peak"] + (1 << 20)
    # the scene's buffers in one staging submit, the TLAS instances in one more
    assert counts["upload_submits"] == 2

    # a staging budget smaller than the scene: many flushes of the one staging buffer, the same image, and the
    # host-visible peak bounded by the budget (and the frame readback)
    small, ms, _ = _render(scene, tmp_path / "small", env=hairpt_env(HAIRPT_PIPELINE_CACHE="",
                                                                     HAIRPT_TEST_STAGING_BUDGET="4096"))
    assert ms["counts"]["upload_submits"] > 10
    # (the frame comes back through a readback buffer per frame buffer, one at a time; the uniforms stay mapped)
    assert ms["memory_bytes"]["host_visible_peak"] <= 4096 + mem["frame_buffers"] + 1024
    assert ms["memory_bytes"]["device_peak"] == mem["device_peak"]
    _same(img, small)


def test_one_scratch_buffer_for_every_blas(tmp_path):
    groom = {"source": "builtin:wavy?strands=300&segments=8&seed=3", "material": {"model": "far_field"}}
    other = {"source": "builtin:straight?strands=200&segments=12&seed=5", "material": {"model": "far_field"}}
    mesh = {"source": "builtin:sphere", "radius": 1.0, "albedo": [0.18, 0.18, 0.18]}
    peaks = {}
    for name, grooms, meshes in (("all", [groom, other], [mesh]), ("groom", [groom], []), ("other", [other], []),
                                 ("mesh", [], [mesh])):
        scene = _scene(tmp_path, name, scene={"grooms": grooms, "meshes": meshes})
        _, m, _ = _render(scene, tmp_path / name / "o")
        peaks[name] = m
    m = peaks["all"]
    assert m["counts"]["hair_blas"] == 2 and m["counts"]["meshes"] == 1
    assert m["counts"]["scratch_buffers"] == 2, "one scratch for the three BLAS builds, one for the TLAS"
    largest = max(peaks[k]["memory_bytes"]["scratch_peak"] for k in ("groom", "other", "mesh"))
    assert m["memory_bytes"]["scratch_peak"] == largest, "the largest single build's scratch, not a sum"
    # what a scratch buffer per build would have added: the other two builds' scratch
    per_build = [peaks[k]["memory_bytes"]["scratch_peak"] for k in ("groom", "other", "mesh")]
    assert m["memory_bytes"]["scratch_saved"] > 0
    assert m["memory_bytes"]["scratch_saved"] <= sum(per_build) - largest
    for k in ("groom", "other", "mesh"):
        assert peaks[k]["memory_bytes"]["scratch_saved"] == 0, "one BLAS: nothing shared"


def test_workers_pass_one_cache_file_per_device(tmp_path, monkeypatch, device):
    """The service side: Settings.pipeline_cache_folder (default <data_dir>/pipeline-cache, 'off' for none), and
    render_job passing the folder to hairpt, which keeps the device's file in it."""
    from hairlook.config import Settings
    from hairlook.renderer import render_job

    monkeypatch.setenv("HAIRLOOK_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.delenv("HAIRLOOK_PIPELINE_CACHE_DIR", raising=False)
    folder = Settings().pipeline_cache_folder()
    assert folder == tmp_path / "data" / "pipeline-cache"
    monkeypatch.setenv("HAIRLOOK_PIPELINE_CACHE_DIR", "off")
    assert Settings().pipeline_cache_folder() is None
    job = tmp_path / "job.json"
    job.write_text(json.dumps(build_job(render=RENDER)))
    for status in ("miss", "hit"):
        r = render_job(job, tmp_path / status, pipeline_cache=folder, previews=False)
        metrics = json.loads(r.metrics_path.read_text())
        assert metrics["pipeline_cache"]["status"] == status
    assert [f.name for f in folder.iterdir()] == [f"hairpt-{device['uuid']}.vkpipelinecache"]
