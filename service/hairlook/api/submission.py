"""Submission: what a job goes through between the route that read its body and the store, below the routes
(POST /v1/jobs, the jobs of POST /v1/batches).

* ``rewrite_asset_sources``: ``asset:ID[?query]`` groom and mesh sources become ``file:<data_dir>/assets/ID.ext``
  (the uploads, hairlook.api.routes.assets) before the job is validated.
* ``admission_errors``: every file a job names is one a service job may read (the service policy; the worker
  checks again when it loads), and its render is within the service's bounds of samples and memory
  (hairlook.quality.bounds); checked at submission so the client hears it at once.
* ``submit_job``: the whole pipeline of one job (quality target or time budget, validation, file checks, the
  store); ``submit_wedge`` and ``submit_turntable`` that of a batch (every combination or frame validated and
  admitted before any job is queued). They raise ``Invalid`` (422), a JobError (422) or a store error the app
  maps to its answer.
"""

from __future__ import annotations

import copy
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hairlook.api.budgets import budget_view, choose_budget, record_budget
from hairlook.api.deps import Invalid
from hairlook.assets.access import resolve_asset_path
from hairlook.batches.sheets import frame_tag, index_tag
from hairlook.batches.turntable import TurntableError, TurntableSpec, check_job, frame_label, iter_frames
from hairlook.batches.wedge import WedgeAxis, WedgeError, iter_combinations, label_of
from hairlook.config import Settings
from hairlook.errors import AssetError
from hairlook.quality.bounds import cost_errors
from hairlook.schema.job import MAX_ERRORS, Job, JobError, validate_job, with_target_error
from hairlook.schema.sources import ASSET_PREFIX, split_file_source
from hairlook.store import AssetRecord, BatchRecord, JobRecord, NotFound, Store
from hairlook.worker import service_policy

_ID = re.compile(r"[0-9a-f]{64}")


def assets_dir(settings: Settings) -> Path:
    return Path(settings.data_dir) / "assets"


def asset_path(settings: Settings, rec: AssetRecord) -> Path:
    """Where an asset's bytes are kept: <data_dir>/assets/<id><ext>."""
    return assets_dir(settings) / f"{rec.id}{Path(rec.filename).suffix.lower()}"


def _rewrite_one(value: Any, field: str, store: Store, settings: Settings, errors: list[str]) -> Any:
    if not isinstance(value, str) or not value.startswith(ASSET_PREFIX):
        return value
    ident, sep, query = value[len(ASSET_PREFIX):].partition("?")
    if not _ID.fullmatch(ident):
        errors.append(f"{field}: {value!r}: an asset id is the 64-character SHA-256 hex an upload returned")
        return value
    try:
        rec = store.get_asset(ident)
    except NotFound:
        errors.append(f"{field}: {value!r}: no asset {ident} (upload it with POST /v1/assets)")
        return value
    path = asset_path(settings, rec)
    if not path.is_file():
        errors.append(f"{field}: {value!r}: the asset's file is missing on the service")
        return value
    # relative to the job's folder, which is the assets folder for every service job: the stored document (and
    # the EXR header the renderer copies it into) never holds the service's data folder
    return f"file:{path.name}{sep}{query}"


def rewrite_asset_sources(document: Any, store: Store, settings: Settings) -> tuple[Any, list[str]]:
    """``document`` with every ``asset:ID[?query]`` groom or mesh source turned into
    ``file:ID.ext[?query]`` (relative: a service job's folder is <data_dir>/assets) (a copy; the input is unchanged), and one error line per unknown
    or malformed id, naming the field. A document without asset sources comes back as it is."""
    if not isinstance(document, dict):
        return document, []
    scene = document.get("scene")
    if not isinstance(scene, dict):
        return document, []
    errors: list[str] = []
    out = None
    for key in ("grooms", "meshes"):
        items = scene.get(key)
        if not isinstance(items, list):
            continue
        for i, item in enumerate(items):
            if isinstance(item, dict) and isinstance(item.get("source"), str) \
                    and item["source"].startswith(ASSET_PREFIX):
                if out is None:
                    out = copy.deepcopy(document)
                out["scene"][key][i]["source"] = _rewrite_one(item["source"], f"scene.{key}.{i}.source", store,
                                                              settings, errors)
    return (document if out is None else out), errors


def admission_errors(job: Job, settings: Settings) -> list[str]:
    """Why the service does not take a valid job (empty: it does): a file it may not read, a render over the
    service's bounds of samples and memory (hairlook.quality.bounds)."""
    errors = file_source_errors(job, settings) + cost_errors(job, max_samples=settings.max_samples,
                                                             max_bytes=settings.max_render_bytes)
    return [without_data_dir(e, settings) for e in errors]


def without_data_dir(text: str, settings: Settings) -> str:
    """``text`` with the service's data folder written ``<data_dir>``: a client hears which file, not where the
    service keeps its files."""
    for root in sorted({str(Path(settings.data_dir)), str(Path(settings.data_dir).resolve())}, key=len, reverse=True):
        text = text.replace(root, "<data_dir>")
    return text


def file_source_errors(job: Job, settings: Settings) -> list[str]:
    """One line per file a job names (``file:`` groom and mesh sources, the environment map) that a service
    job may not read: outside data_dir/assets and the asset roots (absolute paths, '..', symbolic links out
    of a root), missing, not a regular file (a device, a FIFO), or over max_asset_bytes. Checked at submission
    so the client hears it at once as a 422 naming the field; the worker checks again when it loads."""
    policy = service_policy(settings)
    base = assets_dir(settings)
    wanted: list[tuple[str, str]] = []
    for key, items in (("grooms", job.scene.grooms), ("meshes", job.scene.meshes)):
        for i, item in enumerate(items):
            if item.source.startswith("file:"):
                wanted.append((f"scene.{key}.{i}.source", split_file_source(item.source)))
    env = job.scene.environment
    if env.file:
        wanted.append(("scene.environment.file", env.file))
    errors = []
    for field, path in wanted:
        try:
            resolve_asset_path(path, base, policy, field=field, max_bytes=settings.max_asset_bytes)
        except AssetError as e:
            errors.append(str(e))
    return errors


class OverQuota(Exception):
    """A submission that would take its client over max_queued_jobs_per_client (REST: 429)."""

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message


def check_quota(store: Store, settings: Settings, client: str | None, adding: int) -> None:
    """OverQuota when ``client``'s queued jobs and ``adding`` more would pass max_queued_jobs_per_client."""
    if client is None:
        return
    limit = settings.max_queued_jobs_per_client
    queued = store.queued_of(client)
    if queued + adding > limit:
        raise OverQuota(f"this client has {queued} queued job(s); {adding} more would pass its limit of {limit} "
                        "(max_queued_jobs_per_client): wait for some to run, or cancel some")


@dataclass(frozen=True)
class JobOptions:
    """How a job is queued (the query of POST /v1/jobs): the store's arguments, checked by the store."""
    priority: int = 0
    tags: tuple[str, ...] = ()
    requires: str | None = None
    time_limit_s: float | None = None
    max_attempts: int = 3
    idempotency_key: str | None = None     # namespaced by the client (hairlook.api.deps.client_namespace)
    client: str | None = None              # who submits (client_namespace): its queue quota, stored with the job


@dataclass(frozen=True)
class Submitted:
    record: JobRecord
    created: bool                          # False: an Idempotency-Key replay of an earlier submission
    budget: dict[str, Any] | None          # the time budget's choice (budget_view), when one was asked


def submit_job(store: Store, settings: Settings, document: Any, options: JobOptions, *,
               target_error: float | None = None, time_budget_ms: float | None = None,
               device_class: str | None = None) -> Submitted:
    """Submit one job document (as the client sent it). Blocking: run it in a worker thread."""
    if target_error is not None:
        if time_budget_ms is not None:
            raise Invalid("target_error and time_budget_ms: give one of the two (a quality target or a time "
                          "budget), or neither and the job's own settings")
        document = with_target_error(document, target_error)
    t = options.time_limit_s
    if t is not None and not (math.isfinite(t) and t <= settings.max_time_limit_s):
        raise Invalid(f"time_limit_s: {t!r} is not allowed; a finite number of seconds > 0 and at most "
                      f"{settings.max_time_limit_s:g} (max_time_limit_s)")
    document, asset_errors = rewrite_asset_sources(document, store, settings)
    if asset_errors:   # asset:ID sources that name no upload
        raise Invalid(f"invalid job: {len(asset_errors)} error(s)", asset_errors)
    job = validate_job(document)
    choice = None
    if time_budget_ms is not None:   # knobs from the latest trade table (Invalid when none or nothing fits)
        document, *choice = choose_budget(store, document, time_budget_ms, device_class)
        job = validate_job(document)
    refused = admission_errors(job, settings)
    if refused:   # files a service job may not read (outside the asset roots, missing, devices ...), or too costly
        raise Invalid(f"invalid job: {len(refused)} error(s)", refused)
    if options.idempotency_key is None or store.find_by_idempotency_key(options.idempotency_key) is None:
        check_quota(store, settings, options.client, 1)   # a replay adds nothing
    rec, created = store.submit(document, priority=options.priority, tags=options.tags,
                                requires=options.requires, time_limit_s=options.time_limit_s,
                                max_attempts=options.max_attempts, idempotency_key=options.idempotency_key,
                                client=options.client)
    budget = None
    if choice:
        record_budget(store, rec.id, *choice)
        budget = budget_view(store, rec)
    return Submitted(rec, created, budget)


# ---------------------------------------------------------------------------------------------------- batches
MAX_TAG = 128


def _tag_label(label: str) -> str:
    return label if len(label) <= MAX_TAG else label[:MAX_TAG - 3] + "..."


def _base_document(store: Store, settings: Settings, base: Any) -> Any:
    base, errors = rewrite_asset_sources(base, store, settings)
    if errors:
        raise Invalid(f"invalid job: {len(errors)} error(s)", [f"job.{e}" for e in errors])
    return base


def _admitted(job: Job, settings: Settings, where: str) -> Job:
    """``job`` when the service takes it (admission_errors); else JobError naming each field under ``where``."""
    errors = admission_errors(job, settings)
    if errors:
        raise JobError([f"{where}.{e}" for e in errors])
    return job


def submit_wedge(store: Store, settings: Settings, base: Any, axes: list[WedgeAxis],
                 priority: int = 0, client: str | None = None) -> tuple[BatchRecord, list[str]]:
    """A wedge batch: every combination validated and file-checked (an axis may replace a source, a whole groom
    list or the environment), then the batch and one job per combination, tagged ``wedge``, ``wedge:NNN`` and its
    label. Blocking."""
    base = _base_document(store, settings, base)
    limit = settings.max_wedge_combinations
    try:
        _admitted(validate_job(base), settings, "job")
        combos = []
        for i, (chosen, data) in enumerate(iter_combinations(base, axes, validate=False, limit=limit)):
            label = label_of(chosen)
            try:
                job = validate_job(data)
            except JobError as e:
                raise JobError([f"[wedge {label}] {line}" for line in e.errors[:MAX_ERRORS]], count=e.count) from None
            _admitted(job, settings, f"[{label}] job")
            combos.append({"index": i, "settings": chosen, "label": label})
    except WedgeError as e:
        raise Invalid(f"invalid wedge: {e}", [str(e)]) from None
    spec = {"job": base, "wedge": [{"path": a.path, "values": a.values} for a in axes], "combinations": combos}
    check_quota(store, settings, client, len(combos))
    batch = store.create_batch("wedge", spec)
    ids = []
    for i, (chosen, data) in enumerate(iter_combinations(base, axes, validate=False, limit=limit)):
        rec, _ = store.submit(data, priority=priority, batch_id=batch.id, client=client,
                              tags=["wedge", index_tag(i), _tag_label(label_of(chosen))])
        ids.append(rec.id)
    return batch, ids


def submit_turntable(store: Store, settings: Settings, base: Any, turntable: TurntableSpec,
                     priority: int = 0, client: str | None = None) -> tuple[BatchRecord, list[str]]:
    """A turntable batch: every frame validated, then the batch and one job per frame, tagged ``turntable`` and
    ``frame:NNN``. Blocking."""
    base = _base_document(store, settings, base)
    try:
        check_job(turntable, _admitted(validate_job(base), settings, "job"))
    except TurntableError as e:
        raise Invalid(f"invalid turntable: {e}", [str(e)]) from None
    combos = []
    for k, angle, data in iter_frames(base, turntable):
        try:
            validate_job(data)
        except JobError as e:
            raise JobError([f"[turntable {frame_label(k, angle)}] {line}" for line in e.errors[:MAX_ERRORS]],
                           count=e.count) from None
        combos.append({"index": k, "angle": angle, "label": frame_label(k, angle), "settings": {"angle_deg": angle}})
    spec = {"job": base, "turntable": turntable.to_json(), "combinations": combos}
    check_quota(store, settings, client, len(combos))
    batch = store.create_batch("turntable", spec)
    ids = []
    for k, _, data in iter_frames(base, turntable):
        rec, _ = store.submit(data, priority=priority, batch_id=batch.id, client=client,
                              tags=["turntable", frame_tag(k)])
        ids.append(rec.id)
    return batch, ids
