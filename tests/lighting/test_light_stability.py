"""Lights and maps at the extremes (docs/STABILITY.md, "Lights and environment maps"): zero-area and huge lights
against their analytic irradiance, a light inside the groom, a black map, a map that is all sun, a 1 x 1 map, and a
16k x 8k map refused by its header before anything is decoded."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from hairlook.errors import AssetError
from hairlook.prepare.pipeline import prepare
from support import build_job

from .maps import write_map
from .test_light_transport import ALBEDO, _plane_job, _render

pytestmark = pytest.mark.usefixtures("hairpt_path")


def test_point_light_and_a_zero_area_rect(tmp_path):
    """Radius 0 is a point light, I = P / (4 pi): the plane below shows rho I / (pi D^2). A 1 um square of power P
    facing down is nearly a point of on-axis intensity L A = P / pi: rho P / (pi^2 D^2). Both finite, both exact."""
    P, D = 100.0, 4.0
    point = _render(tmp_path, "point", _plane_job(tmp_path, [{"type": "sphere", "position": [0, 0, D],
                                                             "radius": 0.0, "power": P}]))
    assert point["lum"].mean() == pytest.approx(ALBEDO * P / (4 * np.pi) / (np.pi * D * D), rel=0.01)
    tiny = _render(tmp_path, "tiny", _plane_job(tmp_path, [{"type": "rect", "position": [0, 0, D],
                                                           "direction": [0, 0, -1], "up": [0, 1, 0],
                                                           "size": [1e-6, 1e-6], "power": P}]))
    assert tiny["lum"].mean() == pytest.approx(ALBEDO * P / (np.pi**2 * D * D), rel=0.01)


def test_huge_lights(tmp_path):
    """A 1e6 m square 10 m above the plane covers its sky: E -> pi L, the plane shows rho L. A sphere of radius
    1e5 m whose surface is 10 m above the plane: E = pi L (r / d)^2 with d = r + 10."""
    L = 2.0
    rect = _render(tmp_path, "rect", _plane_job(tmp_path, [{"type": "rect", "position": [0, 0, 10.0],
                                                           "direction": [0, 0, -1], "up": [0, 1, 0],
                                                           "size": [1e6, 1e6], "radiance": L}]))
    assert rect["lum"].mean() == pytest.approx(ALBEDO * L, rel=0.01)
    r = 1e5
    sphere = _render(tmp_path, "sphere", _plane_job(tmp_path, [{"type": "sphere", "position": [0, 0, r + 10.0],
                                                               "radius": r, "radiance": L}]))
    assert sphere["lum"].mean() == pytest.approx(ALBEDO * L * (r / (r + 10.0)) ** 2, rel=0.01)


def test_light_inside_the_groom(tmp_path):
    """A small bright sphere among the strands: every path sample finite, the hair around it lit."""
    job = build_job(render={"width": 32, "height": 32, "spp": 16, "max_bounces": 4})
    job["scene"]["meshes"] = []
    job["scene"]["lights"] = [{"type": "sphere", "position": [0.0, 0.0, 0.2], "radius": 0.02, "power": 1e4}]
    job["scene"]["environment"] = {"type": "uniform", "radiance": [0.0, 0.0, 0.0]}
    r = _render(tmp_path, "inside", job)
    assert r["lum"].max() > 0.0
    assert np.isfinite(r["rgb"]).all()


def test_black_map_and_all_sun_map(tmp_path):
    """A black map contributes nothing and is not sampled (metrics say so); a map that is all 1e4 renders as
    the uniform environment of 1e4, within 1 %."""
    base = build_job(render={"width": 24, "height": 24, "spp": 32, "max_bounces": 3})
    base["scene"]["lights"] = []
    black = copy.deepcopy(base)
    black["scene"]["environment"] = {"type": "latlong", "radiance": [1, 1, 1],
                                     "file": str(write_map(tmp_path / "black.exr", np.zeros((16, 32, 3))))}
    rb = _render(tmp_path, "black", black)
    assert rb["lum"].max() == 0.0
    assert "environment importance sampling (the map is black)" in rb["metrics"]["skipped"]
    sun = copy.deepcopy(base)
    sun["scene"]["environment"] = {"type": "latlong", "radiance": [1, 1, 1],
                                   "file": str(write_map(tmp_path / "sun.exr", np.full((16, 32, 3), 1e4)))}
    uni = copy.deepcopy(base)
    uni["scene"]["environment"] = {"type": "uniform", "radiance": [1e4] * 3}
    rs, ru = _render(tmp_path, "sun", sun), _render(tmp_path, "uni", uni)
    assert rs["lum"].mean() == pytest.approx(ru["lum"].mean(), rel=0.01)
    one = copy.deepcopy(base)
    one["scene"]["environment"] = {"type": "latlong", "radiance": [1, 1, 1],
                                   "file": str(write_map(tmp_path / "one.exr", np.full((1, 1, 3), 1e4)))}
    assert _render(tmp_path, "one", one)["lum"].mean() == pytest.approx(ru["lum"].mean(), rel=0.01)


def test_16k_map_is_refused_by_its_header(tmp_path):
    """A 16384 x 8192 map (written a scanline at a time, zip-compressed: a small file) declares 16384 x 8192 x
    (4 x 3 + 16) bytes decoded, past the default 1 GiB asset limit: prepare refuses it naming the field, the size
    and the limit, before any texel is read."""
    import OpenImageIO as oiio

    path = tmp_path / "huge.exr"
    w, h = 16384, 8192
    spec = oiio.ImageSpec(w, h, 3, "half")
    spec.attribute("compression", "zip")
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), spec)
    row = np.ones((1, w, 3), np.float16)
    for y in range(h):
        out.write_scanline(y, 0, row)
    out.close()
    assert path.stat().st_size < 64 << 20
    job = build_job(render={"width": 16, "height": 16, "spp": 1})
    job["scene"]["environment"] = {"type": "latlong", "file": str(path), "radiance": [1, 1, 1]}
    jp = tmp_path / "job.json"
    jp.write_text(json.dumps(job))
    with pytest.raises(AssetError) as e:
        prepare(jp, tmp_path / "prep")
    msg = str(e.value)
    assert "scene.environment.file" in msg and "16384 x 8192" in msg and "limit" in msg
