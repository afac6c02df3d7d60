"""Wedges render through render_job: every setting a single render honours, a wedge honours too."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hairlook.schema.job import JobError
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


def test_wedge_paths_and_values():
    from hairlook.tools.wedge import WedgeError, combinations, parse_set, set_path, split_values

    assert split_values("chiang,far_field") == ["chiang", "far_field"]
    assert split_values("[1, 0.5, 0.2],[1,1,1]") == ["[1, 0.5, 0.2]", "[1,1,1]"]
    ax = parse_set("material.tint=[1,0.5,0.2],[1,1,1]")
    assert ax.values == [[1, 0.5, 0.2], [1, 1, 1]]
    assert parse_set("material.tip_melanin=null,0.8").values == [None, 0.8]
    job = {"scene": {"grooms": [{}, {"material": {"melanin": 0.2}}]}}
    set_path(job, "material.coat", 0.5)
    set_path(job, "render.max_bounces", 4)
    set_path(job, "scene.grooms.1.material.melanin", 0.9)
    assert job["scene"]["grooms"][0]["material"]["coat"] == 0.5 == job["scene"]["grooms"][1]["material"]["coat"]
    assert job["render"] == {"max_bounces": 4} and job["scene"]["grooms"][1]["material"]["melanin"] == 0.9
    with pytest.raises(WedgeError, match="no index 5"):
        set_path(job, "scene.grooms.5.material.coat", 0.1)
    combos = combinations(job, [parse_set("material.model=chiang,far_field"), parse_set("render.spp=1,2,3")])
    assert len(combos) == 6 and combos[-1][0] == {"material.model": "far_field", "render.spp": 3}
    with pytest.raises(JobError) as ei:
        combinations(job, [parse_set("material.coat=0.5,2")])
    assert "coat=2" in str(ei.value) and "scene.grooms.0.material.coat" in str(ei.value)


@pytest.mark.gpu
def test_wedge_cli_small(tmp_path, capsys):
    from hairlook.cli import main

    job = write_job_file(tmp_path, "job.json", **{"render": {"width": 32, "height": 32, "spp": 2},
                                                  "scene__grooms": [{"source": "builtin:straight?strands=100&"
                                                                               "segments=4"}]})
    out = tmp_path / "w"
    assert main(["wedge", str(job), "--set", "material.model=chiang,far_field", "--set",
                 "render.max_bounces=0,2", "--out", str(out), "--quiet"]) == 0
    w = json.loads((out / "wedge.json").read_text())
    assert w["grid"] == {"rows": 2, "cols": 2} and len(w["renders"]) == 4
    assert [r["settings"] for r in w["renders"]][1] == {"material.model": "chiang", "render.max_bounces": 2}
    for r in w["renders"]:
        assert Path(r["exr"]).is_file() and r["seconds"] > 0 and r["metrics"]["timings_ms"]["path_tracing"] > 0
        assert json.loads(Path(r["dir"], "job.json").read_text())["scene"]["grooms"][0]["material"]["model"] == \
            r["settings"]["material.model"]
    assert (out / "contact_sheet.png").stat().st_size > 1000
    # an invalid value is refused before anything renders, naming the combination and the field
    capsys.readouterr()
    bad = tmp_path / "bad"
    assert main(["wedge", str(job), "--set", "material.coat=0,3", "--out", str(bad), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "scene.grooms.0.material.coat" in err and "coat=3" in err and not bad.exists()
