"""Path regeneration in pathtrace.rgen: a lane whose path ends starts its next sample of the batch at once.

Each sample must still be computed exactly as on its own: the same random numbers, the same vertices, the same
order of summation. So a job rendered with one sample per batch (every sample its own dispatch, nothing to
regenerate) and the same job with all its samples in one batch (lanes run different samples side by side) give
the same image bit for bit, in every channel. State that leaks from one sample into the next (a bounce limit, the
alpha, the throughput, the random stream) breaks that.
"""

from __future__ import annotations

import numpy as np
import pytest

from hairlook.renderer import render_job
from support import read_exr, write_job_file


@pytest.mark.parametrize("mode", ["lss_emulated", "dots"])
def test_one_batch_equals_one_sample_per_batch(tmp_path, mode):
    # roulette from the first bounce, hair and opaque paths, misses: paths of very different lengths side by side
    render = {"width": 48, "height": 40, "spp": 8, "max_bounces": 6, "max_opaque_bounces": 2, "roulette_start": 1,
              "seed": 7}
    images = {}
    for batch in (1, 8):
        job = write_job_file(tmp_path / f"b{batch}", geometry={"mode": mode},
                             render={**render, "spp_per_batch": batch, "path_loop": "megakernel"})
        r = render_job(job, tmp_path / f"out{batch}", previews=False)
        images[batch], _ = read_exr(r.exr)
    one, many = images[1], images[8]
    assert set(one) == set(many) and {"R", "G", "B", "A"} <= set(one)
    beauty = np.stack([one[c] for c in "RGB"])
    assert beauty.max() > 0 and 0 < (one["A"] > 0).mean() < 1, "the test scene must show hair, head and sky"
    for c in sorted(one):
        assert np.array_equal(one[c], many[c]), f"channel {c} differs between 1 and 8 samples per batch"
