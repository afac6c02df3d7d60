"""What a worker renders with, made once per worker from its settings: the warm renderer of its device
(hairlook.renderer.RendererSession), the prepare cache, the pipeline-cache folder and the limits of a job's inputs.

The embedded pool makes one per worker thread and the Celery worker one per worker process; both pass it to
every attempt, so no attempt reads configuration of its own (``settings()`` is read by the worker's entry point
only) and every job of a worker reuses the same process, pipelines and cached geometry. ``Settings.warm_renderer`` false: a ``hairpt render`` process per job, as before.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hairlook.config import Settings
from hairlook.prepare.cache import PrepareCache
from hairlook.renderer import RendererNotFound, RendererSession, RenderFailed
from hairlook.schema.limits import Budget

log = logging.getLogger("hairlook.worker")


@dataclass
class WorkerRenderer:
    session: RendererSession | None = None
    prepare_cache: PrepareCache | None = None
    pipeline_cache: Path | None = None
    previews: bool = True              # publish progressive previews while rendering (Settings.progress_previews)
    limits: Budget = field(default_factory=Budget)   # each job's input limits (Budget.from_settings)
    time_limit_s: float | None = None  # an attempt's limit when its job names none (Settings.default_time_limit_s)

    @classmethod
    def for_device(cls, settings: Settings, device: str | None) -> WorkerRenderer:
        pipeline_cache = settings.pipeline_cache_folder()
        session = None
        if settings.warm_renderer:
            session = RendererSession(device=device, pipeline_cache=pipeline_cache,
                                      scene_cache_bytes=settings.scene_cache_bytes)
        return cls(session=session, prepare_cache=PrepareCache.from_settings(settings),
                   pipeline_cache=pipeline_cache, previews=settings.progress_previews,
                   limits=Budget.from_settings(settings), time_limit_s=settings.default_time_limit_s)

    def budget(self) -> Budget:
        """One job's budget: the worker's limits, nothing charged yet."""
        return self.limits.fresh()

    def start(self) -> dict[str, Any] | None:
        """Start and warm up the renderer before the worker takes its first job (no job pays the compile).
        A renderer that cannot start is logged: the first job's attempt then fails with the reason."""
        if self.session is None:
            return None
        try:
            self.session.start()
        except RenderFailed as e:
            if e.kind == "usage":   # a renderer without `hairpt serve`: a process per job, as before
                log.warning("the renderer has no warm mode (%s); one hairpt process per job", e)
                self.session = None
            else:
                log.error("the warm renderer did not start: %s", e)
            return None
        except RendererNotFound as e:
            log.error("the warm renderer did not start: %s", e)
            return None
        warm = self.session.warmed_up or {}
        log.info("warm renderer on %s: pid %s, warm-up %.0f ms", (self.session.ready or {}).get("device"),
                 self.session.pid, float(warm.get("ms", 0.0)))
        return warm

    def close(self) -> None:
        if self.session is not None:
            self.session.close()


__all__ = ["WorkerRenderer"]
