"""Outputs appear atomically, only when complete, and belong to the run that made them (render_job): one run at a
time per output folder, the previous run's outputs removed first, a killed run leaves nothing under final names."""

from __future__ import annotations

import json
import os
import subprocess
import threading

import pytest

from hairlook.renderer import RenderFailed, render_job
from hairlook.renderer.render import OutputInUse
from support import STANDIN, VENV_PYTHON, hairpt_env, read_exr, standin_env, write_job_file

TINY = {"width": 24, "height": 16, "spp": 2}


def _hairlook_render(job, out):
    """`hairlook render` on the stand-in renderer (20 ms a sample): the lock and the outputs are the point."""
    return subprocess.Popen([str(VENV_PYTHON), "-m", "hairlook", "render", str(job), "--out", str(out), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=hairpt_env(**standin_env(HAIRPT_STANDIN_SAMPLE_S="0.02")))


def test_two_renders_into_one_folder_never_swap(tmp_path):
    """Two different jobs started together into one --out, many times: one renders, the other is refused with
    the reason, and the folder holds exactly the winner's job (renderer: the stand-in)."""
    a = write_job_file(tmp_path / "a", render={**TINY, "width": 24})
    b = write_job_file(tmp_path / "b", render={**TINY, "width": 40, "spp": 24})
    out = tmp_path / "shared"
    overlaps = 0
    for trial in range(4):
        pa, pb = _hairlook_render(a, out), _hairlook_render(b, out)
        ra, rb = pa.wait(120), pb.wait(120)
        results = {"a": (ra, pa.stderr.read()), "b": (rb, pb.stderr.read())}
        ok = [k for k, (rc, _) in results.items() if rc == 0]
        for k, (rc, err) in results.items():
            assert rc in (0, 2), (trial, k, rc, err)
            if rc == 2:
                assert "is in use by another render" in err, err
        assert ok, f"trial {trial}: neither rendered: {results}"
        if len(ok) == 1:                       # they overlapped: the folder is the winner's, whole
            overlaps += 1
            width = {"a": 24, "b": 40}[ok[0]]
            ch, attrs = read_exr(out / "render.exr")
            assert ch["R"].shape[1] == width, trial
            assert json.loads((out / "metrics.json").read_text())["render"]["width"] == width
            assert json.loads((out / "prepared" / "scene.json").read_text())["render"]["width"] == width
        assert not list(out.glob(".partial-*"))
    assert overlaps >= 1, "the runs never overlapped: the test did not exercise the lock"


def test_in_process_lock(tmp_path):
    job = write_job_file(tmp_path, render={"width": 64, "height": 64, "spp": 64, "spp_per_batch": 1})
    started, errors = threading.Event(), []

    def first():
        try:
            render_job(job, tmp_path / "o", on_progress=lambda p: started.set(), previews=False)
        except Exception as e:  # noqa: BLE001
            errors.append(e)

    t = threading.Thread(target=first)
    t.start()
    assert started.wait(60)
    with pytest.raises(OutputInUse, match="in use by another render"):
        render_job(job, tmp_path / "o")
    t.join(120)
    assert not errors and (tmp_path / "o" / "metrics.json").is_file()


def test_previous_outputs_do_not_survive(tmp_path):
    out = tmp_path / "o"
    r1 = render_job(write_job_file(tmp_path / "1", render={**TINY, "denoise": True}), out)
    assert r1.denoised_preview.is_file()
    r2 = render_job(write_job_file(tmp_path / "2", render=TINY), out)
    assert r2.denoised_preview is None and not (out / "render_denoised.png").exists(), "stale denoised preview"
    assert sorted(p.name for p in out.iterdir()) == [".hairlook.lock", "metrics.json", "prepared", "render.exr",
                                                     "render.png"]


@pytest.mark.parametrize("mode,kind", [("killed", "signal"), ("done_without_metrics", "protocol")])
def test_a_failed_run_leaves_nothing_under_final_names(tmp_path, monkeypatch, demo_job_path, mode, kind):
    """The stand-in renderer writes a truncated render.exr under its final name, then is killed or reports done
    without a metrics.json."""
    out = tmp_path / "o"
    out.mkdir()
    (out / "render.exr").write_text("the previous run's")
    monkeypatch.setenv("HAIRPT_STANDIN_MODE", mode)
    with pytest.raises(RenderFailed) as e:
        render_job(demo_job_path, out, exe=str(STANDIN))
    assert e.value.kind == kind
    assert sorted(os.listdir(out)) == [".hairlook.lock"], "no partial, stale or half-written output"
