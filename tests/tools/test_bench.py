"""`hairlook bench table` and `bench scaling` on the real renderer, tiny: the BMF they write has the seed's rows
for every mode, ratios to DOTS, and fitted exponents that follow from what the renderer reports. The scaling run
on the real renderer is slow (test-all); make test runs its driver on the stand-in renderer."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from support import hairpt_env, standin_env


def _bench(*args, env: dict | None = None) -> dict:
    p = subprocess.run([sys.executable, "-m", "hairlook", "bench", *args, "--json"], capture_output=True, text=True,
                       env=env or hairpt_env(), timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout)


def test_table_rows_and_ratios():
    bmf = _bench("table", "--strands", "300", "--segments", "8", "--width", "32", "--height", "32", "--runs", "1",
                 "--modes", "off,dots,lss_emulated")
    assert set(bmf) == {"table/off", "table/dots", "table/lss_emulated"}
    for mode, m in bmf.items():
        for k in ("hair_primary_ms", "path_tracing_ms", "blas_build_ms", "hair_blas_mb"):
            v = m[k]
            assert v["lower_value"] <= v["value"] <= v["upper_value"] and math.isfinite(v["value"]), (mode, k)
    assert bmf["table/off"]["hair_blas_mb"]["value"] == 0
    # emulated LSS: one box per segment against DOTS' four triangles
    e, d = bmf["table/lss_emulated"], bmf["table/dots"]
    assert 0 < e["hair_blas_bytes_per_segment"]["value"] < d["hair_blas_bytes_per_segment"]["value"]


def test_scaling_driver_on_the_standin():
    """The driver of `bench scaling` (runs, fits, BMF) on the stand-in renderer, which reports BLAS bytes in
    proportion to the segments and a coverage that grows with the strands."""
    res = _bench("scaling", "--counts", "2000,8000,32000", "--segments", "16", "--width", "32", "--height", "32",
                 "--runs", "1", "--plot", "/dev/null", env=hairpt_env(**standin_env()))
    ex = {k.removeprefix("exponent_"): v["value"] for k, v in res["scaling/lss_emulated"].items()}
    assert set(ex) >= {"blas_build_ms", "hair_blas_bytes", "hair_primary_ms", "hair_coverage",
                       "hair_primary_us_per_hit"}
    assert ex["hair_blas_bytes"] == pytest.approx(1.0) and ex["hair_coverage"] > 0


@pytest.mark.slow
def test_scaling_exponents():
    res = _bench("scaling", "--counts", "2000,8000,32000", "--segments", "16", "--width", "32", "--height", "32",
                 "--runs", "1", "--plot", "/dev/null")
    ex = {k.removeprefix("exponent_"): v["value"] for k, v in res["scaling/lss_emulated"].items()}
    assert set(ex) >= {"blas_build_ms", "hair_blas_bytes", "hair_primary_ms", "hair_coverage",
                       "hair_primary_us_per_hit"}
    assert abs(ex["hair_blas_bytes"] - 1.0) < 0.05, "BLAS bytes grow linearly with boxes"
    assert ex["hair_coverage"] > 0, "more strands of the same radius cover more pixels"
