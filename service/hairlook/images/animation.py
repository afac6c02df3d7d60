"""Animated previews: a sequence of uint8 RGB frames as an animated GIF (OpenImageIO: one subimage per frame,
each with its own palette, ``FramesPerSecond`` for the delay, looping forever) and as an animated WebP (Pillow,
when it is installed with WebP support)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np


def _fit(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """``img`` cropped or padded (black) to h x w, so every frame of an animation has the first one's size."""
    img = np.ascontiguousarray(img[:h, :w, :3], np.uint8)
    if img.shape[:2] == (h, w):
        return img
    out = np.zeros((h, w, 3), np.uint8)
    out[:img.shape[0], :img.shape[1]] = img
    return out


def write_gif(path: str | Path, frames: Sequence[np.ndarray], fps: int = 24) -> Path:
    """Write uint8[H, W, 3] ``frames`` as a looping animated GIF at ``fps`` frames per second (GIF delays are in
    hundredths of a second, so the rate is rounded to one of those). Raises OSError naming the path."""
    import OpenImageIO as oiio

    if not frames:
        raise ValueError("an animation needs at least one frame")
    h, w = frames[0].shape[:2]
    spec = oiio.ImageSpec(w, h, 3, "uint8")
    spec.attribute("FramesPerSecond", oiio.TypeDesc("rational"), (int(fps), 1))
    spec.attribute("oiio:LoopCount", 0)
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise OSError(f"{path}: cannot create an image writer: {oiio.geterror()}")
    try:
        for i, frame in enumerate(frames):
            if not out.open(str(path), spec, "Create" if i == 0 else "AppendSubimage"):
                raise OSError(f"{path}: cannot open frame {i}: {out.geterror() or oiio.geterror()}")
            if not out.write_image(_fit(frame, h, w)):
                raise OSError(f"{path}: cannot write frame {i}: {out.geterror() or oiio.geterror()}")
    finally:
        out.close()
    return Path(path)


def webp_available() -> bool:
    try:
        from PIL import features
    except ImportError:
        return False
    return bool(features.check("webp"))


def write_webp(path: str | Path, frames: Sequence[np.ndarray], fps: int = 24, quality: int = 90) -> Path:
    """Write the frames as a looping animated WebP (lossy at ``quality``); needs Pillow with WebP (see
    webp_available). Raises OSError naming the path."""
    from PIL import Image

    if not frames:
        raise ValueError("an animation needs at least one frame")
    h, w = frames[0].shape[:2]
    images = [Image.fromarray(_fit(f, h, w)) for f in frames]
    try:
        images[0].save(str(path), format="WEBP", save_all=True, append_images=images[1:],
                       duration=max(1, round(1000 / fps)), loop=0, quality=quality, method=4)
    except (OSError, ValueError) as e:
        raise OSError(f"{path}: cannot write the WebP animation: {e}") from e
    return Path(path)
