"""BLAS compaction: every BLAS is built compactable, its compacted size queried, and a compacted copy replaces it
where that is smaller (NVIDIA; lavapipe reports the build size, so there nothing is copied). Forcing the copy
(HAIRPT_FORCE_BLAS_COMPACTION=1) runs the copy path on lavapipe: the renders must be bit for bit the same."""

from __future__ import annotations

import json

import numpy as np

from support import build_job, hairpt_env, prepare_scene, read_exr, run_hairpt


def test_compacted_copies_render_the_same(tmp_path):
    job = tmp_path / "job.json"
    job.write_text(json.dumps(build_job(geometry={"mode": "lss_emulated"},
                                        render={"width": 48, "height": 48, "spp": 2})))
    scene = prepare_scene(job, tmp_path)
    out = {}
    for name, env in (("plain", hairpt_env()), ("forced", hairpt_env(HAIRPT_FORCE_BLAS_COMPACTION="1"))):
        run_hairpt("render", scene, "--out", tmp_path / name, env=env, check=True)
        out[name] = (read_exr(tmp_path / name / "render.exr")[0],
                     json.loads((tmp_path / name / "metrics.json").read_text()))
    (a, ma), (b, mb) = out["plain"], out["forced"]
    for c in ("R", "G", "B", "A", "Z", "hair.primitive_id"):
        assert np.array_equal(a[c], b[c]), c
    assert mb["counts"]["blas_compacted"] == 2, "the hair and the head BLAS are copied"
    assert mb["timings_ms"]["blas_compact"] > 0
    for m in (ma, mb):
        mem = m["memory_bytes"]
        assert 0 < mem["hair_blas"] <= mem["hair_blas_build"]
    if ma["device"]["backend"] == "lavapipe":  # its compacted size is the build size: nothing to gain, no copy
        assert ma["counts"]["blas_compacted"] == 0 and ma["timings_ms"]["blas_compact"] == 0
