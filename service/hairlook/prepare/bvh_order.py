"""The SAH count-median BVH input order (geometry.segment_order "sah"): native library, numpy reference.

lavapipe (Mesa <= 25.0) builds its BVH by splitting the input index range [first, last] at (first + last) / 2, the
left child taking ceil(n / 2) items, with no sorting: the input order is the tree. ``sah_median_order`` orders
boxes so that this tree is a count-balanced binary tree with SAH-chosen axes.

Two implementations of the same permutation (bit for bit: same stable sorts, same float64 arithmetic in the same
order, same tie-breaking):

* native: ``libhairlook_order.so`` (renderer_cpp/src/bvh_order.cpp, built next to hairpt), through ctypes;
  found as $HAIRLOOK_ORDER_LIB (hairlook.config), else next to $HAIRLOOK_HAIRPT, else <checkout>/build or
  <checkout>/build-portable, else next to hairpt on PATH;
* ``sah_median_order_numpy``: the reference, level by level with numpy; used when the library is absent (or the
  input has NaN, or more than 2^32 - 1 boxes). About 13 us a box, so ``segment_order: auto`` uses it only up to
  prepare.SAH_AUTO_MAX_BOXES boxes (Morton above); natively at every size.
"""

from __future__ import annotations

import ctypes
import os
import shutil
from pathlib import Path

import numpy as np

from hairlook.config import settings, source_checkout

LIB_NAME = "libhairlook_order.so"
ABI_VERSION = 1

_lib: ctypes.CDLL | None = None
_lib_path: str | None = None
_searched = False


def _candidates() -> list[Path]:
    cfg = settings()
    if cfg.order_lib:
        return [Path(cfg.order_lib)]  # an explicit library is the only one tried
    out = []
    if cfg.hairpt:                  # the library is built next to the renderer
        out.append(Path(cfg.hairpt).resolve().parent / LIB_NAME)
    root = source_checkout()
    if root is not None:
        out += [root / "build" / LIB_NAME, root / "build-portable" / LIB_NAME]
    which = shutil.which("hairpt")
    if which:
        out.append(Path(which).resolve().parent / LIB_NAME)
    return out


def _load() -> ctypes.CDLL | None:
    global _lib, _lib_path, _searched
    if _searched:
        return _lib
    _searched = True
    for p in _candidates():
        if not p.is_file():
            continue
        try:
            lib = ctypes.CDLL(str(p))
            lib.hairlook_order_abi_version.restype = ctypes.c_int
            lib.hairlook_order_abi_version.argtypes = []
            if lib.hairlook_order_abi_version() != ABI_VERSION:
                continue
            f = lib.hairlook_sah_median_order
            f.restype = ctypes.c_int
            f.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p, ctypes.c_int]
        except (OSError, AttributeError):
            continue
        _lib, _lib_path = lib, str(p)
        break
    return _lib


def native_library() -> str | None:
    """Path of the native order library in use, or None (numpy fallback)."""
    _load()
    return _lib_path


def native_available() -> bool:
    return _load() is not None


def order_implementation() -> str:
    """"native" or "numpy": which implementation sah_median_order runs (for NaN-free input)."""
    return "native" if native_available() else "numpy"


def _threads() -> int:
    n = settings().order_threads
    if n:
        return n
    return 2 if (os.cpu_count() or 1) >= 2 else 1


def sah_median_order_native(lo: np.ndarray, hi: np.ndarray, threads: int | None = None) -> np.ndarray | None:
    """The order from the native library; None when it is absent or cannot take this input."""
    lib = _load()
    lo = np.ascontiguousarray(lo, np.float64)
    hi = np.ascontiguousarray(hi, np.float64)
    n = lo.shape[0]
    if lib is None or lo.shape != (n, 3) or hi.shape != (n, 3) or n >= 2**32:
        return None
    if np.isnan(lo).any() or np.isnan(hi).any():
        return None
    out = np.empty(n, np.int64)
    rc = lib.hairlook_sah_median_order(lo.ctypes.data, hi.ctypes.data, n, out.ctypes.data,
                                       _threads() if threads is None else int(threads))
    return out if rc == 0 else None


def sah_median_order(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Order (int64[n]) of boxes [lo, hi] (n x 3) whose middle-of-the-index-range splits follow a count-balanced
    binary tree with SAH-chosen axes (see sah_median_order_numpy): the native library when found, else numpy."""
    r = sah_median_order_native(lo, hi)
    return r if r is not None else sah_median_order_numpy(lo, hi)


def sah_median_order_numpy(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Order (int64[n]) of boxes [lo, hi] whose middle-of-the-index-range splits follow a count-balanced
    binary tree with SAH-chosen axes.

    lavapipe (Mesa <= 25.0) builds its BVH by splitting the input index range [first, last] at
    (first + last) / 2, the left child taking ceil(n / 2) items, with no sorting. This builds that tree top-down
    in the input order itself: each range is split into its ceil(n / 2) boxes with the smallest centroid along
    one axis and the rest, the axis being the one whose split minimises SA(left) n_left + SA(right) n_right.
    Level by level with numpy: per axis a list of the boxes sorted along that axis inside each range, split by
    an O(n) stable partition (no sort after the first), so a level costs O(n) and the whole order O(n log n)."""
    n = lo.shape[0]
    if n <= 2:
        return np.arange(n, dtype=np.int64)
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    cen = lo + hi
    lists = [np.argsort(cen[:, a], kind="stable").astype(np.int64) for a in range(3)]
    lo_pad = np.vstack([lo, lo[:1]])
    hi_pad = np.vstack([hi, hi[:1]])
    starts, ends = np.array([0], np.int64), np.array([n], np.int64)
    pos = np.arange(n, dtype=np.int64)
    while True:
        sizes = ends - starts
        active = np.nonzero(sizes > 1)[0]
        if active.size == 0:
            break
        mids = starts + (sizes + 1) // 2
        rid = np.repeat(np.arange(sizes.shape[0], dtype=np.int64), sizes)
        # SAH cost of the count-median split of every active range along each axis
        idx = np.stack([starts[active], mids[active], ends[active]], axis=1).ravel()
        nl = (mids - starts)[active].astype(np.float64)
        nr = (ends - mids)[active].astype(np.float64)
        cost = np.empty((3, active.size))
        for a in range(3):
            L = np.append(lists[a], n)
            mn = np.minimum.reduceat(lo_pad[L], idx, axis=0)
            mx = np.maximum.reduceat(hi_pad[L], idx, axis=0)
            e = np.maximum(mx - mn, 0.0)
            area = e[:, 0] * e[:, 1] + e[:, 1] * e[:, 2] + e[:, 2] * e[:, 0]
            cost[a] = area[0::3] * nl + area[1::3] * nr
        axis = np.zeros(sizes.shape[0], np.int64)
        axis[active] = np.argmin(cost, axis=0)
        # which boxes go left: the first ceil(n/2) of the range in the chosen axis' list (size-1 ranges: all)
        is_left = np.zeros(n, bool)
        in_left = pos < mids[rid]
        for a in range(3):
            m = in_left & (axis[rid] == a)
            is_left[lists[a][m]] = True
        # stable partition of every list into (left, right) inside each range
        for a in range(3):
            L = lists[a]
            f = is_left[L]
            cl = np.cumsum(f) - f
            lrank = cl - cl[starts[rid]]
            rrank = (pos - starts[rid]) - lrank
            new_pos = np.where(f, starts[rid] + lrank, mids[rid] + rrank)
            out = np.empty_like(L)
            out[new_pos] = L
            lists[a] = out
        ns = np.stack([starts, mids], axis=1).ravel()
        ne = np.stack([mids, ends], axis=1).ravel()
        keep = ne > ns
        starts, ends = ns[keep], ne[keep]
    return lists[0]
