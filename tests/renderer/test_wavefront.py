"""The wavefront path loop (render.path_loop "wavefront", pathtrace_wave.rgen and the wave_*.comp kernels).

It runs the paths one vertex per launch, sorts the live ones between launches and sums each pixel's samples at the
end. Each path must still be computed exactly as the megakernel (pathtrace.rgen) computes it: the same random
numbers, the same vertices, the same order of summation. So the two loops give the same image bit for bit, in every
channel, and anything the wavefront loop loses or counts twice between launches (a path, its alpha, its first-hit
AOVs, a sample of a chunk, a tile) breaks that.
"""

from __future__ import annotations

import numpy as np
import pytest

from hairlook.renderer import render_job
from hairlook.schema.job import JobError, load_job
from support import read_exr, write_job_file

# roulette from the first bounce, hair and opaque paths, misses: paths of very different lengths side by side
RENDER = {"width": 48, "height": 40, "spp": 8, "spp_per_batch": 4, "max_bounces": 5, "max_opaque_bounces": 2,
          "roulette_start": 1, "seed": 11}


def _render(tmp_path, name, mode, loop, render=None, **kw):
    job = write_job_file(tmp_path / name, geometry={"mode": mode}, render={**RENDER, **(render or {}), "path_loop": loop},
                         **kw)
    r = render_job(job, tmp_path / f"out_{name}", previews=False)
    image, _ = read_exr(r.exr)
    return image, r.metrics


def _assert_same(a: dict, b: dict, what: str) -> None:
    assert set(a) == set(b) and {"R", "G", "B", "A"} <= set(a)
    for c in sorted(a):
        assert np.array_equal(a[c], b[c]), f"channel {c} differs: {what}"


@pytest.mark.parametrize("mode", ["lss_emulated", "dots"])
def test_wavefront_equals_megakernel(tmp_path, mode):
    mega, m_mega = _render(tmp_path, "mega", mode, "megakernel")
    wave, m_wave = _render(tmp_path, "wave", mode, "wavefront")
    assert m_mega["path_loop"] == "megakernel" and "wave_launches" not in m_mega["counts"]
    assert m_wave["path_loop"] == "wavefront" and m_wave["requested_path_loop"] == "wavefront"
    # two batches of one chunk each, one launch per vertex of the longest path (max bounce limit + 1)
    assert m_wave["counts"]["wave_launches"] == 2 * (5 + 1)
    assert m_wave["memory_bytes"]["wave_buffers"] >= 48 * 40 * 4 * 112
    beauty = np.stack([mega[c] for c in "RGB"])
    assert beauty.max() > 0 and 0 < (mega["A"] > 0).mean() < 1, "the test scene must show hair, head and sky"
    assert "albedo.R" in mega and "N.X" in mega, "the first-hit AOVs are part of the comparison"
    _assert_same(mega, wave, f"megakernel vs wavefront ({mode})")


def test_wavefront_chunks_and_tiles(tmp_path, monkeypatch):
    """A batch in several chunks of samples, a frame in several tiles: the same image as the megakernel that sums
    the same groups of samples (a batch of one chunk's size), because the sums are grouped alike."""
    chunk = _render(tmp_path, "mega2", "lss_emulated", "megakernel", render={"spp_per_batch": 2})[0]
    monkeypatch.setenv("HAIRPT_TEST_WAVE_SLOTS", str(48 * 40 * 2))           # two samples per chunk
    monkeypatch.setenv("HAIRPT_TEST_LIMIT_STORAGE_BUFFER_RANGE", "100000")     # tiles of rows
    wave, m = _render(tmp_path, "wave2", "lss_emulated", "wavefront")
    assert m["frame"]["tiles"] > 1, m["frame"]
    assert m["counts"]["wave_launches"] == m["frame"]["tiles"] * 2 * 2 * (5 + 1)  # tiles x batches x chunks x waves
    _assert_same(chunk, wave, "megakernel (2 spp per batch) vs wavefront (2 samples per chunk, tiles)")


def test_auto_is_wavefront_on_a_cpu_device(tmp_path):
    _, m = _render(tmp_path, "auto", "lss_emulated", "auto", render={"spp": 2, "spp_per_batch": 2})
    assert m["requested_path_loop"] == "auto"
    assert m["path_loop"] == ("wavefront" if m["device"]["type"] == "cpu" else "megakernel")


def test_path_loop_is_validated(tmp_path):
    job = write_job_file(tmp_path, render={"path_loop": "sorted"})
    with pytest.raises(JobError) as e:
        load_job(job)
    text = str(e.value)
    assert "render.path_loop" in text and "sorted" in text and "wavefront" in text
