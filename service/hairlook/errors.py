"""Exception types shared by the hairlook Python modules (the renderer's own failures: hairlook.renderer)."""


class AssetError(ValueError):
    """An input asset (hair file, OBJ mesh, environment map, builtin spec) cannot be used.

    The message always names the asset (file path or source string) and the problem.
    """
