"""``render_job``: one job to its outputs. Prepare (validate, assets, LOD, order) in process, render the prepared
scene with hairpt, denoise when the job asks, write the previews. The CLI, wedges, trades, benchmarks and the
service's workers all render through it, so a job renders the same way wherever it comes from.

Outputs in ``out``: render.exr (beauty + AOVs, plus denoised.R/G/B when denoised), metrics.json, render.png
(sRGB preview of the beauty), render_denoised.png (when denoised), prepared/ (scene.json + arrays).

Outputs appear only when complete: a run holds an exclusive lock on ``out`` (a second run into the same folder is
refused, so two jobs never swap scenes), removes the previous run's outputs first, works in ``out/.partial-*``
and moves each finished file into place with a rename, metrics.json last. What a run did not produce is not there.

Progressive previews (``on_preview``): the renderer writes the frame so far to ``.partial-*/.preview.rgba`` after
its batches and ``on_preview`` gets each (hairlook.renderer.process.Preview: read it in the callback). The file is
removed before the outputs are published: a preview is never one of them.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hairlook.assets.access import AccessPolicy
from hairlook.images.denoise import DenoiseError, denoise_exr, read_denoised
from hairlook.images.io import read_beauty, tonemap_preview, write_png
from hairlook.prepare.cache import PrepareCache
from hairlook.prepare.pipeline import prepare_job
from hairlook.renderer.errors import RenderFailed
from hairlook.renderer.process import Preview, Progress, run_hairpt
from hairlook.renderer.session import RendererSession
from hairlook.schema.job import Job, load_job, validate_job
from hairlook.schema.limits import Budget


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


def _as_job(job: Job | dict | str | Path, job_path: str | Path | None,
            budget: Budget | None) -> tuple[Job, Path]:
    """(validated job, the path relative file sources resolve against)."""
    if isinstance(job, Job):
        return job, Path(job_path or "job.json")
    if isinstance(job, dict):
        return validate_job(job, str(job_path) if job_path else None), Path(job_path or "job.json")
    return load_job(job, max_bytes=budget.max_job_bytes if budget is not None else None), Path(job)


OUTPUT_NAMES = ("render.exr", "render.exr.f32", "render.exr.json", "metrics.json", "render.png",
                "render_denoised.png", "prepared")
LOCK_NAME = ".hairlook.lock"
PARTIAL_PREFIX = ".partial-"
PREVIEW_NAME = ".preview.rgba"        # the renderer's progressive preview, in the run's stage, never published


class OutputInUse(OSError):
    """Another run holds the output folder."""


@contextmanager
def _exclusive(out: Path) -> Iterator[None]:
    fd = os.open(out / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno in (errno.EAGAIN, errno.EACCES):
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
                raise OutputInUse(errno.EBUSY, f"{out} is in use by another render (pid {holder}); use another "
                                               "--out folder") from None
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)   # releases the lock


def _clear(out: Path) -> None:
    """Remove a previous run's outputs and any run's leftovers (under the lock, so no run is using them)."""
    for name in OUTPUT_NAMES:
        p = out / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()
    for p in out.glob(PARTIAL_PREFIX + "*"):
        shutil.rmtree(p, ignore_errors=True)


def _publish(stage: Path, out: Path) -> None:
    """Move everything the run produced into out, metrics.json last (its presence says the run completed)."""
    names = sorted((p.name for p in stage.iterdir()), key=lambda n: n == "metrics.json")
    for name in names:
        os.replace(stage / name, out / name)


def render_job(job: Job | dict | str | Path, out: str | Path, *, job_path: str | Path | None = None,
               prepared: str | Path | None = None, device: int | str | None = None, exposure: float = 0.0,
               previews: bool = True, on_progress: Callable[[Progress], None] | None = None,
               timeout_s: float | None = None, cancel: threading.Event | None = None,
               exe: str | None = None, policy: AccessPolicy | None = None, budget: Budget | None = None,
               pipeline_cache: str | Path | None = None, prepare_cache: PrepareCache | None = None,
               session: RendererSession | None = None,
               on_preview: Callable[[Preview], None] | None = None) -> RenderResult:
    """Render ``job`` (a Job, a job dict or a job file) into ``out``.

    ``job_path``: where a Job or dict came from (relative ``file:`` sources resolve against its folder).
    ``prepared``: a scene.json already prepared from this very job (a benchmark repeating one job); skips
    preparing. ``policy``: the files the job may read (hairlook.assets.access; the service confines them to its
    asset roots; None: any). ``budget``: the limits of the job's inputs (hairlook.schema.limits; one per job, made
    by the entry point from its Settings; None: the defaults of ``Budget()``). ``pipeline_cache``: a folder
    (created if missing) where hairpt keeps a Vulkan pipeline cache per device (``--pipeline-cache``; the
    service's workers pass Settings.pipeline_cache_folder()). ``prepare_cache``: a
    hairlook.prepare.cache.PrepareCache (PrepareCache.from_settings(settings)) the geometry arrays are
    taken from and stored in; metrics.json then reports ``cache.prepare`` {hit, key, bytes, ms}.
    ``session``: a warm renderer (hairlook.renderer.session) to render with instead of a ``hairpt render``
    process; ``device``, ``exe`` and ``pipeline_cache`` are then the session's own. ``on_preview``: called with
    the frame so far after path-tracing batches (at most every 250 ms, never after the last: the result follows),
    in the thread that follows the renderer; an exception in it stops the render. Raises
    JobError / AssetError for bad input, RendererNotFound, RenderFailed (typed, see hairlook.renderer.errors),
    DenoiseError when the job asked for denoising and it failed."""
    t_start = time.perf_counter()
    job, base_path = _as_job(job, job_path, budget)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with _exclusive(out):
        _clear(out)
        stage = Path(tempfile.mkdtemp(prefix=PARTIAL_PREFIX, dir=out))
        try:
            result = _render_into(job, base_path, stage, prepared, device=device, exposure=exposure,
                                  previews=previews, on_progress=on_progress, timeout_s=timeout_s, cancel=cancel,
                                  exe=exe, policy=policy, budget=budget, pipeline_cache=pipeline_cache,
                                  prepare_cache=prepare_cache, session=session, on_preview=on_preview)
            _publish(stage, out)
        finally:
            shutil.rmtree(stage, ignore_errors=True)
    for attr in ("exr", "metrics_path", "scene", "preview", "denoised_preview"):   # the paths they now have
        p = getattr(result, attr)
        if p is not None and stage in p.parents:
            setattr(result, attr, out / p.relative_to(stage))
    result.out = out
    result.seconds["total"] = time.perf_counter() - t_start
    return result


def _render_into(job: Job, base_path: Path, stage: Path, prepared: str | Path | None, *, device, exposure,
                 previews, on_progress, timeout_s, cancel, exe, policy, pipeline_cache, budget=None,
                 prepare_cache=None, session=None, on_preview=None) -> RenderResult:
    seconds: dict[str, float] = {}
    t = time.perf_counter()
    prepare_report: dict[str, Any] = {}
    scene = Path(prepared) if prepared is not None else prepare_job(job, base_path, stage / "prepared",
                                                                    policy=policy, budget=budget,
                                                                    cache=prepare_cache,
                                                                    cache_report=prepare_report)
    seconds["prepare"] = time.perf_counter() - t

    preview = stage / PREVIEW_NAME if on_preview is not None else None
    try:
        if session is not None:
            run = session.render(scene, stage, on_progress=on_progress, timeout_s=timeout_s, cancel=cancel,
                                 preview=preview, on_preview=on_preview)
        else:
            args = ["render", str(scene), "--out", str(stage)]
            if pipeline_cache is not None:   # a folder: hairpt keeps one cache file per device in it
                Path(pipeline_cache).mkdir(parents=True, exist_ok=True)
                args += ["--pipeline-cache", str(pipeline_cache)]
            if preview is not None:
                args += ["--preview", str(preview)]
            run = run_hairpt(args, exe=exe, device=device, on_progress=on_progress, timeout_s=timeout_s,
                             cancel=cancel, on_preview=on_preview)
    finally:
        if preview is not None:   # the frame so far is not an output (nor is a write cut short)
            for p in (preview, preview.with_name(preview.name + ".tmp")):
                p.unlink(missing_ok=True)
    seconds["render"] = run.seconds
    if run.done is None:
        raise RenderFailed("protocol", "the renderer exited 0 without a done event", exit_code=0,
                           seconds=run.seconds, stderr=run.stderr)
    exr = stage / "render.exr"
    metrics_path = stage / "metrics.json"
    if not metrics_path.is_file() or not (exr.is_file() or (stage / "render.exr.f32").is_file()):
        missing = "metrics.json" if exr.is_file() or (stage / "render.exr.f32").is_file() else "render.exr"
        raise RenderFailed("protocol", f"the renderer reported done but wrote no {missing}", exit_code=0,
                           seconds=run.seconds, stderr=run.stderr)
    result = RenderResult(out=stage, exr=exr, metrics_path=metrics_path, metrics={}, scene=scene, preview=None,
                          seconds=seconds, stderr=run.stderr)
    if job.render.denoise:
        t = time.perf_counter()
        info = denoise_exr(exr, metrics_path)
        result.denoise = {"ms": info["ms"], "guides": info["guides"]}
        seconds["denoise"] = time.perf_counter() - t
    if previews:
        t = time.perf_counter()
        try:
            result.preview = stage / "render.png"
            write_png(result.preview, tonemap_preview(read_beauty(exr), exposure))
            if result.denoise is not None:
                result.denoised_preview = stage / "render_denoised.png"
                write_png(result.denoised_preview, tonemap_preview(read_denoised(exr), exposure))
        except OSError as e:
            raise RenderFailed("internal", f"the render finished but its preview failed: {e}") from e
        seconds["previews"] = time.perf_counter() - t
    if prepare_report:
        _merge_metrics(metrics_path, {"prepare": prepare_report})
    result.metrics = json.loads(metrics_path.read_text(encoding="utf-8"))
    return result


def _merge_metrics(path: Path, cache: dict[str, Any]) -> None:
    """Add ``cache`` entries to metrics.json's ``cache`` object (keeping those hairpt wrote); atomic rewrite."""
    metrics = json.loads(path.read_text(encoding="utf-8"))
    merged = metrics.get("cache") if isinstance(metrics.get("cache"), dict) else {}
    metrics["cache"] = {**merged, **cache}
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(metrics, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


__all__ = ["DenoiseError", "OutputInUse", "RenderResult", "render_job"]
