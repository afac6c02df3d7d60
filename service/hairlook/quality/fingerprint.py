"""The renderer's fingerprint: what a cached reference render depends on besides its job (``hairlook trade``'s
reference cache, ``hairlook bench peer``'s reference key)."""

from __future__ import annotations

import hashlib
from pathlib import Path


def renderer_fingerprint(exe: str) -> str:
    """Hash input for the cache: the hairpt binary and the compiled shaders next to it."""
    h = hashlib.sha256()
    p = Path(exe)
    files = [p] + sorted((p.parent / "shaders").glob("*.spv")) if (p.parent / "shaders").is_dir() else [p]
    for f in files:
        try:
            st = f.stat()
            h.update(f"{f.name}:{st.st_size}:{int(st.st_mtime)}".encode())
        except OSError:
            pass
    return h.hexdigest()


__all__ = ["renderer_fingerprint"]
