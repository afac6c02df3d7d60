"""`hairlook bench service` in a very small configuration: it starts its own services, renders, and writes BMF
JSON whose numbers are finite (and positive, except the overhead: a difference of two medians). In make test the
services render with the stand-in renderer (the driver is the point); on the real renderer it is slow (test-all)."""

from __future__ import annotations

import json
import math
import subprocess

import pytest

from support import REPO_ROOT, VENV_PYTHON, hairpt_env, standin_env


@pytest.mark.parametrize("renderer", ["standin", pytest.param("hairpt", marks=pytest.mark.slow)])
def test_service_bench_writes_bmf(tmp_path, renderer):
    out = tmp_path / "bmf.json"
    env = hairpt_env(**(standin_env() if renderer == "standin" else {}))
    r = subprocess.run([str(VENV_PYTHON), "-m", "hairlook", "bench", "service", "--runs", "2", "--queued", "2",
                        "--clients", "5", "--requests", "4", "--json", str(out)],
                       cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "queue overhead" in r.stdout and "API latency" in r.stdout
    bmf = json.loads(out.read_text())
    overhead = bmf["service/queue_overhead"]
    assert {"direct_ms", "service_ms", "overhead_ms", "queue_wait_ms"} <= set(overhead)
    for route in ("submit", "get_job", "list_jobs", "healthz"):
        m = bmf[f"service/latency/{route}"]
        assert set(m) == {"p50_ms", "p99_ms", "requests"}
        assert m["requests"]["value"] == (2 if route == "submit" else 5 * 4)
    for bench, measures in bmf.items():
        for name, m in measures.items():
            assert set(m) == {"value", "lower_value", "upper_value"}, (bench, name)
            assert all(math.isfinite(v) for v in m.values()), (bench, name, m)
            assert m["lower_value"] <= m["value"] <= m["upper_value"], (bench, name, m)
            if name not in ("overhead_ms", "worker_other_ms", "client_other_ms"):   # differences may be < 0
                assert m["lower_value"] > 0, (bench, name, m)
