"""Helpers shared by the tests (imported as ``support``; fixtures are in conftest.py)."""

from __future__ import annotations

import copy
import json
import os
import socket
import subprocess
import threading
from pathlib import Path
from typing import Any

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
VENV_PYTHON = REPO_ROOT / ".venv" / "bin" / "python"
# The stand-in renderer (tests/standin/hairpt: hairpt's command line, events and output files, no pixels worth
# looking at, its faults on demand) for the tests of mechanics: queues, leases, routing, pages, drivers.
STANDIN = REPO_ROOT / "tests" / "standin" / "hairpt"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def standin_env(mode: str | None = None, **extra: str) -> dict:
    """The environment variables that point hairlook at the stand-in renderer (HAIRPT_STANDIN_MODE: a fault)."""
    env = {"HAIRLOOK_HAIRPT": str(STANDIN), **extra}
    if mode:
        env["HAIRPT_STANDIN_MODE"] = mode
    return env


def within(fn, seconds: float = 20.0) -> Any:
    """fn() in a daemon thread; a call that blocks (opening a FIFO for reading) fails the test instead of hanging
    it. Returns fn's value or raises its exception."""
    out: dict = {}

    def run():
        try:
            out["value"] = fn()
        except BaseException as e:  # noqa: BLE001 - handed back to the test
            out["error"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(seconds)
    assert not t.is_alive(), f"the call blocked for more than {seconds} s"
    if "error" in out:
        raise out["error"]
    return out.get("value")


# ------------------------------------------------------------------------------------------------------------
# Renderer helpers: the real hairpt on a real Vulkan device (lavapipe on CI).
# ------------------------------------------------------------------------------------------------------------

# A small scene that renders in well under a second on lavapipe: 500 strands x 10 segments on a unit head
# sphere, 64x64 pixels, 8 spp. Every test overrides only what it is about.
SMALL_JOB: dict = {
    "scene": {
        "grooms": [{"source": "builtin:wavy?strands=500&segments=10&seed=3",
                    "material": {"model": "far_field", "melanin": 0.4}}],
        "meshes": [{"source": "builtin:sphere", "radius": 1.0, "albedo": [0.18, 0.18, 0.18]}],
        "camera": {"position": [0.0, -4.5, 0.6], "look_at": [0.0, 0.0, 0.2], "up": [0.0, 0.0, 1.0],
                   "focal_length_mm": 40.0, "sensor_width_mm": 36.0},
        "lights": [{"type": "directional", "direction_to_light": [1.0, -1.0, 2.0], "irradiance": 3.0}],
        "environment": {"type": "uniform", "radiance": [0.5, 0.5, 0.5]},
    },
    "geometry": {"mode": "lss_emulated"},
    "render": {"width": 64, "height": 64, "spp": 8, "max_bounces": 3, "max_opaque_bounces": 1, "seed": 1},
}


def wait_for_job(store, job_id: str, until=None, timeout: float = 120.0, poll_s: float = 0.02):
    """The store's record of ``job_id`` once ``until(record)`` holds (default: it has ended); an assertion naming
    its status after ``timeout`` seconds."""
    import time

    until = until or (lambda j: j.status.value in ("succeeded", "failed", "canceled"))
    deadline = time.monotonic() + timeout
    while True:
        j = store.get(job_id)
        if until(j):
            return j
        assert time.monotonic() < deadline, f"job still {j.status}: {j}"
        time.sleep(poll_s)


def _merge(base: dict, overrides: dict) -> dict:
    """Recursive dict merge; a value of None deletes the key; lists and scalars replace."""
    out = copy.deepcopy(base)
    for k, v in overrides.items():
        if v is None:
            out.pop(k, None)
        elif isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def build_job(**overrides) -> dict:
    """SMALL_JOB with overrides. Keys are top-level sections (scene=..., render=..., geometry=...) merged
    recursively, or dotted shortcuts with '__' (render__spp=4, geometry__mode='dots', scene__meshes=[])."""
    nested: dict = {}
    for key, value in overrides.items():
        parts = key.split("__")
        d = nested
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        if isinstance(value, dict) and isinstance(d.get(parts[-1]), dict):
            d[parts[-1]] = _merge(d[parts[-1]], value)
        else:
            d[parts[-1]] = value
    return _merge(SMALL_JOB, nested)


def write_job_file(directory: Path, name: str = "job.json", **overrides) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    p = directory / name
    p.write_text(json.dumps(build_job(**overrides), indent=1))
    return p


def hairpt_binary() -> str | None:
    """The renderer the package finds (hairlook.renderer.find_hairpt): $HAIRLOOK_HAIRPT, build/hairpt, PATH."""
    from hairlook.renderer import find_hairpt

    return find_hairpt()


def hairpt_env(**extra: str) -> dict:
    """Environment for running hairpt / hairlook in tests (the renderer named explicitly)."""
    env = dict(os.environ)
    exe = hairpt_binary()
    if exe:
        env["HAIRLOOK_HAIRPT"] = exe
    env.update(extra)
    return env


def require_hairpt_binary() -> str:
    exe = hairpt_binary()
    if exe is None:  # conftest's session check stops the run before this; a direct call still fails loudly
        pytest.fail("hairpt is not built (make build)")
    return exe


def run_hairpt(*args, env: dict | None = None, timeout: float = 300, check: bool = False):
    """Run hairpt with the test environment; returns CompletedProcess (text)."""
    exe = require_hairpt_binary()
    proc = subprocess.run([exe, *map(str, args)], capture_output=True, text=True, timeout=timeout,
                          env=env or hairpt_env())
    if check and proc.returncode != 0:
        raise AssertionError(f"hairpt {' '.join(map(str, args))} failed with {proc.returncode}:\n"
                             f"stdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-3000:]}")
    return proc


def prepare_scene(job_path: Path, out_dir: Path) -> Path:
    """hairlook's prepare of a job file into out_dir/prepared; returns scene.json."""
    from hairlook.prepare import prepare

    return prepare(job_path, Path(out_dir) / "prepared")


def render_job(job_path: Path, out_dir: Path, *extra) -> dict:
    """Prepare the job, then hairpt render scene.json --out DIR; asserts success; returns
    {'out', 'exr', 'metrics', 'events', 'proc', 'scene'}."""
    scene = prepare_scene(job_path, out_dir)
    proc = run_hairpt("render", scene, "--out", out_dir, *extra, check=True)
    events = [json.loads(line) for line in proc.stdout.splitlines() if line.strip()]
    return {"out": out_dir, "exr": out_dir / "render.exr", "metrics": json.loads((out_dir / "metrics.json").read_text()),
            "events": events, "proc": proc, "scene": scene}


def read_exr(path: Path) -> tuple[dict, dict]:
    """(channels: name -> float32[H, W], attributes: name -> value) of an EXR, through OpenImageIO."""
    import numpy as np
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, f"cannot open {path}: {oiio.geterror()}"
    try:
        spec = inp.spec()
        px = inp.read_image(0, 0, 0, spec.nchannels, "float")
        assert px is not None, inp.geterror()
        names = list(spec.channelnames)
        attrs = {a.name: a.value for a in spec.extra_attribs}
    finally:
        inp.close()
    px = np.asarray(px, np.float32).reshape(spec.height, spec.width, spec.nchannels)
    return {n: px[..., i] for i, n in enumerate(names)}, attrs


def demo_scene_job(width: int = 256, height: int = 256, spp: int = 16, strands: int = 2000, segments: int = 16,
             **render) -> dict:
    """examples/demo_job.json's scene at a size."""
    return {
        "scene": {
            "grooms": [{"source": f"builtin:wavy?strands={strands}&segments={segments}&seed=7",
                        "material": {"model": "far_field"}}],
            "meshes": [{"source": "builtin:sphere", "radius": 1.0}],
            "camera": {"position": [0, -4.5, 0.6], "look_at": [0, 0, 0.2], "up": [0, 0, 1],
                       "focal_length_mm": 40, "sensor_width_mm": 36},
            "lights": [{"type": "directional", "direction_to_light": [1, -1, 2], "irradiance": 3.0}],
            "environment": {"type": "uniform", "radiance": [0.5, 0.5, 0.5]},
        },
        "geometry": {"mode": "auto"},
        "render": {"width": width, "height": height, "spp": spp, "seed": 1, **render},
    }
