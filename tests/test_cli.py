"""The hairlook command line, end to end with the real hairpt and Vulkan device: `hairlook render` (progress,
outputs, preview), bad jobs, no device, a missing renderer, `hairlook devices`. hairpt's own contract (events,
error kinds, exit codes, the devices document) is tested in tests/renderer/test_hairpt_contract.py."""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time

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

    png = oiio.ImageInput.open(str(out / "render.png"))
    assert png is not None
    spec = png.spec()
    px = np.asarray(png.read_image(0, 0, 0, spec.nchannels, "uint8")).reshape(spec.height, spec.width, -1)
    png.close()
    assert (spec.width, spec.height, spec.nchannels) == (48, 40, 3)
    # the preview is the EXR beauty through the sRGB transfer function (IEC 61966-2-1, written out here), clamped
    lin = np.clip(np.stack([ch["R"], ch["G"], ch["B"]], axis=-1).astype(np.float64), 0.0, 1.0)
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)
    assert np.abs(px.astype(int) - np.round(srgb * 255).astype(int)).max() <= 1
    assert px.std() > 1.0, "the preview should not be a flat image"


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


def test_unknown_field_and_bad_json_rejected(tmp_path, make_job, hairpt_path):
    job = make_job(render={"sppp": 4})
    proc = hairlook("render", job, "--out", tmp_path / "a")
    assert proc.returncode == 2 and "render.sppp: unknown field 'sppp'" in proc.stderr, proc.stderr
    bad = tmp_path / "broken.json"
    bad.write_text('{"render": {"width": 8,}}')
    proc = hairlook("render", bad, "--out", tmp_path / "c")
    assert proc.returncode == 2 and "<json>:" in proc.stderr and "line 1" in proc.stderr, proc.stderr


# ---------------------------------------------------------------------------------------------- no device
def test_no_device_hairlook_render(tmp_path, make_job, hairpt_path):
    """Without a Vulkan driver: hairpt's no_device exit code (4) and its one-line message, no traceback."""
    proc = hairlook("render", make_job(render=TINY), "--out", tmp_path / "o", env=hairpt_env(**NO_DEVICE))
    assert proc.returncode == 4, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr and "terminate called" not in proc.stderr
    first = proc.stderr.strip().splitlines()[0].lower()
    assert "vulkan" in first and ("device" in first or "driver" in first), proc.stderr
    assert not (tmp_path / "o" / "render.exr").exists()
    proc = hairlook("devices", env=hairpt_env(**NO_DEVICE))
    assert proc.returncode in (0, 4) and "Traceback" not in proc.stderr, proc.stderr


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
def test_devices_table_and_json(hairpt_path):
    proc = hairlook("devices")
    assert proc.returncode == 0, proc.stderr
    header, *rows = proc.stdout.strip().splitlines()
    assert header.split() == ["index", "name", "backend", "type", "can_trace", "native_lss", "uuid"]
    assert sum(r.startswith("* ") for r in rows) == 1, "exactly one device is marked as the default"
    doc = json.loads(hairlook("devices", "--json").stdout)
    raw = json.loads(run_hairpt("devices", "--json", check=True).stdout)
    assert [d["uuid"] for d in doc["devices"]] == [d["uuid"] for d in raw["devices"]]
    assert doc["selected"] == raw["selected"]


def test_render_on_a_device_named_by_uuid(tmp_path, make_job, device_list):
    uuid = next(d["uuid"] for d in device_list if d["can_trace"])
    proc = hairlook("render", make_job(render=TINY), "--out", tmp_path / "o", "--device", uuid, "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert json.loads((tmp_path / "o" / "metrics.json").read_text())["device"]["uuid"] == uuid


def test_device_out_of_range_is_no_device(tmp_path, make_job, device_list):
    proc = hairlook("render", make_job(render=TINY), "--out", tmp_path / "o", "--device", len(device_list))
    assert proc.returncode == 4 and "out of range" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def test_progress_bar_has_a_total(make_job, tmp_path, hairpt_path):
    proc = hairlook("render", make_job(render={**TINY, "spp_per_batch": 2}), "--out", tmp_path / "o")
    assert proc.returncode == 0, proc.stderr
    assert "4/4" in proc.stderr, proc.stderr


# ---------------------------------------------------------------------------------------------- hostile use
def _children(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(d))
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)], ids=["SIGTERM", "SIGINT"])
def test_a_signal_stops_the_renderer_too(make_job, tmp_path, sig, code):
    """SIGTERM or Ctrl-C to `hairlook render` mid-render: hairpt goes with it, the exit code says why, nothing
    half-written is left under the final names."""
    job = make_job(render={"width": 128, "height": 128, "spp": 100000, "spp_per_batch": 1})
    # stderr to a file, not a pipe nobody reads while it runs: the progress bar writes a line per batch, and a
    # full pipe would block hairlook in a write (then in the bar's close after the signal) for good
    err_path = tmp_path / "stderr.txt"
    with open(err_path, "w") as err:
        proc = subprocess.Popen([str(VENV_PYTHON), "-m", "hairlook", "render", str(job), "--out",
                                 str(tmp_path / "o")], stdout=subprocess.DEVNULL, stderr=err, text=True,
                                env=hairpt_env())
    deadline = time.monotonic() + 60
    renderer = []
    while time.monotonic() < deadline and not renderer:
        renderer = [c for c in _children(proc.pid) if "hairpt" in open(f"/proc/{c}/cmdline").read()]
        time.sleep(0.1)
    assert renderer, "hairpt never started"
    time.sleep(1.0)
    proc.send_signal(sig)
    assert proc.wait(30) == code, err_path.read_text()[-3000:]
    for _ in range(100):
        if not _alive(renderer[0]):
            break
        time.sleep(0.05)
    assert not _alive(renderer[0]), "hairpt outlived hairlook render"
    assert "Traceback" not in err_path.read_text()
    assert not (tmp_path / "o" / "render.exr").exists() and not list((tmp_path / "o").glob(".partial-*"))


@pytest.mark.parametrize("args,text", [
    (["--exposure", "1e308"], "outside the allowed range [-32, 32]"),
    (["--exposure", "nan"], "outside the allowed range [-32, 32]"),
    (["--exposure", "bright"], "is not a number of stops"),
    (["--out", "FILE/sub"], "is not a folder"),
    (["--out", "FILE"], "exists and is not a folder"),
], ids=["huge-exposure", "nan-exposure", "word-exposure", "uncreatable-out", "out-is-a-file"])
def test_bad_arguments_are_one_line_exit_2(make_job, tmp_path, args, text):
    f = tmp_path / "a_file"
    f.write_text("x")
    argv = ["render", make_job(render=TINY), "--out", tmp_path / "o",
            *[a.replace("FILE", str(f)) for a in args]]
    proc = hairlook(*argv)
    assert proc.returncode == 2 and text in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def test_a_full_disk_while_preparing_is_one_line(make_job, tmp_path):
    """Writes beyond a file-size limit fail like a full disk does (EFBIG instead of ENOSPC): one line, exit 1."""
    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, 64 * 1024))

    job = make_job(scene__grooms=[{"source": "builtin:wavy?strands=4000&segments=16&seed=3"}], render=TINY)
    proc = subprocess.run([str(VENV_PYTHON), "-m", "hairlook", "render", str(job), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, env=hairpt_env(), preexec_fn=limit, timeout=120)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    line = proc.stderr.strip()
    assert line.startswith("hairlook: cannot write ") and "prepared" in line and "\n" not in line, line
    assert not (tmp_path / "o" / "render.exr").exists() and not list((tmp_path / "o").glob(".partial-*"))
