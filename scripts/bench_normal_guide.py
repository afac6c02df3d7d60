"""The denoiser's normal guide (docs/PERFORMANCE.md): the demo job at 128², rendered once per spp (4, 16, 64)
with the albedo, N (pixel centre) and normal_mean (sample-averaged) AOVs, denoised by OIDN with albedo only,
albedo + N and albedo + normal_mean; the rel-MSE of each against a 1024-spp render. BMF JSON to argv[1].

    python scripts/bench_normal_guide.py [bench_normal_guide.json]
"""

from __future__ import annotations

import copy
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from hairlook.images.denoise import denoise_arrays
from hairlook.quality.metrics import rel_mse

ROOT = Path(__file__).resolve().parents[1]


def _render(base: dict, work: Path, spp: int, seed: int) -> dict[str, np.ndarray]:
    j = copy.deepcopy(base)
    j["render"].update(spp=spp, seed=seed)
    d = work / f"s{spp}_{seed}"
    d.mkdir()
    (d / "job.json").write_text(json.dumps(j))
    subprocess.run([sys.executable, "-m", "hairlook", "render", str(d / "job.json"), "--out", str(d / "out")],
                   check=True, capture_output=True)
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(str(d / "out" / "render.exr"))
    px, names = buf.get_pixels(oiio.FLOAT), list(buf.spec().channelnames)

    def stack(*chs: str) -> np.ndarray:
        return np.stack([px[..., names.index(c)] for c in chs], -1).astype(np.float32)

    return {"color": stack("R", "G", "B"), "albedo": stack("albedo.R", "albedo.G", "albedo.B"),
            "N": stack("N.X", "N.Y", "N.Z"), "normal_mean": stack("normal_mean.X", "normal_mean.Y", "normal_mean.Z")}


def main() -> int:
    base = json.loads((ROOT / "examples" / "demo_job.json").read_text())
    base["render"].update(width=128, height=128, aovs=["albedo", "N", "normal_mean"])
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "bench_normal_guide.json")
    bmf: dict = {}
    with tempfile.TemporaryDirectory(prefix="hairlook-nguide-") as tmp:
        work = Path(tmp)
        ref = _render(base, work, 1024, 99)["color"].astype(np.float64)
        for spp in (4, 16, 64):
            r = _render(base, work, spp, 1)
            row = {"noisy": rel_mse(r["color"], ref),
                   "albedo_only": rel_mse(denoise_arrays(r["color"], r["albedo"]), ref),
                   "albedo_N_centre": rel_mse(denoise_arrays(r["color"], r["albedo"], r["N"]), ref),
                   "albedo_normal_mean": rel_mse(denoise_arrays(r["color"], r["albedo"], r["normal_mean"]), ref)}
            print(f"{spp:3d} spp: " + ", ".join(f"{k} {v:.5f}" for k, v in row.items()), flush=True)
            for k, v in row.items():
                bmf[f"denoise/{spp}spp/{k}"] = {"rel_mse": {"value": v}}
    out.write_text(json.dumps(bmf, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
