"""Image helpers (OpenImageIO): the one EXR reader (read_exr), EXR beauty -> sRGB PNG preview, and the one image
writer (write_image)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def read_exr(path: str | Path):
    """(the image's ``oiio.ImageSpec``, a copy that outlives the file; float32[H,W,C] of every channel of its
    first subimage). OSError naming the file when it cannot be opened or read."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise OSError(f"{path}: cannot open image: {oiio.geterror()}")
    try:
        spec = inp.spec()
        pixels = inp.read_image(0, 0, 0, spec.nchannels, "float")
        if pixels is None:
            raise OSError(f"{path}: cannot read image: {inp.geterror()}")
        spec = oiio.ImageSpec(spec)
    finally:
        inp.close()
    return spec, np.asarray(pixels, np.float32).reshape(spec.height, spec.width, spec.nchannels)


def read_exr_header(path: str | Path):
    """The image's ``oiio.ImageSpec`` (size, channels, attributes), read without its pixels; OSError naming the
    file when it is not an image OpenImageIO reads as OpenEXR."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise OSError(f"{path}: cannot open image: {oiio.geterror()}")
    try:
        if inp.format_name() != "openexr":
            raise OSError(f"{path}: a {inp.format_name()} image, not OpenEXR")
        return oiio.ImageSpec(inp.spec())
    finally:
        inp.close()


def read_beauty(exr_path: str | Path) -> np.ndarray:
    """float32[H,W,3] beauty (channels R, G, B; the first three channels if those are not named so)."""
    spec, pixels = read_exr(exr_path)
    names = list(spec.channelnames)
    if all(c in names for c in ("R", "G", "B")):
        idx = [names.index(c) for c in ("R", "G", "B")]
    else:
        idx = [min(i, spec.nchannels - 1) for i in range(3)]
    return pixels[..., idx]


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(np.nan_to_num(x, nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def tonemap_preview(rgb: np.ndarray, exposure: float = 0.0) -> np.ndarray:
    """uint8[H,W,3]: exposure (stops), sRGB transfer, clamp."""
    v = linear_to_srgb(rgb.astype(np.float32) * np.float32(2.0 ** exposure))
    return np.round(v * 255.0).astype(np.uint8)


def write_image(path: str | Path, pixels: np.ndarray, spec) -> None:
    """Write pixels [H,W,C] through an OpenImageIO ImageBuf of ``spec`` (an ``oiio.ImageSpec``: size, channel
    names, per-channel formats and header attributes all come from it; the file type from the extension).
    Raises OSError naming the path and OpenImageIO's message."""
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(spec)
    if not buf.set_pixels(oiio.ROI(), np.ascontiguousarray(pixels)):
        raise OSError(f"{path}: cannot set pixels: {buf.geterror() or oiio.geterror()}")
    if not buf.write(str(path)):
        raise OSError(f"{path}: cannot write: {buf.geterror() or oiio.geterror()}")


def write_png(path: str | Path, img8: np.ndarray) -> None:
    """Write uint8[H,W,C] as PNG."""
    import OpenImageIO as oiio

    h, w, c = img8.shape
    write_image(path, img8, oiio.ImageSpec(w, h, c, "uint8"))


def write_exr(path: str | Path, pixels: np.ndarray, channel_names: list[str] | None = None) -> None:
    """Write float32[H,W,C] as EXR (used by tests and tools)."""
    import OpenImageIO as oiio

    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, "float")
    if channel_names:
        spec.channelnames = tuple(channel_names)
    write_image(path, np.asarray(pixels, np.float32), spec)


def exr_to_png(exr_path: str | Path, png_path: str | Path, exposure: float = 0.0) -> Path:
    """Write an 8-bit sRGB PNG preview of the EXR beauty."""
    write_png(png_path, tonemap_preview(read_beauty(exr_path), exposure))
    return Path(png_path)
