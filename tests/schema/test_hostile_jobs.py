"""Hostile job files and documents: every problem is one JobError line naming the file, read within the budget.

Jobs will arrive from strangers. The classes checked here: files that must not be read at all (devices, FIFOs,
directories, oversized or sparse files), text that is not UTF-8 or not strict JSON (duplicate keys, NaN, huge
integers, deep nesting), lax coercions (booleans and integers are strict for every such field of the schema), and
error lists that are capped and cheap to build.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
import time
import types
import typing
from pathlib import Path

import pytest
from pydantic import BaseModel

from hairlook.cli import main
from hairlook.schema.job import (
    MAX_ERRORS,
    MAX_JSON_DEPTH,
    Bend,
    Job,
    JobError,
    Keyframe,
    load_job,
    parse_job_json,
    read_job_json,
    validate_job,
)
from support import SMALL_JOB, within

REPO_ROOT = Path(__file__).resolve().parents[2]
GIB = 1 << 30


def _one_line(err: JobError, path: Path | None = None) -> str:
    assert len(err.errors) == 1, err.errors
    assert "Traceback" not in str(err)
    if path is not None:
        assert err.source == str(path) and str(path) in str(err)
    return err.errors[0]


def _load_err(path: Path, **kw) -> str:
    with pytest.raises(JobError) as ei:
        load_job(path, **kw)
    return _one_line(ei.value, path)


# ------------------------------------------------------------------------------------------------ file kinds
def _fifo(tmp_path: Path) -> Path:
    p = tmp_path / "job_fifo.json"
    os.mkfifo(p)
    return p


@pytest.mark.parametrize("kind, expect", [
    ("dev_zero", "character device"),
    ("fifo", "FIFO"),
    ("directory", "directory"),
    ("missing", "No such file"),
    ("sparse_3gib", "more than the limit"),
])
def test_non_regular_and_oversized_job_files_are_refused_unread(tmp_path, kind, expect):
    if kind == "dev_zero":
        path = Path("/dev/zero")
    elif kind == "fifo":
        path = _fifo(tmp_path)
    elif kind == "directory":
        path = tmp_path
    elif kind == "missing":
        path = tmp_path / "nope.json"
    else:
        path = tmp_path / "big.json"
        with open(path, "wb") as f:
            f.truncate(3 * GIB)          # sparse: reading it would take 3 GiB
    t0 = time.perf_counter()
    with pytest.raises(JobError) as ei:
        within(lambda: load_job(path), 10.0)
    line = _one_line(ei.value, path)
    assert expect in line and line.startswith("<file>: cannot read job file")
    assert time.perf_counter() - t0 < 5.0


def test_job_size_limit_is_checked_before_parsing(tmp_path, monkeypatch):
    p = tmp_path / "job.json"
    p.write_text(json.dumps(SMALL_JOB))
    size = p.stat().st_size
    line = _load_err(p, max_bytes=size - 1)
    assert f"{size} bytes" in line and "max_job_bytes" in line
    load_job(p, max_bytes=size)
    with pytest.raises(JobError, match="more than the limit"):
        parse_job_json(p.read_bytes(), max_bytes=size - 1)
    # the CLI, an entry point, takes the limit from its settings (HAIRLOOK_MAX_JOB_BYTES); the library does not
    monkeypatch.setenv("HAIRLOOK_MAX_JOB_BYTES", str(size - 1))
    load_job(p)
    r = subprocess.run([sys.executable, "-m", "hairlook", "job", "validate", str(p)], capture_output=True,
                       text=True)
    assert r.returncode == 2 and "max_job_bytes" in r.stdout, r.stdout


# ------------------------------------------------------------------------------------------------ text and JSON
HOSTILE_TEXT = [
    ("not_utf8", b'{"render": {"width": 64}, "x": "\xff\xfe"}', "not UTF-8 text: byte 0xff at offset"),
    ("latin1", '{"scene": {"grooms": [{"name": "caf\xe9"}]}}'.encode("latin-1"), "not UTF-8"),
    ("deep_array", b"[" * 100_000 + b"]" * 100_000, "nested"),
    ("deep_object", b'{"a":' * 50_000 + b"1" + b"}" * 50_000, "nested"),
    ("deep_but_parsable", b'{"render": ' + b"[" * 200 + b"]" * 200 + b"}", f"more than {MAX_JSON_DEPTH} levels"),
    ("huge_int", b'{"render": {"width": ' + b"9" * 5000 + b"}}", "integer of 5000 digits"),
    ("huge_negative_int", b'{"render": {"seed": -' + b"1" * 100_000 + b"}}", "integer of 100000 digits"),
    ("nan", b'{"render": {"clamp": NaN}}', "NaN is not JSON"),
    ("lone_surrogate", b'{"scene": {"grooms": [{"name": "\\ud800"}]}}', "scene.grooms.0.name: a string with an unpaired"),
    ("lone_low_surrogate_key", b'{"render": {"\\udc00x": 1}}', "render: a key with an unpaired UTF-16 surrogate"),
    ("reversed_pair", b'["\\ude00\\ud83d"]', "0: a string with an unpaired UTF-16 surrogate"),
    ("infinity", b'{"render": {"clamp": -Infinity}}', "-Infinity is not JSON"),
    ("dup_top", b'{"render": {"width": 8}, "render": {"width": 9}}', 'duplicate key "render"'),
    ("dup_nested", b'{"scene": {"grooms": [{"source": "builtin:wavy", "source": "file:/etc/x.hair"}]}}',
     'duplicate key "source"'),
    ("truncated", b'{"render": {"width": 8}', "Expecting"),
    ("empty", b"", "Expecting value"),
    ("nul_bytes", b"\x00" * 64, "Expecting value"),
]


@pytest.mark.parametrize("name, data, expect", HOSTILE_TEXT, ids=[h[0] for h in HOSTILE_TEXT])
def test_hostile_text_is_one_job_error_line(tmp_path, name, data, expect):
    p = tmp_path / f"{name}.json"
    p.write_bytes(data)
    line = _load_err(p)
    assert expect in line, line
    assert len(line) < 400
    # the CLI prints the same single problem and exits 2, no traceback
    assert main(["job", "validate", str(p)]) == 2


def test_hostile_text_through_the_cli_prints_no_traceback(tmp_path):
    p = tmp_path / "deep.json"
    p.write_bytes(b"[" * 200_000)
    proc = subprocess.run([sys.executable, "-m", "hairlook", "job", "validate", str(p)], capture_output=True,
                          text=True, timeout=120, cwd=REPO_ROOT)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stdout + proc.stderr and str(p) in proc.stdout + proc.stderr


def test_byte_order_mark_and_valid_examples_still_load(tmp_path, demo_job_path):
    p = tmp_path / "bom.json"
    p.write_bytes(b"\xef\xbb\xbf" + json.dumps(SMALL_JOB).encode())
    assert load_job(p).render.width == 64
    load_job(demo_job_path)
    for f in sorted((REPO_ROOT / "examples").glob("*.json")):
        load_job(f)


def test_python_documents_with_huge_ints_or_deep_nesting_are_one_line():
    with pytest.raises(JobError) as ei:
        validate_job({"render": {"width": 10 ** 5000}})
    line = _one_line(ei.value)
    assert line.startswith("render.width:") and "integer of about 5000 digits" in line
    deep: list = []
    for _ in range(5000):
        deep = [deep]
    with pytest.raises(JobError) as ei:
        validate_job({"render": {"aovs": deep}})
    assert "nested more than" in _one_line(ei.value)


# ------------------------------------------------------------------------------------------------ strict scalars
def _members(ann) -> list:
    if typing.get_origin(ann) in (typing.Union, types.UnionType):
        return [a for a in typing.get_args(ann) if a is not type(None)]
    return [ann]


def _base(a):
    return typing.get_args(a)[0] if typing.get_origin(a) is typing.Annotated else a


def _union_models(ann) -> list[type[BaseModel]]:
    """The models of a (possibly Annotated, tagged) union of models; [] for anything else."""
    ann = _base(ann)
    if typing.get_origin(ann) not in (typing.Union, types.UnionType):
        return []
    models = [_base(m) for m in typing.get_args(ann)]
    return models if all(isinstance(m, type) and issubclass(m, BaseModel) for m in models) else []


def _scalar_fields(model: type[BaseModel] = Job, prefix: tuple = ()) -> list[tuple[tuple, str, typing.Any]]:
    """(location, kind, default) of every int / float / bool field of the schema, walked from the models (lists
    of models get index 0; a tuple field is tested through its first component, location ending in 0)."""
    out = []
    for name, info in model.model_fields.items():
        for a in _members(info.annotation):
            a = _base(a)
            if typing.get_origin(a) is list and _union_models(typing.get_args(a)[0]):
                # a list of a union of models (the lights): every member, with its 'type' in the document
                for member in _union_models(typing.get_args(a)[0]):
                    tag = member.model_fields["type"].annotation.__args__[0] if "type" in member.model_fields \
                        else None
                    out += _scalar_fields(member, prefix + (name, 0) + ((("type", tag),) if tag else ()))
                break
            if typing.get_origin(a) is list and isinstance(typing.get_args(a)[0], type) \
                    and issubclass(typing.get_args(a)[0], BaseModel):
                out += _scalar_fields(typing.get_args(a)[0], prefix + (name, 0))
                break
            if isinstance(a, type) and issubclass(a, BaseModel):
                out += _scalar_fields(a, prefix + (name,))
                break
            if typing.get_origin(a) is tuple:
                comp = _base(typing.get_args(a)[0])
                if comp in (bool, int, float):
                    out.append((prefix + (name, 0), comp.__name__, info.default))
                    break
            if a in (bool, int, float):
                out.append((prefix + (name,), a.__name__, info.default))
                break
    return out


SCALARS = _scalar_fields()


def _job_with(loc: tuple, value, length: int = 3) -> dict:
    """A job document holding ``value`` at ``loc`` (containers created; an animation gets a bend unless the path
    goes into its keyframes; a keyframe gets a time)."""
    doc: dict = {}
    node: typing.Any = doc
    if isinstance(loc[-1], int):          # a tuple component: the rest of the tuple from the default
        loc, value = loc[:-1], [value] + [1.0] * (length - 1)
    for i, part in enumerate(loc[:-1]):
        nxt = loc[i + 1]
        if isinstance(part, tuple):       # ("type", member) of a union element
            node[part[0]] = part[1]
            continue
        if isinstance(nxt, int):
            node[part] = [{}]
            node = node[part][0]
            if part == "keyframes":
                node["time"] = 0.0
        elif isinstance(part, int):
            continue
        else:
            node = node.setdefault(part, {})
            if part == "animation" and nxt not in ("keyframes", "bend"):
                node["bend"] = {}
    node[loc[-1]] = value
    return doc


def _loc_text(loc: tuple) -> str:
    return ".".join(str(p) for p in loc if not isinstance(p, tuple))


def _loc_id(loc: tuple) -> str:
    return ".".join(str(p) if not isinstance(p, tuple) else f"<{p[1]}>" for p in loc)


def test_the_schema_walk_finds_the_strict_fields():
    kinds = {(_loc_text(loc), kind) for loc, kind, _ in SCALARS}
    for expect in [("render.width", "int"), ("render.denoise", "bool"), ("geometry.smooth_tangents", "bool"),
                   ("scene.grooms.0.skin_to", "int"), ("scene.grooms.0.material.melanin", "float"),
                   ("scene.meshes.0.animation.bend.angle_deg", "float"), ("lod.segment_budget", "int")]:
        assert expect in kinds
    assert ("scene.grooms.0.material.tint.0", "float") in kinds and ("scene.lights.0.irradiance", "float") in kinds
    for expect in [("scene.lights.0.radius", "float"), ("scene.lights.0.size.0", "float"),
                   ("scene.lights.0.two_sided", "bool"), ("scene.lights.0.power", "float"),
                   ("scene.rig.strength", "float"), ("scene.rig.rim", "bool")]:
        assert expect in kinds, expect
    assert len(SCALARS) > 50
    assert Bend and Keyframe   # models the walk goes through


@pytest.mark.parametrize("loc, kind, default", SCALARS, ids=[_loc_id(s[0]) for s in SCALARS])
def test_booleans_and_integers_are_strict_floats_take_integers(loc, kind, default):
    bad = {"int": [True, False, "2", 2.5, 3.0, [1]],
           "bool": ["yes", "true", 1, 0, "on", 1.0, None],
           "float": [True, False, "0.5", "1"]}[kind]
    path = _loc_text(loc)
    n = len(default) if isinstance(default, tuple) else 3
    for value in bad:
        with pytest.raises(JobError) as ei:
            validate_job(_job_with(loc, value, n))
        lines = [e for e in ei.value.errors if e.startswith(path + ":")]
        assert lines, (path, value, ei.value.errors)
        assert f"(got {json.dumps(value)})" in lines[0]
    if kind == "float" and isinstance(default, float) and default.is_integer():
        # a JSON integer for a float field stays valid (0 for 0.0, 1 for 1.0 ...)
        validate_job(_job_with(loc, int(default)))
    if kind == "float" and isinstance(loc[-1], int):
        validate_job(_job_with(loc, 1, n))
    if kind in ("int", "bool") and default is not None:
        validate_job(_job_with(loc, default))


def test_strict_type_errors_name_the_allowed_range():
    with pytest.raises(JobError) as ei:
        validate_job({"render": {"width": True, "denoise": "yes"}})
    lines = ei.value.errors
    assert any(e.startswith("render.width:") and "[1, 16384]" in e and "(got true)" in e for e in lines), lines
    assert any(e.startswith("render.denoise:") and "boolean" in e and '(got "yes")' in e for e in lines), lines
    with pytest.raises(JobError, match="schema_version must be the integer 1"):
        validate_job({"schema_version": True})


# ------------------------------------------------------------------------------------------------ error lists
def test_error_list_is_capped_and_cheap():
    n = 10_000
    doc = {"scene": {"meshes": [{"animation": {"keyframes": [{"time": "x", "scale": "y"} for _ in range(n)]}}]}}
    t0 = time.perf_counter()
    with pytest.raises(JobError) as ei:
        validate_job(doc)
    secs = time.perf_counter() - t0
    err = ei.value
    assert err.count >= 2 * n and len(err.errors) == MAX_ERRORS + 1
    assert err.errors[-1] == f"... and {err.count - MAX_ERRORS} more error(s)"
    assert len(str(err).splitlines()) == MAX_ERRORS + 2
    assert secs < 20.0, f"{secs:.1f} s to report {err.count} errors"


def test_error_values_are_bounded_text():
    huge = {"k" * 10: list(range(100_000))}
    with pytest.raises(JobError) as ei:
        validate_job({"render": {"width": huge}})
    line = _one_line(ei.value)
    assert len(line) < 400 and line.endswith("...)")


# ------------------------------------------------------------------------------------------------ sources
def test_builtin_groom_size_is_refused_at_validation():
    with pytest.raises(JobError) as ei:
        validate_job({"scene": {"grooms": [{"source": "builtin:wavy?strands=5000000&segments=512"}]}})
    line = _one_line(ei.value)
    assert line.startswith("scene.grooms.0.source:") and "2565000000 points" in line and "500000000" in line
    with pytest.raises(JobError, match="a value of 3000 characters"):
        validate_job({"scene": {"grooms": [{"source": "builtin:wavy?strands=" + "9" * 3000}]}})


# ------------------------------------------------------------------------------------------------ memory bound
_LIMITED = textwrap.dedent("""
    import json, resource, sys
    resource.setrlimit(resource.RLIMIT_AS, ({limit}, {limit}))
    from hairlook.schema.job import JobError, load_job
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss   # the interpreter and its imports
    try:
        load_job(sys.argv[1])
        print(json.dumps({{"result": "loaded"}}))
    except JobError as e:
        print(json.dumps({{"result": "JobError", "lines": e.errors,
                          "grown_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base}}))
""")


@pytest.mark.parametrize("kind", ["dev_zero", "sparse_3gib", "deep_8mib", "huge_int_8mib"])
def test_job_loading_stays_within_a_1gib_address_space(tmp_path, kind):
    if kind == "dev_zero":
        path = "/dev/zero"
    else:
        p = tmp_path / f"{kind}.json"
        if kind == "sparse_3gib":
            with open(p, "wb") as f:
                f.truncate(3 * GIB)
        elif kind == "deep_8mib":
            p.write_bytes(b"[" * (8 << 20))
        else:
            p.write_bytes(b'{"render": {"width": ' + b"7" * (8 << 20) + b"}}")
        path = str(p)
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", _LIMITED.format(limit=GIB), path], capture_output=True, text=True,
                          timeout=120, env=env, cwd=REPO_ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "MemoryError" not in proc.stderr and "Traceback" not in proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["result"] == "JobError" and len(out["lines"]) == 1, out
    # refusing the file costs next to nothing beyond the interpreter (the job cap is 16 MiB)
    assert out["grown_kib"] < 64 * 1024, f"{out['grown_kib'] / 1024:.0f} MiB more resident while refusing it"


def test_read_job_json_returns_the_document(tmp_path):
    p = tmp_path / "job.json"
    p.write_text(json.dumps(SMALL_JOB))
    assert read_job_json(p) == SMALL_JOB
    assert math.isfinite(load_job(p).render.clamp)
