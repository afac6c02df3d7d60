"""Asset uploads against a real `hairlook serve`: .hair / .obj / USD upload, content-hash de-duplication,
validation by the loaders (422, nothing kept), the size limit (413), and a render of an uploaded groom."""

from __future__ import annotations

import hashlib
import json

import pytest

from hairlook.assets.grooms import builtin_groom
from hairlook.assets.hairfile import write_groom
from servicekit import InProcessService

UPLOAD_LIMIT = 100_000


@pytest.fixture(scope="module")
def svc(server):
    """The session's shared service (tests/api/conftest.py: uploads of at most UPLOAD_LIMIT bytes)."""
    return server


@pytest.fixture(scope="module")
def hair_bytes(tmp_path_factory) -> bytes:
    p = tmp_path_factory.mktemp("hair") / "groom.hair"
    write_groom(p, builtin_groom("wavy", strands=200, segments=6, seed=5))
    return p.read_bytes()


def _upload(svc, name: str, data: bytes):
    return svc.client.post("/v1/assets", files={"file": (name, data, "application/octet-stream")})


def _kept(svc) -> list[str]:
    return sorted(p.name for p in (svc.data_dir / "assets").iterdir() if p.is_file())


def test_upload_dedup_get_and_list(svc, hair_bytes):
    assert len(hair_bytes) < UPLOAD_LIMIT
    r = _upload(svc, "head.hair", hair_bytes)
    assert r.status_code == 201, r.text
    a = r.json()
    digest = hashlib.sha256(hair_bytes).hexdigest()
    assert a["id"] == digest and a["kind"] == "hair" and a["size"] == len(hair_bytes)
    assert a["filename"] == "head.hair" and a["source"] == f"asset:{digest}"
    assert r.headers["location"] == f"/v1/assets/{digest}"
    assert (svc.data_dir / "assets" / f"{digest}.hair").read_bytes() == hair_bytes

    again = _upload(svc, "other-name.hair", hair_bytes)
    assert again.status_code == 200 and again.json()["id"] == digest
    assert again.json()["filename"] == "head.hair"          # the first upload's record
    assert _kept(svc).count(f"{digest}.hair") == 1

    got = svc.client.get(f"/v1/assets/{digest}")
    assert got.status_code == 200 and got.json()["id"] == digest
    assert svc.client.get("/v1/assets/" + "0" * 64).status_code == 404
    listed = svc.client.get("/v1/assets").json()
    assert digest in [x["id"] for x in listed["assets"]]
    assert [x["id"] for x in svc.client.get("/v1/assets", params={"kind": "obj"}).json()["assets"]] == []


def test_obj_upload(svc):
    obj = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
    r = _upload(svc, "tri.OBJ", obj)
    assert r.status_code == 201 and r.json()["kind"] == "obj", r.text
    assert (svc.data_dir / "assets" / f"{hashlib.sha256(obj).hexdigest()}.obj").is_file()


def test_bad_files_are_422_with_the_loaders_reason_and_nothing_is_kept(svc):
    before = _kept(svc)
    r = _upload(svc, "broken.hair", b"HAIR but not really a hair file" * 8)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert "broken.hair" in detail and str(svc.data_dir) not in detail
    r = _upload(svc, "bad.obj", b"v 0 0 0\nf 1 2 9\n")
    assert r.status_code == 422 and "bad.obj" in r.json()["detail"], r.text
    r = _upload(svc, "bad.usda", b"#usda 1.0\ndef Xform \"Root\" {}\n")
    assert r.status_code == 422 and "bad.usda" in r.json()["detail"], r.text
    r = _upload(svc, "notes.txt", b"hello")
    assert r.status_code == 415 and ".txt" in r.json()["detail"]
    r = svc.client.post("/v1/assets", content=b"raw", headers={"content-type": "application/octet-stream"})
    assert r.status_code == 415
    r = svc.client.post("/v1/assets", files={"other": ("a.hair", b"x")})
    assert r.status_code == 400 and "'file'" in r.json()["detail"]
    assert _kept(svc) == before


def test_too_big_is_413_and_nothing_is_kept(svc):
    before = _kept(svc)
    r = _upload(svc, "huge.hair", b"\0" * (UPLOAD_LIMIT + 1))
    assert r.status_code == 413, r.text
    assert str(UPLOAD_LIMIT) in r.json()["detail"]
    assert _kept(svc) == before


def test_render_a_job_using_an_uploaded_groom(svc, kit, hair_bytes):
    digest = _upload(svc, "head.hair", hair_bytes).json()["id"]
    job = kit.tiny_job(spp=1)
    job["scene"]["grooms"][0]["source"] = f"asset:{digest}?max_points=100000"
    r = svc.client.post("/v1/jobs", json=job)
    assert r.status_code == 201, r.text
    done = svc.wait(r.json()["id"])
    assert done["status"] == "succeeded", done
    # shown as the client named it: the service's data folder never appears in a job document
    assert done["document"]["scene"]["grooms"][0]["source"] == f"asset:{digest}?max_points=100000"
    assert str(svc.data_dir) not in json.dumps(done)

    bad = kit.tiny_job()
    bad["scene"]["grooms"][0]["source"] = "asset:" + "ab" * 32
    for r in (svc.client.post("/v1/jobs", json=bad),
              svc.client.post("/v1/batches", json={"job": bad, "wedge": [{"path": "render.seed", "values": [1]}]})):
        assert r.status_code == 422, r.text
        assert any("scene.grooms.0.source" in e and "no asset" in e for e in r.json()["errors"]), r.json()


def test_writes_need_the_token_when_configured(tmp_path, hair_bytes):
    with InProcessService(tmp_path / "tok", api_token="s3cret") as s:      # the app in process: routes only
        assert _upload(s, "head.hair", hair_bytes).status_code == 401
        r = s.client.post("/v1/assets", files={"file": ("head.hair", hair_bytes)},
                          headers={"Authorization": "Bearer s3cret"})
        assert r.status_code == 201, r.text
        assert s.client.get("/v1/assets").status_code == 200


def test_usd_curves_upload_is_checked_in_a_child_process(svc, tmp_path):
    import numpy as np

    from hairlook.assets.usd import write_usd_curves

    p = tmp_path / "curves.usda"
    pts = np.array([[0, 0, 1], [0, 0, 1.2], [0, 0.1, 1.4], [0.1, 0, 1], [0.1, 0, 1.3], [0.2, 0, 1.5]], np.float32)
    write_usd_curves(p, pts, np.array([3, 3]))
    r = _upload(svc, "curves.usda", p.read_bytes())
    assert r.status_code == 201 and r.json()["kind"] == "usd", r.text
    assert (svc.data_dir / "assets" / f"{r.json()['id']}.usda").is_file()
