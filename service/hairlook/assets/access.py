"""File-access policy of the asset loaders: which files a job may make the service read.

A local CLI may read any path; a service reading jobs from strangers restricts them to a few folders. Every
asset path (``file:`` groom and mesh sources, environment maps, USD sublayers / references / payloads) goes
through ``resolve_asset_path``, which

* resolves a relative path against the job's folder (``base_dir``),
* under a restricted policy (``AccessPolicy(roots=...)``, or ``Settings.asset_roots``) refuses absolute paths
  outside the roots, ``..`` leading out of them and symbolic links resolving outside them (the check is made
  on the real path, the one that is then opened),
* refuses anything but a regular file, under every policy (FIFOs, devices such as /dev/zero, directories,
  sockets), and files larger than a byte limit when one is given,

and returns the real path. The error (AssetError) names the field, the value as written and what is allowed.

``policy=None`` means unrestricted: the library never reads the environment. The entry points make the policy and
pass it down: the CLI ``AccessPolicy.from_settings(settings)`` (HAIRLOOK_ASSET_ROOTS), the service and its workers
``hairlook.worker.service_policy(settings)`` (the data folder's assets and the asset roots) to every loader of a
job they read.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from hairlook.config import Settings
from hairlook.errors import AssetError
from hairlook.schema.limits import file_kind

__all__ = ["UNRESTRICTED", "AccessPolicy", "policy_or_default", "resolve_asset_path"]


def _real(p: str) -> str:
    return os.path.realpath(p)


def _inside(path: str, root: str) -> bool:
    return path == root or path.startswith(root.rstrip(os.sep) + os.sep)


@dataclass(frozen=True)
class AccessPolicy:
    """Where asset files may be read from: ``roots`` None = anywhere (a local CLI), else only inside these folders
    (stored as real paths: symbolic links resolved)."""

    roots: tuple[str, ...] | None = None

    @classmethod
    def anywhere(cls) -> AccessPolicy:
        return cls(None)

    @classmethod
    def within(cls, roots: Iterable[str | os.PathLike]) -> AccessPolicy:
        """Only inside ``roots`` (folders; resolved to real paths now). An empty list allows nothing."""
        out = []
        for r in roots:
            text = os.fspath(r)
            if not text or "\0" in text:
                raise ValueError(f"asset root {text!r} is not a folder path")
            out.append(_real(os.path.abspath(text)))
        return cls(tuple(dict.fromkeys(out)))

    @classmethod
    def from_settings(cls, s: Settings) -> AccessPolicy:
        roots = s.asset_roots
        return cls.anywhere() if roots is None else cls.within(roots)

    @property
    def restricted(self) -> bool:
        return self.roots is not None

    def allows(self, real_path: str | os.PathLike) -> bool:
        """Whether a real (resolved) path lies inside the roots."""
        if self.roots is None:
            return True
        p = os.fspath(real_path)
        return any(_inside(p, r) for r in self.roots)

    def describe(self) -> str:
        if self.roots is None:
            return "any path"
        if not self.roots:
            return "no path (the policy has no roots)"
        return "paths inside " + ", ".join(self.roots)


UNRESTRICTED = AccessPolicy()


def policy_or_default(policy: AccessPolicy | None) -> AccessPolicy:
    return UNRESTRICTED if policy is None else policy


def _where(field: str | None, value: str) -> str:
    return f"{field} = {value!r}" if field else repr(value)


def resolve_asset_path(value: str | os.PathLike, base_dir: str | os.PathLike | None = None,
                       policy: AccessPolicy | None = None, *, field: str | None = None,
                       max_bytes: int | None = None, what: str = "asset file") -> Path:
    """The real path of the regular file an asset path names, checked against ``policy``.

    ``value``: the path as written in the job (a ``file:`` source's path, an environment map, a USD layer's asset
    path made absolute); relative paths resolve against ``base_dir`` (the job's folder; default the current
    folder). ``field`` (e.g. 'scene.grooms.0.source') and ``what`` only word the error. ``max_bytes``: refuse a
    larger file (from its size; nothing is read). Raises AssetError naming the field, the value and what is
    allowed; the file is not opened (stat only), so a FIFO cannot block."""
    policy = policy_or_default(policy)
    text = os.fspath(value)
    where = _where(field, text)
    allowed = policy.describe()
    if not text or "\0" in text:
        raise AssetError(f"{where}: not a usable path (empty, or holding a NUL character)")
    base = os.path.abspath(os.fspath(base_dir) if base_dir is not None else ".")
    joined = os.path.join(base, text)          # an absolute value replaces the base
    lexical = os.path.normpath(joined)
    real = _real(joined)
    if not policy.allows(real):
        # The real path decides; the wording says why it lies outside. The folder the path names, resolved:
        folder_ok = policy.allows(_real(os.path.dirname(lexical)))
        if ".." in Path(text).parts and not folder_ok:
            reason = "'..' leads outside the allowed asset roots"
        elif os.path.isabs(text) and not folder_ok:
            reason = "the path lies outside the allowed asset roots"
        elif not folder_ok:
            reason = f"resolved against {base}, it lies outside the allowed asset roots"
        else:
            reason = "resolves through a symbolic link to a file outside the allowed asset roots"
        raise AssetError(f"{where}: {reason}; allowed: {allowed}")
    try:
        st = os.stat(real)
    except OSError as e:
        raise AssetError(f"{where}: cannot read {what} {lexical}: {e.strerror or e}") from None
    if not stat.S_ISREG(st.st_mode):
        raise AssetError(f"{where}: {lexical} is {file_kind(st.st_mode)}; only regular files are read")
    if max_bytes is not None and st.st_size > max_bytes:
        raise AssetError(f"{where}: {lexical} is {st.st_size} bytes, more than the limit of {max_bytes} "
                         "(HAIRLOOK_MAX_ASSET_BYTES)")
    return Path(real)
