"""Denoising of a finished render with Intel Open Image Denoise (OIDN, through the ``pyoidn`` PyPI package).

``hairlook render`` runs :func:`denoise_exr` after hairpt succeeds when the job sets ``render.denoise``; the C++
renderer ignores the flag. The step reads ``render.exr`` (OpenImageIO), denoises the beauty ``R,G,B`` as HDR
colour with the first-hit ``albedo.{R,G,B}`` and ``normal_mean.{X,Y,Z}`` AOVs as guides (both averaged over
the pixel's samples as the beauty is; prepare asks for normal_mean when a job denoises; a render without it falls
back to the pixel-centre ``N.{X,Y,Z}``; OIDN prefilters them, ``clean_aux`` off), and rewrites the EXR
with three more half channels ``denoised.R``, ``denoised.G``, ``denoised.B``. Every existing channel keeps its
name, pixel type and values and every header attribute is kept; ``hairlook:denoise`` (what ran, which guides)
and ``hairlook:timings_ms:denoise`` are added. NaN / Inf never reach OIDN (they become 0; hairpt writes none).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from hairlook.images.io import read_exr, write_image

DENOISED_CHANNELS = ("denoised.R", "denoised.G", "denoised.B")


class DenoiseError(RuntimeError):
    """OIDN is unavailable or failed, or the EXR lacks the beauty."""


def oidn_available() -> tuple[bool, str]:
    """(usable, description): whether pyoidn imports and runs on this machine (a 4x4 CPU filter)."""
    try:
        import pyoidn
    except Exception as e:  # noqa: BLE001 -- any import failure means "not available"
        return False, f"pyoidn cannot be imported: {e}"
    try:
        pyoidn.denoise(np.full((4, 4, 3), 0.5, np.float32), hdr=True)
    except Exception as e:  # noqa: BLE001
        return False, f"pyoidn is installed but OIDN failed: {e}"
    return True, f"OIDN via pyoidn {getattr(pyoidn, '__version__', '')}".strip()


def _clean(a: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    a = np.nan_to_num(np.asarray(a, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    if lo is not None or hi is not None:
        a = np.clip(a, lo, hi)
    return np.ascontiguousarray(a, np.float32)


def denoise_arrays(color: np.ndarray, albedo: np.ndarray | None = None, normal: np.ndarray | None = None,
                   quality: str = "high") -> np.ndarray:
    """OIDN 'RT' filter on float32[H,W,3] HDR colour with optional albedo [0,1] and normal [-1,1] guides.

    A normal guide is used only together with an albedo guide (OIDN's rule)."""
    try:
        import pyoidn
    except Exception as e:  # noqa: BLE001
        raise DenoiseError(f"render.denoise needs the pyoidn package (pip install pyoidn): {e}") from None
    c = _pad(_clean(color, 0.0, None))
    a = _pad(_clean(albedo, 0.0, 1.0)) if albedo is not None else None
    n = _pad(_clean(normal, -1.0, 1.0)) if (normal is not None and a is not None) else None
    try:
        out = pyoidn.denoise(c, albedo=a, normal=n, hdr=True, clean_aux=False, quality=quality)
    except Exception as e:  # noqa: BLE001
        raise DenoiseError(f"OIDN failed: {e}") from None
    out = np.asarray(out)[PAD:-PAD, PAD:-PAD]
    return np.maximum(_clean(out), 0.0)


# OIDN's filter misjudges the frame's border: a constant 0.5 comes back as 0.48-0.51 along the edges of a 256^2
# frame, 0.31-0.54 at 64 x 2 and 0.09 at 1 x 1. Mirroring the frame PAD pixels outwards (repeating an axis of
# one pixel) and cropping afterwards gives 0.499-0.501 at every size (tests/images/test_denoise.py).
PAD = 32


def _pad(a: np.ndarray) -> np.ndarray:
    h, w = a.shape[:2]
    rows = np.pad(a, ((PAD, PAD), (0, 0), (0, 0)), mode="reflect" if h > 1 else "edge")
    return np.ascontiguousarray(np.pad(rows, ((0, 0), (PAD, PAD), (0, 0)), mode="reflect" if w > 1 else "edge"))


def _read_exr(path: Path) -> tuple[Any, np.ndarray]:
    try:
        return read_exr(path)
    except OSError as e:
        raise DenoiseError(str(e)) from None


def denoise_exr(exr_path: str | Path, metrics_path: str | Path | None = None, quality: str = "high") -> dict:
    """Add denoised.{R,G,B} to the EXR in place (replacing earlier ones). Returns {'ms', 'guides', 'exr'}.

    When ``metrics_path`` names the render's metrics.json, ``timings_ms.denoise`` and ``denoise`` {guides, ms,
    backend} are added there too."""
    import OpenImageIO as oiio

    exr_path = Path(exr_path)
    spec, px = _read_exr(exr_path)
    names = list(spec.channelnames)
    if not all(c in names for c in ("R", "G", "B")):
        raise DenoiseError(f"{exr_path}: no R, G, B beauty channels to denoise (channels {names})")

    def stack(chs: tuple[str, ...]) -> np.ndarray | None:
        if not all(c in names for c in chs):
            return None
        return px[..., [names.index(c) for c in chs]]

    color = stack(("R", "G", "B"))
    albedo = stack(("albedo.R", "albedo.G", "albedo.B"))
    # the normal guide: the first-hit normal averaged over the pixel's samples (normal_mean, as the beauty and the
    # albedo are averaged) where the render wrote it, else the pixel-centre normal N
    normal, normal_name = stack(("normal_mean.X", "normal_mean.Y", "normal_mean.Z")), "normal_mean"
    if normal is None:
        normal, normal_name = stack(("N.X", "N.Y", "N.Z")), "N"
    guides = [g for g, a in (("albedo", albedo), (normal_name, normal if albedo is not None else None))
              if a is not None]
    t0 = time.perf_counter()
    den = denoise_arrays(color, albedo, normal, quality=quality)
    ms = (time.perf_counter() - t0) * 1e3

    # Rebuild the channel list: everything but old denoised channels, then the new ones in R's format (half, or
    # float where the beauty exceeds half's range: hairpt's rgb_format).
    keep = [i for i, n in enumerate(names) if n not in DENOISED_CHANNELS]
    formats = list(spec.channelformats) if len(spec.channelformats) == len(names) else [spec.format] * len(names)
    out_px = np.concatenate([px[..., keep], den], axis=-1)
    out_names = [names[i] for i in keep] + list(DENOISED_CHANNELS)
    rgb_format = formats[names.index("R")]
    if np.isfinite(den).all() and float(np.abs(den).max(initial=0.0)) > 65504.0:
        rgb_format = oiio.TypeDesc(oiio.FLOAT)
    out_formats = [formats[i] for i in keep] + [rgb_format] * 3

    out_spec = oiio.ImageSpec(spec.width, spec.height, len(out_names), oiio.FLOAT)
    out_spec.channelnames = tuple(out_names)
    out_spec.channelformats = tuple(out_formats)
    out_spec.alpha_channel = out_names.index("A") if "A" in out_names else -1
    out_spec.z_channel = out_names.index("Z") if "Z" in out_names else -1
    for a in spec.extra_attribs:
        out_spec.attribute(a.name, a.type, a.value)
    out_spec.attribute("hairlook:denoise", f"oidn RT hdr quality={quality} guides={','.join(guides) or 'none'}")
    out_spec.attribute("hairlook:timings_ms:denoise", float(ms))

    tmp = exr_path.with_name(exr_path.name + ".denoise.tmp.exr")
    try:   # ImageBuf.write honours out_spec's per-channel formats (half R, G, B; float depth and ids)
        write_image(tmp, np.asarray(out_px, np.float32), out_spec)
    except OSError as e:
        raise DenoiseError(str(e)) from None
    os.replace(tmp, exr_path)

    if metrics_path is not None and Path(metrics_path).is_file():
        mp = Path(metrics_path)
        m = json.loads(mp.read_text())
        m.setdefault("timings_ms", {})["denoise"] = ms
        m["denoise"] = {"backend": "oidn (pyoidn, CPU)", "guides": guides, "ms": ms, "quality": quality,
                        "channels": list(DENOISED_CHANNELS)}
        mp.write_text(json.dumps(m, indent=2) + "\n")
    return {"ms": ms, "guides": guides, "exr": str(exr_path)}


def read_denoised(exr_path: str | Path) -> np.ndarray:
    """float32[H,W,3] of the denoised.{R,G,B} channels."""
    spec, px = _read_exr(Path(exr_path))
    names = list(spec.channelnames)
    missing = [c for c in DENOISED_CHANNELS if c not in names]
    if missing:
        raise DenoiseError(f"{exr_path}: no {', '.join(missing)} channel (render with render.denoise = true)")
    return px[..., [names.index(c) for c in DENOISED_CHANNELS]]
