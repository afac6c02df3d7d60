import copy
import json

import pytest

from hairlook.cli import main
from hairlook.schema.job import AOV_NAMES, Job, JobError, job_json_schema, load_job, validate_job


def _err(data) -> str:
    with pytest.raises(JobError) as ei:
        validate_job(data)
    return str(ei.value)


def test_demo_job_validates(demo_job_path):
    job = load_job(demo_job_path)
    assert job.scene.grooms[0].material.model == "far_field"
    assert job.scene.meshes[0].source == "builtin:sphere"
    assert job.render.width == 256 and job.render.spp == 16
    dumped = job.model_dump(mode="json")
    assert dumped["render"]["aovs"] == list(AOV_NAMES)
    assert dumped["schema_version"] == 1
    # round trip of a fully defaulted dump
    assert Job.model_validate(dumped) == job


def test_empty_job_has_defaults():
    job = validate_job({})
    assert job.scene.camera.focal_length_mm == 40
    assert job.lod.strand_fraction == 1.0
    assert job.geometry.mode == "auto" and job.geometry.smooth_tangents is True


@pytest.mark.parametrize("data, path", [
    ({"bogus": 1}, "bogus"),
    ({"render": {"widht": 10}}, "render.widht"),
    ({"scene": {"grooms": [{"source": "builtin:straight", "materail": {}}]}}, "scene.grooms.0.materail"),
    ({"scene": {"camera": {"fov": 30}}}, "scene.camera.fov"),
    ({"scene": {"lights": [{"type": "directional", "power": 1}]}}, "scene.lights.0.power"),
    # names that look like pydantic's union tags are still the field's own name
    ({"my-field": 1}, "my-field"),
    ({"render": {"int": 1}}, "render.int"),
    ({"float": 1}, "float"),
    ({"scene": {"camera": {"a[0]": 1}}}, "scene.camera.a[0]"),
    ({"geometry": {"f(x)": 1}}, "geometry.f(x)"),
])
def test_unknown_keys_rejected(data, path):
    msg = _err(data)
    assert path in msg
    assert "unknown field" in msg


@pytest.mark.parametrize("data, path, value, rng", [
    ({"render": {"width": 0}}, "render.width", "0", "[1, 16384]"),
    ({"render": {"height": 20000}}, "render.height", "20000", "[1, 16384]"),
    ({"render": {"spp": 0}}, "render.spp", "0", "1048576"),
    ({"render": {"seed": 2**32}}, "render.seed", str(2**32), "4294967296"),
    ({"render": {"roulette_start": -1}}, "render.roulette_start", "-1", "[0, 64]"),
    ({"scene": {"grooms": [{"material": {"melanin": 1.0}}]}}, "scene.grooms.0.material.melanin", "1.0", "[0.0, 1.0)"),
    ({"scene": {"grooms": [{"material": {"ior": 0.5}}]}}, "scene.grooms.0.material.ior", "0.5", "[1.0, 3.0]"),
    ({"scene": {"grooms": [{"material": {"longitudinal_roughness": 0.001}}]}},
     "scene.grooms.0.material.longitudinal_roughness", "0.001", "[0.01, 1.0]"),
    ({"scene": {"camera": {"focal_length_mm": 0.5}}}, "scene.camera.focal_length_mm", "0.5", "[1.0, 2000.0]"),
    ({"lod": {"strand_fraction": 0}}, "lod.strand_fraction", "0", "(0.0, 1.0]"),
    ({"scene": {"lights": [{"angular_radius_deg": 50}]}}, "scene.lights.0.angular_radius_deg", "50", "[0.0, 45.0]"),
])
def test_out_of_range(data, path, value, rng):
    msg = _err(data)
    assert f"{path}:" in msg
    assert f"(got {value})" in msg
    assert rng in msg


def test_builtin_source_checked():
    msg = _err({"scene": {"grooms": [{"source": "builtin:wavy?strands=0"}]}})
    assert "scene.grooms.0.source" in msg and "strands" in msg and "[1, 5000000]" in msg
    msg = _err({"scene": {"grooms": [{"source": "builtin:wavy?colour=3"}]}})
    assert "colour" in msg and "allowed" in msg
    msg = _err({"scene": {"grooms": [{"source": "builtin:afro"}]}})
    assert "afro" in msg and "straight" in msg
    msg = _err({"scene": {"grooms": [{"source": "file:head.obj"}]}})
    assert ".hair" in msg
    msg = _err({"scene": {"meshes": [{"source": "builtin:cube"}]}})
    assert "scene.meshes.0.source" in msg
    validate_job({"scene": {"grooms": [{"source": "file:sub/head.hair"}], "meshes": [{"source": "file:a.obj"}]}})


def test_absorption_color_conflict():
    msg = _err({"scene": {"grooms": [{"material": {"absorption": [0.1, 0.2, 0.3], "color": [0.5, 0.4, 0.3]}}]}})
    assert "absorption" in msg and "color" in msg and "mutually exclusive" in msg
    validate_job({"scene": {"grooms": [{"material": {"color": [0.5, 0.4, 0.3]}}]}})
    msg = _err({"scene": {"grooms": [{"material": {"color": [0.0, 0.4, 0.3]}}]}})
    assert "scene.grooms.0.material.color.0" in msg


def test_camera_validation():
    msg = _err({"scene": {"camera": {"position": [0, 0, 1], "look_at": [0, 0, 1]}}})
    assert "scene.camera.look_at" in msg
    msg = _err({"scene": {"camera": {"position": [0, 0, 5], "look_at": [0, 0, 0], "up": [0, 0, 1]}}})
    assert "scene.camera.up" in msg and "parallel" in msg


def test_light_and_environment_validation():
    msg = _err({"scene": {"lights": [{"direction_to_light": [0, 0, 0]}]}})
    assert "scene.lights.0.direction_to_light" in msg
    msg = _err({"scene": {"lights": [{"irradiance": -1}]}})
    assert "scene.lights.0.irradiance" in msg and "(got -1)" in msg
    validate_job({"scene": {"lights": [{"irradiance": [1, 2, 3]}]}})
    msg = _err({"scene": {"lights": [{"type": "spot"}]}})
    assert "scene.lights.0.type" in msg and "directional" in msg
    msg = _err({"scene": {"environment": {"type": "latlong"}}})
    assert "scene.environment.file" in msg
    validate_job({"scene": {"environment": {"type": "latlong", "file": "sky.hdr"}}})


def test_aovs_and_counts():
    msg = _err({"render": {"aovs": ["albedo", "beauty"]}})
    assert "render.aovs.1" in msg
    msg = _err({"render": {"aovs": ["Z", "Z"]}})
    assert "duplicate" in msg
    msg = _err({"scene": {"lights": [{}] * 17}})
    assert "scene.lights" in msg
    msg = _err({"schema_version": 2})
    assert "schema_version" in msg


def test_load_job_bad_json(tmp_path):
    p = tmp_path / "j.json"
    p.write_text("{ not json")
    with pytest.raises(JobError) as ei:
        load_job(p)
    assert "line 1" in str(ei.value)


def test_schema_file_in_sync(repo_root):
    on_disk = json.loads((repo_root / "api" / "job.schema.json").read_text())
    assert on_disk == job_json_schema(), \
        "api/job.schema.json is stale: run `python -m hairlook job schema --out api/job.schema.json`"


def test_cli_validate(demo_job_path, write_job, capsys):
    assert main(["job", "validate", str(demo_job_path)]) == 0
    assert capsys.readouterr().out.strip() == "ok"
    bad = copy.deepcopy(json.loads(demo_job_path.read_text()))
    bad["render"]["width"] = 0
    assert main(["job", "validate", str(write_job(bad))]) == 2
    assert "render.width" in capsys.readouterr().out


def _json_type(value) -> str:
    return {dict: "object", list: "array", str: "string", bool: "boolean", type(None): "null"}.get(
        type(value), "number")


def _resolve(schema: dict, node: dict, value=None) -> dict:
    """Follow local "$ref"s; of an anyOf, take the one branch of the value's JSON type (without a value: the one
    branch that is not null)."""
    while True:
        if "$ref" in node:
            assert node["$ref"].startswith("#/$defs/"), node["$ref"]
            node = schema["$defs"][node["$ref"].split("/")[-1]]
        elif "anyOf" in node:
            want = _json_type(value) if value is not None else None
            branches = [b for b in (_resolve(schema, b) for b in node["anyOf"])
                        if (b.get("type") == want if want else b.get("type") != "null")]
            assert len(branches) == 1, node
            node = branches[0]
        elif "oneOf" in node:   # a tagged union (the lights): the branch whose 'type' is the value's
            branches = [_resolve(schema, b) for b in node["oneOf"]]
            tag = value.get("type") if isinstance(value, dict) else None
            chosen = [b for b in branches
                      if (b["properties"]["type"].get("const") == tag if tag is not None
                          else "type" not in b.get("required", []))]
            assert len(chosen) == 1, (node, value)
            node = chosen[0]
        else:
            return node


def _missing_keys(schema: dict, node: dict, value, path: str = "") -> list[str]:
    """Dotted paths of the keys in ``value`` (a job document) that the schema does not declare."""
    if not isinstance(value, dict | list):
        return []
    node = _resolve(schema, node, value)
    out: list[str] = []
    if isinstance(value, dict):
        props = node.get("properties", {})
        for k, v in value.items():
            if k not in props:
                out.append(f"{path}{k}")
            else:
                out += _missing_keys(schema, props[k], v, f"{path}{k}.")
    elif isinstance(node.get("items"), dict):
        for i, v in enumerate(value):
            out += _missing_keys(schema, node["items"], v, f"{path}{i}.")
    return out


def test_cli_schema_document(demo_job_path, capsys):
    """What `hairlook job schema` prints, checked as a JSON Schema document: the demo job's every key is
    declared, the limits and enums users rely on are there, and unknown fields are refused everywhere."""
    assert main(["job", "schema"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert doc["type"] == "object" and doc["additionalProperties"] is False
    assert set(doc["properties"]) == {"schema_version", "scene", "geometry", "lod", "render"}
    demo = json.loads(demo_job_path.read_text())
    assert _missing_keys(doc, doc, demo) == []
    render = _resolve(doc, doc["properties"]["render"])["properties"]
    assert render["width"]["type"] == "integer"
    assert (render["width"]["minimum"], render["width"]["maximum"]) == (1, 16384)
    assert (render["height"]["minimum"], render["height"]["maximum"]) == (1, 16384)
    mode = _resolve(doc, _resolve(doc, doc["properties"]["geometry"])["properties"]["mode"])
    assert mode["enum"] == ["auto", "dots", "lss", "lss_emulated", "off"] and mode["default"] == "auto"
    objects = [d for d in doc["$defs"].values() if d.get("type") == "object"]
    assert objects and all(d.get("additionalProperties") is False for d in objects)
    try:   # not a declared dependency: a full metaschema check where it happens to be installed
        import jsonschema
    except ImportError:
        return
    jsonschema.Draft202012Validator.check_schema(doc)
    jsonschema.validate(demo, doc)
    bad = copy.deepcopy(demo)
    bad["render"]["width"] = 0
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, doc)


def test_geometry_end_caps_default_choices_and_errors():
    # the default is the shape every lss_emulated render had before the option existed (capped round cones)
    assert validate_job({}).geometry.end_caps == "chained"
    assert validate_job({"geometry": {"end_caps": "none"}}).geometry.end_caps == "none"
    msg = _err({"geometry": {"end_caps": "open"}})
    assert "geometry.end_caps" in msg or "end_caps" in msg
    schema = job_json_schema()
    prop = schema["$defs"]["Geometry"]["properties"]["end_caps"]
    assert prop["enum"] == ["chained", "none"] and prop["default"] == "chained"
