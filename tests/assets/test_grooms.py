import numpy as np
import pytest

from hairlook.assets.grooms import builtin_groom, load_groom
from hairlook.assets.meshes import load_mesh, read_obj, uv_sphere, vertex_normals
from hairlook.errors import AssetError


@pytest.mark.parametrize("style", ["straight", "wavy", "curly"])
def test_builtin_deterministic(style):
    a = builtin_groom(style, strands=300, segments=12, seed=5)
    b = builtin_groom(style, strands=300, segments=12, seed=5)
    c = builtin_groom(style, strands=300, segments=12, seed=6)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.radius, b.radius)
    assert not np.array_equal(a.points, c.points)
    assert a.points.dtype == np.float32 and a.radius.dtype == np.float32 and a.strand_offsets.dtype == np.int64
    assert a.points.shape == (300 * 13, 3)
    assert np.array_equal(a.strand_offsets, np.arange(301) * 13)


@pytest.mark.parametrize("style", ["straight", "wavy", "curly"])
@pytest.mark.parametrize("head_radius", [1.0, 2.5])
def test_builtin_geometry(style, head_radius):
    r0 = 0.004 * head_radius
    g = builtin_groom(style, strands=2000, segments=16, seed=3, head_radius=head_radius, radius=r0)
    roots = g.points[g.strand_offsets[:-1]]
    # roots on the cap, just outside the scalp
    assert np.all(roots[:, 2] > 0.2 * head_radius)
    assert np.allclose(np.linalg.norm(roots, axis=1), head_radius + r0, rtol=1e-5)
    # no point inside the head
    assert np.linalg.norm(g.points, axis=1).min() >= head_radius * (1 - 1e-6)
    # taper: root radius -> radius * tip_radius_scale at the tip, monotone
    rad = g.radius.reshape(2000, 17)
    assert np.allclose(rad[:, 0], r0) and np.allclose(rad[:, -1], r0 * 0.3)
    assert np.all(np.diff(rad, axis=1) <= 0)
    # strands hang down: tips lower than roots on average
    tips = g.points[g.strand_offsets[1:] - 1]
    assert np.mean(tips[:, 2] < roots[:, 2]) > 0.9


def test_roots_area_uniform():
    g = builtin_groom("straight", strands=20000, segments=1, seed=1)
    z = g.points[g.strand_offsets[:-1], 2] / 1.004
    # area-uniform on a sphere cap <=> z uniform on [0.2, 1]
    hist, _ = np.histogram(z, bins=8, range=(0.2, 1.0))
    assert hist.min() > 0.85 * hist.mean()


def test_wavy_and_curly_differ_from_straight():
    s = builtin_groom("straight", strands=50, segments=32, seed=2)
    w = builtin_groom("wavy", strands=50, segments=32, seed=2)
    c = builtin_groom("curly", strands=50, segments=32, seed=2)
    assert np.allclose(s.points[s.strand_offsets[:-1]], w.points[w.strand_offsets[:-1]])
    assert np.abs(s.points - w.points).max() > 0.01
    assert np.abs(s.points - c.points).max() > 0.01


def test_load_groom_builtin_and_errors(tmp_path):
    g = load_groom("builtin:curly?strands=10&segments=4&tip_radius_scale=1")
    assert g.num_strands == 10 and g.num_segments == 40
    assert np.allclose(g.radius, 0.004)
    with pytest.raises(AssetError, match="missing.hair"):
        load_groom("file:missing.hair", tmp_path)
    with pytest.raises(AssetError, match="strands"):
        load_groom("builtin:wavy?strands=-1")


def test_uv_sphere():
    m = uv_sphere(2.0, (1.0, 0.0, 0.0))
    assert m.positions.dtype == np.float32 and m.indices.dtype == np.uint32
    assert m.num_triangles == 2 * 64 * 31
    assert np.allclose(np.linalg.norm(m.positions - [1, 0, 0], axis=1), 2.0, rtol=1e-6)
    assert np.allclose(np.linalg.norm(m.normals, axis=1), 1.0, rtol=1e-5)
    p = m.positions.astype(np.float64)
    i = m.indices.astype(np.int64)
    fn = np.cross(p[i[:, 1]] - p[i[:, 0]], p[i[:, 2]] - p[i[:, 0]])
    centroid = p[i].mean(axis=1) - [1, 0, 0]
    assert np.all(np.sum(fn * centroid, axis=1) > 0)  # outward winding


OBJ_QUADS = """\
# unit square as a quad and a pentagon fan
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 0.5 2 0
vt 0 0
f 1/1 2/1 3/1 4/1
f -2 -3 -1
"""


def test_obj_quads_negative_and_computed_normals(tmp_path):
    p = tmp_path / "m.obj"
    p.write_text(OBJ_QUADS)
    m = read_obj(p)
    assert m.num_vertices == 5 and m.num_triangles == 3
    assert m.indices.tolist() == [[0, 1, 2], [0, 2, 3], [3, 2, 4]]
    assert np.allclose(m.normals, [0, 0, 1])


def test_obj_with_normals_splits_vertices(tmp_path):
    p = tmp_path / "n.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvn 0 0 2\nvn 0 0 -1\n"
                 "f 1//1 2//1 3//1\nf 2/1/2 4/1/2 3/1/2\nf 1//-2 2//-2 3//-2\n")
    m = read_obj(p)
    assert m.num_triangles == 3
    assert m.num_vertices == 6  # (1,n1) (2,n1) (3,n1) (2,n2) (4,n2) (3,n2)
    assert np.allclose(np.linalg.norm(m.normals, axis=1), 1.0)
    tri1 = m.normals[m.indices[1]]
    assert np.allclose(tri1, [0, 0, -1])
    assert np.array_equal(m.indices[0], m.indices[2])


def test_obj_area_weighted_normals():
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 10]], np.float32)
    idx = np.array([[0, 1, 2], [0, 3, 1]], np.uint32)  # small xy triangle, large xz triangle
    n = vertex_normals(pos, idx)
    assert abs(n[0, 1]) > abs(n[0, 2])  # larger triangle dominates the shared vertex


def test_obj_errors(tmp_path):
    p = tmp_path / "bad.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nf 1 2 7\n")
    with pytest.raises(AssetError, match=r"bad.obj:3"):
        read_obj(p)
    p.write_text("v 0 0 0\n")
    with pytest.raises(AssetError, match="no faces"):
        read_obj(p)


def test_load_mesh(tmp_path):
    p = tmp_path / "m.obj"
    p.write_text(OBJ_QUADS)
    m = load_mesh("file:m.obj", tmp_path, center=(0, 0, 5))
    assert np.allclose(m.positions[:, 2], 5)
    s = load_mesh("builtin:sphere", radius=0.5)
    assert np.allclose(np.abs(s.positions).max(), 0.5)
