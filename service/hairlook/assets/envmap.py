"""Lat-long environment maps: the path through the access policy and the header against the budget.

hairpt decodes the whole map into float32 channels plus one float4 per texel, so a small, highly compressed file
can declare an image that needs gigabytes. ``check_environment_map`` reads only the header (OpenImageIO) and
refuses a map whose decoded size, width x height x (4 x channels + 16) bytes, exceeds the budget's
max_asset_bytes, before hairpt sees it.
"""

from __future__ import annotations

import os
from pathlib import Path

from hairlook.assets.access import AccessPolicy, resolve_asset_path
from hairlook.errors import AssetError
from hairlook.schema.limits import Budget, budget_or_default

__all__ = ["check_environment_map"]


def check_environment_map(value: str | os.PathLike, base_dir: str | os.PathLike | None = None,
                          policy: AccessPolicy | None = None, budget: Budget | None = None, *,
                          field: str = "scene.environment.file") -> Path:
    """The real path of a usable environment map (``value`` as written in the job, relative to ``base_dir``).

    Raises AssetError naming the field, the value and what is allowed when the path is refused by the policy, is
    not a regular file, is larger than max_asset_bytes, is not an image OpenImageIO can read, or declares more
    texels than the budget allows once decoded."""
    import OpenImageIO as oiio

    budget = budget_or_default(budget)
    where = f"{field} = {os.fspath(value)!r}"
    real = resolve_asset_path(value, base_dir, policy, field=field, max_bytes=budget.max_asset_bytes,
                              what="environment map")
    inp = oiio.ImageInput.open(str(real))
    if inp is None:
        msg = " ".join(oiio.geterror().split())[:300]
        raise AssetError(f"{where}: {real} is not an image OpenImageIO can read ({msg or 'unknown format'})")
    try:
        spec = inp.spec()
        w, h, nc = int(spec.width), int(spec.height), int(spec.nchannels)
    finally:
        inp.close()
    if w < 1 or h < 1 or nc < 1 or w >= 2**31 or h >= 2**31:
        raise AssetError(f"{where}: {real} declares a {w} x {h} image of {nc} channel(s); a map needs at least one "
                         "texel and one channel")
    decoded = w * h * (4 * nc + 16)
    if decoded > budget.max_asset_bytes:
        raise AssetError(f"{where}: the {w} x {h} map of {nc} channel(s) needs {decoded} bytes decoded, more than "
                         f"the limit of {budget.max_asset_bytes} (HAIRLOOK_MAX_ASSET_BYTES)")
    return real
