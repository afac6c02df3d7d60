"""Synthetic benchmark results for the dashboard and time-budget tests (tools/, api/, web/): a seed table as
`hairlook bench table` writes it and a `hairlook trade` table."""

from __future__ import annotations

BASE = {"mode": "lss_emulated", "bsdf": "chiang", "bounces": 6, "roulette": 3, "spp": 16,
        "strand_fraction": 1.0, "segment_budget": None, "smooth_tangents": True, "denoise": False}

# (setting, time_ms, rel_mse, changed knobs): interactive dominates spp=4 and bounces=0
TRADE = [
    ("baseline", 2000.0, 0.010, {}),
    ("spp=4", 600.0, 0.040, {"spp": 4}),
    ("spp=64", 7000.0, 0.003, {"spp": 64}),
    ("preview", 150.0, 0.200, {"mode": "dots", "bsdf": "far_field", "bounces": 2, "spp": 4,
                               "strand_fraction": 0.5}),
    ("bounces=0", 800.0, 0.500, {"bounces": 0}),
    ("interactive", 400.0, 0.030, {"bsdf": "far_field", "bounces": 4, "spp": 8}),
]


def trade_doc(rows=TRADE, device="llvmpipe (LLVM 15.0.6, 256 bits)") -> dict:
    """A trade.json as `hairlook trade` writes it (the fields bench post reads)."""
    out = []
    for name, t, e, changed in rows:
        out.append({"setting": name, "settings": {**BASE, **changed}, "changed": changed,
                    "time_ms": t, "time_ms_min": t * 0.95, "time_ms_max": t * 1.05,
                    "rel_mse": e, "rel_mse_min": e * 0.9, "rel_mse_max": e * 1.1,
                    "flip": float("nan"), "flip_min": float("nan"), "flip_max": float("nan"),
                    "blas_bytes": 1000})
    return {"rows": out, "summary": {"source": "standard scene (quick)", "device": device, "native_lss": False,
                                     "size": [48, 48], "seeds": 2}}


def table_bmf(scale: float = 1.0) -> dict:
    """The seed table's BMF as `hairlook bench table` writes it (scale: every time multiplied)."""
    def m(v, spread=0.05):
        return {"value": v, "lower_value": v * (1 - spread), "upper_value": v * (1 + spread)}
    return {
        "table/off": {"hair_primary_ms": m(0.0), "path_tracing_ms": m(3.6 * scale), "blas_build_ms": m(0.3 * scale),
                      "hair_blas_mb": m(0.0)},
        "table/dots": {"hair_primary_ms": m(24.0 * scale), "path_tracing_ms": m(250.0 * scale),
                       "blas_build_ms": m(13.7 * scale), "hair_blas_mb": m(133.1),
                       "hair_blas_bytes_per_segment": m(416.0)},
        "table/lss_emulated": {"hair_primary_ms": m(10.0 * scale), "path_tracing_ms": m(171.0 * scale),
                               "blas_build_ms": m(8.36 * scale), "hair_blas_mb": m(36.97),
                               "hair_blas_bytes_per_segment": m(88.0)},
    }
