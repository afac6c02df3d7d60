"""Wedge batches against a real `hairlook serve`: one job per combination, the status summary, the contact sheet
once every job has ended, and combinations refused before anything is queued."""

from __future__ import annotations

import struct
import time

import pytest


@pytest.fixture(scope="module")
def svc(server):
    """The session's shared service (tests/api/conftest.py: wedges of at most 8 combinations)."""
    return server


def _png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def _wait_done(svc, batch_id: str, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        b = svc.client.get(f"/v1/batches/{batch_id}").json()
        if b["done"] and b["contact_sheet"]:
            return b
        assert time.monotonic() < deadline, (b, svc.log[-3000:])
        time.sleep(0.2)


def test_wedge_batch_renders_every_combination_and_a_contact_sheet(svc, kit):
    wedge = [{"path": "material.melanin", "values": [0.2, 0.8]}, {"path": "render.spp", "values": [1]}]
    r = svc.client.post("/v1/batches", json={"job": kit.tiny_job(), "wedge": wedge})
    assert r.status_code == 201, r.text
    body = r.json()
    batch_id, job_ids = body["id"], body["job_ids"]
    assert len(job_ids) == 2 and r.headers["location"] == f"/v1/batches/{batch_id}"
    assert svc.client.get(f"/v1/batches/{batch_id}/contact-sheet.png").status_code == 404

    first = svc.client.get(f"/v1/jobs/{job_ids[0]}").json()
    assert first["batch_id"] == batch_id and "melanin=0.2 spp=1" in first["tags"] and "wedge" in first["tags"]
    assert first["document"]["scene"]["grooms"][0]["material"]["melanin"] == 0.2
    assert first["document"]["render"]["spp"] == 1
    listed = svc.client.get("/v1/jobs", params={"batch": batch_id}).json()["jobs"]
    assert sorted(j["id"] for j in listed) == sorted(job_ids)

    b = _wait_done(svc, batch_id)
    assert b["counts"]["succeeded"] == 2 and b["count"] == 2
    assert [(j["job_id"], j["label"], j["status"]) for j in b["jobs"]] == [
        (job_ids[0], "melanin=0.2 spp=1", "succeeded"), (job_ids[1], "melanin=0.8 spp=1", "succeeded")]
    assert b["jobs"][1]["settings"] == {"material.melanin": 0.8, "render.spp": 1}
    assert b["contact_sheet"] == f"/v1/batches/{batch_id}/contact-sheet.png"

    png = svc.client.get(b["contact_sheet"])
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    # one column (the last axis has one value), two rows of 24x24 renders in 96-pixel-wide cells with
    # two-line labels under a title: width 4 + (96 + 4), height 20 + 2 * (30 + 24 + 4) + 4
    assert _png_size(png.content) == (104, 140)
    assert len(png.content) > 500
    assert any(b_["id"] == batch_id for b_ in svc.client.get("/v1/batches").json()["batches"])


def test_bad_combinations_are_422_naming_them_and_nothing_is_queued(svc, kit):
    before = len(svc.client.get("/v1/jobs", params={"limit": 500}).json()["jobs"])
    r = svc.client.post("/v1/batches", json={"job": kit.tiny_job(),
                                             "wedge": [{"path": "render.spp", "values": [1, -1]}]})
    assert r.status_code == 422, r.text
    errors = r.json()["errors"]
    assert any("[wedge spp=-1]" in e and "render.spp" in e for e in errors), errors

    r = svc.client.post("/v1/batches", json={"job": kit.tiny_job(),
                                             "wedge": [{"path": "render.seed", "values": list(range(9))}]})
    assert r.status_code == 422 and "9 combinations" in r.json()["detail"], r.text
    r = svc.client.post("/v1/batches", json={"job": kit.tiny_job(),
                                             "wedge": [{"path": "scene.lights.5.irradiance", "values": [1]}]})
    assert r.status_code == 422 and "no index 5" in r.json()["detail"], r.text
    r = svc.client.post("/v1/batches", json={"job": kit.tiny_job(), "wedge": []})
    assert r.status_code == 422 and "wedge" in r.json()["detail"]
    r = svc.client.post("/v1/batches", json={"job": kit.tiny_job(spp=0),
                                             "wedge": [{"path": "render.seed", "values": [1]}]})
    assert r.status_code == 422 and any("render.spp" in e for e in r.json()["errors"])
    assert len(svc.client.get("/v1/jobs", params={"limit": 500}).json()["jobs"]) == before
    assert svc.client.get("/v1/batches/" + "0" * 32).status_code == 404


def test_a_canceled_cell_is_marked_on_the_sheet(svc, kit):
    import numpy as np
    import OpenImageIO as oiio

    r = svc.client.post("/v1/batches", json={"job": kit.tiny_job(),
                                             "wedge": [{"path": "render.spp", "values": [1, 100000]}]})
    assert r.status_code == 201, r.text
    batch_id, (_, slow) = r.json()["id"], r.json()["job_ids"]
    assert svc.client.post(f"/v1/jobs/{slow}/cancel").status_code == 200
    b = _wait_done(svc, batch_id)
    assert b["counts"]["succeeded"] == 1 and b["counts"]["canceled"] == 1
    assert [j["status"] for j in b["jobs"]] == ["succeeded", "canceled"]
    path = svc.data_dir / "sheet.png"
    path.write_bytes(svc.client.get(b["contact_sheet"]).content)
    # two columns; labels of two lines ("spp=100000" and "CANCELED"): 4 + 2 * 100 by 20 + (30 + 24 + 4) + 4
    px = np.asarray(oiio.ImageBuf(str(path)).get_pixels(oiio.UINT8))
    assert px.shape == (82, 204, 3)
    assert tuple(px[54 + 12, 104 + 12]) == (110, 24, 24)        # the canceled cell, dark red
    assert tuple(px[54 + 12, 4 + 12]) != (110, 24, 24)          # the rendered one
