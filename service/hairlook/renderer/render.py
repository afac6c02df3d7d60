"""``render_job``: one job to its outputs. Prepare (validate, assets, LOD, order) in process, render the prepared
scene with hairpt, denoise when the job asks, write the previews. The CLI, wedges, trades, benchmarks and the
service's workers all render through it, so a job renders the same way wherever it comes from.

Outputs in ``out``: render.exr (beauty + AOVs, plus denoised.R/G/B when denoised), metrics.json, render.png
(sRGB preview of the beauty), render_denoised.png (when denoised), prepared/ (scene.json + arrays).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hairlook.images.denoise import DenoiseError, denoise_exr, read_denoised
from hairlook.images.io import read_beauty, tonemap_preview, write_png
from hairlook.prepare.pipeline import prepare_job
from hairlook.renderer.errors import RenderFailed
from hairlook.renderer.process import Progress, run_hairpt
from hairlook.schema.job import Job, load_job, validate_job


@dataclass
class RenderResult:
    out: Path
    exr: Path
    metrics_path: Path
    metrics: dict[str, Any]
    scene: Path                                  # the prepared scene.json
    preview: Path | None                         # render.png
    denoised_preview: Path | None = None         # render_denoised.png
    denoise: dict[str, Any] | None = None        # {"ms", "guides"} when denoised
    seconds: dict[str, float] = field(default_factory=dict)   # prepare, render, denoise, previews, total (wall)
    stderr: str = ""                             # the renderer's diagnostics (warnings) of a successful run

    def beauty(self) -> Any:
        """float32[H, W, 3]: the denoised beauty when the job was denoised, else the beauty."""
        return read_denoised(self.exr) if self.denoise is not None else read_beauty(self.exr)


def _as_job(job: Job | dict | str | Path, job_path: str | Path | None) -> tuple[Job, Path]:
    """(validated job, the path relative file sources resolve against)."""
    if isinstance(job, Job):
        return job, Path(job_path or "job.json")
    if isinstance(job, dict):
        return validate_job(job, str(job_path) if job_path else None), Path(job_path or "job.json")
    return load_job(job), Path(job)


def render_job(job: Job | dict | str | Path, out: str | Path, *, job_path: str | Path | None = None,
               prepared: str | Path | None = None, device: int | str | None = None, exposure: float = 0.0,
               previews: bool = True, on_progress: Callable[[Progress], None] | None = None,
               timeout_s: float | None = None, cancel: threading.Event | None = None,
               exe: str | None = None) -> RenderResult:
    """Render ``job`` (a Job, a job dict or a job file) into ``out``.

    ``job_path``: where a Job or dict came from (relative ``file:`` sources resolve against its folder).
    ``prepared``: a scene.json already prepared from this very job (a benchmark repeating one job); skips
    preparing. Raises JobError / AssetError for bad input, RendererNotFound, RenderFailed (typed, see
    hairlook.renderer.errors), DenoiseError when the job asked for denoising and it failed."""
    t_start = time.perf_counter()
    job, base_path = _as_job(job, job_path)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}
    t = time.perf_counter()
    scene = Path(prepared) if prepared is not None else prepare_job(job, base_path, out / "prepared")
    seconds["prepare"] = time.perf_counter() - t

    run = run_hairpt(["render", str(scene), "--out", str(out)], exe=exe, device=device, on_progress=on_progress,
                     timeout_s=timeout_s, cancel=cancel)
    seconds["render"] = run.seconds
    if run.done is None:
        raise RenderFailed("protocol", "the renderer exited 0 without a done event", exit_code=0,
                           seconds=run.seconds, stderr=run.stderr)
    exr = Path(run.done.get("exr") or out / "render.exr")
    metrics_path = Path(run.done.get("metrics") or out / "metrics.json")
    result = RenderResult(out=out, exr=exr, metrics_path=metrics_path, metrics={}, scene=scene, preview=None,
                          seconds=seconds, stderr=run.stderr)

    if job.render.denoise:
        t = time.perf_counter()
        info = denoise_exr(exr, metrics_path)
        result.denoise = {"ms": info["ms"], "guides": info["guides"]}
        seconds["denoise"] = time.perf_counter() - t
    if previews:
        t = time.perf_counter()
        try:
            result.preview = out / "render.png"
            write_png(result.preview, tonemap_preview(read_beauty(exr), exposure))
            if result.denoise is not None:
                result.denoised_preview = out / "render_denoised.png"
                write_png(result.denoised_preview, tonemap_preview(read_denoised(exr), exposure))
        except OSError as e:
            raise RenderFailed("internal", f"the render finished but its preview failed: {e}") from e
        seconds["previews"] = time.perf_counter() - t
    result.metrics = json.loads(metrics_path.read_text(encoding="utf-8"))
    seconds["total"] = time.perf_counter() - t_start
    return result


__all__ = ["DenoiseError", "RenderResult", "render_job"]
