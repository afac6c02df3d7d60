"""LOD on the device: the two degenerate modes (rebuild vs keep topology with zero radii) render the same picture,
and metrics report which one ran. (This caught lavapipe's builder spreading the NaN of a spec-inactive AABB into
its parents' bounds: 20 % of pixels changed; dead boxes are now zero-volume boxes the intersection rejects.)"""

from __future__ import annotations

import numpy as np
import pytest

from support import read_exr, render_job, write_job_file


@pytest.mark.parametrize("mode", ["lss_emulated", "dots"])
def test_degenerate_modes_render_the_same(tmp_path, hairpt_path, mode):
    out = {}
    for dm in ("rebuild", "zero_radius"):
        job = write_job_file(tmp_path, f"{dm}.json", geometry={"mode": mode},
                             lod={"strand_fraction": 0.4, "degenerate_mode": dm, "segment_budget": None},
                             render={"width": 48, "height": 48, "spp": 2})
        r = render_job(job, tmp_path / dm)
        g = r["metrics"]["grooms"][0]
        assert g["lod"]["degenerate_mode"] == dm
        out[dm] = (read_exr(r["exr"])[0], g)
    (a, ga), (b, gb) = out["rebuild"], out["zero_radius"]
    # the same live strands either way; zero_radius also emits the dropped ones, with radius 0
    assert ga["strands"] == gb["strands"] and ga["segments"] == gb["segments"]
    assert gb["segments_emitted"] > gb["segments"] == ga["segments_emitted"]
    # same geometry and the same random numbers: the same picture (the BVHs differ, so only float ties may)
    beauty_a = np.stack([a[c] for c in "RGB"], -1)
    beauty_b = np.stack([b[c] for c in "RGB"], -1)
    differ = np.abs(beauty_a - beauty_b).max(axis=-1) > 1e-3
    assert differ.mean() < 0.01, f"{differ.mean():.2%} of pixels differ"
    # primitive ids: equal but at joints, where the sphere of a shared vertex belongs to both neighbouring
    # segments (an exact tie that the two BVHs may break differently): there they differ by one segment
    ida, idb = a["hair.primitive_id"], b["hair.primitive_id"]
    tie = ida != idb
    assert tie.mean() < 0.01 and np.all(np.abs(ida[tie] - idb[tie]) == 1)
