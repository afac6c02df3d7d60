"""A soak of the warm renderer: hundreds of varied jobs through one hairpt serve must keep its resident memory and
its device memory bounded (a long-lived process makes every leak fatal).

The jobs cycle through frame sizes, geometry modes, both path loops, skinned and animated grooms, a tiled frame, a
groom and a mesh read from files, scenes that fail (a bad scene), cancelled renders, and a scene cache small enough
to evict. The bound: after the first ``WARM`` jobs (pipelines, kernels, allocator pools and the cache have reached
their working size), the resident set grows by less than ``RSS_SLACK`` over the rest, the device-local bytes held
between jobs never exceed the scene cache's budget, and the host-visible ones (the kept staging and readback
buffers) the staging budget.
"""

from __future__ import annotations

import os
import struct
import threading

import numpy as np
import pytest

from hairlook.renderer import RendererSession, RenderFailed, render_job
from support import write_job_file

WARM = 100
RSS_SLACK = 32 << 20
CACHE_BYTES = 24 << 20


def _hair_file(path):
    """A small Cem Yuksel .hair file: 60 strands of 6 points."""
    strands, pts = 60, 6
    rng = np.random.default_rng(4)
    p = np.zeros((strands, pts, 3), np.float32)
    roots = rng.uniform(-0.5, 0.5, (strands, 2))
    for k in range(pts):
        p[:, k, 0], p[:, k, 1], p[:, k, 2] = roots[:, 0], roots[:, 1], 0.2 * k
    # points only (flags 0x2), every strand pts - 1 segments, default thickness 0.01
    header = struct.pack("<4sIIIIff3f88s", b"HAIR", strands, strands * pts, 0x2, pts - 1, 0.01, 0.0, 1, 1, 1, b"")
    path.write_bytes(header + p.astype("<f4").tobytes())
    return path


def _obj_file(path):
    path.write_text("v -1 -1 -1\nv 1 -1 -1\nv 0 1 -1\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 2 3 4\nf 3 1 4\n")
    return path


def _jobs(tmp_path, n):
    hair = _hair_file(tmp_path / "strands.hair")
    obj = _obj_file(tmp_path / "tet.obj")
    sizes = [(16, 16), (24, 20), (32, 24), (40, 32)]
    for i in range(n):
        w, h = sizes[i % len(sizes)]
        render = {"width": w, "height": h, "spp": 1 + i % 3, "seed": i, "path_loop": ("wavefront", "megakernel")[i % 2]}
        over: dict = {"geometry": {"mode": ("lss_emulated", "dots")[(i // 2) % 2]}}
        kind = i % 10
        if kind == 3:   # a skinned groom on an animated head, at a time of its own
            over["scene"] = {"grooms": [{"source": "builtin:wavy?strands=150&segments=6&seed=2", "skin_to": 0}],
                             "meshes": [{"source": "builtin:sphere", "animation": {"keyframes": [
                                 {"time": 0}, {"time": 1, "rotate_deg": [30, 0, 90]}]}}]}
            over["lod"] = {"segment_budget": None}
            render["time"] = (i % 7) / 7
        elif kind == 5:   # files
            over["scene"] = {"grooms": [{"source": f"file:{hair}"}],
                             "meshes": [{"source": f"file:{obj}", "radius": 1.0}]}
        elif kind == 7:   # a geometry of its own (the cache evicts)
            over["scene"] = {"grooms": [{"source": f"builtin:curly?strands=400&segments=8&seed={i}"}]}
        yield i, kind, write_job_file(tmp_path / f"j{i}", render=render, **over)


def _soak(tmp_path, hairpt_path, n):
    env = dict(os.environ)
    rss, device = [], []
    with RendererSession(exe=hairpt_path, env=env, warm_up=True, scene_cache_bytes=CACHE_BYTES) as s:
        bad = tmp_path / "bad" / "scene.json"
        bad.parent.mkdir()
        bad.write_text('{"format": "hairlook-prepared", "version": 2, "job": {}}')
        for i, kind, job in _jobs(tmp_path, n):
            out = tmp_path / "out"
            if kind == 9 and i % 20 == 9:
                with pytest.raises(RenderFailed):
                    s.render(bad, tmp_path / "o_bad")
            elif kind == 1 and i % 30 == 1:   # cancelled at its first progress event
                cancel = threading.Event()
                with pytest.raises(RenderFailed):
                    render_job(job, out, previews=False, session=s, cancel=cancel,
                               on_progress=lambda _p, c=cancel: c.set())
            else:
                r = render_job(job, out, previews=False, session=s)
                assert r.exr.is_file()
            if i % 10 == 9:
                st = s.stats()
                rss.append(st["rss_bytes"])
                device.append(st["device_bytes_now"])
                assert st["cache"]["bytes"] <= CACHE_BYTES
                assert st["device_bytes_now"] <= CACHE_BYTES + (1 << 20), st
                # the kept staging (at most the 64 MiB staging budget) and readback buffers
                assert st["host_visible_bytes_now"] <= (64 << 20) + (1 << 20), st
        starts = s.starts
    return rss, device, starts


def _check(rss, device, starts, n):
    base = rss[WARM // 10 - 1]
    assert max(rss[WARM // 10:]) - base < RSS_SLACK, (
        f"resident set grew by {(max(rss[WARM // 10:]) - base) / 2**20:.1f} MiB over {n - WARM} jobs: "
        f"{[round(r / 2**20, 1) for r in rss]}")
    assert starts == 1, "no fault of these jobs needed a new renderer process"


@pytest.mark.parametrize("n", [150, pytest.param(300, marks=pytest.mark.slow)])
def test_soak(tmp_path, hairpt_path, n):
    """150 jobs in make test (every kind of job at least once after the warm-up's 100, the resident set over 50);
    the 300-job soak is slow (make test-all)."""
    rss, device, starts = _soak(tmp_path, hairpt_path, n)
    _check(rss, device, starts, n)
    print(f"soak {n}: rss MiB {[round(r / 2**20, 1) for r in rss]}; device bytes between jobs {max(device)}")
