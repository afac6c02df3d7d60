"""The renderer under hostile scenes and arguments, on the real device (lavapipe here), one parametrised family per
class of failure (docs/STABILITY.md has the measured numbers, docs/RENDERER.md the contract):

1. sizes the schema allows but the device cannot bind, allocate or dispatch in one piece: the frame is traced in
   tiles of rows (bit-identical to one tile), hair build inputs in chunks; what cannot be split (scene arrays over
   maxStorageBufferRange, a frame over the memory there is) is refused before anything is allocated, naming the
   limit, the need and the device. The device limits are lowered for the fast checks (HAIRPT_TEST_LIMIT_*); the
   sizes themselves (8200 x 8200, 16384 x 16384) are rendered once each;
2. non-finite output: radiance beyond the half range is written as float32 RGB (hairlook:rgb_format), NaN or
   infinite path samples are dropped and counted, environment maps with non-finite or negative texels refused;
3. one huge or far-away object must not change anyone else's shading (ray offsets follow each hit's own scale);
4. outputs are never half-written under their final names (temporary names, renamed when complete);
5. --device values that are no index, and environment-map files that are no image.
"""

from __future__ import annotations

import json
import os
import resource
import signal
import struct
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from support import build_job, hairpt_env, prepare_scene, read_exr, require_hairpt_binary, run_hairpt

HALF_MAX = 65504.0
OCTAHEDRON = ("v 1 0 0\nv -1 0 0\nv 0 1 0\nv 0 -1 0\nv 0 0 1\nv 0 0 -1\n"
              "f 1 3 5\nf 3 2 5\nf 2 4 5\nf 4 1 5\nf 3 1 6\nf 2 3 6\nf 4 2 6\nf 1 4 6\n")


def _quad_obj(half: float, z: float) -> str:
    """OBJ text of a square of side 2 half at height z, normal +z (two triangles)."""
    return (f"v {-half} {-half} {z}\nv {half} {-half} {z}\nv {half} {half} {z}\nv {-half} {half} {z}\n"
            "vn 0 0 1\nvn 0 0 1\nvn 0 0 1\nvn 0 0 1\nf 1//1 2//2 3//3\nf 1//1 3//3 4//4\n")


def _prepare(tmp_path: Path, name: str, job: dict, files: dict[str, str | bytes] | None = None) -> Path:
    """Writes the job (and the asset files it names, next to it) into tmp_path/name and prepares it."""
    d = tmp_path / name
    d.mkdir(parents=True, exist_ok=True)
    for fname, data in (files or {}).items():
        (d / fname).write_bytes(data if isinstance(data, bytes) else data.encode())
    (d / "job.json").write_text(json.dumps(job))
    return prepare_scene(d / "job.json", d)


def _events(proc) -> list[dict]:
    return [json.loads(line) for line in proc.stdout.splitlines() if line.strip()]


def _render(scene: Path, out: Path, env_extra: dict | None = None, timeout: float = 600, check: bool = True):
    proc = run_hairpt("render", scene, "--out", out, env=hairpt_env(**(env_extra or {})), timeout=timeout)
    if check:
        assert proc.returncode == 0, f"hairpt failed ({proc.returncode}):\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
    return proc


def _error(proc) -> dict:
    ev = _events(proc)
    assert ev and ev[-1]["event"] == "error", proc.stdout[-2000:]
    return ev[-1]


def _metrics(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text())


def _assert_finite(ch: dict, label: str = "") -> None:
    bad = [k for k, v in ch.items() if not np.isfinite(v).all()]
    assert not bad, f"{label}: non-finite values in {bad}"


# =============================================================================================== 1. device limits
# Small scenes whose arrays stay within the lowered limits (no builtin sphere: its 11904 indices are 47 KB).
def _small_job(mode: str = "lss_emulated", **render) -> dict:
    r = {"width": 96, "height": 80, "spp": 3, "spp_per_batch": 2, "max_bounces": 2, "max_opaque_bounces": 1,
         "seed": 5, **render}
    return build_job(scene__grooms=[{"source": "builtin:wavy?strands=40&segments=8&seed=3",
                                     "material": {"model": "far_field", "melanin": 0.4}}],
                     scene__meshes=[{"source": "file:head.obj", "albedo": [0.4, 0.4, 0.4]}],
                     geometry={"mode": mode, **({"boxes_per_segment": 3} if mode == "lss_emulated" else {})},
                     render=r)


# (lowered limits, what must set the tile height)
TILE_LIMITS = {
    "dispatch": ({"HAIRPT_TEST_LIMIT_RAY_DISPATCH_INVOCATIONS": "300"}, "maxRayDispatchInvocationCount"),
    "binding": ({"HAIRPT_TEST_LIMIT_STORAGE_BUFFER_RANGE": "12000"}, "maxStorageBufferRange"),
    "allocation": ({"HAIRPT_TEST_LIMIT_MEMORY_ALLOCATION_SIZE": "200000"}, "maxMemoryAllocationSize"),
    "all": ({"HAIRPT_TEST_LIMIT_RAY_DISPATCH_INVOCATIONS": "700", "HAIRPT_TEST_LIMIT_STORAGE_BUFFER_RANGE": "12000",
             "HAIRPT_TEST_LIMIT_MEMORY_ALLOCATION_SIZE": "200000"}, "maxStorageBufferRange"),
}


@pytest.mark.parametrize("mode", ["lss_emulated", "dots"])
@pytest.mark.parametrize("limits", list(TILE_LIMITS))
def test_frame_over_limits_is_tiled_bit_identically(tmp_path, mode, limits):
    """A frame whose per-pixel buffers exceed a binding or allocation, or whose trace exceeds the dispatch limit,
    renders in tiles of rows; every channel equals the one-tile render bit for bit (the same per-pixel samples),
    one progress event per batch as before. dots: its 96 B per segment build inputs are written in chunks too."""
    env, by = TILE_LIMITS[limits]
    scene = _prepare(tmp_path, "s", _small_job(mode), {"head.obj": OCTAHEDRON})
    _render(scene, tmp_path / "one")
    proc = _render(scene, tmp_path / "tiled", env)
    one, _ = read_exr(tmp_path / "one" / "render.exr")
    tiled, _ = read_exr(tmp_path / "tiled" / "render.exr")
    m = _metrics(tmp_path / "tiled")
    assert _metrics(tmp_path / "one")["frame"]["tiles"] == 1
    assert m["frame"]["tiles"] > 1 and by in m["frame"]["limited_by"], m["frame"]
    assert set(one) == set(tiled)
    for k in one:
        assert np.array_equal(one[k], tiled[k]), f"channel {k} differs between 1 and {m['frame']['tiles']} tiles"
    _assert_finite(tiled)
    progress = [e for e in _events(proc) if e["event"] == "progress"]
    assert [e["samples"] for e in progress] == [2, 3] and all(e["batches"] == 2 for e in progress)


@pytest.mark.parametrize("mode", ["lss_emulated", "dots"])
def test_tiled_render_is_clean_under_validation(tmp_path, mode):
    """Tiles (one descriptor set each) and chunked build-input bindings (at offsets) under the Khronos validation
    layer with synchronization validation: nothing reported (the layer checks the real limits, and the offsets)."""
    log, settings = tmp_path / "validation.log", tmp_path / "vk_layer_settings.txt"
    settings.write_text("khronos_validation.report_flags = error,warn,perf,info\n"
                        f"khronos_validation.log_filename = {log}\n")
    sync = "VK_VALIDATION_FEATURE_ENABLE_SYNCHRONIZATION_VALIDATION"
    env = {"VK_INSTANCE_LAYERS": "VK_LAYER_KHRONOS_validation", "VK_LAYER_SETTINGS_PATH": str(settings),
           "VK_LAYER_ENABLES": f"{sync}_EXT:VALIDATION_CHECK_ENABLE_SYNCHRONIZATION_VALIDATION_QUEUE_SUBMIT",
           **TILE_LIMITS["all"][0]}
    scene = _prepare(tmp_path, "s", _small_job(mode, width=48, height=40), {"head.obj": OCTAHEDRON})
    _render(scene, tmp_path / "o", env)
    assert _metrics(tmp_path / "o")["frame"]["tiles"] > 1
    text = log.read_text(errors="replace")
    assert "Khronos Validation Layer Active" in text and sync in text, text[:2000]
    found = [x for x in text.splitlines() if "(ERROR" in x or "(WARN" in x or "(PERF" in x or "SYNC-HAZARD" in x]
    assert not found, "\n".join(found[:20])


# (array, lowered binding limit, scene edit); each case exceeds only the array it names
def _hair_heavy(job):
    job["scene"]["grooms"][0]["source"] = "builtin:wavy?strands=400&segments=8&seed=3"


def _mesh_heavy(job):
    job["scene"]["meshes"] = [{"source": "builtin:sphere"}]
    job["scene"]["grooms"] = []


REFUSALS = {
    "hair vertices": ({"HAIRPT_TEST_LIMIT_STORAGE_BUFFER_RANGE": "40000"}, _hair_heavy),
    "mesh triangle indices": ({"HAIRPT_TEST_LIMIT_STORAGE_BUFFER_RANGE": "40000"}, _mesh_heavy),
    "dots vertices": ({"HAIRPT_TEST_LIMIT_MEMORY_ALLOCATION_SIZE": "20000"}, None),
    "one row": ({"HAIRPT_TEST_LIMIT_STORAGE_BUFFER_RANGE": "400"}, None),
    "host memory": ({"HAIRPT_TEST_LIMIT_HOST_MEMORY": "30000"}, None),
}


@pytest.mark.parametrize("what", list(REFUSALS))
def test_what_cannot_be_split_is_refused_up_front(tmp_path, what):
    """Scene arrays bound whole (hair vertices, mesh indices) over maxStorageBufferRange, a build input over
    maxMemoryAllocationSize, a frame not one row of which fits a binding: bad_scene, exit 3, naming the array, the
    bytes needed, the limit and the device; a frame over the memory there is: out_of_memory, exit 6. Refused
    before anything is rendered (no progress event) and with nothing written."""
    env, edit = REFUSALS[what]
    job = _small_job("dots")
    if edit:
        edit(job)
    scene = _prepare(tmp_path, "s", job, {"head.obj": OCTAHEDRON})
    t0 = time.monotonic()
    proc = _render(scene, tmp_path / "o", env, check=False)
    err = _error(proc)
    kind, code = ("out_of_memory", 6) if what == "host memory" else ("bad_scene", 3)
    assert (proc.returncode, err["kind"]) == (code, kind), err
    msg = err["message"]
    if what == "one row":
        assert "one row" in msg and "maxStorageBufferRange" in msg
    elif what == "host memory":
        assert "host memory" in msg and "available" in msg
    else:
        limit = "maxMemoryAllocationSize" if what == "dots vertices" else "maxStorageBufferRange"
        assert what in msg and limit in msg and "bytes" in msg, msg
    assert "device" in msg
    assert not any(e["event"] == "progress" for e in _events(proc))
    assert not (tmp_path / "o" / "render.exr").exists()
    assert time.monotonic() - t0 < 60


def _big_frame_job(size: int, aovs: list | None) -> dict:
    """hair + mesh, 1 spp, 0 bounces, few strands; the head far enough to cover a small part of the frame."""
    render = {"width": size, "height": size, "spp": 1, "max_bounces": 0, "max_opaque_bounces": 0, "seed": 1}
    if aovs is not None:
        render["aovs"] = aovs
    return build_job(scene__grooms=[{"source": "builtin:straight?strands=50&segments=4&seed=3"}],
                     scene__camera={"position": [0.0, -40.0, 0.6], "look_at": [0.0, 0.0, 0.2], "up": [0, 0, 1],
                                    "focal_length_mm": 40.0, "sensor_width_mm": 36.0},
                     render=render)


def _check_big(tmp_path: Path, size: int, proc) -> None:
    out = tmp_path / "o"
    if proc.returncode != 0:  # the only acceptable failure: the memory is not there, said before rendering
        err = _error(proc)
        assert (proc.returncode, err["kind"]) == (6, "out_of_memory"), err
        assert f"frame {size}x{size}" in err["message"] and "available" in err["message"]
        return
    m = _metrics(out)
    assert m["frame"]["tiles"] > 1 and m["counts"]["nonfinite_values"] == 0
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(out / "render.exr"))
    spec = inp.spec()
    assert (spec.width, spec.height) == (size, size)
    # the rows of the head (centre) and the last tile's last row, without reading the whole frame
    mid = np.asarray(inp.read_scanlines(0, 0, size // 2 - 2, size // 2 + 2, 0, 0, 4, "float"))
    last = np.asarray(inp.read_scanlines(0, 0, size - 1, size, 0, 0, 4, "float"))
    inp.close()
    assert np.isfinite(mid).all() and np.isfinite(last).all()
    assert mid[..., 3].max() == 1.0, "the head in the middle of the frame is not there"
    assert np.allclose(last[..., :3], 0.5), "the sky in the last row (the last tile) is wrong"


@pytest.mark.slow
def test_8200_square_renders_in_tiles(tmp_path):
    """8200 x 8200 (above maxRayDispatchInvocationCount 2^26 and, at 16 B per pixel, above maxStorageBufferRange)
    used to end with signal 11 in the driver; it renders in tiles (measured 38 s, 2.3 GB). Slow (test-all):
    make test tiles small frames under lowered limits (test_frame_over_limits_is_tiled_bit_identically)."""
    scene = _prepare(tmp_path, "s", _big_frame_job(8200, []))
    _check_big(tmp_path, 8200, _render(scene, tmp_path / "o", timeout=900, check=False))


@pytest.mark.slow
@pytest.mark.parametrize("aovs", [[], None], ids=["beauty", "all_aovs"])
def test_16384_square_renders_or_is_refused_for_memory(tmp_path, aovs):
    """16384 x 16384, the schema's largest frame: beauty only renders in 32 tiles (measured 191 s, 8.6 GB); with
    every AOV it needs 40 GiB here (frame read back plus lavapipe's buffers, which are host memory) and is
    refused at once with out_of_memory where that much is not available."""
    scene = _prepare(tmp_path, "s", _big_frame_job(16384, aovs))
    _check_big(tmp_path, 16384, _render(scene, tmp_path / "o", timeout=1800, check=False))


# =============================================================================================== 2. non-finite
def _edit_scene(scene: Path, fn) -> Path:
    s = json.loads(scene.read_text())
    fn(s)
    out = scene.with_name("edited.json")
    out.write_text(json.dumps(s))
    return out


HDR_CASES = {
    "sun_1e6": dict(scene__lights=[{"type": "directional", "direction_to_light": [1, -1, 2], "irradiance": 1e6}]),
    "sky_1e6": dict(scene__environment={"type": "uniform", "radiance": [1e6, 1e6, 1e6]}),
    "envmap_1e6": dict(scene__environment={"type": "latlong", "file": "sky.exr", "radiance": [1.0, 1.0, 1.0]}),
}


def _write_exr(path: Path, img: np.ndarray) -> None:
    import OpenImageIO as oiio

    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), oiio.ImageSpec(img.shape[1], img.shape[0], img.shape[2], "float"))
    out.write_image(np.ascontiguousarray(img, np.float32))
    out.close()


@pytest.mark.parametrize("case", list(HDR_CASES))
def test_radiance_beyond_half_is_written_as_float(tmp_path, case):
    """The schema allows irradiance and radiance up to 1e6; half floats end at 65504 (above: infinity). Such a
    render's R, G, B are float32 (hairlook:rgb_format float), finite, with the value itself (a sky pixel is the
    sky's radiance); an ordinary render stays half."""
    d = tmp_path / case
    d.mkdir()
    _write_exr(d / "sky.exr", np.full((8, 16, 3), 1e6, np.float32))
    job = build_job(render={"width": 24, "height": 24, "spp": 2, "aovs": []}, **HDR_CASES[case])
    (d / "job.json").write_text(json.dumps(job))
    _render(prepare_scene(d / "job.json", d), d / "o")
    ch, attrs = read_exr(d / "o" / "render.exr")
    _assert_finite(ch, case)
    rgb = np.stack([ch[c] for c in "RGB"])
    assert rgb.max() > HALF_MAX and attrs["hairlook:rgb_format"] == "float"
    assert _metrics(d / "o")["rgb_format"] == "float"
    if case != "sun_1e6":
        sky = ch["A"] == 0
        assert sky.any() and np.allclose(rgb[:, sky], 1e6, rtol=1e-3)


def test_ordinary_render_stays_half(tmp_path):
    scene = _prepare(tmp_path, "s", build_job(render={"width": 16, "height": 16, "spp": 1, "aovs": []}))
    _render(scene, tmp_path / "o")
    _, attrs = read_exr(tmp_path / "o" / "render.exr")
    assert attrs["hairlook:rgb_format"] == "half"


# scene.json edits (past the schema, which stops these at 1e6) that make path samples or their sums non-finite
def _infinite_light_sum(s: dict) -> None:
    """Eight lights of 3e38 behind the camera on a white head: next-event estimation picks one with probability
    1/8 and divides by it, 2.4e39, past float32's 3.4e38, so the sample is infinite."""
    to_camera = [-x for x in s["camera"]["forward"]]
    s["lights"] = [{"type": "directional", "direction": to_camera, "cos_angle": 1.0, "irradiance": [3e38] * 3,
                    "radiance": [0.0] * 3, "position": [0.0] * 3, "radius": 0.0, "axis_u": [0.0] * 3,
                    "axis_v": [0.0] * 3, "two_sided": False}] * 8
    for m in s["meshes"]:
        m["albedo"] = [1.0, 1.0, 1.0]


def _overflowing_sky(s: dict) -> None:
    """A sky of 3e38: every sample is finite, the sum of four overflows."""
    s["environment"]["radiance"] = [3e38, 3e38, 3e38]


NONFINITE = {"infinite_samples": (_infinite_light_sum, "nonfinite_samples"),
             "overflowing_sum": (_overflowing_sky, "nonfinite_values")}


@pytest.mark.parametrize("case", list(NONFINITE))
def test_nonfinite_never_reaches_the_exr(tmp_path, case):
    """A NaN or infinite path sample is replaced by 0 (that sample only; counts.nonfinite_samples and a warning on
    stderr); a value still not finite when read back is saturated (overflow) or 0 (NaN), counted in
    counts.nonfinite_values. Exit 0 and a finite EXR either way."""
    edit, counter = NONFINITE[case]
    scene = _prepare(tmp_path, "s", build_job(render={"width": 24, "height": 24, "spp": 4, "spp_per_batch": 4,
                                                      "max_bounces": 1, "max_opaque_bounces": 1}))
    proc = _render(_edit_scene(scene, edit), tmp_path / "o")
    ch, _ = read_exr(tmp_path / "o" / "render.exr")
    _assert_finite(ch, case)
    counts = _metrics(tmp_path / "o")["counts"]
    assert counts[counter] > 0, counts
    if counter == "nonfinite_samples":
        assert "NaN or infinite" in proc.stderr


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -1.0])
def test_environment_map_texels_checked(tmp_path, value):
    """A lat-long map with one NaN, infinite or negative texel: bad_scene naming the file and the texel."""
    img = np.ones((8, 16, 3), np.float32)
    img[3, 5, 1] = value
    _write_exr(tmp_path / "sky.exr", img)
    scene = _prepare(tmp_path, "s", build_job(render={"width": 8, "height": 8, "spp": 1}))
    edited = _edit_scene(scene, lambda s: s["environment"].update(type="latlong", file=str(tmp_path / "sky.exr")))
    proc = _render(edited, tmp_path / "o", check=False)
    err = _error(proc)
    assert (proc.returncode, err["kind"]) == (3, "bad_scene")
    assert "sky.exr" in err["message"] and "x 5, y 3" in err["message"] and "channel G" in err["message"]


# =============================================================================================== 3. ray offsets
HEAD = {"source": "builtin:sphere", "radius": 1.0, "albedo": [0.5, 0.5, 0.5]}


def _offset_job(meshes: list, grooms: list | None = None) -> dict:
    g = [{"source": "builtin:wavy?strands=800&segments=10&seed=3", "material": {"model": "far_field", "melanin": 0.3}}]
    return build_job(scene__grooms=g + (grooms or []), scene__meshes=[HEAD] + meshes,
                     scene__camera={"position": [0.0, -4.5, 2.5], "look_at": [0.0, 0.0, -0.5], "up": [0, 0, 1],
                                    "focal_length_mm": 35.0, "sensor_width_mm": 36.0},
                     render={"width": 64, "height": 64, "spp": 16, "max_bounces": 2, "max_opaque_bounces": 2,
                             "seed": 1})


def _far_strand_bytes(tmp_path: Path) -> bytes:
    """A .hair file of one 3-vertex strand 40 units from the head, out of view."""
    from hairlook.assets.hairfile import write_hair

    p = tmp_path / "far.hair"
    write_hair(p, np.array([[30.0, 30.0, 5.0], [30.0, 30.0, 5.5], [30.0, 30.0, 6.0]]), segments=np.array([2]),
               thickness=np.full(3, 0.01))
    return p.read_bytes()


def _set_vertex_x(scene: Path, groom: int, vertex: int, x: float) -> None:
    """Patches a prepared groom's raw vertex array (float32 x, y, z, radius per vertex)."""
    s = json.loads(scene.read_text())
    assert s["grooms"][groom]["vertices"] > vertex
    f = scene.parent / s["grooms"][groom]["vertices_file"]
    raw = bytearray(f.read_bytes())
    struct.pack_into("<f", raw, 16 * vertex, x)
    f.write_bytes(bytes(raw))


GROUND = {"source": "file:ground3.obj", "albedo": [0.5, 0.5, 0.5]}
# what is added to the baseline (head, hair, a 6 x 6 ground at the head's foot), far from the head and out of view;
# black, so that it adds no light and takes none the baseline's paths would have had
FAR_OBJECTS = {
    "plane_1e5_far_below": ([GROUND, {"source": "file:far_plane.obj", "albedo": [0, 0, 0]}], None, None),
    "sphere_r1e4_far": ([GROUND, {"source": "builtin:sphere", "radius": 1e4, "center": [0, 9e5, 0],
                                  "albedo": [0, 0, 0]}], None, None),
    "strand_vertex_3e38": ([GROUND], [{"source": "file:far.hair"}], 3e38),
    "strand_vertex_1e8": ([GROUND], [{"source": "file:far.hair"}], 1e8),
}


@pytest.fixture(scope="module")
def offset_baseline(tmp_path_factory):
    d = tmp_path_factory.mktemp("offsets")
    scene = _prepare(d, "base", _offset_job([GROUND]), _offset_files())
    _render(scene, d / "base" / "o")
    return _regions(scene, read_exr(d / "base" / "o" / "render.exr")[0])


def _offset_files() -> dict:
    return {"ground3.obj": _quad_obj(3.0, -1.0), "ground1e5.obj": _quad_obj(1e5, -1.0),
            "far_plane.obj": _quad_obj(1e5, -1e5)}


def _regions(scene: Path, ch: dict) -> dict:
    """Pixel masks of the baseline (hair, head, ground, the ground within 1.3 of the contact point) from its
    depth, and the channels."""
    s = json.loads(scene.read_text())
    cam, org = s["camera"], np.asarray(s["origin"], float)
    h, w = ch["R"].shape
    ys, xs = np.mgrid[0:h, 0:w] + 0.5
    d = (np.asarray(cam["forward"])[None, None] + (2 * xs / w - 1)[..., None] * np.asarray(cam["right"])
         + (1 - 2 * ys / h)[..., None] * np.asarray(cam["up"]))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    p = np.asarray(cam["position"]) + d * ch["Z"][..., None] + org
    hair = ch["hair.model_id"] >= 0
    ground = ~hair & (np.abs(p[..., 2] + 1.0) < 1e-3)
    return {"ch": ch, "hair": hair, "ground": ground,
            "contact": ground & (np.hypot(p[..., 0], p[..., 1]) < 1.3),
            "head": ~hair & ~ground & (np.linalg.norm(p, axis=-1) < 1.01) & (ch["A"] > 0.5)}


def _lum(ch: dict) -> np.ndarray:
    return (ch["R"] + ch["G"] + ch["B"]) / 3.0


def _region_means(base: dict, ch: dict) -> dict:
    y = _lum(ch)
    return {k: float(y[base[k]].mean()) for k in ("hair", "head", "ground", "contact")}


@pytest.mark.parametrize("case", list(FAR_OBJECTS))
def test_far_object_does_not_change_shading(tmp_path, offset_baseline, case):
    """The baseline and the baseline plus one huge or far-away object outside the view give the same hair, head
    and ground shading (means within 1 %; measured: identical), and the contact shadow is not black. Before,
    ray offsets were 1e-5 x the render-space extent: the 1e5 plane made them 1.0, the head's contact shadow a
    black disc (15 % of its pixels black) and the hair shadows on the head gone."""
    meshes, grooms, far_x = FAR_OBJECTS[case]
    files = _offset_files()
    if grooms:
        files["far.hair"] = _far_strand_bytes(tmp_path)
    scene = _prepare(tmp_path, "s", _offset_job(meshes, grooms), files)
    if far_x is not None:  # past what prepare accepts from an asset: patched into the prepared arrays
        _set_vertex_x(scene, 1, 2, far_x)
    _render(scene, tmp_path / "o")
    ch, _ = read_exr(tmp_path / "o" / "render.exr")
    _assert_finite(ch, case)
    base = _region_means(offset_baseline, offset_baseline["ch"])
    got = _region_means(offset_baseline, ch)
    for k in base:
        assert abs(got[k] - base[k]) <= 0.01 * base[k], f"{case}: {k} mean {got[k]:.4f} vs {base[k]:.4f}"
    contact = _lum(ch)[offset_baseline["contact"]]
    assert (contact < 0.01).mean() < 0.01, "the contact shadow turned black"


def test_huge_ground_keeps_contact_and_hair_shadows(tmp_path, offset_baseline):
    """The ground itself 2e5 wide (at the head's foot): the contact region and the head keep their shading
    (within 3 %: the wider ground adds a little bounce light; measured +0.1 % and +1.3 %, hair +4 %), no black
    disc. Before: contact 0.245 vs 0.418 with 15 % of it black, head +26 % (no hair shadows)."""
    scene = _prepare(tmp_path, "s", _offset_job([{"source": "file:ground1e5.obj", "albedo": [0.5, 0.5, 0.5]}]),
                     _offset_files())
    _render(scene, tmp_path / "o")
    ch, _ = read_exr(tmp_path / "o" / "render.exr")
    base = _region_means(offset_baseline, offset_baseline["ch"])
    got = _region_means(offset_baseline, ch)
    for k in ("contact", "head"):
        assert abs(got[k] - base[k]) <= 0.03 * base[k], f"{k} mean {got[k]:.4f} vs {base[k]:.4f}"
    assert abs(got["hair"] - base["hair"]) <= 0.08 * base["hair"]
    assert (_lum(ch)[offset_baseline["contact"]] < 0.01).mean() < 0.01


# =============================================================================================== 4. outputs
def _outputs(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(out.iterdir())}


@pytest.mark.parametrize("fraction", [0.0, 0.5, 0.95])
def test_failed_write_leaves_the_previous_outputs(tmp_path, fraction):
    """The EXR's write fails part-way (a file-size limit set on the running hairpt once it has rendered, standing
    in for a full disk; hairpt ignores SIGXFSZ, so the write fails with EFBIG): exit 1 naming the file, no done
    event, and the directory exactly as the previous render left it (no truncated render.exr, no metrics.json of
    this run, no temporary files)."""
    scene = _prepare(tmp_path, "s", build_job(render={"width": 200, "height": 200, "spp": 1, "max_bounces": 0}))
    out = tmp_path / "o"
    _render(scene, out)
    before = _outputs(out)
    limit = int(len(before["render.exr"]) * fraction)
    proc = subprocess.Popen([require_hairpt_binary(), "render", str(scene), "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=hairpt_env())
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if json.loads(line)["event"] == "progress":  # rendered; nothing written yet (readback comes first)
            os.kill(proc.pid, signal.SIGSTOP)
            resource.prlimit(proc.pid, resource.RLIMIT_FSIZE, (limit, limit))
            os.kill(proc.pid, signal.SIGCONT)
            break
    rest, stderr = proc.communicate(timeout=300)
    events = [json.loads(x) for x in lines + rest.splitlines() if x.strip()]
    assert proc.returncode == 1, (proc.returncode, events[-1:], stderr[-500:])
    assert events[-1]["event"] == "error" and events[-1]["kind"] == "internal"
    assert "render.exr" in events[-1]["message"]
    assert not any(e["event"] == "done" for e in events)
    assert _outputs(out) == before


@pytest.mark.parametrize("delay", [0.0, 0.03, 0.1, 0.3])
def test_killed_render_never_leaves_a_truncated_exr(tmp_path, delay):
    """SIGKILL at some moment after the last batch (while the outputs are being written): render.exr is either
    absent or complete and readable, and metrics.json exists only with it."""
    scene = _prepare(tmp_path, "s", build_job(render={"width": 320, "height": 320, "spp": 1, "max_bounces": 0}))
    out = tmp_path / "o"
    proc = subprocess.Popen([require_hairpt_binary(), "render", str(scene), "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env=hairpt_env())
    for line in proc.stdout:
        if json.loads(line)["event"] == "progress":
            break
    time.sleep(delay)
    proc.kill()
    proc.wait(timeout=60)
    exr, metrics = out / "render.exr", out / "metrics.json"
    if metrics.exists():
        assert exr.exists()
    if exr.exists():
        ch, _ = read_exr(exr)
        assert ch["R"].shape == (320, 320)


# =============================================================================================== 5. arguments, files
@pytest.mark.parametrize("value", ["4294967296", "2147483648", "99999999999999999999", "-1", "+1", " 1", "1 ",
                                   "0x1", "1e3", "1.0", "\uff11"])
def test_device_value_that_is_no_index_is_usage(value):
    """--device takes an index below 2^31 or a UUID; anything else (an index that would wrap around, a sign, a
    space, hex, a full-width digit) is a usage error naming the value, never another device."""
    for args in (["devices", "--device", value], ["devices", f"--device={value}"]):
        proc = run_hairpt(*args)
        err = _error(proc)
        assert (proc.returncode, err["kind"]) == (2, "usage"), (args, err)
        assert value.strip() in err["message"]


def test_device_index_beyond_the_devices_is_no_device():
    proc = run_hairpt("devices", "--device", "2147483647")
    err = _error(proc)
    assert (proc.returncode, err["kind"]) == (4, "no_device") and "2147483647" in err["message"]


def _env_file(tmp_path: Path, kind: str) -> tuple[str, str]:
    """(path, what the message must say) for an environment-map file that is not an image hairpt can use."""
    p = tmp_path / f"env_{kind}"
    if kind == "directory":
        p.mkdir()
        return str(p), "directory"
    if kind == "device":
        return "/dev/zero", "not a regular file"
    if kind == "fifo":
        os.mkfifo(p)
        return str(p), "not a regular file"
    if kind == "missing":
        return str(p), "no such file"
    if kind == "empty":
        p.write_bytes(b"")
        return str(p), "empty"
    if kind == "junk":
        p = p.with_suffix(".exr")
        p.write_bytes(b"not an image" * 10)
        return str(p), "not an image"
    if kind == "huge_hdr":  # a Radiance header of 1e6 x 1e6 texels and no data
        p = p.with_suffix(".hdr")
        p.write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 1000000 +X 1000000\n")
        return str(p), "maxStorageBufferRange"
    if kind == "huge_pfm":
        p = p.with_suffix(".pfm")
        p.write_bytes(b"PF\n100000 100000\n-1.0\n")
        return str(p), "maxStorageBufferRange"
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["directory", "device", "fifo", "missing", "empty", "junk", "huge_hdr", "huge_pfm"])
def test_environment_map_file_errors_are_bad_scene(tmp_path, kind):
    """The map must be a regular, readable image whose texels fit one binding: anything else is bad_scene naming
    the file and what is wrong, at once (no read of /dev/zero or a FIFO, no allocation from a huge header)."""
    path, says = _env_file(tmp_path, kind)
    scene = _prepare(tmp_path, "s", build_job(render={"width": 8, "height": 8, "spp": 1}))
    edited = _edit_scene(scene, lambda s: s["environment"].update(type="latlong", file=path))
    t0 = time.monotonic()
    proc = _render(edited, tmp_path / "o", timeout=60, check=False)
    err = _error(proc)
    assert (proc.returncode, err["kind"]) == (3, "bad_scene"), err
    assert path in err["message"] and says in err["message"], err["message"]
    assert time.monotonic() - t0 < 30
