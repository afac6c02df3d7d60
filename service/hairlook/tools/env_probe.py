"""Environment probe: run the shipped importance sampling of lat-long maps (shaders/envmap.glsl) through
``hairpt probe-env``, on a map hairpt loads and whose distribution it builds exactly as a render does.

``sample(u)`` draws directions from two uniforms each (the density in solid angle each was drawn with, and the
density re-evaluated at the direction); ``evaluate(dirs)`` returns the density and the map's bilinear radiance of
given directions. The records (EnvProbeIn, EnvProbeOut) come from host_device.h through ``hairpt layouts``.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hairlook.renderer import RenderFailed, find_hairpt, run_hairpt
from hairlook.renderer.layouts import struct_dtype
from hairlook.renderer.locate import not_found_message

__all__ = ["EnvProbe", "EnvProbeError", "EnvProbeResult"]

MODE_SAMPLE, MODE_PDF = 0, 1


class EnvProbeError(RuntimeError):
    """hairpt is missing or the probe run failed."""


@dataclass
class EnvProbeResult:
    dirs: np.ndarray       # [N,3] the sampled (or given) unit directions
    pdf: np.ndarray        # [N] density in solid angle: as sampled (sample) or evaluated (evaluate)
    pdf_eval: np.ndarray   # [N] env_pdf(dir) re-evaluated at the direction
    radiance: np.ndarray   # [N,3] the map's bilinear radiance there (no multiplier)
    info: dict             # width, height, integral (sr x radiance, channel mean), sampled, build_ms


class EnvProbe:
    """Runs ``hairpt probe-env`` on one map. One hairpt process per call (so batch queries)."""

    def __init__(self, map_path: str | os.PathLike, hairpt: str | None = None, device: int | None = None):
        self.map_path = Path(map_path)
        self.hairpt = hairpt or find_hairpt()
        if not self.hairpt:
            raise EnvProbeError(not_found_message())
        self.device = device

    def _run(self, q: np.ndarray, mode: int, rotation: float) -> EnvProbeResult:
        qd, od = struct_dtype("EnvProbeIn", self.hairpt), struct_dtype("EnvProbeOut", self.hairpt)
        rec = np.zeros(q.shape[0], qd)
        rec["q"][:, :q.shape[1]] = q
        rec["mode"][:, 0] = mode
        with tempfile.TemporaryDirectory(prefix="hairlook-env-") as tmp:
            qp, rp = Path(tmp, "queries.bin"), Path(tmp, "results.bin")
            rec.tofile(qp)
            try:
                run = run_hairpt(["probe-env", str(self.map_path), str(qp), str(rp), repr(float(rotation))],
                                 exe=self.hairpt, device=self.device, capture_stdout=True)
            except RenderFailed as e:
                raise EnvProbeError(f"hairpt probe-env failed ({e.kind}): {e}") from e
            out = np.fromfile(rp, od)
        if out.shape[0] != q.shape[0]:
            raise EnvProbeError(f"probe returned {out.shape[0]} results for {q.shape[0]} queries")
        info = json.loads(run.stdout.strip().splitlines()[-1])
        return EnvProbeResult(dirs=out["dir_pdf"][:, :3].astype(np.float64), pdf=out["dir_pdf"][:, 3].astype(np.float64),
                              pdf_eval=out["radiance_pdf"][:, 3].astype(np.float64),
                              radiance=out["radiance_pdf"][:, :3].astype(np.float64), info=info)

    def sample(self, u: np.ndarray, rotation: float = 0.0) -> EnvProbeResult:
        """Directions drawn by env_sample from ``u`` ([N,2] uniforms in [0, 1))."""
        return self._run(np.asarray(u, np.float32).reshape(-1, 2), MODE_SAMPLE, rotation)

    def evaluate(self, dirs: np.ndarray, rotation: float = 0.0) -> EnvProbeResult:
        """env_pdf and the bilinear lookup at ``dirs`` ([N,3] unit vectors)."""
        return self._run(np.asarray(dirs, np.float32).reshape(-1, 3), MODE_PDF, rotation)
