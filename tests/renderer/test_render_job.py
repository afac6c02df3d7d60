"""render_job: the one way a job becomes outputs (prepare, the real hairpt on lavapipe, denoise, previews)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hairlook.renderer import RenderFailed, render_job
from hairlook.schema.job import JobError
from support import read_exr, write_job_file

TINY = {"width": 40, "height": 32, "spp": 6, "spp_per_batch": 2}


def test_progress_outputs_and_timings(tmp_path):
    job = write_job_file(tmp_path, render=TINY)
    seen = []
    r = render_job(job, tmp_path / "out", on_progress=seen.append)
    # one progress event per batch of 2 samples, in order, ending at the job's spp
    assert [(p.batch, p.batches, p.samples) for p in seen] == [(1, 3, 2), (2, 3, 4), (3, 3, 6)]
    assert seen[-1].fraction == 1.0
    assert r.exr.is_file() and r.preview.is_file() and r.denoised_preview is None and r.denoise is None
    assert r.metrics == json.loads(r.metrics_path.read_text())
    assert r.scene == tmp_path / "out" / "prepared" / "scene.json"
    assert set(r.seconds) == {"prepare", "render", "previews", "total"}
    assert r.seconds["total"] >= r.seconds["prepare"] + r.seconds["render"] > 0
    ch, attrs = read_exr(r.exr)
    assert ch["R"].shape == (32, 40) and attrs["hairlook:spp"] == 6


def test_a_job_dict_resolves_files_against_its_path(tmp_path, repo_root):
    """A dict job names where it came from: a relative file: source resolves against that folder."""
    from hairlook.assets.grooms import builtin_groom
    from hairlook.assets.hairfile import write_groom

    (tmp_path / "assets").mkdir()
    write_groom(tmp_path / "assets" / "g.hair", builtin_groom("straight", strands=50, segments=4, seed=1))
    data = json.loads(write_job_file(tmp_path, render={"width": 16, "height": 16, "spp": 1}).read_text())
    data["scene"]["grooms"][0]["source"] = "file:assets/g.hair"
    r = render_job(data, tmp_path / "out", job_path=tmp_path / "job.json", previews=False)
    assert r.metrics["counts"]["segments"] == 200 and r.preview is None
    with pytest.raises(JobError):   # nothing renders for an invalid job
        render_job({**data, "render": {"spp": 0}}, tmp_path / "bad", job_path=tmp_path / "job.json")
    assert not (tmp_path / "bad" / "render.exr").exists()


def test_denoise_is_honoured(tmp_path):
    job = write_job_file(tmp_path, render={**TINY, "denoise": True})
    r = render_job(job, tmp_path / "out")
    ch, _ = read_exr(r.exr)
    assert {"denoised.R", "denoised.G", "denoised.B", "R"} <= set(ch)
    # the normal guide is the sample-averaged first-hit normal, which prepare asks for when a job denoises
    assert r.denoise["guides"] == ["albedo", "normal_mean"] and r.denoised_preview.is_file()
    assert {"normal_mean.X", "normal_mean.Y", "normal_mean.Z"} <= set(ch)
    assert np.array_equal(r.beauty()[..., 0], ch["denoised.R"]), "beauty() is the denoised image when denoised"
    # averaged over the pixel's samples: unit length where every sample hit something, shorter at edges
    nm = np.stack([ch[f"normal_mean.{c}"] for c in "XYZ"], -1).astype(np.float64)
    length = np.linalg.norm(nm, axis=-1)
    covered = ch["A"] > 0.999
    assert covered.any() and np.all(length[ch["A"] == 0] == 0)
    assert np.median(length[covered]) > 0.9 and length.max() <= 1.01


def test_time_limit_on_the_real_renderer(tmp_path):
    job = write_job_file(tmp_path, render={"width": 256, "height": 256, "spp": 4096, "spp_per_batch": 1})
    with pytest.raises(RenderFailed) as e:
        render_job(job, tmp_path / "out", timeout_s=3.0)
    assert e.value.kind == "timeout" and not (tmp_path / "out" / "render.exr").exists()
