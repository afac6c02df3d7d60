"""Skinning, Python side: root binding, record packing, the CPU reference deformation, mesh animation and the
prepared skinning files."""

import json

import numpy as np
import pytest

from hairlook.assets.grooms import builtin_groom
from hairlook.assets.meshes import Mesh, uv_sphere
from hairlook.prepare.animation import axis_angle_matrices, deform_mesh, euler_matrix, keyframe_at
from hairlook.prepare.pipeline import prepare, strand_order
from hairlook.prepare.skinning import (
    BARY_BOUND,
    OCT_BOUND_RAD,
    bind_strands,
    closest_points_on_triangles,
    nearest_triangles,
    oct_decode,
    oct_encode,
    pack_barycentrics,
    skin_strands_reference,
    unpack_barycentrics,
)
from hairlook.schema.job import JobError, validate_job


def test_octahedral_round_trip_bound():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(200_000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    axes = np.concatenate([np.eye(3), -np.eye(3), [[1, 1, 1], [-1, -1, -1], [1, -1, 0]] / np.sqrt([[3], [3], [2]])])
    v = np.concatenate([v, axes])
    d = oct_decode(oct_encode(v))
    err = np.arccos(np.clip(np.einsum("ij,ij->i", d, v), -1, 1))
    assert err.max() <= OCT_BOUND_RAD, err.max()                 # stated bound: 6.6e-5 rad
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    assert np.allclose(oct_decode(oct_encode(axes[:6])), axes[:6], atol=1e-12)
    assert oct_encode(v).dtype == np.uint32


def test_barycentric_packing_round_trip():
    rng = np.random.default_rng(2)
    b = rng.dirichlet([1, 1, 1], size=100_000)
    b = np.concatenate([b, [[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.5, 0.5, 0]]])
    u = pack_barycentrics(b)
    r = unpack_barycentrics(u)
    assert np.abs(r[:, :2] - b[:, :2]).max() <= BARY_BOUND + 1e-12
    assert np.abs(r[:, 2] - b[:, 2]).max() <= 2 * BARY_BOUND + 1e-12
    assert np.allclose(r.sum(axis=1), 1.0)
    assert u[-4] == 0xFFFF and u[-3] == 0xFFFF0000 and u[-2] == 0


def test_nearest_triangles_is_exact():
    rng = np.random.default_rng(3)
    # an irregular mesh: random triangles of very different sizes
    a = rng.normal(size=(300, 3)) * 3
    tris = np.concatenate([a, a + rng.normal(size=(300, 3)) * rng.uniform(0.05, 2, (300, 1)),
                           a + rng.normal(size=(300, 3)) * rng.uniform(0.05, 2, (300, 1))])
    idx = np.stack([np.arange(300), np.arange(300) + 300, np.arange(300) + 600], axis=1)
    q = rng.normal(size=(2000, 3)) * 4
    tri, bary, dist = nearest_triangles(q, tris, idx)
    p = tris.astype(np.float64)
    brute = np.empty(q.shape[0])
    for i, x in enumerate(q):
        cp, _ = closest_points_on_triangles(np.repeat(x[None], 300, 0), p[idx[:, 0]], p[idx[:, 1]], p[idx[:, 2]])
        brute[i] = np.linalg.norm(cp - x, axis=1).min()
    assert np.allclose(dist, brute, atol=1e-12)
    recon = np.einsum("nk,nkc->nc", bary, p[idx[tri]])
    assert np.allclose(np.linalg.norm(recon - q, axis=1), dist, atol=1e-9)
    assert np.all(bary >= -1e-12) and np.allclose(bary.sum(axis=1), 1.0)


def _groom_on_sphere():
    g = builtin_groom("wavy", strands=3000, segments=12, seed=4)
    return g, uv_sphere(1.0)


def test_rest_pose_reproduces_input():
    g, m = _groom_on_sphere()
    skin = bind_strands(g.points[g.strand_offsets[:-1]], m.positions, m.indices)
    assert skin.shape == (3000, 4) and skin.dtype == np.uint32 and skin.nbytes == 16 * 3000
    out = skin_strands_reference(g.points, g.strand_offsets, skin, m, m)
    assert np.abs(out - g.points).max() < 1e-6
    v4 = np.concatenate([g.points, g.radius[:, None]], axis=1)
    out4 = skin_strands_reference(v4, g.strand_offsets, skin, m, m)
    assert np.array_equal(out4[:, 3], g.radius) and np.abs(out4[:, :3] - g.points).max() < 1e-6
    # the bound point lies on the root's triangle, next to the root (roots are radius 0.004 off the scalp)
    bary = unpack_barycentrics(skin[:, 1])
    on = np.einsum("sk,skc->sc", bary, m.positions[m.indices[skin[:, 0]]].astype(np.float64))
    assert np.linalg.norm(on - g.points[g.strand_offsets[:-1]], axis=1).max() < 0.01


@pytest.mark.parametrize("deg", [(0, 0, 90), (30, -45, 170)])
def test_rotated_mesh_rotates_hair(deg):
    g, m = _groom_on_sphere()
    skin = bind_strands(g.points[g.strand_offsets[:-1]], m.positions, m.indices)
    r, t = euler_matrix(deg), np.array([0.3, -2.0, 1.0])
    moved = Mesh((m.positions.astype(np.float64) @ r.T + t).astype(np.float32), m.normals, m.indices)
    out = skin_strands_reference(g.points, g.strand_offsets, skin, m, moved)
    expect = g.points.astype(np.float64) @ r.T + t
    # frames are quantised to 16-bit octahedral (<= 6.6e-5 rad each): error <= ~3e-4 x strand length (< 1.4)
    assert np.abs(out - expect).max() < 5e-4


def _rx(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_rotation_conventions_independent():
    """euler_matrix / axis_angle_matrices against rotations worked out by hand: right-handed (+90 about z maps
    x to y), XYZ Euler degrees composed as R = Rz Ry Rx (x applied first, fixed axes)."""
    x, y, z = np.eye(3)
    assert np.allclose(euler_matrix([0, 0, 90]) @ x, y) and np.allclose(euler_matrix([0, 0, 90]) @ y, -x)
    assert np.allclose(euler_matrix([90, 0, 0]) @ y, z) and np.allclose(euler_matrix([90, 0, 0]) @ z, -y)
    assert np.allclose(euler_matrix([0, 90, 0]) @ z, x) and np.allclose(euler_matrix([0, 90, 0]) @ x, -z)
    # x first, then z: x -> x -> y, y -> z -> z, z -> -y -> x (a cyclic permutation)
    assert np.allclose(euler_matrix([90, 0, 90]), np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]]))
    # arbitrary angles: the product of the elementary matrices, written out here
    for deg in [(30, -45, 170), (-12.5, 80, 33), (400, 10, -725)]:
        np.testing.assert_allclose(euler_matrix(deg), _rz(deg[2]) @ _ry(deg[1]) @ _rx(deg[0]), atol=1e-14)
    # axis-angle: right-handed about the (normalised) axis, one matrix per angle
    r = axis_angle_matrices([0, 0, 5], np.radians([0, 90, 180, -90]))
    assert r.shape == (4, 3, 3)
    np.testing.assert_allclose(r @ x, [x, y, -x, -y], atol=1e-15)
    # 120 degrees about (1, 1, 1) permutes the axes cyclically: x -> y -> z -> x
    c = axis_angle_matrices([1, 1, 1], np.radians([120.0]))[0]
    np.testing.assert_allclose(c, [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-15)
    rng = np.random.default_rng(3)
    angles = rng.uniform(-7, 7, 50)
    for axis, elem in ((x, _rx), (y, _ry), (z, _rz)):
        np.testing.assert_allclose(axis_angle_matrices(axis, angles), [elem(np.degrees(a)) for a in angles],
                                   atol=1e-14)
    assert axis_angle_matrices([1, 0, 0], np.zeros(0)).shape == (0, 3, 3)


def test_keyframes_and_bend():
    job = validate_job({"scene": {"meshes": [{"animation": {"keyframes": [
        {"time": 0, "rotate_deg": [0, 0, 0]}, {"time": 2, "rotate_deg": [0, 0, 360], "translate": [2, 0, 0]}]}}]}})
    keys = job.scene.meshes[0].animation.keyframes
    k = keyframe_at(keys, 0.5)
    assert np.allclose(k.rotation, euler_matrix([0, 0, 90])) and np.allclose(k.translate, [0.5, 0, 0])
    assert np.allclose(keyframe_at(keys, -1).translate, 0) and np.allclose(keyframe_at(keys, 5).translate, [2, 0, 0])
    # Euler order: R = Rz Ry Rx (x first)
    x90 = euler_matrix([90, 0, 0])
    z90 = euler_matrix([0, 0, 90])
    assert np.allclose(euler_matrix([90, 0, 90]), z90 @ x90)
    m = uv_sphere(1.0, (0, 0, 1))
    d = deform_mesh(m, job.scene.meshes[0].animation, (0, 0, 1), 0.5)
    assert np.allclose(d.positions, (m.positions - [0, 0, 1]) @ z90.T + [0.5, 0, 1], atol=1e-6)
    assert np.allclose(d.normals, m.normals @ z90.T, atol=1e-6)
    bend = validate_job({"scene": {"meshes": [{"animation": {"bend": {"axis": [1, 0, 0], "angle_deg": 90}}}]}})
    b = deform_mesh(m, bend.scene.meshes[0].animation, (0, 0, 1), 0.0)
    low = m.positions[:, 2] <= 1.0
    assert np.allclose(b.positions[low], m.positions[low])                     # below the pivot: unbent
    top = int(np.argmax(m.positions[:, 2]))
    assert np.allclose(b.positions[top], [0, -1, 1], atol=1e-6)                # the top turns by 90 degrees
    with pytest.raises(JobError, match="strictly increasing"):
        validate_job({"scene": {"meshes": [{"animation": {"keyframes": [{"time": 1}, {"time": 1}]}}]}})
    with pytest.raises(JobError, match="skin_to"):
        validate_job({"scene": {"grooms": [{"skin_to": 2}], "meshes": [{}]}})


def test_prepare_writes_skinning_files(tmp_path, write_job):
    src = "builtin:wavy?strands=1000&segments=8&seed=2"
    data = {"scene": {"grooms": [{"source": src, "skin_to": 0}, {"source": src}],
                      "meshes": [{"source": "builtin:sphere", "animation": {"keyframes": [
                          {"time": 0}, {"time": 1, "rotate_deg": [0, 0, 90]}]}}]},
            "lod": {"strand_fraction": 0.5, "segment_budget": None}, "render": {"time": 0.5}}
    out = tmp_path / "p"
    d = json.loads(prepare(write_job(data), out).read_text())
    g, plain = d["grooms"]
    mesh = d["meshes"][0]
    assert g["skin_mesh"] == 0 and "skin_file" not in plain and mesh["animated"] is True
    s = g["strands_emitted"]
    assert s == 500
    skin = np.fromfile(out / g["skin_file"], "<u4").reshape(-1, 4)
    offs = np.fromfile(out / g["strand_offsets_file"], "<u4")
    assert skin.shape == (s, 4) and offs.tolist() == (np.arange(s + 1) * 9).tolist()
    # vertices_file stays the REST pose, identical to the unskinned groom
    v = np.fromfile(out / g["vertices_file"], "<f4").reshape(-1, 4)
    assert np.array_equal(v, np.fromfile(out / plain["vertices_file"], "<f4").reshape(-1, 4))
    # skin rows are in kept strand order: row i binds the root of emitted strand i
    asset = builtin_groom("wavy", strands=1000, segments=8, seed=2)
    origin = np.asarray(d["origin"])      # prepare binds in render space (world minus the camera position)
    full = asset.transformed(-origin)
    head = uv_sphere(1.0, -origin)
    ref_skin = bind_strands(full.points[full.strand_offsets[:-1]], head.positions, head.indices)
    assert np.array_equal(skin, ref_skin[strand_order(asset)[:s]])
    # meshes: rest positions and the deformed pose at time 0.5 (45 degrees)
    rest = np.fromfile(out / mesh["rest_positions_file"], "<f4").reshape(-1, 4)
    pos = np.fromfile(out / mesh["positions_file"], "<f4").reshape(-1, 4)
    r45 = euler_matrix([0, 0, 45])
    c = -origin                            # the head's centre (its pivot) in render space
    assert np.allclose(pos[:, :3], (rest[:, :3] - c) @ r45.T + c, atol=1e-5) and np.all(pos[:, 3] == 1)
    # the CPU reference of the GPU pass: the rest hair rotated with the head
    dref = np.fromfile(out / g["deformed_reference_file"], "<f4").reshape(-1, 4)
    assert np.abs(dref[:, :3] - ((v[:, :3] - c) @ r45.T + c)).max() < 5e-4 and np.array_equal(dref[:, 3], v[:, 3])
    # unanimated mesh: no reference file, positions == rest positions
    data["scene"]["meshes"][0].pop("animation")
    d2 = json.loads(prepare(write_job(data, "j2.json"), tmp_path / "q").read_text())
    assert "deformed_reference_file" not in d2["grooms"][0] and d2["meshes"][0]["animated"] is False
    assert (tmp_path / "q" / d2["meshes"][0]["rest_positions_file"]).read_bytes() == \
        (tmp_path / "q" / d2["meshes"][0]["positions_file"]).read_bytes()
