"""Turntable batches against a real `hairlook serve`: one job per frame with the camera (or a light) orbiting, the
contact sheet and the animated GIF once every job has ended, a failed frame dark red, and bad specs refused with
a 422 naming the field before anything is queued."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest

PIL = pytest.importorskip("PIL")
from PIL import Image, ImageSequence  # noqa: E402

FAILED_RGB = (110, 24, 24)


@pytest.fixture(scope="module")
def svc(server):
    """The session's shared service (tests/api/conftest.py: wedges of at most 8 combinations)."""
    return server


def _wait_done(svc, batch_id: str, timeout: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        b = svc.client.get(f"/v1/batches/{batch_id}").json()
        if b["done"] and b["contact_sheet"] and b["animation"]:
            return b
        assert time.monotonic() < deadline, (b, svc.log[-3000:])
        time.sleep(0.2)


def _frames(data: bytes) -> list[np.ndarray]:
    im = Image.open(io.BytesIO(data))
    return [np.asarray(f.convert("RGB"), np.int16) for f in ImageSequence.Iterator(im)]


def _png(svc, url: str) -> np.ndarray:
    r = svc.client.get(url)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png", r.text
    return np.asarray(Image.open(io.BytesIO(r.content)).convert("RGB"), np.int16)


def test_camera_turntable_renders_every_frame_a_contact_sheet_and_an_animation(svc, kit):
    spec = {"frames": 4, "orbit": "camera", "fps": 12}
    r = svc.client.post("/v1/batches", json={"job": kit.tiny_job(), "turntable": spec})
    assert r.status_code == 201, r.text
    body = r.json()
    batch_id, job_ids = body["id"], body["job_ids"]
    assert len(job_ids) == 4 and body["kind"] == "turntable"
    early = svc.client.get(f"/v1/batches/{batch_id}/animation.gif")
    assert early.status_code == 404 and "when every job of the batch has ended" in early.json()["detail"]

    docs = [svc.client.get(f"/v1/jobs/{i}").json() for i in job_ids]
    for k, j in enumerate(docs):
        assert j["batch_id"] == batch_id and "turntable" in j["tags"] and f"frame:{k:03d}" in j["tags"]
    cams = [j["document"]["scene"]["camera"] for j in docs]
    assert cams[0] == kit.tiny_job()["scene"]["camera"]
    target = np.array(cams[0]["look_at"])
    dist = [np.linalg.norm(np.array(c["position"]) - target) for c in cams]
    assert np.allclose(dist, dist[0]) and all(c["look_at"] == cams[0]["look_at"] for c in cams)
    assert np.allclose(cams[1]["position"], [4.5, 0.0, 0.6], atol=1e-9)    # 90 deg about +z (the camera's up)
    assert np.allclose(cams[2]["position"], [0.0, 4.5, 0.6], atol=1e-9)

    b = _wait_done(svc, batch_id)
    assert b["kind"] == "turntable" and b["counts"]["succeeded"] == 4 and b["count"] == 4
    assert b["turntable"] == {"frames": 4, "orbit": "camera", "degrees": 360.0, "axis": "up", "light": None,
                              "fps": 12}
    assert b["wedge"] is None
    assert [(j["job_id"], j["angle"], j["label"], j["status"]) for j in b["jobs"]] == [
        (job_ids[k], 90.0 * k, f"frame {k:03d} {90 * k} deg", "succeeded") for k in range(4)]
    assert b["animation"] == f"/v1/batches/{batch_id}/animation.gif"
    assert b["contact_sheet"] == f"/v1/batches/{batch_id}/contact-sheet.png"

    gif = svc.client.get(b["animation"])
    assert gif.status_code == 200 and gif.headers["content-type"] == "image/gif"
    im = Image.open(io.BytesIO(gif.content))
    assert im.format == "GIF" and im.n_frames == 4 and im.size == (24, 24)
    assert im.info.get("loop") == 0
    frames = _frames(gif.content)
    assert all(f.shape == (24, 24, 3) for f in frames)
    for a in range(4):
        for c in range(a + 1, 4):
            assert np.abs(frames[a] - frames[c]).mean() > 1.0, (a, c)     # the camera moved
    # each frame is its job's render, in order (up to the GIF palette)
    for k, job_id in enumerate(job_ids):
        render = _png(svc, f"/v1/jobs/{job_id}/outputs/render.png")
        assert np.abs(frames[k] - render).mean() < 4.0, k

    # 2 x 2 grid of 24x24 renders in 96-pixel-wide cells with two-line labels under a title:
    # width 4 + 2 * (96 + 4), height 20 + 2 * (30 + 24 + 4) + 4
    sheet = _png(svc, b["contact_sheet"])
    assert sheet.shape == (140, 204, 3)
    assert np.abs(sheet[54:78, 4:28] - frames[0]).mean() < 4.0         # the first cell is frame 0

    if b["animation_webp"]:
        webp = svc.client.get(b["animation_webp"])
        assert webp.status_code == 200 and webp.headers["content-type"] == "image/webp"
        w = Image.open(io.BytesIO(webp.content))
        assert w.n_frames == 4 and w.size == (24, 24)


def test_light_turntable_marks_a_canceled_frame_dark_red(svc, kit):
    r = svc.client.post("/v1/batches", json={"job": kit.tiny_job(),
                                             "turntable": {"frames": 3, "orbit": "light", "light": 0}})
    assert r.status_code == 201, r.text
    batch_id, job_ids = r.json()["id"], r.json()["job_ids"]
    assert svc.client.post(f"/v1/jobs/{job_ids[2]}/cancel").status_code == 200

    base = kit.tiny_job()
    docs = [svc.client.get(f"/v1/jobs/{i}").json()["document"] for i in job_ids]
    assert all(d["scene"]["camera"] == base["scene"]["camera"] for d in docs)
    dirs = [np.array(d["scene"]["lights"][0]["direction_to_light"]) for d in docs]
    assert np.allclose(dirs[0], base["scene"]["lights"][0]["direction_to_light"])
    assert not np.allclose(dirs[1], dirs[0]) and dirs[1][2] == pytest.approx(dirs[0][2])

    b = _wait_done(svc, batch_id)
    assert [j["status"] for j in b["jobs"]] == ["succeeded", "succeeded", "canceled"]
    frames = _frames(svc.client.get(b["animation"]).content)
    assert len(frames) == 3
    assert np.abs(frames[2] - np.array(FAILED_RGB)).max() <= 3               # the canceled frame
    assert np.abs(frames[0] - np.array(FAILED_RGB)).mean() > 10
    assert np.abs(frames[0] - frames[1]).mean() > 0.5                        # the light moved
    sheet = _png(svc, b["contact_sheet"])
    # 2 columns, 2 rows; labels of three lines at most ("frame 002", "240 deg", "CANCELED"): 44 + 2 pixels
    # the canceled cell is row 1, column 0: y = 20 + 4 + (44 + 24 + 4) + 44, x = 4
    y = 20 + 4 + 72 + 44
    assert tuple(sheet[y + 12, 4 + 12]) == FAILED_RGB
    assert tuple(sheet[20 + 4 + 44 + 12, 4 + 12]) != FAILED_RGB


def test_bad_turntables_are_422_naming_the_field_and_nothing_is_queued(svc, kit):
    before = len(svc.client.get("/v1/jobs", params={"limit": 500}).json()["jobs"])
    job = kit.tiny_job()
    cases = [
        ({"frames": 0}, "turntable.frames", "0"),
        ({"frames": 100000}, "turntable.frames", "100000"),
        ({"frames": 9}, "turntable.frames", "max_wedge_combinations"),
        ({"frames": 4, "orbit": "sideways"}, "turntable.orbit", "'sideways'"),
        ({"frames": 4, "orbit": "light", "light": 3}, "turntable.light", "0..0"),
        ({"frames": 4, "axis": "w"}, "turntable.axis", "up | x | y | z"),
        ({"frames": 4, "fps": 1000}, "turntable.fps", "1..50"),
        ({"frames": 4, "spin": 1}, "turntable", "spin"),
        ("four", "turntable", "object"),
    ]
    for spec, field, words in cases:
        r = svc.client.post("/v1/batches", json={"job": job, "turntable": spec})
        assert r.status_code == 422, (spec, r.text)
        detail = r.json()["detail"]
        assert f"{field}:" in detail and words in detail, (spec, detail)
        assert r.json()["errors"][0].startswith(field), r.json()

    r = svc.client.post("/v1/batches", json={"job": job, "turntable": {"frames": 4},
                                             "wedge": [{"path": "render.spp", "values": [1]}]})
    assert r.status_code == 422 and "exactly one of 'wedge' or 'turntable', got both" in r.json()["detail"]
    r = svc.client.post("/v1/batches", json={"job": job})
    assert r.status_code == 422 and "got neither" in r.json()["detail"]
    r = svc.client.post("/v1/batches", json={"job": kit.tiny_job(spp=0), "turntable": {"frames": 2}})
    assert r.status_code == 422 and any("render.spp" in e for e in r.json()["errors"]), r.text
    # a frame whose camera leaves the coordinate range (|x| <= 1e6) is named
    far = kit.tiny_job()
    far["scene"]["camera"] = {"position": [999000.0, 600000.0, 0.0], "look_at": [0.0, 600000.0, 0.0],
                              "up": [0.0, 0.0, 1.0]}
    r = svc.client.post("/v1/batches", json={"job": far, "turntable": {"frames": 4}})
    assert r.status_code == 422, r.text
    assert any(e.startswith("[turntable frame 001 90 deg] scene.camera.position") for e in r.json()["errors"]), \
        r.json()
    assert len(svc.client.get("/v1/jobs", params={"limit": 500}).json()["jobs"]) == before


def test_animation_404_reasons(svc, kit):
    assert svc.client.get("/v1/batches/" + "0" * 32 + "/animation.gif").status_code == 404
    r = svc.client.post("/v1/batches", json={"job": kit.tiny_job(),
                                             "wedge": [{"path": "render.spp", "values": [1]}]})
    assert r.status_code == 201, r.text
    batch_id = r.json()["id"]
    r = svc.client.get(f"/v1/batches/{batch_id}/animation.gif")
    assert r.status_code == 404 and "only turntable batches have an animation" in r.json()["detail"]
    b = svc.client.get(f"/v1/batches/{batch_id}").json()
    assert b["animation"] is None and b["turntable"] is None
