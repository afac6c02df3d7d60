"""Command-line behaviour of rendering, end to end with the real hairpt and Vulkan device: `hairlook render`,
`hairpt render` error paths (bad job, no device) and `hairpt devices --json`."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from support import VENV_PYTHON, hairpt_env, read_exr, run_hairpt

NO_DEVICE = {"VK_DRIVER_FILES": "/nonexistent.json", "VK_ICD_FILENAMES": "/nonexistent.json"}
TINY = {"width": 32, "height": 32, "spp": 4}


def hairlook(*args, env=None, timeout=300) -> subprocess.CompletedProcess:
    """Run the hairlook CLI as a user would (python -m hairlook from the venv)."""
    py = str(VENV_PYTHON) if VENV_PYTHON.is_file() else sys.executable
    return subprocess.run([py, "-m", "hairlook", *map(str, args)], capture_output=True, text=True, timeout=timeout,
                          env=env or hairpt_env())


# ---------------------------------------------------------------------------------------------- hairlook render
def test_hairlook_render_end_to_end(make_job, tmp_path, hairpt_path):
    job = make_job(render={"width": 48, "height": 40, "spp": 6, "spp_per_batch": 2})
    out = tmp_path / "out"
    proc = hairlook("render", job, "--out", out)
    assert proc.returncode == 0, proc.stderr
    # stdout: the three result paths
    lines = dict(ln.split(": ", 1) for ln in proc.stdout.strip().splitlines())
    assert set(lines) == {"exr", "metrics", "preview"}
    assert lines["exr"].endswith("render.exr") and lines["preview"].endswith("render.png")
    # progress JSON lines reached the CLI: its progress bar (stderr) shows every batch of 2 samples
    for b in (1, 2, 3):
        assert f"batch {b}/3" in proc.stderr, proc.stderr
    assert "6/6" in proc.stderr  # the bar knows the total number of samples
    assert '{"event"' not in proc.stdout + proc.stderr, "raw progress JSON must be consumed, not echoed"
    # outputs
    ch, attrs = read_exr(out / "render.exr")
    assert ch["R"].shape == (40, 48) and attrs["hairlook:spp"] == 6
    m = json.loads((out / "metrics.json").read_text())
    assert m["render"]["spp_per_batch"] == 2 and len(m["timings_ms"]["path_tracing_batches"]) == 3
    import OpenImageIO as oiio

    from hairlook.images.io import read_beauty, tonemap_preview

    png = oiio.ImageInput.open(str(out / "render.png"))
    assert png is not None
    spec = png.spec()
    px = np.asarray(png.read_image(0, 0, 0, spec.nchannels, "uint8")).reshape(spec.height, spec.width, -1)
    png.close()
    assert (spec.width, spec.height, spec.nchannels) == (48, 40, 3)
    # the preview is the sRGB tone map of the EXR beauty
    assert np.abs(px.astype(int) - tonemap_preview(read_beauty(out / "render.exr")).astype(int)).max() <= 1
    assert px.std() > 1.0, "the preview should not be a flat image"


def test_run_renderer_receives_progress_and_done(tmp_path, make_job, hairpt_path):
    """The CLI's hairpt driver (in process) parses the renderer's JSON lines: it gets the done event."""
    from hairlook.cli import run_renderer
    from hairlook.prepare.pipeline import prepare

    scene = prepare(make_job(render={**TINY, "spp_per_batch": 1}), tmp_path / "prepared")
    rc, done, stderr, secs = run_renderer([hairpt_path, "render", str(scene), "--out", str(tmp_path / "o")],
                                          quiet=True)
    assert rc == 0, stderr
    assert done == {"event": "done", "exr": str(tmp_path / "o" / "render.exr"),
                    "metrics": str(tmp_path / "o" / "metrics.json")}
    assert secs > 0 and (tmp_path / "o" / "render.exr").is_file()


# ---------------------------------------------------------------------------------------------- bad jobs
BAD_JOBS = [
    # (override, dotted field path, value as printed, allowed range as printed)
    ({"render": {"width": 0}}, "render.width", "0", "[1, 16384]"),
    ({"render": {"spp": 2000000}}, "render.spp", "2000000", "[1, 1048576]"),
    ({"scene": {"grooms": [{"source": "builtin:straight?strands=10", "material": {"melanin": 1.5}}]}},
     "scene.grooms.0.material.melanin", "1.5", "[0.0, 1.0)"),
    ({"render": {"max_bounces": 65}}, "render.max_bounces", "65", "[0, 64]"),
    ({"lod": {"strand_fraction": 0.0}}, "lod.strand_fraction", "0.0", "(0.0, 1.0]"),
]
# Fields typed through Annotated aliases inside a union or a tuple (NonNeg | RGBNonNeg, Vec3, RGB01): the range
# comes from the component's own constraints.
BAD_JOBS_COMPONENTS = [
    pytest.param({"scene": {"lights": [{"type": "directional", "irradiance": -2.0}]}},
                 "scene.lights.0.irradiance", "-2.0", "[0.0, 1000000.0]",
                 id="scene.lights.0.irradiance"),
    pytest.param({"scene": {"environment": {"type": "uniform", "radiance": [-1.0, 0.5, 0.5]}}},
                 "scene.environment.radiance.0", "-1.0", "[0.0, 1000000.0]",
                 id="scene.environment.radiance.0"),
]


def _check_bad_job_message(text: str, path: str, value: str, rng: str):
    line = next((ln for ln in text.splitlines() if ln.strip().startswith(path + ":")), None)
    assert line is not None, f"no line names {path}:\n{text}"
    assert f"(got {value})" in line, line
    assert f"allowed range {rng}" in line, line
    assert "Traceback" not in text


@pytest.mark.parametrize("override,path,value,rng",
                         [pytest.param(*b, id=b[1]) for b in BAD_JOBS] + BAD_JOBS_COMPONENTS)
def test_bad_job_hairlook_render(make_job, tmp_path, override, path, value, rng):
    job = make_job(**override)
    proc = hairlook("render", job, "--out", tmp_path / "out")
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    _check_bad_job_message(proc.stderr, path, value, rng)
    assert not (tmp_path / "out" / "render.exr").exists()


@pytest.mark.parametrize("override,path,value,rng", [pytest.param(*b, id=b[1]) for b in BAD_JOBS])
def test_bad_job_hairpt_render(make_job, tmp_path, override, path, value, rng, hairpt_path):
    job = make_job(**override)
    proc = run_hairpt("render", job, "--out", tmp_path / "out")
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    _check_bad_job_message(proc.stderr, path, value, rng)
    assert proc.stdout == "", "no progress events for a job that never rendered"
    assert not (tmp_path / "out" / "render.exr").exists()


def test_unknown_field_and_bad_json_rejected(tmp_path, make_job, hairpt_path):
    job = make_job(render={"sppp": 4})
    for proc in (hairlook("render", job, "--out", tmp_path / "a"), run_hairpt("render", job, "--out", tmp_path / "b")):
        assert proc.returncode == 2 and "render.sppp: unknown field 'sppp'" in proc.stderr, proc.stderr
    bad = tmp_path / "broken.json"
    bad.write_text('{"render": {"width": 8,}}')
    for proc in (hairlook("render", bad, "--out", tmp_path / "c"), run_hairpt("render", bad, "--out", tmp_path / "d")):
        assert proc.returncode == 2 and "<json>:" in proc.stderr and "line 1" in proc.stderr, proc.stderr


# ---------------------------------------------------------------------------------------------- no device
def _assert_clean_device_error(stderr: str):
    assert "Traceback" not in stderr and "terminate called" not in stderr
    err = stderr.strip().splitlines()[-1]
    assert err.startswith("hairpt: error:"), stderr
    assert "vulkan" in err.lower() and ("device" in err.lower() or "driver" in err.lower()), err
    return err


def test_no_device_hairpt_render(tmp_path, make_job, hairpt_path):
    job = make_job(render=TINY)
    env = hairpt_env(**NO_DEVICE)
    proc = run_hairpt("render", job, "--out", tmp_path / "raw", env=env)
    assert proc.returncode not in (0, 2) and proc.returncode > 0, (proc.returncode, proc.stderr)
    err = _assert_clean_device_error(proc.stderr)
    assert proc.stdout == "" and not (tmp_path / "raw" / "render.exr").exists()
    # for a prepared scene the error is the one and only stderr line
    proc = run_hairpt("render", tmp_path / "raw" / "prepared" / "scene.json", "--out", tmp_path / "prep", env=env)
    assert proc.returncode == 1 and proc.stderr.strip() == err


def test_no_device_hairlook_render_and_probe(tmp_path, make_job, hairpt_path):
    env = hairpt_env(**NO_DEVICE)
    proc = hairlook("render", make_job(render=TINY), "--out", tmp_path / "o", env=env)
    assert proc.returncode == 1, (proc.returncode, proc.stderr)
    _assert_clean_device_error(proc.stderr)
    rays = tmp_path / "rays.bin"
    np.zeros((4, 16), np.float32).tofile(rays)
    proc = run_hairpt("probe-lss", rays, tmp_path / "hits.bin", env=env)
    assert proc.returncode == 1
    _assert_clean_device_error(proc.stderr)
    proc = run_hairpt("devices", "--json", env=env)
    assert proc.returncode >= 0, "no crash (signal) without devices"
    if proc.returncode == 0:
        assert json.loads(proc.stdout) in ([], {"devices": []})
    else:
        _assert_clean_device_error(proc.stderr)


@pytest.mark.parametrize("command", [["render", "JOB", "--out", "OUT"], ["devices"],
                                     ["wedge", "JOB", "--set", "render.spp=1,2", "--out", "OUT"],
                                     ["trade", "JOB", "--quick", "--out", "OUT"]])
def test_bad_renderer_path_exits_127_with_its_name(tmp_path, make_job, command):
    """HAIRLOOK_HAIRPT naming no executable: one line naming the variable and its value, exit 127, no traceback."""
    job = make_job(render=TINY)
    args = [str(job) if a == "JOB" else str(tmp_path / "o") if a == "OUT" else a for a in command]
    proc = hairlook(*args, env=hairpt_env(HAIRLOOK_HAIRPT=str(tmp_path / "no-hairpt")))
    assert proc.returncode == 127, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr
    assert "HAIRLOOK_HAIRPT=" in proc.stderr and "no-hairpt" in proc.stderr and "not an executable" in proc.stderr


# ---------------------------------------------------------------------------------------------- devices
def test_devices_json_lists_lavapipe(hairpt_path):
    proc = run_hairpt("devices", "--json", check=True)
    data = json.loads(proc.stdout)
    devices = data.get("devices", data) if isinstance(data, dict) else data
    assert isinstance(devices, list) and devices
    for d in devices:
        assert {"index", "name", "backend", "ray_tracing_pipeline", "native_lss"} <= set(d), sorted(d)
        assert isinstance(d["native_lss"], bool) and isinstance(d["ray_tracing_pipeline"], bool)
    lvp = [d for d in devices if d["backend"] == "lavapipe" or "llvmpipe" in d["name"]]
    if not lvp:
        pytest.skip("lavapipe is not installed here (another Vulkan driver is)")
    assert lvp[0]["ray_tracing_pipeline"] is True and lvp[0]["native_lss"] is False
    assert sum(bool(d.get("selected")) for d in devices) == 1
    # hairlook devices --json passes the same JSON through
    proc2 = hairlook("devices", "--json")
    assert proc2.returncode == 0 and json.loads(proc2.stdout) == data


def test_device_index_out_of_range(tmp_path, make_job, hairpt_path, device_list):
    proc = run_hairpt("render", make_job(render=TINY), "--out", tmp_path / "o", "--device", len(device_list))
    assert proc.returncode == 1
    err = proc.stderr.strip().splitlines()[-1]
    assert err.startswith("hairpt: error: --device") and "out of range" in err
    proc = run_hairpt("render", make_job(render=TINY), "--out", tmp_path / "o", "--device", "x")
    assert proc.returncode == 1 and "--device expects a device index" in proc.stderr


def test_progress_bar_has_a_total(make_job, tmp_path, hairpt_path):
    proc = hairlook("render", make_job(render={**TINY, "spp_per_batch": 2}), "--out", tmp_path / "o")
    assert proc.returncode == 0, proc.stderr
    assert "4/4" in proc.stderr, proc.stderr
