"""The SAH count-median BVH input order: the native library gives the numpy reference's permutation."""

import numpy as np
import pytest

from hairlook.assets.grooms import builtin_groom
from hairlook.prepare import pipeline as prepare
from hairlook.prepare.bvh_order import sah_median_order, sah_median_order_native, sah_median_order_numpy


def _boxes(n, seed, kind):
    rng = np.random.default_rng(seed)
    c = rng.random((n, 3))
    e = rng.random((n, 3)) * 0.05
    if kind == "ties":          # centroids on a coarse grid: many equal keys per axis
        c = np.round(c * 4) / 4
    elif kind == "dup":         # whole boxes repeated
        c = c[rng.integers(0, max(1, n // 4), n)]
        e = e[rng.integers(0, max(1, n // 4), n)]
    elif kind == "flat":        # zero-extent boxes (points) and boxes flat on one axis
        e[::2] = 0.0
        e[1::3, 1] = 0.0
    elif kind == "same":        # every box the same: all costs tie, every sort a tie
        c[:] = 0.5
        e[:] = 0.1
    elif kind == "signed0":     # -0.0 and +0.0 centroids (equal keys)
        c[:, 0] = 0.0
        e[:, 0] = 0.0
        c[::2, 0] = -0.0
    elif kind == "wide":        # very different scales per axis
        c *= np.array([1e-6, 1.0, 1e6])
        e *= np.array([1e-6, 1.0, 1e6])
    return c - e, c + e


SIZES = [1, 2, 3, 4, 5, 6, 7, 8, 9, 15, 16, 17, 31, 33, 100, 257, 1001, 4097, 10_001]
KINDS = ["random", "ties", "dup", "flat", "same", "signed0", "wide"]


def test_numpy_small_sizes_are_identity():
    for n in (0, 1, 2):
        lo, hi = _boxes(n, 0, "random")
        assert np.array_equal(sah_median_order_numpy(lo, hi), np.arange(n))


@pytest.mark.parametrize("kind", KINDS)
def test_native_matches_numpy(kind):
    for i, n in enumerate(SIZES):
        lo, hi = _boxes(n, 100 + i, kind)
        ref = sah_median_order_numpy(lo, hi)
        for threads in (1, 2):
            got = sah_median_order_native(lo, hi, threads=threads)
            assert got is not None and got.dtype == np.int64
            assert np.array_equal(got, ref), (kind, n, threads)


@pytest.mark.parametrize("n", [40_000, 70_001, 150_003])
def test_native_matches_numpy_large(n):
    """Sizes past the native code's compact-problem size (8 k boxes) and its two-thread limit (32 k boxes), so the
    breadth-first levels and both threads run."""
    lo, hi = _boxes(n, n, "ties" if n % 2 else "random")
    ref = sah_median_order_numpy(lo, hi)
    for threads in (1, 2):
        assert np.array_equal(sah_median_order_native(lo, hi, threads=threads), ref), (n, threads)


def test_native_matches_numpy_on_a_groom():
    """Real segment boxes (float32 points widened by radii, in float64), as build_groom makes them."""
    g = builtin_groom("curly", strands=300, segments=24, seed=5)
    first, _ = prepare.groom_segments(g)
    p, r = g.points.astype(np.float64), g.radius.astype(np.float64)
    lo = np.minimum(p[first] - r[first, None], p[first + 1] - r[first + 1, None])
    hi = np.maximum(p[first] + r[first, None], p[first + 1] + r[first + 1, None])
    assert np.array_equal(sah_median_order_native(lo, hi), sah_median_order_numpy(lo, hi))


def test_native_falls_back_on_nan():
    lo, hi = _boxes(50, 1, "random")
    lo[7, 1] = np.nan
    assert sah_median_order_native(lo, hi) is None
    assert sah_median_order(lo, hi).shape == (50,)


def test_prepare_reexports_the_order():
    assert prepare.sah_median_order is sah_median_order


def _check_count_median_splits(lo, hi, perm):
    """Every range of the implied tree (the middle-of-the-range splits) is split into ceil(n/2) | rest along some
    axis: the left part holds ceil(n/2) boxes of smallest (centroid, index) along that axis."""
    cen = (lo + hi)[perm]
    idx = np.asarray(perm)
    stack = [(0, len(perm))]
    while stack:
        s, e = stack.pop()
        if e - s <= 2:
            continue
        m = s + (e - s + 1) // 2
        ok = False
        for a in range(3):
            key = np.lexsort((idx[s:e], cen[s:e, a]))   # (centroid, index) order inside the range
            if np.array_equal(np.sort(key[: m - s]), np.arange(m - s)):
                ok = True
                break
        assert ok, (s, e)
        stack += [(s, m), (m, e)]


@pytest.mark.parametrize("impl", ["numpy", "native"])
def test_every_split_is_a_count_median(impl):
    f = sah_median_order_numpy if impl == "numpy" else sah_median_order_native
    for i, (n, kind) in enumerate([(3, "random"), (17, "ties"), (1000, "random"), (2049, "flat"), (5003, "dup")]):
        lo, hi = _boxes(n, 7 + i, kind)
        perm = f(lo, hi)
        assert np.array_equal(np.sort(perm), np.arange(n))
        _check_count_median_splits(lo, hi, perm)


def test_auto_is_sah_at_every_size_natively(monkeypatch):
    g = builtin_groom("straight", strands=40, segments=8, seed=1)
    monkeypatch.setattr(prepare, "SAH_AUTO_MAX_BOXES", 10)   # the numpy limit must not apply natively
    pg = prepare.build_groom(g, np.arange(g.num_strands), order="auto")
    assert pg["segment_order"] == "sah" and pg["segment_order_impl"] == "native"
    monkeypatch.setattr(prepare, "native_available", lambda: False)
    pg = prepare.build_groom(g, np.arange(g.num_strands), order="auto")
    assert pg["segment_order"] == "morton" and pg["segment_order_impl"] is None
