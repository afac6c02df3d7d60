"""Nothing rendered twice: a job whose reuse key equals that of a succeeded job is answered from that job's
result instead of being rendered again.

The reuse key (``reuse_key``) is a SHA-256 naming everything that can change a pixel of the result:

* the job document, validated with every default filled in (``Job.model_dump``), without ``render.reuse`` (it
  chooses whether to reuse, not what is rendered; nothing else is left out: the record's bookkeeping
  -- priority, tags, time limit, attempts, batch -- is not part of the document);
* the content of every file the job reads, in place of its path: each ``file:`` groom and mesh source becomes
  ``sha256:<hex><.ext>[?query]`` (a USD source hashes every layer the stage pulls in, with their paths relative
  to the root layer's folder) and the environment map ``sha256:<hex><.ext>``, so the same bytes under another
  path (an uploaded asset in an API's or a Celery worker's asset folder) give the same key, and one changed byte
  gives another;
* the renderer build (``renderer_fingerprint``): the bytes of the hairpt binary, of its compiled shaders
  (``$HAIRLOOK_SHADER_DIR`` or ``shaders/`` next to the binary, as hairpt finds them) and of the native segment
  order library, the Python sources of the packages that prepare, render and denoise a job, and the versions
  of the libraries they compute with;
* the device identity (``device_identity``): vendor (backend), device name, type, driver name, version text and
  id, Vulkan version as ``hairpt devices --json`` reports them (lavapipe and NVIDIA differ in bits; two GPUs of
  one model and driver do not, so the device UUID is left out).

The worker computes the key after claiming (``try_reuse``, the hook of attempt.run_attempt) and asks its port
for a succeeded job that rendered a result with it (the store for the embedded pool; ``POST
/v1/internal/jobs/{id}/reuse`` for a Celery worker). One found, ``publish_reused`` hard-links (or copies) its
outputs into a fresh folder, writes a metrics.json of its own marked ``"reused": {"from": <job>}``, and
publishes that folder exactly as a render's (moved into place whole, then ``succeed``), with the original's
timings, ``timings.reused_from`` and the ``reused_from`` column set; hairpt is not started. None found: the job is
rendered and the key stored with its result. A job with ``render.reuse: false`` is neither looked up nor keyed.
Anything that goes wrong while keying or looking up is logged and the job is rendered.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import logging
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from hairlook.assets.access import AccessPolicy, resolve_asset_path
from hairlook.renderer import list_devices, require_hairpt
from hairlook.schema.job import Job, validate_job
from hairlook.schema.sources import parse_groom_source, parse_mesh_source
from hairlook.store import JobRecord, JobStatus, Store

log = logging.getLogger("hairlook.worker.reuse")

KEY_VERSION = 1
# the document fields that are not part of the key: (section, field)
EXCLUDED_FIELDS = (("render", "reuse"),)
# the packages whose code turns a job into pixels (their sources are part of the renderer build)
PIXEL_PACKAGES = ("prepare", "renderer", "images", "assets", "schema")
PIXEL_LIBRARIES = ("numpy", "pyoidn", "usd-core", "OpenEXR")
_CHUNK = 1 << 20


# ------------------------------------------------------------------------------------------------ hashing
_digests: dict[tuple, str] = {}


def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 of a file's content (remembered while its inode, size and times stay the same)."""
    st = os.stat(path)
    ident = (os.fspath(path), st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
    digest = _digests.get(ident)
    if digest is None:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            while chunk := f.read(_CHUNK):
                h.update(chunk)
        digest = h.hexdigest()
        if len(_digests) > 4096:
            _digests.clear()
        _digests[ident] = digest
    return digest


def _shader_dir(exe: Path) -> Path:
    named = os.environ.get("HAIRLOOK_SHADER_DIR")
    return Path(named) if named else exe.resolve().parent / "shaders"


_python_part: str | None = None


def _python_fingerprint() -> str:
    """The hairlook sources that prepare, render and denoise, and the library versions (once per process: the
    code that runs is the code that was loaded)."""
    global _python_part
    if _python_part is None:
        import hairlook

        h = hashlib.sha256(f"hairlook {hairlook.__version__}\n".encode())
        root = Path(hairlook.__file__).resolve().parent
        for pkg in PIXEL_PACKAGES:
            for f in sorted((root / pkg).rglob("*.py")):
                h.update(f"{f.relative_to(root).as_posix()} {file_sha256(f)}\n".encode())
        for lib in PIXEL_LIBRARIES:
            try:
                version = importlib.metadata.version(lib)
            except importlib.metadata.PackageNotFoundError:
                version = "-"
            h.update(f"{lib} {version}\n".encode())
        _python_part = h.hexdigest()
    return _python_part


def renderer_fingerprint(exe: str | os.PathLike) -> str:
    """The renderer build: the hairpt binary, its compiled shaders, the native order library and the Python
    side (see the module docstring)."""
    from hairlook.prepare.bvh_order import native_library

    exe = Path(exe)
    h = hashlib.sha256(f"hairpt {file_sha256(exe)}\n".encode())
    shaders = _shader_dir(exe)
    for f in sorted(shaders.glob("*.spv")) if shaders.is_dir() else []:
        h.update(f"shader {f.name} {file_sha256(f)}\n".encode())
    lib = native_library()
    h.update(f"order {file_sha256(lib) if lib else '-'}\n".encode())
    h.update(f"python {_python_fingerprint()}\n".encode())
    return h.hexdigest()


_devices: dict[tuple[str, str], dict[str, Any]] = {}
DEVICE_FIELDS = ("backend", "name", "type", "api_version")


def device_identity(exe: str, device: str | None, renderer: str) -> dict[str, Any]:
    """What of the device can change a pixel: vendor (backend), name, type, driver and Vulkan version
    (``hairpt devices --json``, asked once per renderer build and device)."""
    cache = (renderer, str(device))
    ident = _devices.get(cache)
    if ident is None:
        d = list_devices(exe).find(device)
        if d is None:
            raise LookupError(f"hairpt lists no device {device!r}")
        ident = {**{k: getattr(d, k) for k in DEVICE_FIELDS}, "driver": d.driver.model_dump(mode="json")}
        _devices[cache] = ident
    return ident


# ------------------------------------------------------------------------------------------------ the key
def _file_ref(real: Path, query: str, digest: str) -> str:
    return f"sha256:{digest}{real.suffix.lower()}" + (f"?{query}" if query else "")


def _source_ref(source: str, fmt: str, base_dir: Path, policy: AccessPolicy, field: str) -> str:
    path, _, query = source[len("file:"):].rpartition("?") if "?" in source else (source[len("file:"):], "", "")
    real = resolve_asset_path(path, base_dir, policy, field=field)
    if fmt != "usd":
        return _file_ref(real, query, file_sha256(real))
    from hairlook.assets.usd import layer_files

    files = layer_files(real, policy)
    h = hashlib.sha256()
    for f in files:
        rel = os.path.relpath(f, real.parent)
        h.update(f"{Path(rel).as_posix()} {file_sha256(f)}\n".encode())
    return _file_ref(real, query, h.hexdigest())


def canonical_document(job: Job, base_dir: str | os.PathLike, policy: AccessPolicy) -> dict[str, Any]:
    """The part of the key that is the job: defaults filled, EXCLUDED_FIELDS dropped, files named by content.
    Raises AssetError / OSError when a file cannot be read (the render reports it)."""
    doc = job.model_dump(mode="json")
    for section, name in EXCLUDED_FIELDS:
        doc[section].pop(name, None)
    base = Path(base_dir)
    scene = doc["scene"]
    for key, parse in (("grooms", parse_groom_source), ("meshes", parse_mesh_source)):
        for i, item in enumerate(scene[key]):
            src = parse(item["source"])
            if src.kind == "file":
                item["source"] = _source_ref(item["source"], src.format, base, policy, f"scene.{key}.{i}.source")
    env = scene["environment"]
    if env.get("file"):
        real = resolve_asset_path(env["file"], base, policy, field="scene.environment.file")
        env["file"] = _file_ref(real, "", file_sha256(real))
    return doc


def reuse_key(job: Job, *, base_dir: str | os.PathLike, policy: AccessPolicy, renderer: str,
              device: dict[str, Any]) -> str:
    """The reuse key of ``job`` (see the module docstring): 64 hex digits."""
    text = json.dumps({"version": KEY_VERSION, "job": canonical_document(job, base_dir, policy),
                       "renderer": renderer, "device": device},
                      sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def job_reuse_key(job: Job, *, job_path: str | os.PathLike, policy: AccessPolicy, device: str | None,
                  exe: str | None = None) -> str:
    """The key of a job a worker holds: its renderer (``exe``, default the one render_job runs) on ``device``."""
    exe = exe or require_hairpt()
    renderer = renderer_fingerprint(exe)
    return reuse_key(job, base_dir=Path(job_path).parent, policy=policy, renderer=renderer,
                     device=device_identity(exe, device, renderer))


# ------------------------------------------------------------------------------------------------ publishing
@dataclass(frozen=True)
class Reused:
    """A job answered from an earlier result: its new status (None: the lease was lost) and that result's job."""

    status: JobStatus | None
    source: str


def link_result(source: Path, dest: Path, source_id: str) -> None:
    """``dest`` (created, must not exist): every output of ``source`` hard-linked (copied across file systems),
    and a metrics.json of its own with ``"reused": {"from": source_id}``. A folder that fails halfway is
    removed (never published)."""
    dest.mkdir(parents=True)
    try:
        for f in sorted(source.rglob("*")):
            if not f.is_file() or f.is_symlink():
                continue
            target = dest / f.relative_to(source)
            target.parent.mkdir(parents=True, exist_ok=True)
            if f.relative_to(source).as_posix() == "metrics.json":
                metrics = json.loads(f.read_text())
                if isinstance(metrics, dict):
                    metrics["reused"] = {"from": source_id}
                target.write_text(json.dumps(metrics, indent=1) + "\n")
                continue
            try:
                os.link(f, target)
            except OSError:
                shutil.copy2(f, target)
    except BaseException:
        shutil.rmtree(dest, ignore_errors=True)
        raise


def publish_reused(store: Store, outputs: Path, staging: Path, job_id: str, attempt: int, worker_id: str,
                   key: str) -> Reused | None:
    """Answer the running job ``job_id`` (leased to ``worker_id``) from the latest job that rendered a result with
    ``key``: its outputs linked into ``staging`` and published as attempt ``attempt``'s result. None: there is
    none (or its folder is gone): render."""
    from hairlook.worker.attempt import publish_outputs

    src = store.find_reusable(key, exclude=job_id)
    if src is None or not src.result_dir or not (Path(src.result_dir) / "metrics.json").is_file():
        return None
    if staging.exists():
        shutil.rmtree(staging)
    link_result(Path(src.result_dir), staging, src.id)
    timings = {**(src.timings or {}), "reused_from": src.id, "reuse_key": key}
    try:
        status = publish_outputs(store, outputs, job_id, attempt, worker_id, staging, timings, src.device,
                                 reused_from=src.id)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    log.info("job %s: answered from job %s (reuse key %s...)", job_id, src.id, key[:12])
    return Reused(status, src.id)


def stored_key(timings: Any) -> str | None:
    """The reuse key a worker sent with its result's timings, when it is one (else None: nothing is stored)."""
    key = timings.get("reuse_key") if isinstance(timings, dict) else None
    if isinstance(key, str) and len(key) == 64 and all(c in "0123456789abcdef" for c in key):
        return key
    return None


# ------------------------------------------------------------------------------------------------ the hook
class ReusePort(Protocol):
    def reuse(self, job: Any, worker_id: str, key: str, work: Path) -> Reused | None: ...


@dataclass
class Attempt:
    """What ``try_reuse`` decided for one attempt: ``answered`` (then ``status`` is the job's new status, None
    when the lease was lost), else render and store ``key`` with the result (``timings``)."""

    answered: bool = False
    status: JobStatus | None = None
    key: str | None = None

    def timings(self, timings: dict[str, Any]) -> dict[str, Any]:
        return timings if self.key is None else {**timings, "reuse_key": self.key}


def try_reuse(job: JobRecord | Any, port: Any, worker_id: str, *, device: str | None, policy: AccessPolicy,
              job_path: Path, work: Path, keyer: Callable[..., str] = job_reuse_key) -> Attempt:
    """The hook of attempt.run_attempt, before the render: key the job and, when the port finds an earlier
    result with that key, publish it as this job's. Never raises (a problem here means: render)."""
    try:
        parsed = validate_job(job.document)
    except Exception:
        return Attempt()          # the render reports what is wrong with it
    if not parsed.render.reuse:
        return Attempt()
    try:
        key = keyer(parsed, job_path=job_path, policy=policy, device=device)
    except Exception as e:
        log.info("job %s: no reuse key (%s: %s); rendering", job.id, type(e).__name__, e)
        return Attempt()
    reuse = getattr(port, "reuse", None)
    if reuse is None:
        return Attempt(key=key)
    try:
        found = reuse(job, worker_id, key, work)
    except Exception:
        log.exception("job %s: looking up an earlier result failed; rendering", job.id)
        return Attempt(key=key)
    if found is None:
        return Attempt(key=key)
    return Attempt(answered=True, status=found.status, key=key)
