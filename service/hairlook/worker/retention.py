"""The retention policy of the service's data: finished jobs and their outputs, batches and uploaded assets are
removed by age and by total bytes, and new work is refused while the data directory's disk is nearly full.

``RetentionPolicy(store, settings).run_once(now)`` applies, in this order (each step guarded by the store, so a
queued or running job, a batch that still has a job and an asset a job or batch names are never removed):

1. by age (``retention_days`` > 0): jobs in a final state (succeeded, failed, canceled) finished more than
   retention_days ago, with ``<data_dir>/outputs/<job_id>/``; then the batches left without jobs, with
   ``<data_dir>/batches/<batch_id>/`` (contact sheet, animation); then the uploaded assets created more than
   retention_days ago that no remaining job's document and no batch's spec names, with their file
   ``<data_dir>/assets/<id><ext>``.
2. by bytes (``max_data_bytes`` set): while outputs/, batches/ and assets/ together hold more (file sizes, a
   hard-linked file counted once), the oldest finished jobs go (with their outputs and the batches they leave
   without jobs), then the oldest unreferenced assets, until they hold at most max_data_bytes. What is left over
   the limit is queued or running work and named assets: the run says so in its report (``over_limit``).

Rows go first, files after them: only the files of a row the store did remove are removed, so a row that could
not be removed (its job was retried meanwhile, the database failed) keeps its files. The files a run is about
to remove are journaled first (``<data_dir>/tmp/retention-*.json``): a run that stops between a row and its
files, or a file that could not be removed, is finished by the next run (only where the row is gone). A batch
without jobs or an asset is kept for GRACE_S after its creation whatever the limits (a batch being submitted
has no job for a moment; an upload comes before the job that names it). Both limits off (retention_days 0,
max_data_bytes None): nothing is removed.

``Janitor`` runs the policy in a thread every ``retention_interval_s`` (first at start), logs one line per run
that removed something and never dies of an exception. ``disk_refusal(settings)`` is the one-line reason to
refuse new work (HTTP 507) while the data directory's file system has less than ``min_free_bytes`` free.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import stat
import threading
from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path

from hairlook.batches.sheets import batch_dir
from hairlook.config import Settings
from hairlook.store import AssetRecord, BatchRecord, FinishedJob, NotFound, Store
from hairlook.worker.embedded import data_dirs

log = logging.getLogger("hairlook.worker.retention")

GRACE_S = 3600.0          # a batch without jobs or an asset younger than this always stays
PAGE = 200                # jobs / batches / assets per store call
JOURNAL_PREFIX = "retention-"


def human_bytes(n: int) -> str:
    """``n`` bytes for a person: 1.5 GiB, 200.0 MiB, 512 bytes."""
    for unit, shift in (("TiB", 40), ("GiB", 30), ("MiB", 20), ("KiB", 10)):
        if abs(n) >= 1 << shift:
            return f"{n / (1 << shift):.1f} {unit}"
    return f"{n} bytes"


# ------------------------------------------------------------------------------------------------ files
def _regular_files(path: Path) -> Iterable[os.stat_result]:
    """lstat of every regular file at or under ``path`` (links never followed); nothing when it is missing."""
    try:
        st = os.lstat(path)
    except OSError:
        return
    if stat.S_ISREG(st.st_mode):
        yield st
        return
    if not stat.S_ISDIR(st.st_mode):
        return
    for root, _dirs, files in os.walk(path):
        for name in files:
            try:
                st = os.lstat(os.path.join(root, name))
            except OSError:
                continue
            if stat.S_ISREG(st.st_mode):
                yield st


def tree_bytes(*paths: Path) -> int:
    """The bytes of the regular files at or under ``paths``, each hard-linked file (inode) counted once."""
    seen: dict[tuple[int, int], int] = {}
    for p in paths:
        for st in _regular_files(p):
            seen[(st.st_dev, st.st_ino)] = st.st_size
    return sum(seen.values())


def remove_tree(path: Path) -> int:
    """Remove the file or folder ``path`` (a symbolic link itself, never its target). Returns the bytes this
    freed: the files whose every link was under ``path`` (a result shared by hard links with a job that stays
    frees nothing). Missing: 0. Raises OSError when something could not be removed."""
    links: dict[tuple[int, int], list[os.stat_result]] = {}
    for st in _regular_files(path):
        links.setdefault((st.st_dev, st.st_ino), []).append(st)
    freed = sum(sts[0].st_size for sts in links.values() if len(sts) >= sts[0].st_nlink)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return 0
    if stat.S_ISDIR(st.st_mode):
        shutil.rmtree(path)
    else:
        os.unlink(path)
    return freed


def _inside(path: Path, root: Path) -> bool:
    try:
        return path.resolve().is_relative_to(root.resolve())
    except OSError:
        return False


# ------------------------------------------------------------------------------------------------ report
@dataclass
class Report:
    """What one run removed: the ids of the jobs, batches and assets (their rows and files), the bytes their
    files freed; ``recovered``: files of rows an earlier run removed but could not finish (a crash, an error),
    removed now; ``data_bytes``: what outputs/ + batches/ + assets/ hold afterwards (measured when
    max_data_bytes is set, else None); ``over_limit``: still over max_data_bytes (the rest is queued or running
    work and assets that jobs name); ``errors``: one line per file that could not be removed (its row is gone;
    the next run tries again)."""

    jobs: list[str] = field(default_factory=list)
    batches: list[str] = field(default_factory=list)
    assets: list[str] = field(default_factory=list)
    recovered: list[str] = field(default_factory=list)
    bytes_freed: int = 0
    data_bytes: int | None = None
    over_limit: bool = False
    errors: list[str] = field(default_factory=list)

    @property
    def removed(self) -> bool:
        return bool(self.jobs or self.batches or self.assets or self.recovered)

    def summary(self) -> str:
        """One line: what went and how much it freed."""
        parts = [f"{len(self.jobs)} job(s)", f"{len(self.batches)} batch(es)", f"{len(self.assets)} asset(s)"]
        if self.recovered:
            parts.append(f"{len(self.recovered)} file(s) of an earlier run")
        line = f"removed {', '.join(parts)}, {human_bytes(self.bytes_freed)} freed"
        if self.data_bytes is not None:
            line += f"; data now {human_bytes(self.data_bytes)}"
        if self.errors:
            line += f"; {len(self.errors)} file(s) could not be removed"
        return line


# ------------------------------------------------------------------------------------------------ journal
class _Journal:
    """The files a run is about to remove, written before their rows are deleted (``<data_dir>/tmp/
    retention-<host>-<pid>.json``, one per process), so that files whose rows went are removed by the next run
    even when this one stops between the two. An entry is (kind, id, paths); a later run removes its paths
    only when the row is gone (a row the store kept keeps its files)."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.path = folder / f"{JOURNAL_PREFIX}{socket.gethostname()}-{os.getpid()}.json"

    def write(self, entries: list[dict]) -> None:
        """Best effort: a journal that cannot be written (a full disk, when the policy matters most) costs only
        the recovery of a run that stops halfway."""
        try:
            if not entries:
                self.path.unlink(missing_ok=True)
                return
            tmp = self.path.with_suffix(".tmp")
            tmp.write_text(json.dumps(entries))
            os.replace(tmp, self.path)
        except OSError as e:
            log.warning("retention: cannot write the journal %s: %s", self.path, e)

    def files(self) -> list[Path]:
        try:
            return sorted(p for p in self.folder.glob(f"{JOURNAL_PREFIX}*.json") if p.is_file())
        except OSError:
            return []

    @staticmethod
    def read(path: Path) -> list[dict]:
        try:
            entries = json.loads(path.read_text())
        except (OSError, ValueError):
            return []
        return [e for e in entries if isinstance(e, dict) and e.get("kind") in ("job", "batch", "asset")
                and isinstance(e.get("id"), str) and isinstance(e.get("paths"), list)] \
            if isinstance(entries, list) else []


# ------------------------------------------------------------------------------------------------ policy
class RetentionPolicy:
    """The retention policy of one data directory (``settings.data_dir``) and its store."""

    def __init__(self, store: Store, settings: Settings):
        self.store = store
        self.settings = settings
        self.dirs = data_dirs(settings)
        self._journal = _Journal(self.dirs["tmp"])

    # ------------------------------------------------------------------------------------------ run
    def run_once(self, now: datetime | None = None) -> Report:
        """Apply the policy once (the module docstring says what goes, in which order). ``now``: the time the
        ages are counted from (default the system clock, UTC; timezone-aware)."""
        now = datetime.now(UTC) if now is None else now
        if now.tzinfo is None:
            raise ValueError("run_once: now must be timezone-aware")
        s = self.settings
        report = Report()
        self._recover(report)
        if s.retention_days <= 0 and s.max_data_bytes is None:
            return report
        grace = now - timedelta(seconds=GRACE_S)
        if s.retention_days > 0:
            cutoff = now - timedelta(days=s.retention_days)
            self._remove_finished(cutoff, report)
            self._remove_empty_batches(grace, report)
            self._remove_assets(min(cutoff, grace), report)
        if s.max_data_bytes is not None:
            self._enforce_bytes(s.max_data_bytes, grace, report)
        return report

    # ------------------------------------------------------------------------------------------ files
    def _present(self, kind: str, ident: str) -> bool:
        """Whether the row is still there (a journal entry's files are removed only once it is not)."""
        try:
            if kind == "job":
                self.store.get(ident)
            elif kind == "batch":
                self.store.get_batch(ident)
            else:
                self.store.get_asset(ident)
        except NotFound:
            return False
        return True

    def _remove_entry(self, entry: dict, report: Report) -> tuple[int, bool]:
        """Remove an entry's files. Returns (bytes freed, every file removed)."""
        freed, done = 0, True
        for p in entry["paths"]:
            try:
                freed += remove_tree(Path(p))
            except OSError as e:
                done = False
                report.errors.append(f"{entry['kind']} {entry['id']}: could not remove {p}: {e}")
                log.warning("retention: %s %s: could not remove %s: %s", entry["kind"], entry["id"], p, e)
        return freed, done

    def _recover(self, report: Report) -> None:
        """The files of journal entries whose rows are gone (an earlier run stopped between the two, or could not
        remove them); what still cannot be removed stays in this process's journal."""
        left = []
        for path in self._journal.files():
            for entry in self._journal.read(path):
                if self._present(entry["kind"], entry["id"]) or not any(os.path.lexists(p) for p in entry["paths"]):
                    continue
                freed, done = self._remove_entry(entry, report)
                report.bytes_freed += freed
                report.recovered.extend(entry["paths"])
                if not done:
                    left.append(entry)
            try:
                path.unlink(missing_ok=True)
            except OSError as e:
                log.warning("retention: cannot remove the journal %s: %s", path, e)
        self._journal.write(left)

    def _delete(self, kind: str, planned: list[tuple[str, list[Path]]], delete, report: Report) -> int:
        """Journal the files of ``planned`` (id, paths), delete the rows (``delete(ids)`` returns the ids the
        store removed), then remove the files of those rows only. Returns the bytes freed."""
        if not planned:
            return 0
        entries = [{"kind": kind, "id": ident, "paths": [str(p) for p in paths]} for ident, paths in planned]
        self._journal.write(entries)
        gone = set(delete([ident for ident, _ in planned]))
        removed = {"job": report.jobs, "batch": report.batches, "asset": report.assets}[kind]
        freed, left = 0, []
        for entry in entries:
            if entry["id"] not in gone:
                continue
            if kind == "asset" and self._present("asset", entry["id"]):
                continue     # uploaded again meanwhile: the file is the new record's
            removed.append(entry["id"])
            n, done = self._remove_entry(entry, report)
            freed += n
            if not done:
                left.append(entry)
        self._journal.write(left)
        report.bytes_freed += freed
        return freed

    # ------------------------------------------------------------------------------------------ jobs
    def _job_paths(self, job: FinishedJob) -> list[Path]:
        """The files of a job: its folder of outputs (every attempt), and its result_dir when that lies in the
        outputs folder but elsewhere (nothing outside the data directory is ever removed)."""
        outputs = self.dirs["outputs"]
        paths = [outputs / job.id]
        if job.result_dir:
            result = Path(job.result_dir)
            if _inside(result, outputs) and not _inside(result, outputs / job.id):
                paths.append(result)
        return paths

    def _delete_jobs(self, jobs: list[FinishedJob], report: Report, before: datetime | None = None) -> int:
        return self._delete("job", [(j.id, self._job_paths(j)) for j in jobs],
                            lambda ids: [j.id for j in self.store.delete_jobs(ids, finished_before=before)], report)

    def _remove_finished(self, cutoff: datetime, report: Report) -> None:
        after = None
        while True:
            page = self.store.finished_jobs(before=cutoff, limit=PAGE, after=after)
            if not page:
                return
            after = (page[-1].finished_at, page[-1].id)
            self._delete_jobs(page, report, before=cutoff)

    # ------------------------------------------------------------------------------------------ batches
    def _batch_paths(self, batch: BatchRecord) -> list[Path]:
        folder = batch_dir(self.settings, batch.id)
        paths = [folder]
        sheet = Path(batch.contact_sheet) if batch.contact_sheet else None
        if sheet is not None and _inside(sheet, self.dirs["batches"]) and not _inside(sheet, folder):
            paths.append(sheet)
        return paths

    def _delete_batches(self, ids: list[str]) -> list[str]:
        return [b for b in ids if self.store.delete_batch(b) is not None]

    def _remove_empty_batches(self, created_before: datetime, report: Report) -> int:
        freed = 0
        while True:
            page = self.store.empty_batches(created_before, limit=PAGE)
            before = len(report.batches)
            freed += self._delete("batch", [(b.id, self._batch_paths(b)) for b in page], self._delete_batches,
                                  report)
            if len(page) < PAGE or len(report.batches) == before:
                return freed

    # ------------------------------------------------------------------------------------------ assets
    def asset_file(self, rec: AssetRecord) -> Path:
        """Where an asset's bytes are kept (as hairlook.api.submission.asset_path): <data_dir>/assets/<id><ext>."""
        return self.dirs["assets"] / f"{rec.id}{Path(rec.filename).suffix.lower()}"

    def _delete_assets(self, ids: list[str]) -> list[str]:
        return [a for a in ids if self.store.delete_asset(a) is not None]

    def _delete_asset(self, rec: AssetRecord, report: Report) -> int:
        return self._delete("asset", [(rec.id, [self.asset_file(rec)])], self._delete_assets, report)

    def _remove_assets(self, created_before: datetime, report: Report) -> None:
        while True:
            page = self.store.unreferenced_assets(created_before, limit=PAGE)
            before = len(report.assets)
            self._delete("asset", [(a.id, [self.asset_file(a)]) for a in page], self._delete_assets, report)
            if len(page) < PAGE or len(report.assets) == before:
                return

    # ------------------------------------------------------------------------------------------ bytes
    def data_bytes(self) -> int:
        """What outputs/, batches/ and assets/ hold (file sizes, each hard-linked file counted once)."""
        return tree_bytes(self.dirs["outputs"], self.dirs["batches"], self.dirs["assets"])

    def _enforce_bytes(self, limit: int, grace: datetime, report: Report) -> None:
        total = self.data_bytes()
        after = None
        while total > limit:
            page = self.store.finished_jobs(limit=PAGE, after=after)
            if not page:
                break
            chosen, estimate = [], 0
            for job in page:     # the oldest, until their outputs cover what is over (estimated before removing)
                chosen.append(job)
                estimate += tree_bytes(*self._job_paths(job))
                if estimate >= total - limit:
                    break
            after = (chosen[-1].finished_at, chosen[-1].id)
            total -= self._delete_jobs(chosen, report)
            total -= self._remove_empty_batches(grace, report)
        assets = self.store.unreferenced_assets(grace, limit=PAGE) if total > limit else []
        for rec in assets:     # oldest first, one at a time: only as many as needed
            total -= self._delete_asset(rec, report)
            if total <= limit:
                break
        report.data_bytes = max(total, 0)
        report.over_limit = total > limit


# ------------------------------------------------------------------------------------------------ janitor
class Janitor:
    """A thread that runs ``policy.run_once()`` at start and then every ``interval_s`` (default the settings'
    retention_interval_s) until ``stop()``. One log line per run that removed something; an exception of a run
    is logged and the next run comes as planned."""

    def __init__(self, policy: RetentionPolicy, interval_s: float | None = None):
        self.policy = policy
        self.interval_s = float(policy.settings.retention_interval_s if interval_s is None else interval_s)
        if not self.interval_s > 0:
            raise ValueError(f"Janitor: interval_s must be > 0, got {interval_s!r}")
        self.runs = 0              # runs attempted
        self.failures = 0          # runs that raised
        self.last_report: Report | None = None
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None

    @classmethod
    def for_service(cls, store: Store, settings: Settings) -> Janitor:
        return cls(RetentionPolicy(store, settings))

    def start(self) -> Janitor:
        if self._thread is not None:
            raise RuntimeError("Janitor: already started")
        self._thread = threading.Thread(target=self._loop, name="retention", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Stop after the run in progress (if any); waits at most ``timeout`` seconds for it."""
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def run(self) -> Report | None:
        """One run as the thread does it: the report, or None when it raised (logged)."""
        self.runs += 1
        try:
            report = self.policy.run_once()
        except Exception:
            self.failures += 1
            log.exception("retention: the run failed; the next one is in %.0f s", self.interval_s)
            return None
        self.last_report = report
        if report.removed:
            log.info("retention: %s", report.summary())
        if report.over_limit:
            log.warning("retention: data still over max_data_bytes (%s of %s): the rest is queued or running "
                        "work and assets that jobs name", human_bytes(report.data_bytes or 0),
                        human_bytes(self.policy.settings.max_data_bytes or 0))
        return report

    def _loop(self) -> None:
        while not self._stopping.is_set():
            self.run()
            if self._stopping.wait(self.interval_s):
                return


# ------------------------------------------------------------------------------------------------ disk
def disk_refusal(settings: Settings) -> str | None:
    """None while the file system of ``settings.data_dir`` has at least ``min_free_bytes`` free (0: always);
    else one line for the client (HTTP 507): the free space, the limit, the setting and what to do."""
    limit = settings.min_free_bytes
    if limit <= 0:
        return None
    where = Path(settings.data_dir)
    while not where.exists() and where != where.parent:   # not created yet: the file system it will be on
        where = where.parent
    try:
        free = shutil.disk_usage(where).free
    except OSError as e:
        log.warning("retention: cannot read the free space of %s: %s", where, e)
        return None
    if free >= limit:
        return None
    return (f"the service's disk is nearly full: {human_bytes(free)} ({free} bytes) free on the file system of "
            f"its data directory, under the {human_bytes(limit)} ({limit} bytes) HAIRLOOK_MIN_FREE_BYTES asks "
            f"for; new work is refused until space is freed (the operator can remove finished jobs, lower "
            f"HAIRLOOK_RETENTION_DAYS or set HAIRLOOK_MAX_DATA_BYTES) or the limit is lowered")
