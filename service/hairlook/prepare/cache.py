"""The prepare cache: geometry prepared once, reused by every job that would prepare the same geometry again.

The jobs of a wedge or a turntable of materials, lights, spp or bounces all prepare the same arrays. The cache
keeps the arrays a prepare wrote (``PreparedGeometry``: the array files, the groom and mesh records without their
per-job fields, the geometry digest) under a key computed BEFORE preparing from the inputs of geometry
preparation (``geometry_inputs``). On a hit, ``prepare_job`` hard-links (else copies) the cached files into its
output folder and writes scene.json with the job's own names, materials, albedo, lights, environment, camera and
render block: scene.json and the arrays are byte for byte what an uncached prepare writes.

What the key holds, i.e. what invalidates an entry (anything else of the job does not):

* each groom, in order: ``source``, ``transform``, ``skin_to``, ``lod`` (not ``name``, not ``material``);
* each mesh, in order: ``source``, ``center``, ``radius``, ``animation`` (not ``name``, not ``albedo``);
  a source as parsed (kind, format, parameters with their defaults), without a file's path: the file's content
  stands for it (the record's ``source`` and ``name`` are per-job fields, taken from the job on a hit);
* the content of every asset file a source reads: ``file:`` grooms and meshes (.hair, .obj: the file; USD: every
  layer the stage pulls in, with its path relative to the root layer's folder), resolved through the same
  AccessPolicy and size limit the loaders use, so a file the policy refuses is never opened (the key is then not
  computed and the uncached prepare refuses the job exactly as without a cache); ``builtin:`` sources are their
  own content (their parameters are in the source string); uploaded ``asset:ID`` sources reach prepare as
  ``file:`` paths of content-named files and are hashed like any file;
* the camera (all of it) and render.width / render.height: LOD (frustum, projected area, distance, vertex skip)
  uses the view and its aspect, and the camera picks render space's origin (the placement nearest it,
  pipeline.render_origin), so a turntable's frames miss here. Their arrays are often equal all the same (the
  origin stays on the groom, LOD keeps the same strands): then scene.json's geometry_key is equal, and hairpt's
  scene cache builds the BLAS once;
* render.time, only when a mesh is animated (the deformed pose and the skinned reference follow it);
* the whole ``lod`` block and geometry.segment_order / segments_per_box / boxes_per_segment (geometry.mode,
  end_caps and smooth_tangents change no array: scene.json's geometry_key takes mode and end_caps);
* the input budget's limits (Budget: max_points, max_points_cap, max_job_points, max_asset_bytes), so a hit is a
  job the same limits accepted;
* the code: PREPARE_CACHE_VERSION, a digest of the Python sources of the prepare step (hairlook/prepare,
  hairlook/assets, hairlook/schema), the numpy version, and which segment order implementation runs (the native
  library's bytes when it is loaded). Bump PREPARE_CACHE_VERSION when the meaning of an entry changes without
  a source change of those packages (the entry layout of this module, a dependency's behaviour that the numpy
  version does not name); a change of the prepare code itself invalidates every entry by the source digest.

On disk (``<dir>/v<PREPARE_CACHE_VERSION>/``): ``entries/<key>/`` holds the array files (read-only) and
``meta.json`` (key, geometry digest, records, file names and sizes, bytes); ``tmp/`` holds entries being written.
An entry is written into a fresh folder under tmp/ and renamed into entries/ whole, so a reader sees a complete
entry or none; when two processes store the same key, the first rename wins and the other discards its copy
(both succeed). A hit touches meta.json (the LRU stamp). After a store, entries beyond the byte budget are
evicted, least recently used first, under an flock of ``<dir>/v*/lock``: an evicted entry is renamed out of
entries/ before it is removed, and files already linked into a job's folder stay valid (hard links). A hit that
finds an entry going away (a file missing, a size wrong) prepares as on a miss. Entry files are never written
again: prepare unlinks an output file before writing it, never writes through a link.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import shutil
import stat
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hairlook.assets.access import AccessPolicy, policy_or_default, resolve_asset_path
from hairlook.config import Settings
from hairlook.prepare.bvh_order import native_library, order_implementation
from hairlook.prepare.pipeline import PreparedGeometry
from hairlook.schema.job import Job
from hairlook.schema.limits import Budget, budget_or_default, open_regular
from hairlook.schema.sources import parse_groom_source, parse_mesh_source

__all__ = ["DEFAULT_PREPARE_CACHE_BYTES", "PREPARE_CACHE_VERSION", "PrepareCache", "geometry_inputs"]

# Bump when an entry's meaning or layout changes without a source change of hairlook/prepare, assets or schema.
PREPARE_CACHE_VERSION = 1
DEFAULT_PREPARE_CACHE_BYTES = 2 << 30
_CODE_PACKAGES = ("prepare", "assets", "schema")
_CHUNK = 1 << 20
_STALE_TMP_S = 3600.0      # a tmp/ folder this old belongs to a writer that died


class _NotCacheable(Exception):
    """The key cannot be computed (an asset the loaders would refuse, a missing library): prepare uncached."""


# ------------------------------------------------------------------------------------------------ the key
_file_digests: dict[tuple, str] = {}
_file_digests_lock = threading.Lock()


def _file_identity(st: os.stat_result) -> tuple:
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


def _file_digest(real: Path, max_bytes: int | None) -> tuple[str, tuple]:
    """(sha256 of the file's bytes, its identity): read through open_regular (a regular file, no symlink as the
    last component, at most max_bytes); remembered per identity (device, inode, size, mtime, ctime) in this
    process."""
    f, _ = open_regular(real, max_bytes, nofollow=True)
    with f:
        ident = (str(real), *_file_identity(os.fstat(f.fileno())))
        with _file_digests_lock:
            known = _file_digests.get(ident)
        if known is not None:
            return known, ident
        h = hashlib.sha256()
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    digest = h.hexdigest()
    with _file_digests_lock:
        if len(_file_digests) > 1024:
            _file_digests.clear()
        _file_digests[ident] = digest
    return digest, ident


_code_digest: str | None = None


def code_version() -> dict[str, Any]:
    """The code part of the key: PREPARE_CACHE_VERSION, the prepare step's Python sources, numpy's version and the
    segment order implementation (with the native library's bytes)."""
    global _code_digest
    if _code_digest is None:
        h = hashlib.sha256()
        pkg = Path(__file__).resolve().parents[1]
        for sub in _CODE_PACKAGES:
            for p in sorted((pkg / sub).rglob("*.py")):
                h.update(str(p.relative_to(pkg)).encode() + b"\0" + p.read_bytes() + b"\0")
        _code_digest = h.hexdigest()
    lib = native_library()
    lib_digest = None
    if lib is not None:
        lib_digest = _file_digest(Path(os.path.realpath(lib)), None)[0]
    return {"version": PREPARE_CACHE_VERSION, "sources": _code_digest, "numpy": np.__version__,
            "order": order_implementation(), "order_lib": lib_digest}


def _asset_content(kind: str, src, base: Path, policy: AccessPolicy, limits: Budget, field: str,
                   files: list[tuple]) -> Any:
    """The content part of one source: None for builtin sources, else the digests of the files it reads."""
    if src.kind == "builtin":
        return None
    what = "groom file" if kind == "groom" else "mesh file"
    real = resolve_asset_path(src.name, base, policy, field=field, max_bytes=limits.max_asset_bytes, what=what)
    if src.format != "usd":
        digest, ident = _file_digest(real, limits.max_asset_bytes)
        files.append(ident)
        return digest
    try:
        from hairlook.assets.usd import _open_layers  # every layer the stage reads, checked by the policy
    except ImportError as e:
        raise _NotCacheable(f"USD: {e}") from None
    _, approved = _open_layers(real, str(real), policy, limits, 4 * limits.max_points)
    out = []
    for p in sorted(approved):
        digest, ident = _file_digest(Path(p), limits.max_asset_bytes)
        files.append(ident)
        out.append([os.path.relpath(p, real.parent), digest])
    return {"root": real.name, "layers": out}


def _source_doc(src) -> dict[str, Any]:
    """A source as the key holds it: parsed (defaults filled in), a file's path left out (its content is in the
    key instead, so the same bytes under another path, e.g. an uploaded asset in another worker's folder, hit)."""
    return {"kind": src.kind, "format": src.format, "name": src.name if src.kind == "builtin" else None,
            "params": dict(sorted(src.params.items()))}


def geometry_inputs(job: Job, base: str | Path, *, policy: AccessPolicy | None = None,
                    budget: Budget | None = None) -> tuple[dict[str, Any], list[tuple]]:
    """(the inputs of geometry preparation as a JSON-able document, the identities of the asset files hashed).

    Raises AssetError (or another error) where the loaders would refuse an asset; nothing the policy refuses is
    opened."""
    policy = policy_or_default(policy)
    limits = budget_or_default(budget)
    base = Path(base)
    files: list[tuple] = []
    sc = job.scene
    grooms = []
    for gi, g in enumerate(sc.grooms):
        src = parse_groom_source(g.source)
        grooms.append({"source": _source_doc(src), "transform": g.transform.model_dump(mode="json"), "skin_to": g.skin_to,
                       "lod": g.lod.model_dump(mode="json") if g.lod is not None else None,
                       "content": _asset_content("groom", src, base, policy, limits, f"scene.grooms.{gi}.source",
                                                 files)})
    meshes = []
    for mi, m in enumerate(sc.meshes):
        src = parse_mesh_source(m.source)
        meshes.append({"source": _source_doc(src), "center": list(m.center), "radius": m.radius,
                       "animation": m.animation.model_dump(mode="json") if m.animation is not None else None,
                       "content": _asset_content("mesh", src, base, policy, limits, f"scene.meshes.{mi}.source",
                                                 files)})
    animated = any(m.animation is not None for m in sc.meshes)
    geo = job.geometry
    doc = {
        "code": code_version(),
        "grooms": grooms, "meshes": meshes,
        "camera": sc.camera.model_dump(mode="json"),
        "size": [job.render.width, job.render.height],
        "time": job.render.time if animated else None,
        "lod": job.lod.model_dump(mode="json"),
        "geometry": {"segment_order": geo.segment_order, "segments_per_box": geo.segments_per_box,
                     "boxes_per_segment": geo.boxes_per_segment},
        "budget": {"max_points": limits.max_points, "max_points_cap": limits.max_points_cap,
                   "max_job_points": limits.max_job_points, "max_asset_bytes": limits.max_asset_bytes},
    }
    return doc, files


def cache_key(doc: dict[str, Any]) -> str:
    return hashlib.sha256(b"hairlook prepare cache key\0" +
                          json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _unchanged(files: list[tuple]) -> bool:
    """Whether the asset files hashed for the key are still the same files (identity), after preparing."""
    for ident in files:
        try:
            st = os.stat(ident[0], follow_symlinks=False)
        except OSError:
            return False
        if (ident[0], *_file_identity(st)) != ident:
            return False
    return True


# ------------------------------------------------------------------------------------------------ the folder
def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError as e:
        if e.errno not in (errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP, errno.EACCES, errno.ENOSYS):
            raise
        shutil.copyfile(src, dst)


class PrepareCache:
    """A prepare cache in ``folder``, at most ``max_bytes`` of entries (least recently used evicted first)."""

    def __init__(self, folder: str | Path, max_bytes: int = DEFAULT_PREPARE_CACHE_BYTES):
        self.folder = Path(folder)
        self.max_bytes = int(max_bytes)
        self.root = self.folder / f"v{PREPARE_CACHE_VERSION}"
        self.entries = self.root / "entries"
        self.tmp = self.root / "tmp"

    @classmethod
    def from_settings(cls, s: Settings) -> PrepareCache | None:
        """The process's cache from Settings (prepare_cache_dir, prepare_cache_bytes); None when it is off."""
        folder = s.prepare_cache_folder()
        if folder is None or s.prepare_cache_bytes <= 0:
            return None
        return cls(folder, s.prepare_cache_bytes)

    def __repr__(self) -> str:
        return f"PrepareCache({str(self.folder)!r}, max_bytes={self.max_bytes})"

    # ---- the step prepare_job calls
    def geometry(self, job: Job, base: Path, out: Path, *, policy: AccessPolicy | None, budget: Budget,
                 build: Callable[..., PreparedGeometry]) -> tuple[PreparedGeometry, dict[str, Any]]:
        """The job's prepared geometry in ``out``: linked from the cache on a hit, else ``build(job, base, out,
        policy=, budget=)`` and stored. Returns (geometry, outcome {"hit", "key", "bytes", "ms"}; "reason" when
        the job could not be keyed or the entry not stored)."""
        t0 = time.perf_counter()
        outcome: dict[str, Any] = {"hit": False, "key": None, "bytes": 0}
        key = files = None
        try:
            doc, files = geometry_inputs(job, base, policy=policy, budget=budget)
            key = cache_key(doc)
        except Exception as e:   # the uncached prepare below raises the loaders' own error, if any
            outcome["reason"] = f"not keyed: {type(e).__name__}"
        outcome["key"] = key
        if key is not None:
            geo = self.load(key, out)
            if geo is not None:
                outcome.update(hit=True, bytes=self._entry_bytes(geo, out),
                               ms=round((time.perf_counter() - t0) * 1e3, 3))
                return geo, outcome
        geo = build(job, base, out, policy=policy, budget=budget)
        if key is not None:
            if not _unchanged(files):
                outcome["reason"] = "not stored: an asset file changed while preparing"
            else:
                try:
                    outcome["bytes"] = self.store(key, geo, out)
                except OSError as e:   # a full or read-only cache folder costs the reuse, not the job
                    outcome["reason"] = f"not stored: {e.strerror or e}"
        outcome["ms"] = round((time.perf_counter() - t0) * 1e3, 3)
        return geo, outcome

    @staticmethod
    def _entry_bytes(geo: PreparedGeometry, out: Path) -> int:
        return sum((out / n).stat().st_size for n in geo.files)

    # ---- entries
    def load(self, key: str, out: Path) -> PreparedGeometry | None:
        """Link entry ``key``'s files into ``out`` and return its geometry; None when there is no complete entry
        (nothing is left in ``out`` then)."""
        entry = self.entries / key
        try:
            meta = json.loads((entry / "meta.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        if meta.get("key") != key or meta.get("version") != PREPARE_CACHE_VERSION:
            return None
        files, sizes = meta["files"], meta["sizes"]
        done: list[Path] = []
        try:
            for name, size in zip(files, sizes, strict=True):
                if "/" in name or name.startswith("."):
                    raise OSError(errno.EINVAL, f"bad entry file name {name!r}")
                dst = out / name
                dst.unlink(missing_ok=True)
                _link_or_copy(entry / name, dst)
                done.append(dst)
                if dst.stat().st_size != size:
                    raise OSError(errno.EIO, f"{entry / name}: size differs from the entry's")
        except (OSError, ValueError):
            for p in done:
                p.unlink(missing_ok=True)
            return None
        try:
            os.utime(entry / "meta.json")   # the LRU stamp
        except OSError:
            pass
        return PreparedGeometry(meta["grooms"], meta["meshes"], list(files), meta["digest"])

    def store(self, key: str, geo: PreparedGeometry, out: Path) -> int:
        """Store ``geo`` (its files in ``out``) as entry ``key``; returns the entry's bytes. Another process's
        entry of the same key, stored first, is kept (ours is discarded)."""
        self.entries.mkdir(parents=True, exist_ok=True)
        self.tmp.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f"{key}.", dir=self.tmp))
        try:
            sizes = []
            for name in geo.files:
                dst = stage / name
                _link_or_copy(out / name, dst)
                os.chmod(dst, stat.S_IRUSR | stat.S_IRGRP | stat.S_IROTH)   # entries are never written again
                sizes.append(dst.stat().st_size)
            total = sum(sizes)
            meta = {"version": PREPARE_CACHE_VERSION, "key": key, "digest": geo.digest, "files": list(geo.files),
                    "sizes": sizes, "bytes": total, "grooms": geo.grooms, "meshes": geo.meshes,
                    "created": time.time()}
            (stage / "meta.json").write_text(json.dumps(meta), encoding="utf-8")
            try:
                os.rename(stage, self.entries / key)
            except OSError as e:
                if e.errno not in (errno.EEXIST, errno.ENOTEMPTY):
                    raise
                # another process stored this key first: keep its entry
        finally:
            if stage.exists():
                shutil.rmtree(stage, ignore_errors=True)
        self.evict()
        return total

    def usage(self) -> list[tuple[float, int, str]]:
        """(last use, bytes, key) of every complete entry."""
        rows = []
        try:
            names = os.listdir(self.entries)
        except FileNotFoundError:
            return rows
        for key in names:
            meta_path = self.entries / key / "meta.json"
            try:
                st = meta_path.stat()
                n = int(json.loads(meta_path.read_text(encoding="utf-8"))["bytes"])
            except (OSError, ValueError, KeyError, TypeError):
                continue   # being written or removed
            rows.append((st.st_mtime, n, key))
        return rows

    def evict(self, max_bytes: int | None = None) -> list[str]:
        """Remove the least recently used entries until the rest fit ``max_bytes`` (default the budget); also
        removes writers' leftovers older than an hour. Returns the keys removed."""
        budget = self.max_bytes if max_bytes is None else max_bytes
        self.root.mkdir(parents=True, exist_ok=True)
        removed = []
        fd = os.open(self.root / "lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            rows = sorted(self.usage())
            total = sum(r[1] for r in rows)
            for _, n, key in rows:
                if total <= budget:
                    break
                trash = self.tmp / f"evict-{key}-{uuid.uuid4().hex[:8]}"
                self.tmp.mkdir(parents=True, exist_ok=True)
                try:
                    os.rename(self.entries / key, trash)
                except FileNotFoundError:
                    continue
                shutil.rmtree(trash, ignore_errors=True)
                total -= n
                removed.append(key)
            now = time.time()
            try:
                for name in os.listdir(self.tmp):
                    p = self.tmp / name
                    try:
                        if now - p.stat().st_mtime > _STALE_TMP_S:
                            shutil.rmtree(p, ignore_errors=True)
                    except OSError:
                        pass
            except FileNotFoundError:
                pass
        finally:
            os.close(fd)
        return removed

    def clear(self) -> None:
        self.evict(0)
