"""Limits on untrusted input: the one budget of points and bytes, and bounded reading of input files.

Every job and asset may come from a stranger (over HTTP), so nothing is allocated or read before its size is known
to fit:

* ``Budget`` holds the limits (an entry point makes it with ``Budget.from_settings(settings)``: ``max_points``,
  ``max_points_cap``, ``max_job_points``, ``max_asset_bytes``, ``max_job_bytes``; a loader given none uses the
  defaults of ``Budget()``, never the environment). Loaders call ``point_limit`` / ``check_points``
  with the counts a header or a source declares, before any array of that size exists, and ``charge_points``
  with what they return (the job total, when ``max_job_points`` is set and one Budget is passed to every loader of
  a job).
* ``open_regular`` / ``read_limited`` open a path without blocking (O_NONBLOCK: a FIFO cannot stall the open),
  refuse anything but a regular file (FIFOs, devices such as /dev/zero, directories, sockets) from fstat of the
  opened descriptor, refuse a file larger than the limit from its size, and read at most limit + 1 bytes (a file
  that grows, or a /proc file whose size reads 0, cannot push more through).

Problems raise ``InputRefused`` (a ValueError) with the reason only; callers prefix the field or file they were
reading and convert it to their own error type (JobError, AssetError).
"""

from __future__ import annotations

import os
import stat
from dataclasses import dataclass, field, replace
from typing import BinaryIO

from hairlook.config import Settings
from hairlook.errors import AssetError

__all__ = ["Budget", "InputRefused", "file_kind", "open_regular", "read_limited"]


class InputRefused(ValueError):
    """An input file cannot be read within the limits; the message is the reason (without the file name)."""


def file_kind(mode: int) -> str:
    """Words for what a stat mode is ('a regular file', 'a FIFO (named pipe)', ...)."""
    for test, name in ((stat.S_ISREG, "a regular file"), (stat.S_ISDIR, "a directory"),
                       (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"), (stat.S_ISLNK, "a symbolic link")):
        if test(mode):
            return name
    return "not a regular file"


def _size_text(n: int) -> str:
    for unit, scale in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n >= scale:
            return f"{n} bytes ({n / scale:.1f} {unit})"
    return f"{n} bytes"


def open_regular(path: str | os.PathLike, max_bytes: int | None, *, nofollow: bool = False,
                 limit_name: str = "max_asset_bytes") -> tuple[BinaryIO, int]:
    """Open ``path`` for reading if it is a regular file of at most ``max_bytes`` (None: any size).

    Returns (binary file object, size from fstat). Raises InputRefused. ``nofollow`` refuses a symbolic link as
    the last component (for paths already resolved by an access check)."""
    text = os.fspath(path)
    if not text or "\0" in text:
        raise InputRefused("an empty path or a path with a NUL character cannot name a file")
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOCTTY", 0)
    if nofollow:
        flags |= getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(text, flags)
    except OSError as e:
        raise InputRefused(str(e.strerror or e)) from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise InputRefused(f"it is {file_kind(st.st_mode)}, not a regular file; only regular files are read")
        if max_bytes is not None and st.st_size > max_bytes:
            raise InputRefused(f"{_size_text(st.st_size)}, more than the limit of {_size_text(max_bytes)} "
                               f"({limit_name})")
        f = os.fdopen(fd, "rb", buffering=0)
    except BaseException:
        os.close(fd)
        raise
    return f, int(st.st_size)


def read_limited(path: str | os.PathLike, max_bytes: int, *, nofollow: bool = False,
                 limit_name: str = "max_asset_bytes") -> bytes:
    """The bytes of the regular file ``path`` if it holds at most ``max_bytes`` (size checked before reading; at
    most max_bytes + 1 bytes are read). Raises InputRefused."""
    f, _ = open_regular(path, max_bytes, nofollow=nofollow, limit_name=limit_name)
    with f:
        try:
            data = read_at_most(f, max_bytes + 1)
        except OSError as e:
            raise InputRefused(str(e.strerror or e)) from None
    if len(data) > max_bytes:
        raise InputRefused(f"more than the limit of {_size_text(max_bytes)} ({limit_name}) (the file grew while "
                           "it was read, or its size is not known in advance)")
    return data


def read_at_most(f: BinaryIO, n: int) -> bytes:
    """Up to ``n`` bytes from ``f`` (fewer at end of file), in chunks so nothing larger than needed is allocated."""
    chunks, left = [], n
    while left > 0:
        chunk = f.read(min(left, 1 << 24))
        if not chunk:
            break
        chunks.append(chunk)
        left -= len(chunk)
    return b"".join(chunks)


@dataclass
class Budget:
    """Limits of one job's inputs, checked before allocation. ``Budget.from_settings(s)`` takes them from a
    Settings (the entry points: CLI, app factory, worker); pass one Budget to every loader of a job so that
    ``max_job_points`` counts the job's total (``fresh()`` gives an uncharged copy for the next job)."""

    max_points: int = 10_000_000
    max_points_cap: int = 500_000_000
    max_job_points: int | None = None
    max_asset_bytes: int = 1 << 30
    max_job_bytes: int = 16 << 20
    used_points: int = field(default=0, compare=False)

    @classmethod
    def from_settings(cls, s: Settings) -> Budget:
        return cls(max_points=s.max_points, max_points_cap=max(s.max_points_cap, 1), max_job_points=s.max_job_points,
                   max_asset_bytes=s.max_asset_bytes, max_job_bytes=s.max_job_bytes)

    def fresh(self) -> Budget:
        """These limits with nothing charged yet: one per job."""
        return replace(self, used_points=0)

    def point_limit(self, requested: int | None, name: str) -> int:
        """The point limit of one asset: a source's ?max_points=N (at most max_points_cap), else max_points."""
        if requested is None:
            return self.max_points
        requested = int(requested)
        if requested > self.max_points_cap:
            raise AssetError(f"{name}: max_points={requested} is above the largest allowed, {self.max_points_cap} "
                             "(HAIRLOOK_MAX_POINTS_CAP)")
        return requested

    def check_points(self, n: int, name: str, limit: int | None = None, what: str = "points",
                     hint: str = "raise the limit with ?max_points=N") -> None:
        """Raise AssetError if an asset of ``n`` points is over its ``limit`` (default max_points) or would take
        the job over max_job_points. Call it with declared counts, before allocating."""
        limit = self.max_points if limit is None else limit
        if n > limit:
            raise AssetError(f"{name}: absurd {what} count {n} (limit {limit}); {hint}")
        if self.max_job_points is not None and self.used_points + n > self.max_job_points:
            raise AssetError(f"{name}: {n} {what} would bring the job to {self.used_points + n}, above the job's "
                             f"limit of {self.max_job_points} (HAIRLOOK_MAX_JOB_POINTS)")

    def charge_points(self, n: int) -> None:
        """Count ``n`` points of a loaded asset towards the job total."""
        self.used_points += int(n)

    def check_bytes(self, n: int, name: str, what: str = "bytes") -> None:
        """Raise AssetError if ``n`` bytes (of a file, or of the arrays a file declares) exceed max_asset_bytes."""
        if n > self.max_asset_bytes:
            raise AssetError(f"{name}: {what} {_size_text(n)}, more than the limit of "
                             f"{_size_text(self.max_asset_bytes)} (HAIRLOOK_MAX_ASSET_BYTES)")


def budget_or_default(budget: Budget | None) -> Budget:
    """``budget``, or the default limits of ``Budget()`` (the library never reads the environment)."""
    return Budget() if budget is None else budget
