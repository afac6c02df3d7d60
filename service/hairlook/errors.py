"""Exception types shared by the hairlook Python modules."""

import os


class AssetError(ValueError):
    """An input asset (hair file, OBJ mesh, environment map, builtin spec) cannot be used.

    The message always names the asset (file path or source string) and the problem.
    """


HAIRPT_NOT_FOUND = ("hairpt renderer not found: set HAIRLOOK_HAIRPT, build it into build/hairpt (make build), "
                    "or put hairpt on PATH")


def hairpt_not_found() -> str:
    """Why no renderer was found: a HAIRLOOK_HAIRPT that names no executable file, or none at all."""
    env = os.environ.get("HAIRLOOK_HAIRPT")
    if env:
        return f"hairpt renderer not found: HAIRLOOK_HAIRPT={env!r} is not an executable file"
    return HAIRPT_NOT_FOUND


class RendererNotFound(RuntimeError):
    """No hairpt binary to run (the CLI exits with EXIT_NO_RENDERER)."""

    def __init__(self, message: str | None = None):
        super().__init__(message or hairpt_not_found())
