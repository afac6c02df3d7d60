"""Wedges render through render_job: every setting a single render honours, a wedge honours too."""

from __future__ import annotations

import json

from hairlook.tools.wedge import run_wedge
from support import read_exr, write_job_file


def test_wedge_honours_denoise(tmp_path):
    job = write_job_file(tmp_path, render={"width": 32, "height": 24, "spp": 2, "denoise": True})
    res = run_wedge(job, ["render.spp=1,2"], tmp_path / "w", quiet=True)
    assert [r["denoised"] for r in res["renders"]] == [True, True]
    for r in res["renders"]:
        ch, _ = read_exr(r["exr"])
        assert "denoised.R" in ch and r["png"].endswith("render_denoised.png")
    assert json.loads((tmp_path / "w" / "wedge.json").read_text())["grid"] == {"rows": 1, "cols": 2}
