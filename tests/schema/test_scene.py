"""The prepared scene contract (scene.json): generated schema on disk, what prepare writes, non-finite values."""

from __future__ import annotations

import json
import warnings

import pytest

from hairlook.errors import AssetError
from hairlook.prepare import prepare
from hairlook.schema.scene import SCENE_VERSION, PreparedScene, scene_json_schema


def test_schema_on_disk_is_current(repo_root):
    on_disk = json.loads((repo_root / "api" / "scene.schema.json").read_text())
    assert on_disk == scene_json_schema(), \
        "api/scene.schema.json is stale: run `python -m hairlook scene schema --out api/scene.schema.json`"


def test_schema_declares_every_field_required_and_closed():
    s = scene_json_schema()
    assert s["properties"]["version"]["const"] == SCENE_VERSION
    assert s["additionalProperties"] is False
    render = s["$defs"]["SceneRender"]
    assert set(render["required"]) == set(render["properties"]), "every render field is required"


def test_prepared_demo_round_trips(demo_job_path, tmp_path):
    data = json.loads(prepare(demo_job_path, tmp_path / "p").read_text())
    scene = PreparedScene.model_validate(data)
    assert scene.render.width == 256 and scene.grooms[0].material.model in ("far_field", "chiang")
    assert "skin_file" not in data["grooms"][0], "a groom that is not skinned has no skin fields"
    with pytest.raises(ValueError):
        PreparedScene.model_validate({**data, "surprise": 1})


def test_float32_overflow_is_an_asset_error_not_infinity(tmp_path, write_job):
    """A vertex float64 can hold but float32 cannot (1e39) never reaches scene.json as Infinity: the OBJ loader
    names the file, the line and the float32 range, and numpy prints no warning."""
    obj = tmp_path / "big.obj"
    obj.write_text("v 0 0 0\nv 1e39 0 0\nv 0 1 0\nf 1 2 3\n")
    job = write_job({"scene": {"meshes": [{"source": f"file:{obj}"}], "grooms": []}})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(AssetError) as e:
            prepare(job, tmp_path / "p")
    assert str(e.value).startswith(f"{obj}:2: coordinate 1e+39 exceeds the float32 range")
    assert not (tmp_path / "p" / "scene.json").exists()


def test_geometry_end_caps_is_required_and_written(demo_job_path, tmp_path):
    """geometry.end_caps (added in version 2) is a required field: hairpt reads it to shape lss and lss_emulated."""
    s = scene_json_schema()
    geo = s["$defs"]["SceneGeometry"]
    assert "end_caps" in geo["required"] and geo["properties"]["end_caps"]["enum"] == ["chained", "none"]
    assert SCENE_VERSION >= 2
    data = json.loads(prepare(demo_job_path, tmp_path / "p").read_text())
    assert data["geometry"]["end_caps"] == "chained"
    del data["geometry"]["end_caps"]
    with pytest.raises(ValueError):
        PreparedScene.model_validate(data)
