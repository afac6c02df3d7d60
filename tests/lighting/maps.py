"""Lat-long maps the lighting tests render and probe, written with OpenImageIO (convention: +z up, u = 0 at +x
turning towards +y, v = 0 at +z; texel (x, y) covers u in [x, x + 1) / w, v in [y, y + 1) / h)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_map(path: Path, img: np.ndarray) -> Path:
    import OpenImageIO as oiio

    img = np.ascontiguousarray(img, np.float32)
    h, w = img.shape[:2]
    nc = 1 if img.ndim == 2 else img.shape[2]
    out = oiio.ImageOutput.create(str(path))
    assert out is not None, oiio.geterror()
    out.open(str(path), oiio.ImageSpec(w, h, nc, "float"))
    out.write_image(img)
    out.close()
    return path


def texel_dirs(w: int, h: int) -> np.ndarray:
    """[h, w, 3] unit direction through each texel's centre."""
    theta = (np.arange(h) + 0.5) / h * np.pi
    phi = (np.arange(w) + 0.5) / w * 2 * np.pi
    t, p = np.meshgrid(theta, phi, indexing="ij")
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1)


def sun_dir(theta_deg: float = 40.0, phi_deg: float = 30.0) -> np.ndarray:
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])


def sun_and_sky(path: Path, w: int = 512, h: int = 256, sun_radiance: float = 2e4, sun_radius_deg: float = 1.0,
                sky: float = 0.6) -> Path:
    """A sky gradient (bluish, brighter at the zenith) and a sun disc of radius sun_radius_deg at theta 40, phi 30
    degrees: the lookdev HDRI whose sun a BSDF-sampled path almost never finds."""
    d = texel_dirs(w, h)
    grad = np.clip(d[..., 2], 0, 1) * sky + 0.05
    img = grad[..., None] * np.array([0.5, 0.7, 1.0])
    img[(d @ sun_dir()) > np.cos(np.radians(sun_radius_deg))] = sun_radiance
    return write_map(path, img)
