"""Configuration: every setting the Python side reads from the environment, in one pydantic-settings class.

Each field is read from ``HAIRLOOK_<FIELD>`` (``HAIRLOOK_HAIRPT``, ``HAIRLOOK_ORDER_LIB`` ...). ``settings()``
builds a fresh instance on every call, so a changed environment (tests, a worker's child process) is seen.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

# The budget of one job's inputs (hairlook.schema.limits.Budget reads these): every loader checks it before it
# allocates or reads, for every source (builtin grooms, .hair, OBJ, USD, environment maps, job files).
DEFAULT_MAX_POINTS = 10_000_000
MAX_POINTS_CAP = 500_000_000


def default_data_dir() -> Path:
    """$XDG_DATA_HOME/hairlook, or ~/.local/share/hairlook when XDG_DATA_HOME is unset or not absolute."""
    xdg = os.environ.get("XDG_DATA_HOME", "")
    base = Path(xdg) if xdg and os.path.isabs(xdg) else Path.home() / ".local" / "share"
    return base / "hairlook"


def source_checkout() -> Path | None:
    """The repository root when the package runs from a source checkout (an editable install), else None: an
    installed wheel or a container image has no build/ folder next to the package to look into."""
    root = Path(__file__).resolve().parents[2]
    if (root / "pyproject.toml").is_file() and (root / "renderer_cpp").is_dir():
        return root
    return None


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="HAIRLOOK_", extra="ignore")

    hairpt: str | None = Field(
        None, description="the renderer binary; when set, that file or none (no search). Default: "
                          "<checkout>/build/hairpt, then hairpt on PATH")
    order_lib: str | None = Field(
        None, description="libhairlook_order.so (native SAH segment order); when set, that file or none. "
                          "Default: next to hairpt, then <checkout>/build")
    order_threads: int | None = Field(None, ge=1, le=1024,
                                      description="threads of the native segment order (default: 2 where there are 2 cores or more)")
    peer_venv: str | None = Field(
        None, description="virtual environment with Blender's bpy for `hairlook bench peer` "
                          "(default <checkout>/.venv-peer, else ~/.cache/hairlook/venv-peer)")

    # ---- input budget (hairlook.schema.limits.Budget)
    max_points: int = Field(
        DEFAULT_MAX_POINTS, ge=1, le=MAX_POINTS_CAP,
        description="points (grooms: strand vertices; meshes: vertices) of one asset when its source names no "
                    "?max_points=N; builtin grooms use it as their limit")
    max_points_cap: int = Field(
        MAX_POINTS_CAP, ge=1, le=MAX_POINTS_CAP,
        description="the largest ?max_points=N a source may ask for (a service lowers it to max_points)")
    max_job_points: int | None = Field(
        None, ge=1, description="points of all assets of one job together (None: no total, only per asset)")
    max_asset_bytes: int = Field(
        1 << 30, ge=1, description="bytes of one asset file (a USD asset: all its layers together; an "
                                   "environment map: the texels hairpt holds); checked before reading")
    max_job_bytes: int = Field(16 << 20, ge=1, description="bytes of one job file, checked before parsing")
    max_wedge_combinations: int = Field(10_000, ge=1,
                                        description="combinations one wedge may render, counted before building")
    asset_roots: Annotated[list[str] | None, NoDecode] = Field(
        None, description="folders asset files (file: sources, environment maps, USD sublayers and references) "
                          "must lie in, after resolving '..' and symbolic links; None = anywhere (a local CLI). "
                          "The environment variable is a JSON list or a os.pathsep-separated list")

    # ---- the render service (hairlook serve: the REST API and its embedded workers)
    data_dir: Path = Field(default_factory=default_data_dir,
                           description="the service's files: outputs/, tmp/, assets/ and the default SQLite "
                                       "database (default $XDG_DATA_HOME/hairlook, else ~/.local/share/hairlook)")
    database_url: str | None = Field(None, description="the job store (SQLAlchemy URL; default "
                                                       "sqlite:///<data_dir>/jobs.db)")
    api_token: Annotated[tuple[SecretStr, ...], NoDecode] = Field(
        (), description="comma-separated bearer tokens; when set, every write (POST) needs "
                        "'Authorization: Bearer <token>'. Never logged")
    workers: int | None = Field(None, ge=0, le=256,
                                description="embedded render workers of `hairlook serve` (default: one per usable "
                                            "device; 0: API only)")
    pipeline_cache_dir: str | None = Field(
        None, description="folder of the Vulkan pipeline caches the render workers pass to hairpt "
                          "(--pipeline-cache: one file per device, named after its UUID). Default "
                          "<data_dir>/pipeline-cache; 'off' or empty: no cache")
    prepare_cache_dir: str | None = Field(
        None, description="folder of the prepare cache (hairlook.prepare.cache: the geometry arrays of a prepared "
                          "job, reused by jobs that differ only in materials, lights, render settings). Default "
                          "<data_dir>/prepare-cache; 'off' or empty: no cache")
    prepare_cache_bytes: int = Field(
        2 << 30, ge=0, description="bytes of prepare cache entries kept (least recently used evicted first); "
                                   "0: no cache")
    warm_renderer: bool = Field(
        True, description="render workers keep one long-lived renderer per device (hairpt serve: pipelines and "
                          "recent scene geometry stay on the device between jobs); false: a hairpt process per job")
    progress_previews: bool = Field(
        True, description="render workers publish the beauty so far after the renderer's batches (at most every "
                          "250 ms) while a job runs: GET /v1/jobs/{id}/progress.png and the job's `preview` "
                          "events; false: none")
    scene_cache_bytes: int | None = Field(
        None, ge=0, description="bytes of scene geometry (device buffers, BLAS, TLAS) a warm renderer keeps "
                                "between jobs, least recently used evicted first. Default: a quarter of the "
                                "device's memory (of system memory on lavapipe); 0: none")
    lease_s: float = Field(60.0, gt=0, le=86400,
                           description="a worker's lease on a running job; renewed every lease_s / 3, a job "
                                       "whose lease expires goes back to the queue")
    max_upload_bytes: int = Field(1 << 30, ge=1, description="bytes of one uploaded asset")
    max_time_limit_s: float = Field(
        86400.0, gt=0, le=30 * 86400,
        description="the longest time_limit_s a submission may ask for")
    default_time_limit_s: float = Field(
        3600.0, gt=0, le=30 * 86400,
        description="the time limit of an attempt whose job names none (every worker applies it; a timeout is "
                    "final)")
    max_samples: int = Field(
        1 << 34, ge=1, description="the most pixel samples (width x height x render.spp, the cap) a submitted job "
                                   "may ask for; more is refused at submission (422)")
    max_render_bytes: int = Field(
        16 << 30, ge=1 << 20, description="the most memory a submitted job's render may be estimated to need "
                                          "(hairlook.quality.bounds: its image and AOV channels); more is refused at "
                                          "submission (422)")

    # ---- retention of the service's data (hairlook.worker.retention: the janitor of `hairlook serve`)
    retention_days: float = Field(
        30.0, ge=0, le=36500,
        description="finished (succeeded, failed, canceled) jobs whose finished_at is older than this many days "
                    "are removed with their outputs, then the batches left without jobs (with their contact "
                    "sheets) and the uploaded assets older than this that no remaining job or batch names; "
                    "0: kept forever")
    max_data_bytes: int | None = Field(
        None, ge=1,
        description="when outputs/, batches/ and assets/ of data_dir hold more bytes than this, the oldest "
                    "finished jobs (with their outputs and the batches they leave empty), then the oldest "
                    "unreferenced assets, are removed until they hold at most this; None: no limit")
    min_free_bytes: int = Field(
        2 << 30, ge=0,
        description="new work (job and batch submissions, asset uploads) is refused (507) while the file system "
                    "of data_dir has fewer free bytes than this; 0: never refused")
    retention_interval_s: float = Field(
        600.0, gt=0, le=86400,
        description="seconds between two runs of the retention policy (retention_days, max_data_bytes)")

    max_connections: int = Field(
        1024, ge=8, le=1_000_000,
        description="connections and requests in flight that `hairlook serve` takes at once; beyond, it answers 503 "
                    "(uvicorn's limit_concurrency)")
    keep_alive_s: float = Field(5.0, gt=0, le=3600, description="how long an idle keep-alive connection stays open")
    max_queued_jobs_per_client: int = Field(
        10_000, ge=1, le=10_000_000,
        description="queued jobs one client (its bearer token; all clients alike without tokens) may have; a "
                    "submission or batch that would go over is answered 429")
    max_event_streams: int = Field(
        1000, ge=1, le=100_000, description="job event streams (GET /v1/jobs/{id}/events) open at once; one more is "
                                            "answered 429")
    max_event_streams_per_client: int = Field(
        32, ge=1, le=100_000, description="event streams one client (its bearer token, else its address) may hold "
                                          "open; one more is answered 429")

    # ---- the distributed queue (HAIRLOOK_QUEUE=celery: `hairlook worker` processes on other machines or GPUs)
    queue: Literal["embedded", "celery"] = Field(
        "embedded", description="embedded: `hairlook serve` renders with its own worker threads; celery: it "
                                "sends each queued job to a Celery queue (Redis broker) that `hairlook worker` "
                                "processes consume")
    broker_url: str = Field("redis://127.0.0.1:6379/0", description="the Celery broker (Redis)")
    worker_token: Annotated[tuple[SecretStr, ...], NoDecode] = Field(
        (), description="comma-separated bearer tokens of distributed workers (the /v1/internal routes, which "
                        "accept only these; an API token never does); a worker sends the first. Required on the "
                        "celery queue when api_token is set. Never logged")
    redispatch_s: float = Field(
        600.0, gt=0, le=30 * 86400,
        description="a queued job whose message was sent longer ago than this is sent again (a broker that "
                    "lost its messages); a duplicate is harmless, the store lets one worker claim the job")

    # ---- the client (hairlook submit, jobs, job show / cancel)
    server: str = Field("http://127.0.0.1:8000",
                        description="the service the client commands talk to (default: `hairlook serve`'s "
                                    "default address)")

    @field_validator("api_token", "worker_token", mode="before")
    @classmethod
    def _split_tokens(cls, v: Any) -> Any:
        if v is None:
            return ()
        if isinstance(v, str | SecretStr):
            text = v.get_secret_value() if isinstance(v, SecretStr) else v
            tokens = tuple(t.strip() for t in text.split(",") if t.strip())
            if text.strip() and not tokens:   # ' , ' would start a service open to everyone, without a word
                raise ValueError("the token list holds separators but no token; give tokens (comma-separated) "
                                 "or leave it unset")
            return tokens
        return v

    def store_url(self) -> str:
        """The job store's URL: database_url, else SQLite in data_dir."""
        return self.database_url or f"sqlite:///{Path(self.data_dir).resolve() / 'jobs.db'}"

    def pipeline_cache_folder(self) -> Path | None:
        """The workers' pipeline-cache folder (None: off)."""
        v = self.pipeline_cache_dir
        if v is not None and v.strip().lower() in ("", "off"):
            return None
        return Path(v) if v is not None else Path(self.data_dir) / "pipeline-cache"

    def prepare_cache_folder(self) -> Path | None:
        """The prepare cache's folder (None: off)."""
        v = self.prepare_cache_dir
        if v is not None and v.strip().lower() in ("", "off"):
            return None
        return Path(v) if v is not None else Path(self.data_dir) / "prepare-cache"

    def tokens(self) -> tuple[str, ...]:
        return tuple(t.get_secret_value() for t in self.api_token)

    def worker_tokens(self) -> tuple[str, ...]:
        """The tokens /v1/internal accepts: worker_token's only."""
        return tuple(t.get_secret_value() for t in self.worker_token)

    @field_validator("asset_roots", mode="before")
    @classmethod
    def _split_roots(cls, v: Any) -> Any:
        if isinstance(v, str):
            text = v.strip()
            if not text:
                return None
            if text.startswith("["):
                return json.loads(text)
            return [p for p in text.split(os.pathsep) if p]
        return v


def settings() -> Settings:
    return Settings()
