"""The hair-only visibility pass traces only inside the hair's screen rectangle (render.hair_primary_bounds):
the rectangle is conservative (the N, Z and hair id AOVs are bit for bit those of a pass that traces every
pixel), tight (it hugs the pixels that see hair), and right where the easy bounds fail: a skinned groom (the
rectangle comes from the GPU after skinning), a camera inside the hair (the whole frame), hair partly off-screen.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from support import build_job, read_exr, render_job

VIS_CHANNELS = ("Z", "N.X", "N.Y", "N.Z", "hair.primitive_id", "hair.model_id")


def _pair(tmp_path: Path, job: dict) -> tuple[dict, dict, dict, dict]:
    """(channels with the rectangle, channels without, metrics with, metrics without)."""
    out = []
    for bounds in (True, False):
        j = copy.deepcopy(job)
        j["render"]["hair_primary_bounds"] = bounds
        d = tmp_path / ("rect" if bounds else "full")
        d.mkdir()
        (d / "job.json").write_text(json.dumps(j))
        r = render_job(d / "job.json", d / "out")
        out.append((read_exr(r["exr"])[0], r["metrics"]))
    return out[0][0], out[1][0], out[0][1], out[1][1]


def _same_visibility(a: dict, b: dict) -> None:
    for c in VIS_CHANNELS:
        assert np.array_equal(a[c], b[c]), f"{c} differs between the rectangle and the full pass"


def _hair_bbox(ch: dict) -> tuple[int, int, int, int]:
    ys, xs = np.nonzero(ch["hair.primitive_id"] >= 0)
    return int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())


def _vis_job(**overrides) -> dict:
    render = {"width": 96, "height": 64, "spp": 1, "aovs": ["Z", "N", "hair.primitive_id", "hair.model_id"],
              **overrides.pop("render", {})}
    return build_job(render=render, **overrides)


@pytest.mark.parametrize("meshes", [True, False], ids=["head", "hair_only"])
def test_rect_is_exact_and_tight(tmp_path, meshes):
    job = _vis_job() if meshes else _vis_job(scene__meshes=[])
    a, b, ma, mb = _pair(tmp_path, job)
    _same_visibility(a, b)
    w, h = 96, 64
    x0, y0, x1, y1 = ma["hair_primary_rect"]
    hx0, hy0, hx1, hy1 = _hair_bbox(b)
    assert x0 <= hx0 and y0 <= hy0 and x1 >= hx1 and y1 >= hy1, "the rectangle must hold every hair pixel"
    # tight: at most a few pixels of margin (one pixel on each side plus rounding of the sphere bound)
    assert hx0 - x0 <= 3 and hy0 - y0 <= 3 and x1 - hx1 <= 3 and y1 - hy1 <= 3, (ma["hair_primary_rect"],
                                                                                   (hx0, hy0, hx1, hy1))
    assert ma["counts"]["hair_primary_rays"] == (x1 - x0 + 1) * (y1 - y0 + 1) < w * h
    assert ma["counts"]["hair_primary_hits"] == mb["counts"]["hair_primary_hits"] == (b["hair.primitive_id"] >= 0).sum()
    assert mb["counts"]["hair_primary_rays"] == w * h and "hair_primary_rect" not in mb
    assert any(s.startswith("hair_primary rays outside") for s in ma["skipped"])


def test_rect_of_a_skinned_groom_comes_after_skinning(tmp_path):
    """The skinned groom turns with its head (45 degrees by t = 0.5): a rectangle from the rest pose would cut it.
    The rectangle pass (hair_rect.comp) runs on the skinned vertex cache."""
    src = "builtin:wavy?strands=400&segments=8&seed=2"
    job = _vis_job(scene={"grooms": [{"source": src, "skin_to": 0}],
                          "meshes": [{"source": "builtin:sphere", "animation": {"keyframes": [
                              {"time": 0}, {"time": 1, "rotate_deg": [30, 0, 90]}]}}]},
                   lod={"segment_budget": None}, render={"time": 0.5})
    a, b, ma, mb = _pair(tmp_path, job)
    assert ma["timings_ms"]["skinning"] > 0
    _same_visibility(a, b)
    x0, y0, x1, y1 = ma["hair_primary_rect"]
    hx0, hy0, hx1, hy1 = _hair_bbox(b)
    assert x0 <= hx0 and y0 <= hy0 and x1 >= hx1 and y1 >= hy1
    assert hx0 - x0 <= 3 and hy0 - y0 <= 3 and x1 - hx1 <= 3 and y1 - hy1 <= 3


def test_camera_inside_the_hair_traces_the_whole_frame(tmp_path):
    """Vertices behind the camera: no rectangle can be trusted, the pass traces every pixel."""
    job = _vis_job(scene__camera={"position": [0.0, -1.02, 0.3], "look_at": [0.0, 0.0, 0.3], "up": [0, 0, 1],
                                  "focal_length_mm": 20.0, "sensor_width_mm": 36.0})
    a, b, ma, _ = _pair(tmp_path, job)
    _same_visibility(a, b)
    assert ma["hair_primary_rect"] == [0, 0, 95, 63]
    assert ma["counts"]["hair_primary_rays"] == 96 * 64
    assert (b["hair.primitive_id"] >= 0).any()


def test_hair_partly_off_screen(tmp_path):
    """Looking past the groom's side: the rectangle is clamped to the frame and still holds every hair pixel."""
    job = _vis_job(scene__camera={"position": [1.6, -4.5, 0.6], "look_at": [1.6, 0.0, 0.2], "up": [0, 0, 1],
                                  "focal_length_mm": 40.0, "sensor_width_mm": 36.0})
    a, b, ma, _ = _pair(tmp_path, job)
    _same_visibility(a, b)
    x0, y0, x1, y1 = ma["hair_primary_rect"]
    assert (b["hair.primitive_id"] >= 0).any()
    hx0, hy0, hx1, hy1 = _hair_bbox(b)
    assert x0 == 0 and x0 <= hx0 and y0 <= hy0 and x1 >= hx1 and y1 >= hy1
    assert x1 < 95, "the hair ends inside the frame on the right"
