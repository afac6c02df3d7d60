"""lss_emulated box layouts: several segments of a strand per box (geometry.segments_per_box) and a segment's box
split along it (geometry.boxes_per_segment; the split boxes in their own SAH order through a box table, or
consecutive in segment order) change the BLAS, not the picture. The round cones tested and the
hits reported are the same, so beauty, depth and ids must be bit for bit those of one box per segment; the BLAS
size follows the box count."""

from __future__ import annotations

import json

import numpy as np
import pytest

from support import build_job, read_exr, render_job

CHANNELS = ("R", "G", "B", "A", "Z", "N.X", "hair.primitive_id", "hair.model_id")


def _render(tmp_path, name, **geometry):
    job = build_job(geometry={"mode": "lss_emulated", **geometry},
                    scene__grooms=[{"source": "builtin:straight?strands=600&segments=12&seed=4",
                                    "material": {"model": "far_field", "melanin": 0.3}}],
                    render={"width": 48, "height": 48, "spp": 2, "max_bounces": 3})
    d = tmp_path / name
    d.mkdir()
    (d / "job.json").write_text(json.dumps(job))
    r = render_job(d / "job.json", d / "out")
    return read_exr(r["exr"])[0], r["metrics"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return _render(tmp_path_factory.mktemp("boxes"), "one_box_per_segment")


@pytest.mark.parametrize("geometry, boxes_per_segment", [
    ({"segments_per_box": 2}, 0.5), ({"segments_per_box": 4}, 0.25),
    ({"boxes_per_segment": 2}, 2.0), ({"boxes_per_segment": 3}, 3.0),
    # strand order makes no box table: a segment's boxes stay consecutive (the other path of the shaders)
    ({"boxes_per_segment": 2, "segment_order": "strand"}, 2.0),
])
def test_same_picture_other_blas(tmp_path, reference, geometry, boxes_per_segment):
    ref, mref = reference
    ch, m = _render(tmp_path, "variant", **geometry)
    for c in CHANNELS:
        assert np.array_equal(ch[c], ref[c]), f"{c} differs with {geometry}"
    assert (ref["hair.primitive_id"] >= 0).sum() > 50
    ratio = m["memory_bytes"]["hair_blas"] / mref["memory_bytes"]["hair_blas"]
    # about proportional to the box count (boxes of several segments: a strand's last box may hold fewer)
    assert abs(ratio - boxes_per_segment) <= 0.1 * boxes_per_segment, (geometry, ratio)
