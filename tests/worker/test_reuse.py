"""The reuse key (hairlook.worker.reuse): every job field, every byte of every file the job reads, every
shader and the device change it; render.reuse and the files' paths do not; reuse false never reuses."""

from __future__ import annotations

import shutil
from pathlib import Path
from types import SimpleNamespace

from hairlook.assets.access import AccessPolicy
from hairlook.schema.job import Job, validate_job
from hairlook.worker.reuse import (
    EXCLUDED_FIELDS,
    Reused,
    canonical_document,
    renderer_fingerprint,
    reuse_key,
    try_reuse,
)
from support import build_job

DEVICE = {"backend": "lavapipe", "name": "llvmpipe (LLVM 15.0.6, 256 bits)", "type": "cpu",
          "api_version": "1.4.305", "driver": {"name": "llvmpipe", "info": "Mesa 25.0.7", "id": 13}}
POLICY = AccessPolicy.anywhere()
OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"


def key(doc: dict, base: Path, renderer: str = "r" * 64, device: dict | None = None) -> str:
    return reuse_key(validate_job(doc), base_dir=base, policy=POLICY, renderer=renderer,
                     device=DEVICE if device is None else device)


def _leaves(value, path=()):
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(value, list) and value and all(isinstance(v, int | float) and not isinstance(v, bool)
                                                   for v in value):
        for i, v in enumerate(value):
            yield (*path, i), v
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _leaves(v, (*path, i))
    else:
        yield path, value


def _set(doc: dict, path: tuple, value) -> dict:
    out = validate_job(doc).model_dump(mode="json")
    d = out
    for p in path[:-1]:
        d = d[p]
    d[path[-1]] = value
    return out


def _other_values(value):
    if isinstance(value, bool):
        return [not value]
    if isinstance(value, int):
        return [value + 1, value - 1, 1, 2]
    if isinstance(value, float):
        return [value * 0.5 + 0.01, value + 0.25, value - 0.25, 0.3, 1.0]
    return []


def test_every_field_of_the_document_but_render_reuse_is_in_the_key(tmp_path):
    doc = build_job()
    base = key(doc, tmp_path)
    full = validate_job(doc).model_dump(mode="json")
    canon = canonical_document(validate_job(doc), tmp_path, POLICY)
    for section, name in EXCLUDED_FIELDS:
        assert name not in canon[section]
        del full[section][name]
    assert canon == full                   # nothing else is left out: a hash of all of it
    changed = skipped = 0
    for path, value in _leaves(validate_job(doc).model_dump(mode="json")):
        for other in _other_values(value):
            if other == value:
                continue
            try:
                variant = validate_job(_set(doc, path, other))
            except Exception:
                continue
            if path == ("render", "reuse"):
                assert key(variant.model_dump(mode="json"), tmp_path) == base
                skipped += 1
            else:
                assert key(variant.model_dump(mode="json"), tmp_path) != base, path
                changed += 1
            break
    assert changed > 60 and skipped == 1


def test_examples_of_fields(tmp_path):
    base = key(build_job(), tmp_path)
    assert key(build_job(), tmp_path) == base
    assert key(build_job(render__reuse=False), tmp_path) == base
    for variant in (build_job(scene={"grooms": [{"source": "builtin:wavy?strands=500&segments=10&seed=3",
                                                 "material": {"model": "far_field", "melanin": 0.41}}]}),
                    build_job(render__spp=9), build_job(render__denoise=True), build_job(geometry__mode="dots"),
                    build_job(lod__strand_fraction=0.5), build_job(scene__camera__focal_length_mm=41.0)):
        assert key(variant, tmp_path) != base
    assert key(build_job(), tmp_path, device={**DEVICE, "driver": {**DEVICE["driver"], "info": "Mesa 25.1"}}) != base
    assert key(build_job(), tmp_path, renderer="s" * 64) != base


def test_files_are_named_by_content(tmp_path):
    mesh = tmp_path / "a" / "head.obj"
    mesh.parent.mkdir()
    mesh.write_text(OBJ)
    env = tmp_path / "a" / "sky.hdr"
    env.write_bytes(b"#?RADIANCE\n" + bytes(range(64)))
    doc = build_job(scene={"meshes": [{"source": f"file:{mesh}"}],
                           "environment": {"type": "latlong", "file": "a/sky.hdr"}})
    base = key(doc, tmp_path)
    canon = canonical_document(validate_job(doc), tmp_path, POLICY)
    assert canon["scene"]["meshes"][0]["source"].startswith("sha256:") and str(tmp_path) not in str(canon)
    # the same bytes under another path (another worker's asset cache): the same key
    other = tmp_path / "b" / "copy.obj"
    other.parent.mkdir()
    shutil.copy(mesh, other)
    shutil.copy(env, other.parent / "sky.hdr")
    moved = build_job(scene={"meshes": [{"source": f"file:{other}"}],
                             "environment": {"type": "latlong", "file": "b/sky.hdr"}})
    assert key(moved, tmp_path) == base
    # one byte of the mesh, of the environment map: another key
    mesh.write_text(OBJ.replace("f 1 2 3", "f 1 3 2"))
    assert key(doc, tmp_path) != base
    mesh.write_text(OBJ)
    assert key(doc, tmp_path) == base
    data = bytearray(env.read_bytes())
    data[-1] ^= 1
    env.write_bytes(bytes(data))
    assert key(doc, tmp_path) != base


def test_a_usd_source_hashes_every_layer_it_pulls_in(tmp_path):
    (tmp_path / "sub.usda").write_text('#usda 1.0\n\ndef Xform "Extra"\n{\n}\n')
    root = tmp_path / "groom.usda"
    root.write_text('#usda 1.0\n(\n    subLayers = [@./sub.usda@]\n)\n\ndef BasisCurves "Hair"\n{\n'
                    '    int[] curveVertexCounts = [2]\n    point3f[] points = [(0, 0, 0), (0, 0, 1)]\n'
                    '    float[] widths = [0.01]\n    uniform token type = "linear"\n}\n')
    doc = build_job(scene={"grooms": [{"source": f"file:{root}?prim=/Hair"}]})
    base = key(doc, tmp_path)
    (tmp_path / "sub.usda").write_text('#usda 1.0\n\ndef Xform "Extra2"\n{\n}\n')
    assert key(doc, tmp_path) != base


def test_the_renderer_build_covers_the_binary_and_every_shader(tmp_path, monkeypatch):
    monkeypatch.delenv("HAIRLOOK_SHADER_DIR", raising=False)
    exe = tmp_path / "bin" / "hairpt"
    (exe.parent / "shaders").mkdir(parents=True)
    exe.write_bytes(b"\x7fELF hairpt")
    for name in ("pathtrace.rgen.spv", "hair.rchit.spv"):
        (exe.parent / "shaders" / name).write_bytes(b"\x03\x02\x23\x07" + name.encode())
    base = renderer_fingerprint(exe)
    assert renderer_fingerprint(exe) == base
    shader = exe.parent / "shaders" / "hair.rchit.spv"
    shader.write_bytes(shader.read_bytes()[:-1] + b"X")
    changed = renderer_fingerprint(exe)
    assert changed != base
    (exe.parent / "shaders" / "extra.comp.spv").write_bytes(b"\x03\x02\x23\x07")
    assert renderer_fingerprint(exe) not in (base, changed)
    before = renderer_fingerprint(exe)
    exe.write_bytes(b"\x7fELF hairpt 2")
    assert renderer_fingerprint(exe) != before
    other = tmp_path / "elsewhere"
    other.mkdir()
    monkeypatch.setenv("HAIRLOOK_SHADER_DIR", str(other))    # the shaders hairpt would load instead
    assert renderer_fingerprint(exe) != before


class _Port:
    def __init__(self, answer):
        self.answer, self.asked = answer, []

    def reuse(self, job, worker_id, key, work):
        self.asked.append(key)
        return self.answer


def _record(doc: dict):
    return SimpleNamespace(id="j1", document=doc)


def _keyer(job: Job, **_kw) -> str:
    return "a" * 64


def test_reuse_false_never_reuses_and_a_found_result_answers(tmp_path):
    kw = dict(device=None, policy=POLICY, job_path=tmp_path / "job.json", work=tmp_path / "w", keyer=_keyer)
    port = _Port(Reused(None, "other"))
    got = try_reuse(_record(build_job(render__reuse=False)), port, "w1", **kw)
    assert not got.answered and got.key is None and port.asked == []
    assert got.timings({"seconds": {}}) == {"seconds": {}}
    got = try_reuse(_record(build_job()), port, "w1", **kw)
    assert got.answered and got.status is None and port.asked == ["a" * 64]
    nothing = try_reuse(_record(build_job()), _Port(None), "w1", **kw)
    assert not nothing.answered and nothing.timings({}) == {"reuse_key": "a" * 64}


def test_a_failing_lookup_or_key_renders(tmp_path):
    class Broken:
        def reuse(self, *a):
            raise OSError("disk full")

    def no_key(job, **_kw):
        raise FileNotFoundError("gone")

    kw = dict(device=None, policy=POLICY, job_path=tmp_path / "job.json", work=tmp_path / "w")
    got = try_reuse(_record(build_job()), Broken(), "w1", keyer=_keyer, **kw)
    assert not got.answered and got.key == "a" * 64
    got = try_reuse(_record(build_job()), _Port(Reused(None, "x")), "w1", keyer=no_key, **kw)
    assert not got.answered and got.key is None
    got = try_reuse(_record({"render": {"spp": -1}}), _Port(Reused(None, "x")), "w1", keyer=_keyer, **kw)
    assert not got.answered


def test_job_reuse_key_with_the_real_renderer(tmp_path):
    """The real hairpt and device: a stable key, another one for another device identity."""
    from hairlook.worker.reuse import job_reuse_key

    job = validate_job(build_job())
    a = job_reuse_key(job, job_path=tmp_path / "job.json", policy=POLICY, device=None)
    assert a == job_reuse_key(job, job_path=tmp_path / "job.json", policy=POLICY, device=None)
    assert len(a) == 64
