"""The Cycles peer scene (hairlook bench peer) describes the same scene as ours: the export of a prepared scene
puts the camera in the prepared render space, so the camera sees the groom where hairpt sees it. No Blender
needed: this checks the exported files."""

from __future__ import annotations

import json

import numpy as np

from hairlook.prepare.pipeline import prepare
from hairlook.tools import peer


def test_export_puts_camera_and_groom_in_one_space(tmp_path):
    job = peer.peer_job(strands=50, segments=4, width=32, height=32, spp=1, bounces=1)
    job["scene"]["camera"]["position"] = [1000.0, -4.5, 0.6]   # far from the origin: render space != world
    job["scene"]["camera"]["look_at"] = [0.0, 0.0, 0.2]
    (tmp_path / "job.json").write_text(json.dumps(job))
    scene_json = prepare(tmp_path / "job.json", tmp_path / "prepared")
    scene = json.loads(scene_json.read_text())
    cfg_path = peer.export_prepared(scene_json, tmp_path / "peer", tmp_path / "peer.exr")
    cfg = json.loads(cfg_path.read_text())
    origin = np.asarray(scene["origin"], np.float64)
    assert np.abs(origin).max() > 100, "the test needs a render space away from the world origin"
    cam = cfg["camera"]
    np.testing.assert_allclose(np.asarray(cam["position"]) + origin, [1000.0, -4.5, 0.6], atol=1e-9)
    np.testing.assert_allclose(np.asarray(cam["look_at"]) + origin, [0.0, 0.0, 0.2], atol=1e-9)
    # the groom around the head sphere at the world origin: about 1000 units in front of the exported camera
    pts = np.load(tmp_path / "peer" / cfg["grooms"][0]["points"]).astype(np.float64)
    rel = pts - np.asarray(cam["position"])
    assert np.abs(np.linalg.norm(rel.mean(axis=0)) - 1000.0) < 5.0
    mesh = np.load(tmp_path / "peer" / cfg["meshes"][0]["positions"]).astype(np.float64)
    np.testing.assert_allclose(mesh.mean(axis=0) + origin, [0.0, 0.0, 0.0], atol=0.05)
