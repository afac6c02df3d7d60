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
    from hairlook.batches.wedge import WedgeError, combinations, parse_set, set_path, split_values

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
    # (the CLI creates --out when it parses the arguments; nothing is rendered into it)
    assert "scene.grooms.0.material.coat" in err and "coat=3" in err and not (bad.exists() and any(bad.iterdir()))


# ------------------------------------------------------------------------------------------------ hostile wedges
def test_wedge_counts_combinations_before_building_them(tmp_path, monkeypatch):
    """2000 x 2000 values would be 4 M job dicts (GBs): refused from the count, in no time, naming it."""
    import time

    from hairlook.batches.wedge import WedgeError, count_combinations, iter_combinations, parse_set

    axes = [parse_set("render.spp=" + ",".join(str(i) for i in range(1, 2001))),
            parse_set("render.seed=" + ",".join(str(i) for i in range(2000)))]
    t0 = time.perf_counter()
    with pytest.raises(WedgeError) as ei:
        next(iter_combinations({}, axes))
    assert time.perf_counter() - t0 < 1.0
    msg = str(ei.value)
    assert "4000000 combinations" in msg and "2000 (render.spp) x 2000 (render.seed)" in msg and "10000" in msg
    assert count_combinations(axes[:1]) == 2000
    monkeypatch.setenv("HAIRLOOK_MAX_WEDGE_COMBINATIONS", "100")
    with pytest.raises(WedgeError, match="2000 combinations .* at most 100 allowed"):
        count_combinations(axes[:1])
    job = write_job_file(tmp_path)
    out = tmp_path / "w"
    with pytest.raises(WedgeError, match="at most 100 allowed"):
        run_wedge(job, ["render.spp=" + ",".join(str(i) for i in range(1, 2001))], out, quiet=True, hairpt="x")
    assert not out.exists()


def test_wedge_combinations_are_built_one_at_a_time():
    import types

    from hairlook.batches.wedge import iter_combinations, parse_set, validate_combinations

    axes = [parse_set("render.spp=1,2,3"), parse_set("material.coat=0,0.5")]
    job = {"scene": {"grooms": [{}]}}
    it = iter_combinations(job, axes)
    assert isinstance(it, types.GeneratorType)
    first = next(it)
    assert first[0] == {"render.spp": 1, "material.coat": 0}
    assert job == {"scene": {"grooms": [{}]}}              # the base job is never changed
    assert validate_combinations(job, axes) == 6


@pytest.mark.parametrize("text, expect", [
    ("[" * 100_000, "nested"),
    ("9" * 5000, "integer of 5000 digits"),
    ("NaN", "NaN is not JSON"),
    ('{"a": 1, "a": 2}', 'duplicate key "a"'),
])
def test_wedge_values_are_parsed_strictly(text, expect):
    from hairlook.batches.wedge import WedgeError, parse_set, parse_value

    with pytest.raises(WedgeError) as ei:
        parse_value(text)
    assert expect in str(ei.value) and len(str(ei.value)) < 300
    with pytest.raises(WedgeError):
        parse_set(f"render.spp={text}")
    assert parse_value("chiang") == "chiang" and parse_value("'a,b'") == "a,b" and parse_value("[1, 2]") == [1, 2]


def test_contact_sheet_cells_shrink_to_a_bounded_total():
    import numpy as np

    from hairlook.batches.sheets import SHEET_PIXELS, thumbnail

    img = np.full((1024, 2048, 3), 200, np.uint8)
    assert thumbnail(img, SHEET_PIXELS) is img              # small wedges keep full-size cells
    for n in (100, 10_000):
        t = thumbnail(img, SHEET_PIXELS // n)
        assert t.shape[0] * t.shape[1] * n <= SHEET_PIXELS and t.dtype == np.uint8 and (t == 200).all()


def test_wedge_errors_keep_the_capped_count():
    from hairlook.batches.wedge import combinations, parse_set
    from hairlook.schema.job import MAX_ERRORS

    bad = json.dumps({f"k{i}": i for i in range(60)})
    with pytest.raises(JobError) as ei:
        combinations({}, [parse_set(f"render={bad}")])
    err = ei.value
    assert err.count == 60 and len(err.errors) == MAX_ERRORS + 1
    assert err.errors[0].startswith("[wedge render=") and err.errors[-1] == "... and 10 more error(s)"
