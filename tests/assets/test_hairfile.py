import struct

import numpy as np
import pytest

from hairlook.assets.grooms import builtin_groom, load_groom
from hairlook.assets.hairfile import HEADER_SIZE, parse_hair, read_hair, write_groom, write_hair
from hairlook.errors import AssetError


def _strands(seg_counts, seed=0):
    rng = np.random.default_rng(seed)
    seg = np.asarray(seg_counts, np.uint16)
    n = int(seg.astype(int).sum() + len(seg))
    return seg, rng.normal(size=(n, 3)).astype(np.float32)


def test_round_trip_all_arrays(tmp_path):
    seg, pts = _strands([3, 1, 5])
    n = pts.shape[0]
    thick = np.linspace(0.01, 0.02, n, dtype=np.float32)
    transp = np.linspace(0, 1, n, dtype=np.float32)
    cols = np.random.default_rng(1).random((n, 3)).astype(np.float32)
    p = tmp_path / "a.hair"
    write_hair(p, pts, seg, thickness=thick, transparency=transp, colors=cols, info="test file")
    assert p.stat().st_size == HEADER_SIZE + 2 * 3 + n * (12 + 4 + 4 + 12)
    h = read_hair(p)
    assert np.array_equal(h.points, pts) and np.array_equal(h.segments, seg)
    assert np.array_equal(h.thickness, thick) and np.array_equal(h.transparency, transp)
    assert np.array_equal(h.colors, cols)
    assert h.info == "test file" and h.flags == 1 | 2 | 4 | 8 | 16
    g = h.to_groom()
    assert g.strand_offsets.tolist() == [0, 4, 6, 12]
    assert np.allclose(g.radius, thick / 2)


def test_defaults_when_arrays_absent(tmp_path):
    _, pts = _strands([4, 4, 4, 4])
    p = tmp_path / "b.hair"
    write_hair(p, pts, strand_count=4, default_segments=4, default_thickness=0.01)
    assert p.stat().st_size == HEADER_SIZE + pts.nbytes
    h = read_hair(p)
    assert h.thickness is None and h.transparency is None and h.colors is None
    assert h.segments.tolist() == [4, 4, 4, 4]
    g = h.to_groom()
    assert np.allclose(g.radius, 0.005)  # radius = thickness / 2
    assert g.strand_offsets.tolist() == [0, 5, 10, 15, 20]


def test_groom_round_trip(tmp_path):
    g = builtin_groom("wavy", strands=40, segments=8, seed=9)
    for with_seg in (True, False):
        p = tmp_path / f"g{with_seg}.hair"
        write_groom(p, g, with_segments=with_seg)
        g2 = load_groom(f"file:{p.name}", tmp_path)
        assert np.array_equal(g2.points, g.points)
        assert np.allclose(g2.radius, g.radius)
        assert np.array_equal(g2.strand_offsets, g.strand_offsets)


def _header(strands, points, flags, dseg=0, dthick=1.0):
    return struct.pack("<4sIIIIff3f88s", b"HAIR", strands, points, flags, dseg, dthick, 0.0, 1, 1, 1, b"")


def _good(tmp_path):
    seg, pts = _strands([2, 2])
    p = tmp_path / "good.hair"
    write_hair(p, pts, seg)
    return p, p.read_bytes()


def test_bad_magic(tmp_path):
    p, data = _good(tmp_path)
    p.write_bytes(b"HAIX" + data[4:])
    with pytest.raises(AssetError, match=r"good\.hair.*magic"):
        read_hair(p)


def test_truncated(tmp_path):
    p, data = _good(tmp_path)
    p.write_bytes(data[:-5])
    with pytest.raises(AssetError, match=r"good\.hair.*truncated"):
        read_hair(p)
    p.write_bytes(data[:60])
    with pytest.raises(AssetError, match=r"truncated.*header"):
        read_hair(p)


def test_size_disagrees(tmp_path):
    p, data = _good(tmp_path)
    p.write_bytes(data + b"\0" * 8)
    with pytest.raises(AssetError, match=r"size .* disagrees"):
        read_hair(p)


def test_segment_sum_mismatch():
    data = _header(2, 6, 1 | 2) + np.array([2, 3], "<u2").tobytes() + np.zeros(18, "<f4").tobytes()
    with pytest.raises(AssetError, match=r"sum of segments\+1 .* != total points 6"):
        parse_hair(data, "x.hair")
    data = _header(2, 6, 2, dseg=3) + np.zeros(18, "<f4").tobytes()
    with pytest.raises(AssetError, match=r"default segments 3"):
        parse_hair(data, "x.hair")


def test_non_finite_points():
    pts = np.zeros((3, 3), "<f4")
    pts[1, 2] = np.nan
    with pytest.raises(AssetError, match=r"point 1 is not finite"):
        parse_hair(_header(1, 3, 2, dseg=2) + pts.tobytes(), "x.hair")
    pts[1, 2] = np.inf
    with pytest.raises(AssetError, match=r"not finite"):
        parse_hair(_header(1, 3, 2, dseg=2) + pts.tobytes(), "x.hair")


def test_zero_strands_and_missing_points_and_absurd():
    with pytest.raises(AssetError, match="zero strands"):
        parse_hair(_header(0, 0, 2), "x.hair")
    with pytest.raises(AssetError, match="points array missing"):
        parse_hair(_header(1, 3, 4, dseg=2) + np.zeros(3, "<f4").tobytes(), "x.hair")
    with pytest.raises(AssetError, match="absurd point count"):
        parse_hair(_header(1, 20_000_000, 2), "x.hair")
    with pytest.raises(AssetError, match=r"absurd point count 30 \(limit 10\)"):
        parse_hair(_header(1, 30, 2, dseg=29) + np.zeros(90, "<f4").tobytes(), "x.hair", max_points=10)


def test_zero_segment_strand():
    data = _header(2, 4, 1 | 2) + np.array([0, 2], "<u2").tobytes() + np.zeros(12, "<f4").tobytes()
    with pytest.raises(AssetError, match="strand 0 has 0 segments"):
        parse_hair(data, "x.hair")


def test_missing_file(tmp_path):
    with pytest.raises(AssetError, match="nope.hair"):
        read_hair(tmp_path / "nope.hair")
    assert issubclass(AssetError, ValueError)
