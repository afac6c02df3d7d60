"""Numeric guards shared by the loaders: float32 casts that name the asset and the value, and no numpy warnings.

Loaders compute in float64 and store float32. A value float64 holds but float32 cannot (|x| > 3.4e38) would
become Infinity with a RuntimeWarning on stderr; ``to_float32`` instead raises one AssetError naming the asset,
the array, the element and the value. ``quiet_numpy`` runs a loader with numpy's floating-point warnings off
(every result is checked explicitly instead).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from hairlook.errors import AssetError

F = TypeVar("F", bound=Callable[..., Any])

FLOAT32_MAX = float(np.finfo(np.float32).max)


def quiet_numpy(fn: F) -> F:
    """Decorator: run ``fn`` under np.errstate(all='ignore') (no RuntimeWarning reaches stderr)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with np.errstate(all="ignore"):
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


def to_float32(a: Any, name: str, what: str = "point", nonneg: bool = False) -> np.ndarray:
    """``a`` as a float32 array, or AssetError naming ``name`` (the asset) and the first element that is not
    finite or does not fit float32 (``what`` words the element: 'point', 'radius', 'vertex', ...)."""
    src = np.asarray(a)
    with np.errstate(all="ignore"):
        out = src.astype(np.float32)
    if out.size == 0:
        return out
    fine = bool(np.isfinite(out).all()) and (not nonneg or not (out < 0).any())
    if fine:                                   # the common case: one pass, no per-row reduction
        return out
    flat = out.reshape(out.shape[0], -1) if out.ndim > 1 else out.reshape(-1, 1)
    ok = np.isfinite(flat).all(axis=1)
    if nonneg:
        ok &= (flat >= 0).all(axis=1)
    if not ok.all():
        i = int(np.flatnonzero(~ok)[0])
        orig = np.asarray(src.reshape(flat.shape[0], -1)[i], np.float64)
        shown = orig.tolist() if orig.size > 1 else float(orig[0])
        if np.isfinite(orig).all() and (np.abs(orig) > FLOAT32_MAX).any():
            raise AssetError(f"{name}: {what} {i} = {shown} exceeds the float32 range (|x| <= {FLOAT32_MAX:.4g})")
        if not np.isfinite(orig).all():
            raise AssetError(f"{name}: {what} {i} is not finite (NaN/Inf): {shown}")
        raise AssetError(f"{name}: {what} {i} is negative ({shown}); it must be >= 0")
    return out
