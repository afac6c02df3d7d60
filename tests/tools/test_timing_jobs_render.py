"""Benchmarks and trade runs time renders: every job they make says render.reuse false, so the service never
answers one from an earlier result (hairlook.worker.reuse)."""

from __future__ import annotations

import json

from hairlook.quality.knobs import standard_job
from hairlook.schema.job import validate_job
from hairlook.tools import bench, peer, service_bench, trade


def test_the_timing_jobs_never_reuse(tmp_path, monkeypatch):
    peer_job = peer.peer_job(100, 4, 16, 16, 1, 1)
    for job in (bench.standard_job(100, 4, 16, 16, 1, 1), service_bench.small_job(), peer_job,
                peer.ours_quality_job(peer_job, 2, False)):
        assert validate_job(job).render.reuse is False
    written = {}

    def fake_render_job(path, out, **_kw):
        written.update(json.loads(path.read_text()))
        raise RuntimeError("stop")

    monkeypatch.setattr(trade, "render_job", fake_render_job)
    job = standard_job(quick=True)
    try:
        trade.render_one("hairpt", job, tmp_path)
    except RuntimeError:
        pass
    assert written["render"]["reuse"] is False and "reuse" not in job["render"]   # the caller's job unchanged
