"""The prepare cache (hairlook.prepare.cache) and scene.json's geometry_key: what keys them, that a hit writes what
an uncached prepare writes, eviction, two processes on one folder, the access policy."""

from __future__ import annotations

import copy
import json
import multiprocessing
import os
from pathlib import Path

import pytest

from hairlook.assets.access import AccessPolicy
from hairlook.assets.grooms import builtin_groom
from hairlook.assets.hairfile import write_groom
from hairlook.config import Settings
from hairlook.errors import AssetError
from hairlook.prepare import cache as cache_mod
from hairlook.prepare.cache import PrepareCache, cache_key, geometry_inputs
from hairlook.prepare.pipeline import prepare_job
from hairlook.schema.job import validate_job
from support import build_job

ANIMATION = {"keyframes": [{"time": 0.0}, {"time": 1.0, "rotate_deg": [0.0, 0.0, 40.0],
                                              "translate": [0.1, 0.0, 0.0]}]}


def _job(data: dict):
    return validate_job(copy.deepcopy(data))


def _key(data: dict, base: Path, policy: AccessPolicy | None = None) -> str:
    return cache_key(geometry_inputs(_job(data), base, policy=policy)[0])


def _prepare(data: dict, job_dir: Path, out: Path, cache: PrepareCache | None = None,
             policy: AccessPolicy | None = None) -> dict:
    report: dict = {}
    prepare_job(_job(data), job_dir / "job.json", out, cache=cache, cache_report=report, policy=policy)
    return report


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _scene(folder: Path) -> dict:
    return json.loads((folder / "scene.json").read_text())


@pytest.fixture
def hair_file(tmp_path) -> Path:
    p = tmp_path / "assets" / "head.hair"
    p.parent.mkdir(parents=True, exist_ok=True)
    write_groom(p, builtin_groom("wavy", strands=300, segments=8, seed=5))
    return p


# ------------------------------------------------------------------------------------------------ the key
def _set(data: dict, path: str, value) -> dict:
    out = copy.deepcopy(data)
    d = out
    parts = path.split(".")
    for p in parts[:-1]:
        d = d[int(p)] if isinstance(d, list) else d.setdefault(p, {})
    d[parts[-1]] = value
    return out


BASE = build_job(scene__grooms=[{"source": "builtin:wavy?strands=500&segments=10&seed=3",
                                 "material": {"melanin": 0.4}},
                                {"source": "builtin:straight?strands=200&segments=6", "skin_to": 0}])

KEY_CHANGES = {
    "groom source strands": ("scene.grooms.0.source", "builtin:wavy?strands=501&segments=10&seed=3"),
    "groom source segments": ("scene.grooms.0.source", "builtin:wavy?strands=500&segments=11&seed=3"),
    "groom source seed": ("scene.grooms.0.source", "builtin:wavy?strands=500&segments=10&seed=4"),
    "groom source style": ("scene.grooms.0.source", "builtin:curly?strands=500&segments=10&seed=3"),
    "groom translate": ("scene.grooms.0.transform", {"translate": [0.0, 0.0, 0.01]}),
    "groom scale": ("scene.grooms.0.transform", {"scale": 1.01}),
    "groom skin_to": ("scene.grooms.1.skin_to", None),
    "groom lod strand_fraction": ("scene.grooms.0.lod", {"strand_fraction": 0.5}),
    "groom lod max_strands": ("scene.grooms.0.lod", {"max_strands": 100}),
    "lod strand_fraction": ("lod.strand_fraction", 0.5),
    "lod max_strands": ("lod.max_strands", 100),
    "lod segment_budget": ("lod.segment_budget", 2000),
    "lod thickness_compensation": ("lod.thickness_compensation", False),
    "lod vertex_skip": ("lod.vertex_skip", True),
    "lod degenerate_mode": ("lod.degenerate_mode", "zero_radius"),
    "lod cull_hidden": ("lod.cull_hidden", False),
    "geometry segment_order": ("geometry.segment_order", "strand"),
    "geometry segments_per_box": ("geometry.segments_per_box", 2),
    "geometry boxes_per_segment": ("geometry.boxes_per_segment", 2),
    "camera position": ("scene.camera.position", [0.0, -4.4, 0.6]),
    "camera look_at": ("scene.camera.look_at", [0.0, 0.0, 0.3]),
    "camera up": ("scene.camera.up", [0.1, 0.0, 1.0]),
    "camera focal length": ("scene.camera.focal_length_mm", 50.0),
    "camera sensor width": ("scene.camera.sensor_width_mm", 24.0),
    "render width": ("render.width", 65),
    "render height": ("render.height", 65),
    "mesh radius": ("scene.meshes.0.radius", 0.9),
    "mesh center": ("scene.meshes.0.center", [0.0, 0.0, 0.1]),
    "mesh animation": ("scene.meshes.0.animation", ANIMATION),
}

KEY_SAME = {
    "groom material": ("scene.grooms.0.material", {"melanin": 0.9, "model": "chiang"}),
    "groom name": ("scene.grooms.0.name", "fringe"),
    "mesh albedo": ("scene.meshes.0.albedo", [0.5, 0.2, 0.1]),
    "mesh name": ("scene.meshes.0.name", "head"),
    "lights": ("scene.lights", [{"type": "directional", "direction_to_light": [0.0, -1.0, 1.0],
                                 "irradiance": [1.0, 2.0, 3.0]}]),
    "environment": ("scene.environment", {"type": "uniform", "radiance": [0.1, 0.2, 0.3]}),
    "render spp": ("render.spp", 64),
    "render seed": ("render.seed", 7),
    "render bounces": ("render.max_bounces", 9),
    "render opaque bounces": ("render.max_opaque_bounces", 3),
    "render aovs": ("render.aovs", ["albedo"]),
    "render clamp": ("render.clamp", 10.0),
    "render denoise": ("render.denoise", True),
    "render path_loop": ("render.path_loop", "wavefront"),
    "render time (static scene)": ("render.time", 0.5),
    "geometry mode": ("geometry.mode", "dots"),
    "geometry end_caps": ("geometry.end_caps", "none"),
    "geometry smooth_tangents": ("geometry.smooth_tangents", False),
}


@pytest.mark.parametrize("name", sorted(KEY_CHANGES))
def test_key_changes_with_each_geometry_input(name, tmp_path):
    path, value = KEY_CHANGES[name]
    assert _key(_set(BASE, path, value), tmp_path) != _key(BASE, tmp_path), name


@pytest.mark.parametrize("name", sorted(KEY_SAME))
def test_key_ignores_per_job_inputs(name, tmp_path):
    path, value = KEY_SAME[name]
    assert _key(_set(BASE, path, value), tmp_path) == _key(BASE, tmp_path), name


def test_key_takes_render_time_when_a_mesh_is_animated(tmp_path):
    animated = _set(BASE, "scene.meshes.0.animation", ANIMATION)
    assert _key(_set(animated, "render.time", 0.5), tmp_path) != _key(animated, tmp_path)


def test_key_follows_the_bytes_of_a_hair_file_not_its_path(tmp_path, hair_file):
    data = build_job(scene__grooms=[{"source": "file:assets/head.hair"}])
    k0 = _key(data, tmp_path)
    other = tmp_path / "elsewhere" / "copy.hair"
    other.parent.mkdir()
    other.write_bytes(hair_file.read_bytes())
    assert _key(_set(data, "scene.grooms.0.source", f"file:{other}"), tmp_path) == k0   # same bytes
    raw = bytearray(hair_file.read_bytes())
    raw[-1] ^= 0x01                                                 # one bit of the last radius / point
    hair_file.write_bytes(bytes(raw))
    assert _key(data, tmp_path) != k0
    assert _key(_set(data, "scene.grooms.0.source", "file:assets/head.hair?max_points=100000"), tmp_path) != \
        _key(data, tmp_path)


def test_key_changes_with_the_code_version(tmp_path, monkeypatch):
    k0 = _key(BASE, tmp_path)
    monkeypatch.setattr(cache_mod, "PREPARE_CACHE_VERSION", cache_mod.PREPARE_CACHE_VERSION + 1)
    assert _key(BASE, tmp_path) != k0


# ------------------------------------------------------------------------------------------------ hits
SCENES = {
    "builtin grooms and a sphere": BASE,
    "skinned groom on an animated mesh": _set(_set(build_job(scene__grooms=[
        {"source": "builtin:curly?strands=300&segments=8", "skin_to": 0}]), "scene.meshes.0.animation",
        ANIMATION), "render.time", 0.4),
    "skinned groom on a static mesh": build_job(scene__grooms=[{"source": "builtin:straight?strands=300",
                                                                 "skin_to": 0}]),
    "animated mesh, static groom": _set(BASE, "scene.meshes.0.animation", {"bend": {"angle_deg": 40.0}}),
    "segments_per_box 3": _set(BASE, "geometry.segments_per_box", 3),
    "boxes_per_segment 2, morton": _set(_set(BASE, "geometry.boxes_per_segment", 2), "geometry.segment_order",
                                        "morton"),
    "boxes_per_segment 3, sah": _set(_set(BASE, "geometry.boxes_per_segment", 3), "geometry.segment_order", "sah"),
    "LOD budget, vertex skip": _set(_set(_set(BASE, "lod.segment_budget", 3000), "lod.vertex_skip", True),
                                    "lod.vertex_skip_distance", 1.0),
    "LOD zero_radius": _set(_set(BASE, "lod.degenerate_mode", "zero_radius"), "lod.strand_fraction", 0.3),
    "hair file, no mesh": build_job(scene__grooms=[{"source": "file:assets/head.hair"}], scene__meshes=[]),
    "far from the origin": _set(_set(BASE, "scene.camera.position", [1.0e5, -4.5, 0.6]), "scene.camera.look_at",
                                [1.0e5, 0.0, 0.2]),
}


def _wedge_variant(data: dict) -> dict:
    """The same geometry with other materials, names, albedo, lights, render settings."""
    d = copy.deepcopy(data)
    for i, g in enumerate(d["scene"]["grooms"]):
        g["material"] = {"model": "chiang", "melanin": 0.1 + 0.2 * i, "coat": 0.5}
        g["name"] = f"g{i}"
    for m in d["scene"]["meshes"]:
        m["albedo"] = [0.6, 0.3, 0.2]
        m["name"] = "skin"
    d["scene"]["lights"] = [{"type": "directional", "direction_to_light": [0.0, -1.0, 0.5], "irradiance": 5.0}]
    d["render"] = {**d["render"], "spp": 32, "seed": 9, "max_bounces": 5, "aovs": ["N"]}
    d["geometry"] = {**d["geometry"], "mode": "dots", "smooth_tangents": False}
    return d


@pytest.mark.parametrize("name", sorted(SCENES))
def test_a_hit_writes_what_an_uncached_prepare_writes(name, tmp_path, hair_file):
    data = SCENES[name]
    cache = PrepareCache(tmp_path / "cache")
    first = _prepare(data, tmp_path, tmp_path / "first", cache)
    assert first["hit"] is False and first["bytes"] > 0 and "reason" not in first
    _prepare(data, tmp_path, tmp_path / "ref")
    assert _files(tmp_path / "first") == _files(tmp_path / "ref")

    again = _prepare(data, tmp_path, tmp_path / "again", cache)
    assert again["hit"] is True and again["key"] == first["key"] and again["bytes"] == first["bytes"]
    assert _files(tmp_path / "again") == _files(tmp_path / "ref")

    variant = _wedge_variant(data)
    hit = _prepare(variant, tmp_path, tmp_path / "variant", cache)
    assert hit["hit"] is True and hit["key"] == first["key"]
    _prepare(variant, tmp_path, tmp_path / "variant_ref")
    assert _files(tmp_path / "variant") == _files(tmp_path / "variant_ref")
    assert _scene(tmp_path / "variant")["grooms"][0]["material"]["model"] == "chiang"
    assert len(cache.usage()) == 1


def test_geometry_key_across_a_wedge(tmp_path):
    keys = {}
    for name, data in {"base": BASE, "material": _set(BASE, "scene.grooms.0.material", {"melanin": 0.8}),
                       "albedo": _set(BASE, "scene.meshes.0.albedo", [0.7, 0.1, 0.1]),
                       "lights": _set(BASE, "scene.lights.0.irradiance", 9.0),
                       "spp": _set(BASE, "render.spp", 99), "seed": _set(BASE, "render.seed", 5),
                       "names": _set(BASE, "scene.grooms.0.name", "x"),
                       "order": _set(BASE, "geometry.segment_order", "strand"),
                       "mode": _set(BASE, "geometry.mode", "lss"),
                       "end_caps": _set(BASE, "geometry.end_caps", "none"),
                       "budget": _set(BASE, "lod.segment_budget", 3000)}.items():
        _prepare(data, tmp_path, tmp_path / name)
        keys[name] = _scene(tmp_path / name)["geometry_key"]
    assert isinstance(keys["base"], str) and len(keys["base"]) == 64 and int(keys["base"], 16) >= 0
    for same in ("material", "albedo", "lights", "spp", "seed", "names"):
        assert keys[same] == keys["base"], same
    for other in ("order", "mode", "end_caps", "budget"):
        assert keys[other] != keys["base"], other


def test_geometry_key_covers_every_array_byte(tmp_path):
    """Two jobs whose arrays differ only in the box table (boxes_per_segment 2 vs 3 give the same vertices) or
    only in a skinning file get different keys."""
    a = _set(_set(BASE, "geometry.boxes_per_segment", 2), "geometry.segment_order", "morton")
    b = _set(a, "geometry.boxes_per_segment", 3)
    for name, data in (("a", a), ("b", b)):
        _prepare(data, tmp_path, tmp_path / name)
    fa, fb = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert fa["groom1_vertices.f32"] == fb["groom1_vertices.f32"]
    assert _scene(tmp_path / "a")["geometry_key"] != _scene(tmp_path / "b")["geometry_key"]


def test_a_hit_is_never_written_through(tmp_path):
    """Files linked from the cache are read-only entries: preparing again into the same folder replaces them
    (unlink, then write) and leaves the entry as it was."""
    cache = PrepareCache(tmp_path / "cache")
    _prepare(BASE, tmp_path, tmp_path / "a", cache)
    assert _prepare(BASE, tmp_path, tmp_path / "out", cache)["hit"]
    entry = tmp_path / "cache" / f"v{cache_mod.PREPARE_CACHE_VERSION}" / "entries" / cache.usage()[0][2]
    before = _files(entry)
    _prepare(_set(BASE, "render.width", 80), tmp_path, tmp_path / "out")        # other geometry, same folder
    assert _files(entry) == before
    assert _prepare(BASE, tmp_path, tmp_path / "b", cache)["hit"]
    assert _files(tmp_path / "b") == _files(tmp_path / "a")


# ------------------------------------------------------------------------------------------------ the folder
def test_eviction_by_byte_budget_least_recently_used_first(tmp_path):
    jobs = {n: _set(BASE, "scene.grooms.0.source", f"builtin:wavy?strands=500&segments=10&seed={n}")
            for n in (1, 2, 3)}
    probe = PrepareCache(tmp_path / "probe")
    size = _prepare(jobs[1], tmp_path, tmp_path / "probe_out", probe)["bytes"]
    cache = PrepareCache(tmp_path / "cache", max_bytes=int(2.5 * size))
    keys = {n: _prepare(jobs[n], tmp_path, tmp_path / f"m{n}", cache)["key"] for n in (1, 2)}
    meta = {k: cache.entries / k / "meta.json" for k in keys.values()}
    os.utime(meta[keys[1]], (1000, 1000))
    os.utime(meta[keys[2]], (2000, 2000))
    assert _prepare(jobs[1], tmp_path, tmp_path / "h1", cache)["hit"]     # 1 is now the most recent
    keys[3] = _prepare(jobs[3], tmp_path, tmp_path / "m3", cache)["key"]
    assert {r[2] for r in cache.usage()} == {keys[1], keys[3]}            # 2, least recently used, went
    assert sum(r[1] for r in cache.usage()) <= cache.max_bytes
    assert _prepare(jobs[2], tmp_path, tmp_path / "m2b", cache)["hit"] is False
    assert _files(tmp_path / "m2b") == _files(tmp_path / "m2")            # the linked files stayed valid

    small = PrepareCache(tmp_path / "small", max_bytes=size // 2)          # an entry larger than the budget
    assert _prepare(jobs[1], tmp_path, tmp_path / "s1", small)["hit"] is False
    assert small.usage() == []
    assert _files(tmp_path / "s1") == _files(tmp_path / "m1")


def test_same_key_stored_twice_keeps_the_first(tmp_path):
    cache = PrepareCache(tmp_path / "cache")
    r1 = _prepare(BASE, tmp_path, tmp_path / "a", cache)
    (tmp_path / "b").mkdir()
    geo = cache.load(r1["key"], tmp_path / "b")
    assert geo is not None
    assert cache.store(r1["key"], geo, tmp_path / "b") == r1["bytes"]
    assert len(cache.usage()) == 1 and os.listdir(cache.tmp) == []


def _worker(args):
    data, job_dir, out, folder, barrier = args
    barrier.wait()
    return _prepare(data, Path(job_dir), Path(out), PrepareCache(folder))


def test_two_processes_storing_the_same_key(tmp_path):
    data = _set(BASE, "scene.grooms.0.source", "builtin:wavy?strands=4000&segments=16&seed=3")
    ctx = multiprocessing.get_context("spawn")
    with ctx.Manager() as manager:
        barrier = manager.Barrier(2)
        with ctx.Pool(2) as pool:
            reports = pool.map(_worker, [(data, str(tmp_path), str(tmp_path / f"p{i}"), str(tmp_path / "cache"),
                                          barrier) for i in range(2)])
    assert all(r["key"] == reports[0]["key"] for r in reports)
    _prepare(data, tmp_path, tmp_path / "ref")
    for i in range(2):
        assert _files(tmp_path / f"p{i}") == _files(tmp_path / "ref")
    cache = PrepareCache(tmp_path / "cache")
    assert [r[2] for r in cache.usage()] == [reports[0]["key"]]
    assert os.listdir(cache.tmp) == []
    assert _prepare(data, tmp_path, tmp_path / "after", cache)["hit"]


# ------------------------------------------------------------------------------------------------ policy
def test_a_file_outside_the_policy_is_refused_as_without_a_cache(tmp_path, hair_file):
    root = tmp_path / "allowed"
    root.mkdir()
    policy = AccessPolicy.within([root])
    data = build_job(scene__grooms=[{"source": f"file:{hair_file}"}])
    with pytest.raises(AssetError) as plain:
        _prepare(data, tmp_path, tmp_path / "plain", policy=policy)
    cache = PrepareCache(tmp_path / "cache")
    cache_mod._file_digests.clear()
    with pytest.raises(AssetError) as cached:
        _prepare(data, tmp_path, tmp_path / "cached", cache, policy=policy)
    assert str(cached.value) == str(plain.value) and "outside the allowed asset roots" in str(plain.value)
    assert not any(ident[0] == str(hair_file.resolve()) for ident in cache_mod._file_digests)   # never read
    assert cache.usage() == []
    with pytest.raises(AssetError):
        geometry_inputs(_job(data), tmp_path, policy=policy)

    inside = root / "head.hair"
    inside.write_bytes(hair_file.read_bytes())
    ok = build_job(scene__grooms=[{"source": f"file:{inside}"}])
    assert _prepare(ok, tmp_path, tmp_path / "in1", cache, policy=policy)["hit"] is False
    assert _prepare(ok, tmp_path, tmp_path / "in2", cache, policy=policy)["hit"] is True


def test_settings(tmp_path):
    s = Settings(data_dir=tmp_path)
    c = PrepareCache.from_settings(s)
    assert c is not None and c.folder == tmp_path / "prepare-cache" and c.max_bytes == 2 << 30
    assert PrepareCache.from_settings(Settings(data_dir=tmp_path, prepare_cache_dir="off")) is None
    assert PrepareCache.from_settings(Settings(data_dir=tmp_path, prepare_cache_bytes=0)) is None
    c = PrepareCache.from_settings(Settings(data_dir=tmp_path, prepare_cache_dir=str(tmp_path / "x"),
                                            prepare_cache_bytes=1000))
    assert c.folder == tmp_path / "x" and c.max_bytes == 1000


# ------------------------------------------------------------------------------------------------ render_job
def test_render_job_reports_the_prepare_cache_in_metrics(tmp_path, hairpt_path):
    from hairlook.renderer.render import render_job

    cache = PrepareCache(tmp_path / "cache")
    job_path = tmp_path / "job.json"
    job_path.write_text(json.dumps(BASE))
    first = render_job(job_path, tmp_path / "r1", prepare_cache=cache, previews=False, exe=hairpt_path)
    second = render_job(_wedge_variant(BASE) | {"geometry": BASE["geometry"]}, tmp_path / "r2",
                        job_path=job_path, prepare_cache=cache, previews=False, exe=hairpt_path)
    m1 = json.loads((tmp_path / "r1" / "metrics.json").read_text())
    m2 = json.loads((tmp_path / "r2" / "metrics.json").read_text())
    assert m1 == first.metrics and m2 == second.metrics
    p1, p2 = m1["cache"]["prepare"], m2["cache"]["prepare"]
    assert p1["hit"] is False and p2["hit"] is True and p1["key"] == p2["key"]
    assert p2["bytes"] == p1["bytes"] > 0 and p2["ms"] >= 0
    assert _scene(tmp_path / "r1" / "prepared")["geometry_key"] == _scene(tmp_path / "r2" / "prepared")["geometry_key"]
    plain = render_job(job_path, tmp_path / "r3", previews=False, exe=hairpt_path)
    assert "prepare" not in plain.metrics.get("cache", {})
    for key in set(plain.metrics.get("cache", {})):           # what hairpt wrote is kept
        assert key in m1["cache"]


def test_usd_groom_keys_every_layer(tmp_path):
    pytest.importorskip("pxr")
    import numpy as np

    from hairlook.assets.usd import write_usd_curves

    g = builtin_groom("straight", strands=100, segments=4)
    counts = np.diff(g.strand_offsets)
    (tmp_path / "layers").mkdir()
    write_usd_curves(tmp_path / "layers" / "curves.usda", g.points, counts, widths=2.0 * g.radius)
    (tmp_path / "root.usda").write_text('#usda 1.0\n(\n    subLayers = [@layers/curves.usda@]\n)\n')
    data = build_job(scene__grooms=[{"source": "file:root.usda?prim=/Root/Hair"}])
    cache = PrepareCache(tmp_path / "cache")
    assert _prepare(data, tmp_path, tmp_path / "a", cache)["hit"] is False
    assert _prepare(data, tmp_path, tmp_path / "b", cache)["hit"] is True
    _prepare(data, tmp_path, tmp_path / "ref")
    assert _files(tmp_path / "b") == _files(tmp_path / "ref")
    write_usd_curves(tmp_path / "layers" / "curves.usda", g.points * 1.01, counts, widths=2.0 * g.radius)
    assert _prepare(data, tmp_path, tmp_path / "c", cache)["hit"] is False      # the sublayer changed
    _prepare(data, tmp_path, tmp_path / "ref2")
    assert _files(tmp_path / "c") == _files(tmp_path / "ref2")
