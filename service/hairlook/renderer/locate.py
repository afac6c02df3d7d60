"""Where the hairpt binary is: $HAIRLOOK_HAIRPT (exactly that file), else <checkout>/build/hairpt, else PATH."""

from __future__ import annotations

import os
import shutil

from hairlook.config import settings, source_checkout
from hairlook.renderer.errors import RendererNotFound

NOT_FOUND = ("hairpt renderer not found: set HAIRLOOK_HAIRPT, build it into build/hairpt (make build), "
             "or put hairpt on PATH")


def _executable(path: str) -> bool:
    return os.path.isfile(path) and os.access(path, os.X_OK)


def find_hairpt() -> str | None:
    """The renderer binary, or None. A HAIRLOOK_HAIRPT that names no executable file gives None (no search:
    an explicit choice is never silently replaced by another binary)."""
    named = settings().hairpt
    if named:
        return named if _executable(named) else None
    root = source_checkout()
    if root is not None and _executable(str(root / "build" / "hairpt")):
        return str(root / "build" / "hairpt")
    return shutil.which("hairpt")


def not_found_message() -> str:
    named = settings().hairpt
    if named:
        return f"hairpt renderer not found: HAIRLOOK_HAIRPT={named!r} is not an executable file"
    return NOT_FOUND


def require_hairpt() -> str:
    exe = find_hairpt()
    if exe is None:
        raise RendererNotFound(not_found_message())
    return exe
