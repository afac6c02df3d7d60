"""Progressive previews through the renderer seam: ``hairpt render --preview`` under run_hairpt, serve's
``"preview"`` under the warm session, and render_job's ``on_preview``, with the real hairpt (lavapipe on CI).

A preview is the frame so far: its pixels are the render of the same job at that many samples (to the EXR's half
precision), the samples grow from one preview to the next, none comes after the last batch, and none is ever
among a run's outputs.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from hairlook.renderer import Preview, RendererSession, render_job, run_hairpt
from hairlook.renderer.process import notify
from support import build_job, prepare_scene, read_exr, write_job_file

# 32 one-sample batches of 160 x 120: a few hundred ms of batches on lavapipe, so several previews at >= 250 ms
SLOW = {"width": 160, "height": 120, "spp": 32, "spp_per_batch": 1}
OUTPUTS = [".hairlook.lock", "metrics.json", "prepared", "render.exr", "render.png"]


def _rgb(exr) -> np.ndarray:
    ch, _ = read_exr(exr)
    return np.stack([ch["R"], ch["G"], ch["B"]], axis=-1)


def _check_order(previews: list[Preview], spp: int) -> None:
    assert len(previews) >= 2, f"{len(previews)} preview(s); the frame's batches were too fast to show progress"
    samples = [p.samples for p in previews]
    assert samples == sorted(set(samples)), f"previews out of order or repeated: {samples}"
    assert 0 < samples[0] and samples[-1] < spp, f"a preview after the last batch: {samples} of {spp}"
    batches = [p.batch for p in previews]
    assert batches == sorted(set(batches))


@pytest.fixture
def session(hairpt_path):
    s = RendererSession(exe=hairpt_path, warm_up=False)
    yield s
    s.close()


def test_notify_reads_progress_and_preview_events_and_ignores_malformed_ones(tmp_path):
    progress, previews = [], []
    events = [
        {"event": "progress", "batch": 1, "batches": 4, "samples": 2, "spp": 8, "elapsed_s": 0.1},
        {"event": "preview", "id": "render-3", "path": str(tmp_path / "p.rgba"), "samples": 2, "batch": 1,
         "width": 3, "height": 2},
        {"event": "preview", "path": str(tmp_path / "p.rgba"), "samples": 4, "batch": 2},   # no size
        {"event": "preview", "path": "", "samples": 4, "batch": 2, "width": 3, "height": 2},
        {"event": "preview", "path": "x", "samples": "many", "batch": 2, "width": 3, "height": 2},
        {"event": "done", "exr": "x", "metrics": "y"},
    ]
    for ev in events:
        notify(ev, progress.append, previews.append)
    assert [p.samples for p in progress] == [2]
    assert previews == [Preview(tmp_path / "p.rgba", samples=2, batch=1, width=3, height=2)]
    frame = np.arange(3 * 2 * 4, dtype="<f4").reshape(2, 3, 4)
    (tmp_path / "p.rgba").write_bytes(frame.tobytes())
    assert np.array_equal(previews[0].read(), frame)
    assert np.array_equal(previews[0].beauty(), frame[..., :3])
    (tmp_path / "p.rgba").write_bytes(frame.tobytes()[:-4])
    with pytest.raises(OSError, match="bytes"):
        previews[0].read()
    notify(events[1], None, None)   # no callbacks: nothing to do


def test_hairpt_render_preview_events_under_run_hairpt(tmp_path, hairpt_path):
    job = write_job_file(tmp_path, render=SLOW)
    scene = prepare_scene(job, tmp_path / "prep")
    path = tmp_path / "frame.rgba"
    previews: list[Preview] = []
    frames: list[np.ndarray] = []

    def on_preview(p: Preview) -> None:
        previews.append(p)
        frames.append(p.read())

    progress = []
    run = run_hairpt(["render", str(scene), "--out", str(tmp_path / "out"), "--preview", str(path)],
                     exe=hairpt_path, on_progress=progress.append, on_preview=on_preview)
    _check_order(previews, SLOW["spp"])
    assert all(p.path == path and (p.width, p.height) == (160, 120) for p in previews)
    assert len(progress) == SLOW["spp"]                       # the progress events are untouched
    assert [e["event"] for e in run.events].count("preview") == len(previews)
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["counts"]["previews"] == len(previews)
    assert metrics["timings_ms"]["previews"] >= 0
    final = _rgb(tmp_path / "out" / "render.exr")
    for f in frames:
        assert f.shape == (120, 160, 4) and np.isfinite(f).all()
    # the frame so far converges towards the result
    err = [float(np.abs(f[..., :3] - final).mean()) for f in frames]
    assert err[-1] < err[0]


def test_a_preview_is_the_render_at_that_many_samples(tmp_path):
    """Each pixel's mean over the samples it took: the render of the same job with spp = the preview's samples."""
    render = {**SLOW, "spp": 8, "width": 200, "height": 150}
    got: dict[int, np.ndarray] = {}
    render_job(build_job(render=render), tmp_path / "full", on_preview=lambda p: got.setdefault(p.samples, p.read()))
    assert got, "no preview"
    n = min(got)
    short = render_job(build_job(render={**render, "spp": n}), tmp_path / f"spp{n}")
    ref = _rgb(short.exr)
    assert np.allclose(got[n][..., :3], ref, rtol=2e-3, atol=1e-4), np.abs(got[n][..., :3] - ref).max()


def test_render_job_one_shot_previews_are_never_outputs(tmp_path):
    previews: list[Preview] = []
    res = render_job(build_job(render=SLOW), tmp_path / "out", on_preview=previews.append)
    _check_order(previews, SLOW["spp"])
    assert all(p.path.parent.name.startswith(".partial-") for p in previews)   # in the run's stage
    assert sorted(p.name for p in res.out.iterdir()) == OUTPUTS
    assert not any(p.path.exists() for p in previews)
    assert res.metrics["counts"]["previews"] == len(previews)


def test_render_job_without_on_preview_asks_for_none(tmp_path):
    res = render_job(build_job(render={**SLOW, "spp": 4}), tmp_path / "out")
    assert "previews" not in res.metrics["counts"]


def test_warm_session_job_with_preview_gets_its_callbacks(tmp_path, session):
    job = build_job(render=SLOW)
    warm: list[Preview] = []
    progress = []
    res = render_job(job, tmp_path / "warm", session=session, on_preview=warm.append, on_progress=progress.append)
    _check_order(warm, SLOW["spp"])
    assert len(progress) == SLOW["spp"]
    assert res.metrics["counts"]["previews"] == len(warm)
    assert not any(p.path.exists() for p in warm)
    assert sorted(p.name for p in res.out.iterdir()) == OUTPUTS
    # the next job on the same process without previews: none asked for, none written
    res2 = render_job(job, tmp_path / "warm2", session=session)
    assert "previews" not in res2.metrics["counts"]
    # and previews leave the image alone: the warm result equals the one-shot one bit for bit
    one = render_job(job, tmp_path / "one")
    assert np.array_equal(_rgb(res.exr), _rgb(one.exr))


def test_warm_session_render_request_carries_the_preview_path(tmp_path, session):
    job = write_job_file(tmp_path, render=SLOW)
    scene = prepare_scene(job, tmp_path / "prep")
    path = tmp_path / "warm.rgba"
    got: list[Preview] = []
    run = session.render(scene, tmp_path / "out", preview=path, on_preview=got.append)
    _check_order(got, SLOW["spp"])
    assert {p.path for p in got} == {path} and path.is_file()       # the caller's file, left to the caller
    rid = run.done["id"]
    assert all(e.get("id") == rid for e in run.events)               # only this request's events
    assert sum(e["event"] == "preview" for e in run.events) == len(got)


def test_an_exception_in_on_preview_stops_the_render(tmp_path, session):
    def boom(p: Preview) -> None:
        raise RuntimeError("preview consumer failed")

    for i, kw in enumerate(({}, {"session": session})):
        with pytest.raises(RuntimeError, match="preview consumer failed"):
            render_job(build_job(render=SLOW), tmp_path / f"out{i}", on_preview=boom, **kw)
        assert not (tmp_path / f"out{i}" / "render.exr").exists()
    # the session renders the next job
    res = render_job(build_job(render={**SLOW, "spp": 2}), tmp_path / "after", session=session)
    assert res.exr.is_file()
