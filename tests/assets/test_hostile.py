"""Hostile assets: every loader refuses, with one AssetError naming the asset, the value and what is allowed, before
it allocates or reads more than the budget; and every loader goes through the access policy.

The classes: the point / byte budget (builtin grooms, .hair headers, OBJ, USD crate arrays, environment maps,
checked in a child process limited to a 1 GiB address space), files that must not be read (devices, FIFOs,
directories, sparse giants), the access policy (roots, '..', symbolic links, absolute paths, USD sublayers,
references, payloads, variants and value clips), float32 range and finiteness with no numpy warnings, and
fuzzed .hair headers and OBJ lines that may only ever raise AssetError.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import textwrap
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hairlook.assets.access import AccessPolicy, resolve_asset_path
from hairlook.assets.envmap import check_environment_map
from hairlook.assets.grooms import builtin_groom, load_groom
from hairlook.assets.hairfile import HEADER_SIZE, read_hair, write_groom
from hairlook.assets.meshes import load_mesh, read_obj
from hairlook.assets.usd import read_usd_curves, read_usd_mesh, write_usd_curves, write_usd_mesh
from hairlook.config import Settings
from hairlook.errors import AssetError
from hairlook.schema.limits import Budget
from support import within

REPO_ROOT = Path(__file__).resolve().parents[2]
GIB = 1 << 30
OBJ_TRI = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"


def _no_warnings(fn, *a, **kw):
    """Call fn with every warning an error (a numpy RuntimeWarning on stderr fails the test)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return fn(*a, **kw)


def _hair_header(strands, points, flags, dseg=0, dthick=1.0) -> bytes:
    return struct.pack("<4sIIIIff3f88s", b"HAIR", strands, points, flags, dseg, dthick, 0.0, 1, 1, 1, b"")


def _write_small_assets(d: Path) -> dict[str, Path]:
    d.mkdir(parents=True, exist_ok=True)
    g = builtin_groom("straight", strands=4, segments=3)
    write_groom(d / "g.hair", g)
    write_usd_curves(d / "g.usda", g.points, np.diff(g.strand_offsets), curve_type="linear")
    (d / "m.obj").write_text(OBJ_TRI)
    write_usd_mesh(d / "m.usda", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [3], [0, 1, 2])
    return {"hair": d / "g.hair", "usd_curves": d / "g.usda", "obj": d / "m.obj", "usd_mesh": d / "m.usda"}


# Every loader, called on a path value relative to a base folder, with a policy.
LOADERS = {
    "load_groom_hair": lambda v, base, pol: load_groom(f"file:{v}", base, policy=pol),
    "load_groom_usd": lambda v, base, pol: load_groom(f"file:{v}", base, policy=pol),
    "load_mesh_obj": lambda v, base, pol: load_mesh(f"file:{v}", base, policy=pol),
    "load_mesh_usd": lambda v, base, pol: load_mesh(f"file:{v}", base, policy=pol),
    "read_hair": lambda v, base, pol: read_hair(Path(base) / v, policy=pol),
    "read_obj": lambda v, base, pol: read_obj(Path(base) / v, policy=pol),
    "read_usd_curves": lambda v, base, pol: read_usd_curves(Path(base) / v, policy=pol),
    "read_usd_mesh": lambda v, base, pol: read_usd_mesh(Path(base) / v, policy=pol),
    "environment_map": lambda v, base, pol: check_environment_map(v, base, pol),
}
EXT = {"load_groom_hair": "hair", "load_groom_usd": "usd_curves", "load_mesh_obj": "obj",
       "load_mesh_usd": "usd_mesh", "read_hair": "hair", "read_obj": "obj", "read_usd_curves": "usd_curves",
       "read_usd_mesh": "usd_mesh", "environment_map": "hair"}
SUFFIX = {"hair": ".hair", "usd_curves": ".usda", "obj": ".obj", "usd_mesh": ".usda"}


# ------------------------------------------------------------------------------------------------ access policy
@pytest.fixture
def tree(tmp_path):
    """root/ (allowed: assets, a job folder, links in and out), outside/ (the same assets)."""
    root, outside = tmp_path / "root", tmp_path / "outside"
    inside = _write_small_assets(root / "assets")
    out = _write_small_assets(outside)
    (root / "jobs").mkdir()
    for kind, p in out.items():
        os.symlink(p, root / "jobs" / f"link_out_{kind}{SUFFIX[kind]}")
        os.symlink(inside[kind], root / "jobs" / f"link_in_{kind}{SUFFIX[kind]}")
    return {"root": root, "outside": outside, "jobs": root / "jobs", "policy": AccessPolicy.within([root])}


@pytest.mark.parametrize("loader", sorted(LOADERS))
@pytest.mark.parametrize("case, reason", [
    ("dotdot", "'..' leads outside the allowed asset roots"),
    ("absolute", "outside the allowed asset roots"),
    ("symlink_out", "symbolic link"),
])
def test_policy_refuses_paths_outside_the_roots(tree, loader, case, reason):
    kind = EXT[loader]
    name = Path({"hair": "g.hair", "usd_curves": "g.usda", "obj": "m.obj", "usd_mesh": "m.usda"}[kind])
    value = {"dotdot": f"../../outside/{name}", "absolute": str(tree["outside"] / name),
             "symlink_out": f"link_out_{kind}{SUFFIX[kind]}"}[case]
    with pytest.raises(AssetError) as ei:
        LOADERS[loader](value, tree["jobs"], tree["policy"])
    msg = str(ei.value)
    assert reason in msg and str(tree["root"].resolve()) in msg, msg
    assert value in msg or str(Path(tree["jobs"]) / value) in msg


@pytest.mark.parametrize("loader", sorted(k for k in LOADERS if k != "environment_map"))
def test_policy_allows_paths_inside_the_roots(tree, loader):
    kind = EXT[loader]
    name = {"hair": "g.hair", "usd_curves": "g.usda", "obj": "m.obj", "usd_mesh": "m.usda"}[kind]
    for value in (f"../assets/{name}", str(tree["root"] / "assets" / name), f"link_in_{kind}{SUFFIX[kind]}"):
        _assert_small_asset(kind, LOADERS[loader](value, tree["jobs"], tree["policy"]))
    # the unrestricted policy (the CLI's default) reads outside too
    _assert_small_asset(kind, LOADERS[loader](f"../../outside/{name}", tree["jobs"], AccessPolicy()))


def _assert_small_asset(kind: str, loaded) -> None:
    """``loaded`` is the asset _write_small_assets wrote: the 4 x 3 straight groom's points, or the triangle."""
    if kind in ("hair", "usd_curves"):
        g = builtin_groom("straight", strands=4, segments=3)
        assert loaded.points.shape == (16, 3) and np.array_equal(loaded.points, g.points)
        if hasattr(loaded, "strand_offsets"):      # a Groom (read_hair gives the file's HairFile record)
            assert list(loaded.strand_offsets) == list(g.strand_offsets)
    else:
        assert loaded.positions.tolist() == [[0, 0, 0], [1, 0, 0], [0, 1, 0]]
        assert loaded.indices.tolist() == [[0, 1, 2]]


def test_the_policy_is_injected_from_settings_never_read_from_the_environment(tree, monkeypatch):
    policy = AccessPolicy.from_settings(Settings(asset_roots=json.dumps([str(tree["root"])])))
    with pytest.raises(AssetError, match="outside the allowed asset roots"):
        load_groom("file:../../outside/g.hair", tree["jobs"], policy=policy)
    load_groom("file:../assets/g.hair", tree["jobs"], policy=policy)
    both = AccessPolicy.from_settings(Settings(asset_roots=os.pathsep.join([str(tree["outside"]), str(tree["root"])])))
    load_groom("file:../../outside/g.hair", tree["jobs"], policy=both)
    assert not AccessPolicy.from_settings(Settings(asset_roots=None)).restricted
    # the environment is the entry points' business (CLI, app factory, worker): a loader given no policy reads
    # what its caller allows, whatever HAIRLOOK_ASSET_ROOTS says
    monkeypatch.setenv("HAIRLOOK_ASSET_ROOTS", json.dumps([str(tree["root"])]))
    load_groom("file:../../outside/g.hair", tree["jobs"])
    job = tree["jobs"] / "outside-job.json"
    job.write_text(json.dumps({"schema_version": 1, "scene": {"grooms": [{"source": "file:../../outside/g.hair"}]}}))
    r = subprocess.run([sys.executable, "-m", "hairlook", "prepare", str(job), "--out", str(tree["jobs"] / "p")],
                       capture_output=True, text=True, env={**os.environ, "HAIRLOOK_ASSET_ROOTS": str(tree["root"])})
    assert r.returncode == 2 and "outside the allowed asset roots" in r.stderr, r.stderr


def test_resolve_asset_path_names_field_value_and_roots(tree):
    with pytest.raises(AssetError) as ei:
        resolve_asset_path("../../outside/g.hair", tree["jobs"], tree["policy"], field="scene.grooms.3.source")
    msg = str(ei.value)
    assert msg.startswith("scene.grooms.3.source = '../../outside/g.hair': '..' leads outside")
    assert msg.endswith(f"allowed: paths inside {tree['root'].resolve()}")
    assert resolve_asset_path("../assets/g.hair", tree["jobs"], tree["policy"]) == \
        (tree["root"] / "assets" / "g.hair").resolve()
    for bad in ("", "a\0b.hair"):
        with pytest.raises(AssetError, match="not a usable path"):
            resolve_asset_path(bad, tree["jobs"], tree["policy"])
    with pytest.raises(AssetError, match="no path"):
        resolve_asset_path("../assets/g.hair", tree["jobs"], AccessPolicy.within([]))


# ------------------------------------------------------------------------------------------------ file kinds
@pytest.mark.parametrize("loader", sorted(LOADERS))
@pytest.mark.parametrize("kind, expect", [("dev_zero", "character device"), ("fifo", "FIFO"),
                                          ("directory", "directory"), ("missing", "No such file")])
def test_every_loader_refuses_non_regular_files_without_blocking(tmp_path, loader, kind, expect):
    ext = SUFFIX[EXT[loader]]
    if kind == "dev_zero":
        value = "/dev/zero"
        # a name with the loader's extension, pointing at the device
        os.symlink("/dev/zero", tmp_path / f"zero{ext}")
        value = f"zero{ext}"
    elif kind == "fifo":
        os.mkfifo(tmp_path / f"pipe{ext}")
        value = f"pipe{ext}"
    elif kind == "directory":
        (tmp_path / f"dir{ext}").mkdir()
        value = f"dir{ext}"
    else:
        value = f"nope{ext}"
    with pytest.raises(AssetError) as ei:
        within(lambda: LOADERS[loader](value, tmp_path, AccessPolicy()))
    assert expect in str(ei.value) and value in str(ei.value)


# ------------------------------------------------------------------------------------------------ budget
def test_builtin_groom_points_are_checked_before_allocation(monkeypatch):
    with pytest.raises(AssetError) as ei:
        builtin_groom("wavy", strands=5_000_000, segments=512)
    assert "2565000000" in str(ei.value) and "limit 10000000" in str(ei.value)
    with pytest.raises(AssetError, match=r"absurd point count 101000000 \(limit 10000000\).*HAIRLOOK_MAX_POINTS"):
        load_groom("builtin:wavy?strands=1000000&segments=100")
    small = Budget.from_settings(Settings(max_points=1000))
    with pytest.raises(AssetError, match="limit 1000"):
        load_groom("builtin:wavy?strands=100&segments=10", budget=small)
    assert load_groom("builtin:wavy?strands=100&segments=9", budget=small.fresh()).num_points == 1000
    monkeypatch.setenv("HAIRLOOK_MAX_POINTS", "1000")   # read by the entry points only
    assert load_groom("builtin:wavy?strands=100&segments=10").num_points == 1100


def test_max_points_query_is_capped_and_the_job_total_counts(tmp_path):
    g = builtin_groom("straight", strands=10, segments=4)
    write_groom(tmp_path / "g.hair", g)
    b = Budget(max_points=40, max_points_cap=60)
    with pytest.raises(AssetError, match="absurd point count 50 .limit 40"):
        load_groom("file:g.hair", tmp_path, budget=b)
    assert load_groom("file:g.hair?max_points=50", tmp_path, budget=b).num_points == 50
    with pytest.raises(AssetError, match="max_points=100 is above the largest allowed, 60"):
        load_groom("file:g.hair?max_points=100", tmp_path, budget=b)
    job = Budget(max_points=100, max_job_points=120)
    load_groom("file:g.hair", tmp_path, budget=job)
    load_groom("builtin:straight?strands=10&segments=6", budget=job)
    assert job.used_points == 120
    (tmp_path / "m.obj").write_text(OBJ_TRI)
    with pytest.raises(AssetError, match="above the job's limit of 120"):
        load_mesh("file:m.obj", tmp_path, budget=job)


@pytest.mark.parametrize("dseg", [0, 65536, 70000, 2**32 - 1])
def test_hair_default_segments_out_of_range(tmp_path, dseg):
    strands = 1
    points = min(strands * (dseg + 1), 2**32 - 1) if dseg else 2
    p = tmp_path / "d.hair"
    with open(p, "wb") as f:
        f.write(_hair_header(strands, points, 2, dseg=dseg))
        f.truncate(HEADER_SIZE + 12 * points)            # sparse body of the size the header implies
    with pytest.raises(AssetError) as ei:
        read_hair(p, max_points=2**32 - 1, budget=Budget(max_asset_bytes=1 << 40, max_points_cap=2**32))
    assert f"default segments {dseg} out of range" in str(ei.value) and "[1, 65535]" in str(ei.value)


def test_hair_header_is_checked_before_the_body_is_read(tmp_path):
    p = tmp_path / "big.hair"
    n = 200_000_000
    with open(p, "wb") as f:                              # 2.4 GB sparse, consistent header
        f.write(_hair_header(1, n, 2, dseg=n - 1))
        f.truncate(HEADER_SIZE + 12 * n)
    with pytest.raises(AssetError, match="max_asset_bytes|HAIRLOOK_MAX_ASSET_BYTES|limit"):
        read_hair(p, max_points=n)


# ------------------------------------------------------------------------------------------------ memory
_LIMITED = textwrap.dedent("""
    import json, resource, sys
    resource.setrlimit(resource.RLIMIT_AS, ({limit}, {limit}))
    from hairlook.errors import AssetError
    from hairlook.assets.grooms import builtin_groom, load_groom
    from hairlook.assets.meshes import load_mesh
    try:
        kind, arg = sys.argv[1], sys.argv[2]
        if kind == "groom":
            load_groom(arg)
        elif kind == "mesh":
            load_mesh(arg)
        else:
            builtin_groom("wavy", strands=int(arg), segments=512)
        print(json.dumps({{"result": "loaded"}}))
    except AssetError as e:
        print(json.dumps({{"result": "AssetError", "message": str(e),
                          "maxrss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}}))
""")


def _sparse(path: Path, size: int, head: bytes = b"") -> Path:
    with open(path, "wb") as f:
        f.write(head)
        f.truncate(size)
    return path


def _crate_bomb(d: Path) -> Path:
    """A small crate file whose points array claims 10^12 elements (usd-core would allocate, or crash)."""
    pts = np.zeros((1000, 3), np.float32)
    pts[:, 0] = np.arange(1000)
    p = d / "bomb.usdc"
    write_usd_curves(p, pts, np.full(100, 10), curve_type="linear")
    data = bytearray(p.read_bytes())
    needle = struct.pack("<Q", 1000) + pts[:1].tobytes()   # the points array: count, then the first point
    at = bytes(data).find(needle)
    assert at > 0
    struct.pack_into("<Q", data, at, 10 ** 12)
    p.write_bytes(data)
    return p


@pytest.mark.parametrize("case", ["builtin_5M_x_512", "builtin_source_1M_x_100", "hair_3gib_no_magic",
                                  "hair_3gib_consistent_header", "obj_3gib", "obj_dev_zero", "usda_3gib",
                                  "usdc_array_bomb"])
def test_loaders_stay_within_a_1gib_address_space(tmp_path, case):
    if case == "builtin_5M_x_512":
        argv = ["raw", "5000000"]
    elif case == "builtin_source_1M_x_100":
        argv = ["groom", "builtin:wavy?strands=1000000&segments=100"]
    elif case == "hair_3gib_no_magic":
        argv = ["groom", f"file:{_sparse(tmp_path / 'x.hair', 3 * GIB)}"]
    elif case == "hair_3gib_consistent_header":
        n = (3 * GIB) // 12
        p = _sparse(tmp_path / "y.hair", HEADER_SIZE + 12 * n, _hair_header(1, n, 2, dseg=n - 1))
        argv = ["groom", f"file:{p}?max_points=500000000"]
    elif case == "obj_3gib":
        argv = ["mesh", f"file:{_sparse(tmp_path / 'x.obj', 3 * GIB, b'v 0 0 0' + b' ' * 100)}"]
    elif case == "obj_dev_zero":
        os.symlink("/dev/zero", tmp_path / "zero.obj")
        argv = ["mesh", f"file:{tmp_path / 'zero.obj'}"]
    elif case == "usda_3gib":
        argv = ["groom", f"file:{_sparse(tmp_path / 'x.usda', 3 * GIB, b'#usda 1.0')}"]
    else:
        argv = ["groom", f"file:{_crate_bomb(tmp_path)}"]
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", _LIMITED.format(limit=GIB), *argv], capture_output=True,
                          text=True, timeout=300, env=env, cwd=REPO_ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "MemoryError" not in proc.stderr and "Traceback" not in proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["result"] == "AssetError", out
    # well under the 1 GiB address space (interpreter, numpy and usd-core included; the defect was 6.3 GB)
    assert out["maxrss_kib"] < 768 * 1024, f"{out['maxrss_kib'] / 1024:.0f} MiB resident"
    assert "\n" not in out["message"]


# ------------------------------------------------------------------------------------------------ USD layers
def _layer(p: Path, body: str) -> Path:
    p.write_text("#usda 1.0\n" + body)
    return p


@pytest.mark.parametrize("how", ["sublayer", "reference", "payload", "variant_reference", "value_clip"])
def test_usd_dependencies_go_through_the_policy(tree, how):
    root = tree["root"]
    rel = "../outside/g.usda"
    body = {
        "sublayer": f'(\n    subLayers = [@{rel}@]\n)\n',
        "reference": f'def Xform "Root" (\n    references = @{rel}@</Root>\n)\n{{\n}}\n',
        "payload": f'def Xform "Root" (\n    payload = @{rel}@</Root>\n)\n{{\n}}\n',
        "variant_reference": ('def Xform "Root" (\n    variants = {\n        string v = "a"\n    }\n'
                              '    prepend variantSets = "v"\n)\n{\n    variantSet "v" = {\n        "a" (\n'
                              f'            references = @{rel}@</Root>\n        ) {{\n        }}\n    }}\n}}\n'),
        "value_clip": None,
    }[how]
    p = root / f"{how}.usda"
    if body is None:
        from pxr import Sdf, Usd, UsdGeom

        stage = Usd.Stage.CreateNew(str(p))
        c = UsdGeom.BasisCurves.Define(stage, "/Root/Hair")
        c.CreateTypeAttr("linear")
        c.CreateCurveVertexCountsAttr([2])
        c.CreatePointsAttr([(0, 0, 0), (1, 1, 1)])
        clips = Usd.ClipsAPI(c.GetPrim())
        clips.SetClipAssetPaths([Sdf.AssetPath(rel)])
        clips.SetClipPrimPath("/Root/Hair")
        clips.SetClipActive([(0, 0)])
        clips.SetClipTimes([(0, 0)])
        stage.GetRootLayer().Save()
    else:
        _layer(p, body)
    with pytest.raises(AssetError) as ei:
        read_usd_curves(p, policy=tree["policy"])
    msg = str(ei.value)
    assert f"@{rel}@" in msg and "outside the allowed asset roots" in msg and str(root.resolve()) in msg, msg
    assert read_usd_curves(p, policy=AccessPolicy()).num_points >= 2   # unrestricted: today's behaviour


def test_usd_dependencies_inside_the_roots_and_fifo_layers(tree):
    root = tree["root"]
    p = _layer(root / "ok.usda", '(\n    subLayers = [@assets/g.usda@]\n)\n')
    assert read_usd_curves(p, policy=tree["policy"]).num_points == 16
    os.mkfifo(root / "pipe.usda")
    q = _layer(root / "fifo.usda", '(\n    subLayers = [@pipe.usda@]\n)\n')
    for pol in (tree["policy"], AccessPolicy()):
        with pytest.raises(AssetError, match="FIFO"):
            within(lambda pol=pol: read_usd_curves(q, policy=pol))


def test_usd_layer_bytes_count_together(tree):
    root = tree["root"]
    p = _layer(root / "two.usda", '(\n    subLayers = [@assets/g.usda@]\n)\n')
    total = p.stat().st_size + (root / "assets" / "g.usda").stat().st_size
    with pytest.raises(AssetError, match="USD layers together"):
        read_usd_curves(p, budget=Budget(max_asset_bytes=total - 1))
    read_usd_curves(p, budget=Budget(max_asset_bytes=total))


def test_usdc_array_bombs_are_refused_before_usd_core_reads_them(tmp_path):
    p = _crate_bomb(tmp_path)
    with pytest.raises(AssetError, match="refused USD crate file: an array value declares 1000000000000"):
        read_usd_curves(p)
    data = bytearray(p.read_bytes())
    at = bytes(data).find(struct.pack("<Q", 10 ** 12))
    struct.pack_into("<Q", data, at, 2000)             # more elements than the file holds after the count
    p.write_bytes(data)
    with pytest.raises(AssetError, match="only .* bytes follow it in the file"):
        read_usd_curves(p)


def test_usdz_packages_are_checked_entry_by_entry(tmp_path):
    from pxr import Sdf, UsdUtils

    g = builtin_groom("straight", strands=4, segments=3)
    write_usd_curves(tmp_path / "g.usdc", g.points, np.diff(g.strand_offsets), curve_type="linear")
    assert UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(tmp_path / "g.usdc")), str(tmp_path / "g.usdz"))
    assert read_usd_curves(tmp_path / "g.usdz").num_points == 16
    with zipfile.ZipFile(tmp_path / "c.usdz", "w", zipfile.ZIP_DEFLATED) as z:
        z.write(tmp_path / "g.usdc", "g.usdc")
    with pytest.raises(AssetError, match="is compressed"):
        read_usd_curves(tmp_path / "c.usdz")
    bomb = _crate_bomb(tmp_path)
    with zipfile.ZipFile(tmp_path / "b.usdz", "w", zipfile.ZIP_STORED) as z:
        z.write(bomb, "bomb.usdc")
    with pytest.raises(AssetError, match=r"b.usdz\[bomb.usdc\].*declares 1000000000000"):
        read_usd_curves(tmp_path / "b.usdz")


# ------------------------------------------------------------------------------------------------ float32
def test_obj_vertex_beyond_float32_names_file_line_and_range(tmp_path):
    p = tmp_path / "big.obj"
    p.write_text("v 0 0 0\nv 1e39 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(AssetError) as ei:
        _no_warnings(read_obj, p)
    assert str(ei.value).startswith(f"{p}:2: coordinate 1e+39 exceeds the float32 range")
    p.write_text("v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(AssetError, match="non-finite vertex coordinates"):
        _no_warnings(read_obj, p)
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 1e300 0 0\nf 1//1 2//1 3//1\n")
    m = _no_warnings(read_obj, p)                      # a huge normal is only a direction
    assert np.isfinite(m.normals).all()


def test_usd_values_beyond_float32_are_named(tmp_path):
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    p = tmp_path / "d.usda"
    stage = Usd.Stage.CreateNew(str(p))
    c = UsdGeom.BasisCurves.Define(stage, "/Root/Hair")
    c.CreateTypeAttr("linear")
    c.CreateCurveVertexCountsAttr([2])
    c.GetPrim().CreateAttribute("points", Sdf.ValueTypeNames.Point3dArray).Set(
        Vt.Vec3dArray([Gf.Vec3d(0, 0, 0), Gf.Vec3d(1e39, 0, 0)]))
    stage.GetRootLayer().Save()
    # usd-core converts the double points to the schema's point3f itself (1e39 -> inf): named as not finite
    with pytest.raises(AssetError, match=r"Root/Hair: point 1 is not finite \(NaN/Inf\): \[inf, 0.0, 0.0\]"):
        _no_warnings(read_usd_curves, p)
    g = builtin_groom("straight", strands=2, segments=2)
    p = tmp_path / "scaled.usda"
    write_usd_curves(p, g.points, [3, 3], curve_type="linear")
    stage = Usd.Stage.Open(str(p))
    UsdGeom.Xformable(stage.GetPrimAtPath("/Root")).AddScaleOp(UsdGeom.XformOp.PrecisionDouble).Set(
        Gf.Vec3d(1e300, 1e300, 1e300))
    stage.GetRootLayer().Save()
    with pytest.raises(AssetError, match="after the prim's transform.*exceeds the float32 range"):
        _no_warnings(read_usd_curves, p)


def test_groom_transform_beyond_float32_is_named():
    g = builtin_groom("straight", strands=2, segments=2)
    big = type(g)(g.points * np.float32(1e33), g.radius, g.strand_offsets)
    with pytest.raises(AssetError, match=r"scene.grooms.0 \(scale 1e\+06.*transformed point .* float32"):
        _no_warnings(big.transformed, (0, 0, 0), 1e6, name="scene.grooms.0")


def test_environment_map_header_against_the_budget(tmp_path):
    import OpenImageIO as oiio

    small = tmp_path / "sky.exr"
    buf = oiio.ImageBuf(oiio.ImageSpec(8, 4, 3, "float"))
    assert buf.write(str(small))
    assert check_environment_map("sky.exr", tmp_path) == small.resolve()
    # 8 x 4 texels x (3 float channels + one float4) = 896 bytes decoded
    with pytest.raises(AssetError, match="needs 896 bytes decoded, more than the limit of 800"):
        check_environment_map("sky.exr", tmp_path, budget=Budget(max_asset_bytes=800))
    # decoded size is what counts, not the file's: a constant 2048 x 1024 EXR compresses to a few KB
    flat = tmp_path / "flat.exr"
    spec = oiio.ImageSpec(2048, 1024, 3, "half")
    spec.attribute("compression", "zip")
    assert oiio.ImageBuf(spec).write(str(flat)) and flat.stat().st_size < 100_000
    with pytest.raises(AssetError, match="2048 x 1024 map of 3 channel.* needs 58720256 bytes decoded"):
        check_environment_map(str(flat), None, budget=Budget(max_asset_bytes=50 << 20))
    (tmp_path / "junk.exr").write_bytes(b"not an image")
    with pytest.raises(AssetError, match="scene.environment.file = 'junk.exr'.*not an image"):
        check_environment_map("junk.exr", tmp_path)


# ------------------------------------------------------------------------------------------------ fuzzing
_INTERESTING = st.sampled_from([0, 1, 2, 3, 7, 65535, 65536, 2**31 - 1, 2**32 - 1])


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(strands=st.one_of(_INTERESTING, st.integers(0, 50)), points=st.one_of(_INTERESTING, st.integers(0, 200)),
       flags=st.integers(0, 31), dseg=st.one_of(_INTERESTING, st.integers(0, 10)),
       dthick=st.floats(allow_nan=True, allow_infinity=True, width=32), body=st.integers(0, 4000),
       fill=st.sampled_from([b"\0", b"\xff", b"\x7f\x7f\x7f\x7f", b"\x01\x00"]))
def test_fuzzed_hair_files_only_raise_asset_error(tmp_path, strands, points, flags, dseg, dthick, body, fill):
    p = tmp_path / "f.hair"
    p.write_bytes(_hair_header(strands, points, flags, dseg, dthick) + (fill * body)[:body])
    try:
        h = _no_warnings(read_hair, p, max_points=1000)
    except AssetError:
        return
    g = h.to_groom()
    assert g.num_points == points <= 1000 and np.isfinite(g.points).all()


_OBJ_TOKEN = st.sampled_from(["0", "1", "-1", "2", "1e39", "-1e39", "1e308", "nan", "inf", "x", "",
                              "9" * 5000, "1/1", "1//1", "1/1/1", "-2//-1", "0.5", "3/", "//"])
_OBJ_LINE = st.builds(lambda tag, toks: " ".join([tag, *toks]), st.sampled_from(["v", "vn", "vt", "f", "#", "o"]),
                      st.lists(_OBJ_TOKEN, max_size=6))


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lines=st.lists(_OBJ_LINE, max_size=12))
def test_fuzzed_obj_files_only_raise_asset_error(tmp_path, lines):
    p = tmp_path / "f.obj"
    p.write_text(OBJ_TRI + "\n".join(lines) + "\n")
    try:
        m = _no_warnings(read_obj, p)
    except AssetError as e:
        assert "\n" not in str(e) and len(str(e)) < 1000
        return
    assert np.isfinite(m.positions).all() and np.isfinite(m.normals).all()
    assert m.indices.max() < m.num_vertices
