"""Asset readers: USD BasisCurves / Mesh, .hair limits, source syntax, bad-asset errors, load speed."""

import os
import time

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, Vt  # noqa: E402

from hairlook.assets.groom_types import Groom, check_groom
from hairlook.assets.grooms import builtin_groom, load_groom
from hairlook.assets.hairfile import read_hair, write_groom, write_hair
from hairlook.assets.meshes import load_mesh
from hairlook.assets.usd import read_usd_curves, read_usd_mesh, write_usd_curves, write_usd_mesh
from hairlook.errors import AssetError
from hairlook.schema.job import JobError, validate_job
from hairlook.schema.sources import parse_groom_source, parse_mesh_source


# ------------------------------------------------------------------------------------------------ sources
def test_source_syntax():
    s = parse_groom_source("file:a/b.usda?prim=/Root/Hair&tolerance=0.001&max_subdiv=8&width=0.02")
    assert s.format == "usd" and s.name == "a/b.usda"
    # max_points None: the loader takes the budget's limit (HAIRLOOK_MAX_POINTS, default 10 M)
    assert s.params == {"prim": "/Root/Hair", "tolerance": 0.001, "max_subdiv": 8, "width": 0.02,
                        "max_points": None}
    assert parse_groom_source("file:x.usdc").params["prim"] is None
    assert parse_groom_source("file:x.hair?max_points=5").params == {"max_points": 5}
    assert parse_mesh_source("file:h.usd?prim=/Head").params["prim"] == "/Head"
    for bad, msg in [("file:x.usda?tolerance=0", "out of range"), ("file:x.usda?prim=Root", "absolute prim path"),
                     ("file:x.usda?colour=1", "unknown USD curves parameter"), ("file:x.hair?prim=/a", "unknown"),
                     ("file:x.usda?tolerance=1&tolerance=2", "given twice"), ("file:x.abc", "USD"),
                     ("file:x.hair?max_points=0", "out of range"), ("file:x.usda?max_subdiv=x", "integer")]:
        with pytest.raises(ValueError, match=msg):
            parse_groom_source(bad)
    with pytest.raises(ValueError, match="takes no parameters"):
        parse_mesh_source("file:m.obj?prim=/a")
    with pytest.raises(JobError, match="scene.grooms.0.source"):
        validate_job({"scene": {"grooms": [{"source": "file:g.usda?tolerance=-1"}]}})
    validate_job({"scene": {"grooms": [{"source": "file:g.usda?prim=/R/H"}], "meshes": [{"source": "file:h.usdz"}]}})


# ------------------------------------------------------------------------------------------------ USD curves
def _rand_strands(n_curves, n_pts, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n_curves * n_pts, 3)).astype(np.float32), np.full(n_curves, n_pts)


def test_usd_linear_widths_interpolations(tmp_path):
    pts, counts = _rand_strands(3, 5)
    p = tmp_path / "lin.usda"
    write_usd_curves(p, pts, counts, curve_type="linear", widths=np.arange(15) * 0.01 + 0.01)
    g = read_usd_curves(p)
    assert np.array_equal(g.points, pts) and g.strand_offsets.tolist() == [0, 5, 10, 15]
    assert np.allclose(g.radius, (np.arange(15) * 0.01 + 0.01) / 2)     # widths are diameters
    write_usd_curves(p, pts, counts, curve_type="linear", widths=np.array([0.1, 0.2, 0.3]),
                     widths_interpolation="uniform")
    assert np.allclose(read_usd_curves(p).radius, np.repeat([0.05, 0.1, 0.15], 5))
    write_usd_curves(p, pts, counts, curve_type="linear", widths=np.array([0.4]), widths_interpolation="constant")
    assert np.allclose(read_usd_curves(p).radius, 0.2)
    write_usd_curves(p, pts, counts, curve_type="linear", widths=np.arange(15) * 0.1, widths_interpolation="varying")
    assert np.allclose(read_usd_curves(p).radius, np.arange(15) * 0.05)
    write_usd_curves(p, pts, counts, curve_type="linear")                       # no widths: ?width= default
    assert np.allclose(read_usd_curves(p).radius, 0.005)
    assert np.allclose(read_usd_curves(p, width=0.5).radius, 0.25)
    # primvars:widths overrides widths
    write_usd_curves(p, pts, counts, curve_type="linear", widths=np.array([0.4]), widths_interpolation="constant")
    stage = Usd.Stage.Open(str(p))
    pv = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/Root/Hair")).CreatePrimvar(
        "widths", Sdf.ValueTypeNames.FloatArray, "uniform")
    pv.Set(Vt.FloatArray([0.02, 0.04, 0.06]))
    stage.GetRootLayer().Save()
    assert np.allclose(read_usd_curves(p).radius, np.repeat([0.01, 0.02, 0.03], 5))
    # a periodic linear curve gets its closing segment
    write_usd_curves(p, pts, counts, curve_type="linear", wrap="periodic", widths=np.arange(15) * 1.0,
                     widths_interpolation="varying")
    g = read_usd_curves(p)
    assert g.strand_offsets.tolist() == [0, 6, 12, 18]
    assert np.array_equal(g.points[5], pts[0]) and g.radius[5] == 0.0 and g.radius[11] == 2.5


def _basis_eval(basis, q, t):
    """Independent reference: evaluate one span with its own basis functions."""
    if basis == "bezier":
        s = 1 - t
        w = [s**3, 3 * s * s * t, 3 * s * t * t, t**3]
    elif basis == "bspline":
        w = [(1 - t) ** 3 / 6, (3 * t**3 - 6 * t**2 + 4) / 6, (-3 * t**3 + 3 * t**2 + 3 * t + 1) / 6, t**3 / 6]
    else:  # catmullRom, tension 1/2
        w = [(-t**3 + 2 * t**2 - t) / 2, (3 * t**3 - 5 * t**2 + 2) / 2, (-3 * t**3 + 4 * t**2 + t) / 2,
             (t**3 - t**2) / 2]
    return sum(wi[:, None] * qi for wi, qi in zip(w, q, strict=True))


def _dist_to_polyline(x, poly):
    a, b = poly[:-1], poly[1:]
    ab = b - a
    den = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
    t = np.clip(np.einsum("pij,ij->pi", x[:, None, :] - a[None], ab) / den, 0, 1)
    c = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(x[:, None, :] - c, axis=2).min(axis=1)


@pytest.mark.parametrize("basis", ["bezier", "bspline", "catmullRom"])
@pytest.mark.parametrize("tol", [1e-2, 1e-3])
def test_usd_cubic_tessellation_within_tolerance(tmp_path, basis, tol):
    n = 10 if basis == "bezier" else 8
    rng = np.random.default_rng(3)
    ctrl = np.cumsum(rng.normal(size=(n, 3)), axis=0)
    p = tmp_path / "c.usda"
    write_usd_curves(p, ctrl, [n], curve_type="cubic", basis=basis, widths=np.linspace(0.1, 0.2, n),
                     widths_interpolation="vertex")
    g = read_usd_curves(p, tolerance=tol, max_subdiv=4096)
    poly = g.points.astype(np.float64)
    step, spans = (3, (n - 1) // 3) if basis == "bezier" else (1, n - 3)
    t = np.linspace(0, 1, 200)
    dense = np.concatenate([_basis_eval(basis, [ctrl[k * step + i] for i in range(4)], t) for k in range(spans)])
    assert _dist_to_polyline(dense, poly).max() <= tol * 1.01 + 1e-6
    assert np.allclose(poly[0], dense[0], atol=1e-5) and np.allclose(poly[-1], dense[-1], atol=1e-5)
    # the polyline samples lie on the curve; a coarser tolerance gives fewer points
    assert _dist_to_polyline(poly, dense).max() < 1e-3
    assert read_usd_curves(p, tolerance=tol * 10).num_points < g.num_points
    # vertex widths follow the same basis: monotone 0.1 -> 0.2 diameters stay within [0.05, 0.1] radius
    assert g.radius.min() >= 0.05 - 1e-6 and g.radius.max() <= 0.1 + 1e-6


def test_usd_cubic_wraps(tmp_path):
    ang = np.linspace(0, 2 * np.pi, 9)[:-1]
    ring = np.stack([np.cos(ang), np.sin(ang), np.zeros(8)], axis=1)
    p = tmp_path / "r.usda"
    write_usd_curves(p, ring, [8], curve_type="cubic", basis="bspline", wrap="periodic")
    g = read_usd_curves(p, tolerance=1e-4)
    assert np.allclose(g.points[0], g.points[-1])                       # closed
    r = np.linalg.norm(g.points, axis=1)
    assert np.allclose(r, (4 + 2 * np.cos(np.pi / 4)) / 6, atol=2e-3)   # uniform B-spline of a regular octagon
    line = np.stack([np.linspace(0, 1, 5), np.zeros(5), np.zeros(5)], axis=1)
    for basis in ("bspline", "catmullRom"):
        write_usd_curves(p, line, [5], curve_type="cubic", basis=basis, wrap="pinned")
        g = read_usd_curves(p)
        assert np.allclose(g.points[0], line[0], atol=1e-6) and np.allclose(g.points[-1], line[-1], atol=1e-6)


def test_usd_prim_selection_and_transform(tmp_path):
    p = tmp_path / "two.usda"
    stage = Usd.Stage.CreateNew(str(p))
    for name, dx in (("A", 0.0), ("B", 10.0)):
        xf = UsdGeom.Xform.Define(stage, f"/Root/{name}")
        xf.AddTranslateOp().Set(Gf.Vec3d(dx, 0, 0))
        xf.AddScaleOp().Set(Gf.Vec3f(2, 2, 2))
        c = UsdGeom.BasisCurves.Define(stage, f"/Root/{name}/Hair")
        c.CreateTypeAttr("linear")
        c.CreateCurveVertexCountsAttr([2])
        c.CreatePointsAttr([(0, 0, 0), (0, 0, 1)])
        c.CreateWidthsAttr([0.1])
        c.SetWidthsInterpolation("constant")
    UsdGeom.Mesh.Define(stage, "/Root/Head")
    stage.GetRootLayer().Save()
    with pytest.raises(AssetError, match=r"2 BasisCurves prims \(/Root/A/Hair, /Root/B/Hair\).*\?prim="):
        read_usd_curves(p)
    g = read_usd_curves(p, prim="/Root/B/Hair")
    assert np.allclose(g.points, [[10, 0, 0], [10, 0, 2]]) and np.allclose(g.radius, 0.1)  # width x scale / 2
    g2 = load_groom("file:two.usda?prim=/Root/A/Hair", tmp_path)
    assert np.allclose(g2.points[1], [0, 0, 2])
    with pytest.raises(AssetError, match="no prim at /Root/C"):
        read_usd_curves(p, prim="/Root/C")
    with pytest.raises(AssetError, match="is a Mesh, not BasisCurves"):
        read_usd_curves(p, prim="/Root/Head")


def _curves_stage(p, counts, pts, curve_type="linear", basis="bezier", widths=None, interp="vertex"):
    stage = Usd.Stage.CreateInMemory()
    c = UsdGeom.BasisCurves.Define(stage, "/Hair")
    c.CreateTypeAttr(curve_type)
    c.CreateBasisAttr(basis)
    c.CreateCurveVertexCountsAttr(Vt.IntArray(list(counts)))
    c.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, x)) for x in pts]))
    if widths is not None:
        c.CreateWidthsAttr(Vt.FloatArray(list(widths)))
        c.SetWidthsInterpolation(interp)
    stage.GetRootLayer().Export(str(p))


def test_usd_bad_curves(tmp_path):
    p = tmp_path / "bad.usda"
    cases = [
        (dict(counts=[], pts=[]), "zero curves"),
        (dict(counts=[1, 2], pts=np.zeros((3, 3))), "curve 0 has 1 vertex"),
        (dict(counts=[3], pts=np.zeros((4, 3))), r"sum to 3 but the prim has 4 points"),
        (dict(counts=[2], pts=[[0, 0, 0], [np.nan, 0, 0]]), r"point 1 is not finite"),
        (dict(counts=[2], pts=[[0, 0, 0], [np.inf, 0, 0]]), r"point 1 is not finite"),
        (dict(counts=[5], pts=np.zeros((5, 3)), curve_type="cubic"), r"bezier curve 0 has 5 vertices; it needs 3k \+ 1"),
        (dict(counts=[2], pts=np.zeros((2, 3)), widths=[1, 2, 3]), r"3 widths for vertex interpolation"),
        (dict(counts=[2], pts=np.zeros((2, 3)), widths=[-1, 2]), r"negative or non-finite"),
        (dict(counts=[3], pts=np.zeros((3, 3)), curve_type="cubic", basis="bspline"), "needs at least 4"),
    ]
    for kw, msg in cases:
        _curves_stage(p, **kw)
        with pytest.raises(AssetError, match=msg):
            read_usd_curves(p)
    _curves_stage(p, counts=[3] * 4, pts=np.zeros((12, 3)))
    with pytest.raises(AssetError, match=r"absurd count.*limit 10\)"):
        read_usd_curves(p, max_points=10)
    with pytest.raises(AssetError, match=r"limit 10\)"):
        load_groom("file:bad.usda?max_points=10", tmp_path)
    # tessellation that would blow past the limit is refused before it allocates
    _curves_stage(p, counts=[4], pts=[[0, 0, 0], [0, 5, 0], [5, 5, 0], [5, 0, 0]], curve_type="cubic")
    with pytest.raises(AssetError, match="tessellation"):
        read_usd_curves(p, tolerance=1e-6, max_subdiv=4096, max_points=100)
    # not a USD file / truncated binary crate / missing
    (tmp_path / "junk.usda").write_text("#usda 1.0\n( this is not usd")
    with pytest.raises(AssetError, match="cannot open USD stage"):
        read_usd_curves(tmp_path / "junk.usda")
    good = tmp_path / "good.usdc"
    write_usd_curves(good, *_rand_strands(20, 4))
    data = good.read_bytes()
    (tmp_path / "trunc.usdc").write_bytes(data[: len(data) // 2])
    with pytest.raises(AssetError, match="trunc.usdc"):
        read_usd_curves(tmp_path / "trunc.usdc")
    with pytest.raises(AssetError, match="No such file"):
        load_groom("file:nope.usda", tmp_path)


# ------------------------------------------------------------------------------------------------ USD mesh
def test_usd_mesh(tmp_path):
    p = tmp_path / "m.usda"
    pts = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 2, 0]]
    write_usd_mesh(p, pts, [4, 3], [0, 1, 2, 3, 3, 2, 4])
    m = read_usd_mesh(p)
    assert m.indices.tolist() == [[0, 1, 2], [0, 2, 3], [3, 2, 4]]
    assert np.allclose(m.normals, [0, 0, 1])
    m2 = load_mesh("file:m.usda?prim=/Root/Head", tmp_path, center=(0, 0, 5))
    assert np.allclose(m2.positions[:, 2], 5)
    # leftHanded orientation flips the winding; authored vertex normals are used
    write_usd_mesh(p, pts, [4, 3], [0, 1, 2, 3, 3, 2, 4], normals=np.tile([0, 0, -2.0], (5, 1)))
    stage = Usd.Stage.Open(str(p))
    UsdGeom.Mesh(stage.GetPrimAtPath("/Root/Head")).CreateOrientationAttr("leftHanded")
    stage.GetRootLayer().Save()
    m3 = read_usd_mesh(p)
    assert m3.indices.tolist() == [[0, 2, 1], [0, 3, 2], [3, 4, 2]] and np.allclose(m3.normals, [0, 0, -1])
    # faceVarying normals split vertices
    write_usd_mesh(p, pts[:4], [3, 3], [0, 1, 2, 0, 2, 3],
                   normals=[[0, 0, 1]] * 3 + [[1, 0, 0]] * 3, normals_interpolation="faceVarying")
    m4 = read_usd_mesh(p)
    assert m4.num_triangles == 2 and m4.num_vertices == 6
    assert np.allclose(m4.normals[m4.indices[1]], [1, 0, 0])
    for counts, idx, msg in [([4], [0, 1, 2], "sum to 4"), ([2], [0, 1], "at least 3"),
                             ([3], [0, 1, 9], "out of range")]:
        write_usd_mesh(p, pts, counts, idx)
        with pytest.raises(AssetError, match=msg):
            read_usd_mesh(p)


# ------------------------------------------------------------------------------------------------ .hair
def test_hair_limit_and_oversize_from_source(tmp_path):
    g = builtin_groom("straight", strands=10, segments=4)
    write_groom(tmp_path / "g.hair", g)
    assert load_groom("file:g.hair?max_points=50", tmp_path).num_points == 50
    with pytest.raises(AssetError, match=r"absurd point count 50 \(limit 49\)"):
        load_groom("file:g.hair?max_points=49", tmp_path)
    # an oversized file is refused from its header and size, before the body is read
    with open(tmp_path / "g.hair", "ab") as f:
        f.truncate(os.path.getsize(tmp_path / "g.hair") + (1 << 30))   # sparse: 1 GiB more
    with pytest.raises(AssetError, match="disagrees with the header"):
        read_hair(tmp_path / "g.hair")


def test_hair_defaults_and_thickness_is_diameter(tmp_path):
    pts = np.random.default_rng(0).normal(size=(6, 3)).astype(np.float32)
    write_hair(tmp_path / "d.hair", pts, strand_count=2, default_segments=2, default_thickness=0.3,
               default_transparency=0.25, default_color=(0.1, 0.2, 0.3))
    h = read_hair(tmp_path / "d.hair")
    assert h.flags == 2 and h.default_segments == 2 and h.default_transparency == 0.25
    assert np.allclose(h.default_color, (0.1, 0.2, 0.3)) and np.allclose(h.to_groom().radius, 0.15)


def test_check_groom():
    g = builtin_groom("straight", strands=3, segments=2)
    check_groom(g, "x")
    with pytest.raises(AssetError, match="strand 1 has 1 point"):
        check_groom(Groom(g.points[:5], g.radius[:5], np.array([0, 3, 4, 5])), "x")
    bad = g.points.copy()
    bad[4, 1] = np.nan
    with pytest.raises(AssetError, match="point 4 is not finite"):
        check_groom(Groom(bad, g.radius, g.strand_offsets), "x")
    with pytest.raises(AssetError, match="zero strands"):
        check_groom(Groom(g.points[:0], g.radius[:0], np.array([0])), "x")
    r = g.radius.copy()
    r[2] = -1
    with pytest.raises(AssetError, match="radius of point 2"):
        check_groom(Groom(g.points, r, g.strand_offsets), "x")
    with pytest.raises(AssetError, match="absurd point count"):
        check_groom(g, "x", max_points=8)


# ------------------------------------------------------------------------------------------------ speed
@pytest.mark.slow
def test_large_groom_load_times(tmp_path):
    """50 k strands x 48 segments (2.4 M segments, 2.45 M points) from .hair and from USD (crate and text)."""
    g = builtin_groom("wavy", strands=50_000, segments=48, seed=3)
    write_groom(tmp_path / "big.hair", g)
    counts = np.diff(g.strand_offsets)
    write_usd_curves(tmp_path / "big.usdc", g.points, counts, curve_type="linear", widths=g.radius * 2)
    times = {}
    for name in ("big.hair", "big.usdc"):
        t0 = time.perf_counter()
        h = load_groom(f"file:{name}", tmp_path)
        times[name] = time.perf_counter() - t0
        assert h.num_segments == 2_400_000 and np.array_equal(h.points, g.points)
    print(f"\nload 50k strands / 2.4M segments: .hair {times['big.hair']:.2f} s, .usdc {times['big.usdc']:.2f} s")
    assert times["big.hair"] < 5.0 and times["big.usdc"] < 10.0
