"""The warm renderer (hairpt serve under hairlook.renderer.session): one process renders many jobs, keeps its
pipelines and the geometry of recent scenes, and must give exactly the one-shot picture.

Every image here is compared bit for bit, every channel, with ``hairpt render`` of the same job: a cache hit may
skip the upload and the BLAS builds, never change a pixel. Faults (kill -9, a hang past the time limit, a cancel,
a bad scene, a frame that does not fit memory) fail that one render with its kind, and the next job renders.
"""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest

from hairlook.renderer import RendererSession, RenderFailed, render_job
from support import read_exr, write_job_file

SKINNED = {"scene": {"grooms": [{"source": "builtin:wavy?strands=300&segments=8&seed=2", "skin_to": 0},
                                {"source": "builtin:straight?strands=200&segments=6&seed=5"}],
                     "meshes": [{"source": "builtin:sphere", "animation": {"keyframes": [
                         {"time": 0}, {"time": 1, "rotate_deg": [30, 0, 90]}]}}]},
           "lod": {"segment_budget": None}}

CASES = {
    "lss_emulated": {},
    "dots": {"geometry": {"mode": "dots"}},
    "megakernel": {"render": {"path_loop": "megakernel"}},
    "skinned_animated": {**SKINNED, "render": {"time": 0.6}},
    "split_boxes": {"geometry": {"mode": "lss_emulated", "boxes_per_segment": 2}},
}

SMALL = {"width": 40, "height": 32, "spp": 4}


@pytest.fixture
def session(hairpt_path):
    s = RendererSession(exe=hairpt_path, warm_up=False)
    yield s
    s.close()


def _job(tmp_path, name, case, render=None, **extra):
    over = {k: v for k, v in case.items() if k != "render"}
    for k, v in extra.items():
        over[k] = v
    return write_job_file(tmp_path / name, render={**SMALL, **case.get("render", {}), **(render or {})}, **over)


def _assert_same(a_exr, b_exr, what):
    a, _ = read_exr(a_exr)
    b, _ = read_exr(b_exr)
    assert set(a) == set(b) and {"R", "G", "B", "A"} <= set(a)
    for c in sorted(a):
        assert np.array_equal(a[c], b[c], equal_nan=True), f"channel {c} differs: {what}"


@pytest.mark.parametrize("case", sorted(CASES))
def test01_warm_renders_equal_one_shot_bit_for_bit(tmp_path, session, case):
    job = _job(tmp_path, "a", CASES[case])
    one = render_job(job, tmp_path / "one", previews=False)
    miss = render_job(job, tmp_path / "miss", previews=False, session=session)
    hit = render_job(job, tmp_path / "hit", previews=False, session=session)
    assert one.metrics["cache"]["geometry"]["hit"] is False
    assert miss.metrics["cache"]["geometry"]["hit"] is False and miss.metrics["cache"]["geometry"]["stored"]
    assert hit.metrics["cache"]["geometry"]["hit"] is True and hit.metrics["cache"]["blas"]["hit"] is True
    assert hit.metrics["cache"]["geometry"]["key"] == miss.metrics["cache"]["geometry"]["key"]
    assert any("geometry cache hit" in s for s in hit.metrics["skipped"])
    _assert_same(one.exr, miss.exr, f"{case}: warm miss vs one-shot")
    _assert_same(one.exr, hit.exr, f"{case}: warm hit vs one-shot")
    # the BVH the hit used is the one that was built: its size and build time are reported as built
    for k in ("hair_blas", "mesh_blas", "tlas"):
        assert hit.metrics["memory_bytes"][k] == miss.metrics["memory_bytes"][k]


def test02_material_light_and_samples_change_reuses_geometry(tmp_path, session):
    base = _job(tmp_path, "base", {})
    render_job(base, tmp_path / "o_base", previews=False, session=session)
    variants = {
        "melanin": _job(tmp_path, "m", {}, scene={"grooms": [{"source": "builtin:wavy?strands=500&segments=10&seed=3",
                                                              "material": {"model": "chiang", "melanin": 0.9}}]}),
        "light": _job(tmp_path, "l", {}, scene={"lights": [{"type": "directional", "direction_to_light": [-1, -1, 1],
                                                             "irradiance": 5.0}]}),
        "albedo": _job(tmp_path, "al", {}, scene={"meshes": [{"source": "builtin:sphere", "radius": 1.0,
                                                              "albedo": [0.6, 0.2, 0.1]}]}),
        "spp_seed_bounces": _job(tmp_path, "s", {}, render={"spp": 6, "seed": 9, "max_bounces": 2}),
    }
    for name, job in variants.items():
        warm = render_job(job, tmp_path / f"w_{name}", previews=False, session=session)
        assert warm.metrics["cache"]["geometry"]["hit"] is True, name
        one = render_job(job, tmp_path / f"o_{name}", previews=False)
        _assert_same(one.exr, warm.exr, f"{name} on cached geometry")
    # a camera move keeps the geometry (render space's origin stays at the groom; LOD keeps every strand)
    cam = _job(tmp_path, "c", {}, scene={"camera": {"position": [2.0, -4.0, 0.9], "look_at": [0.0, 0.0, 0.2],
                                                    "up": [0.0, 0.0, 1.0], "focal_length_mm": 40.0,
                                                    "sensor_width_mm": 36.0}})
    warm = render_job(cam, tmp_path / "w_cam", previews=False, session=session)
    assert warm.metrics["cache"]["geometry"]["hit"] is True
    _assert_same(render_job(cam, tmp_path / "o_cam", previews=False).exr, warm.exr, "camera move on cached geometry")
    # a geometry change misses
    moved = _job(tmp_path, "g", {}, geometry={"mode": "lss_emulated", "segment_order": "strand"})
    r = render_job(moved, tmp_path / "w_moved", previews=False, session=session)
    assert r.metrics["cache"]["geometry"]["hit"] is False
    assert session.starts == 1


def test03_tiled_frame_on_a_warm_renderer(tmp_path, hairpt_path):
    env = {**os.environ, "HAIRPT_TEST_LIMIT_STORAGE_BUFFER_RANGE": "100000"}   # tiles of rows
    job = _job(tmp_path, "t", {}, render={"width": 96, "height": 80})
    with RendererSession(exe=hairpt_path, env=env, warm_up=False) as s:
        a = render_job(job, tmp_path / "a", previews=False, session=s)
        b = render_job(job, tmp_path / "b", previews=False, session=s)
    assert a.metrics["frame"]["tiles"] > 1
    assert b.metrics["cache"]["geometry"]["hit"] is True
    _assert_same(a.exr, b.exr, "tiled, miss vs hit")


def test04_warm_up_creates_every_pipeline_before_the_first_job(tmp_path, hairpt_path):
    with RendererSession(exe=hairpt_path, warm_up=True) as s:
        s.start()
        runs = s.warmed_up["runs"]
        assert {(r["geometry_mode"], r["path_loop"]) for r in runs} >= {("dots", "megakernel"),
                                                                       ("lss_emulated", "wavefront")}
        r = render_job(_job(tmp_path, "w", {}), tmp_path / "o", previews=False, session=s)
    m = r.metrics
    assert m["timings_ms"]["compute_pipeline_create"] == 0.0
    assert any("ray-tracing pipeline creation" in x for x in m["skipped"])
    assert any("pipeline warm-up" in x for x in m["skipped"])


def _slow_job(tmp_path, name="slow"):
    # enough batches that a render is still running when the test acts
    return _job(tmp_path, name, {}, render={"width": 128, "height": 128, "spp": 64, "spp_per_batch": 1})


def _render_in_thread(job, out, session, **kw):
    box: dict = {}
    first = threading.Event()

    def on_progress(p):
        box.setdefault("progress", p)
        first.set()

    def run():
        try:
            box["result"] = render_job(job, out, previews=False, session=session, on_progress=on_progress, **kw)
        except Exception as e:   # noqa: BLE001 - handed to the test
            box["error"] = e
        first.set()

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, first, box


def test05_kill_9_mid_render_fails_that_job_and_the_next_renders(tmp_path, session):
    t, first, box = _render_in_thread(_slow_job(tmp_path), tmp_path / "o1", session)
    assert first.wait(60), "no progress"
    pid = session.pid
    os.kill(pid, signal.SIGKILL)
    t.join(30)
    assert isinstance(box.get("error"), RenderFailed) and box["error"].kind == "signal", box
    assert "SIGKILL" in str(box["error"])
    r = render_job(_job(tmp_path, "next", {}), tmp_path / "o2", previews=False, session=session)
    assert r.exr.is_file() and session.starts == 2 and session.pid != pid


def test06_cancel_stops_within_a_second(tmp_path, session):
    cancel = threading.Event()
    t, first, box = _render_in_thread(_slow_job(tmp_path), tmp_path / "o1", session, cancel=cancel)
    assert first.wait(60), "no progress"
    t0 = time.monotonic()
    cancel.set()
    t.join(10)
    assert time.monotonic() - t0 < 1.0
    assert isinstance(box.get("error"), RenderFailed) and box["error"].kind == "canceled", box
    assert not (tmp_path / "o1" / "render.exr").exists()
    r = render_job(_job(tmp_path, "next", {}), tmp_path / "o2", previews=False, session=session)
    assert r.exr.is_file()


def test07_time_limit_fails_with_timeout_and_the_session_goes_on(tmp_path, session):
    with pytest.raises(RenderFailed) as e:
        render_job(_slow_job(tmp_path), tmp_path / "o1", previews=False, session=session, timeout_s=1.0)
    assert e.value.kind == "timeout" and not e.value.transient   # the same limit runs out again: final
    r = render_job(_job(tmp_path, "next", {}), tmp_path / "o2", previews=False, session=session)
    assert r.exr.is_file()


def test08_failed_renders_keep_the_process(tmp_path, hairpt_path):
    # a frame that does not fit the (lowered) host memory fails out_of_memory; a bad scene fails bad_scene; the
    # same process renders the next job
    env = {**os.environ, "HAIRPT_TEST_LIMIT_HOST_MEMORY": str(64 << 20)}
    with RendererSession(exe=hairpt_path, env=env, warm_up=False) as s:
        big = _job(tmp_path, "big", {}, render={"width": 4096, "height": 4096, "spp": 1})
        with pytest.raises(RenderFailed) as e:
            render_job(big, tmp_path / "o_big", previews=False, session=s)
        assert e.value.kind == "out_of_memory"
        pid = s.pid
        bad = tmp_path / "bad" / "scene.json"
        bad.parent.mkdir()
        bad.write_text('{"format": "hairlook-prepared", "version": 2}')
        with pytest.raises(RenderFailed) as e:
            s.render(bad, tmp_path / "o_bad")
        assert e.value.kind == "bad_scene"
        r = render_job(_job(tmp_path, "ok", {}), tmp_path / "o_ok", previews=False, session=s)
        assert r.exr.is_file() and s.pid == pid and s.starts == 1


def test09_scene_cache_is_bounded_by_its_budget(tmp_path, hairpt_path):
    with RendererSession(exe=hairpt_path, warm_up=False, scene_cache_bytes=12 << 20) as s:
        for i in range(4):   # four geometries of several MB each: at most the budget stays
            job = _job(tmp_path, f"g{i}", {}, scene={"grooms": [{"source": f"builtin:wavy?strands=2000&segments=12&seed={i}"}]})
            render_job(job, tmp_path / f"o{i}", previews=False, session=s)
        st = s.stats()
    cache = st["cache"]
    assert cache["bytes"] <= 12 << 20 and cache["evictions"] >= 1 and cache["entries"] >= 1


def test10_a_progress_callback_that_raises_stops_the_render(tmp_path, session):
    def boom(_p):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        render_job(_slow_job(tmp_path), tmp_path / "o1", previews=False, session=session, on_progress=boom)
    assert not session.alive   # not left rendering for nobody
    r = render_job(_job(tmp_path, "next", {}), tmp_path / "o2", previews=False, session=session)
    assert r.exr.is_file() and session.starts == 2


def test11_environment_map_and_its_distribution_are_kept(tmp_path, session):
    """A wedge under one map decodes it and builds its CDFs once: the second job reports the map kept (and no
    CDF build), an edited map (new bytes, new mtime) is loaded again, and each warm image equals the one-shot's bit
    for bit, under MIS with a sphere and a rect light."""
    from lighting.maps import sun_and_sky

    sky = sun_and_sky(tmp_path / "sky.exr", w=128, h=64, sun_radiance=500.0, sun_radius_deg=4.0)
    scene = {"environment": {"type": "latlong", "file": str(sky), "radiance": [0.5, 0.5, 0.5]},
             "lights": [{"type": "sphere", "position": [1.5, -2.0, 1.5], "radius": 0.5, "power": 300.0},
                        {"type": "rect", "position": [-2.0, -1.0, 1.0], "size": [1.0, 1.0], "power": 200.0}]}
    a = _job(tmp_path, "a", {}, scene=scene)
    b = _job(tmp_path, "b", {}, scene=scene, render={"seed": 4})
    ra = render_job(a, tmp_path / "wa", previews=False, session=session)
    rb = render_job(b, tmp_path / "wb", previews=False, session=session)
    assert "env_cdf_build" in ra.metrics["timings_ms"]
    assert "env_cdf_build" not in rb.metrics["timings_ms"]
    assert any("environment map decode and CDF build (kept" in s for s in rb.metrics["skipped"])
    assert any("environment map upload (kept on the device" in s for s in rb.metrics["skipped"])
    assert not any("environment map upload" in s for s in ra.metrics["skipped"])
    for name, job, warm in (("a", a, ra), ("b", b, rb)):
        _assert_same(render_job(job, tmp_path / f"o{name}", previews=False).exr, warm.exr, f"map job {name}")
    time.sleep(0.01)
    sun_and_sky(sky, w=128, h=64, sun_radiance=900.0, sun_radius_deg=4.0)  # edited in place
    rc = render_job(b, tmp_path / "wc", previews=False, session=session)
    assert "env_cdf_build" in rc.metrics["timings_ms"]
    _assert_same(render_job(b, tmp_path / "oc", previews=False).exr, rc.exr, "edited map")
