"""The one image writer (hairlook.images.io.write_image, an OpenImageIO ImageBuf) and its users: PNG previews,
float EXRs and the denoise step's rewrite of a multi-format EXR, checked by reading the files back."""

from __future__ import annotations

import numpy as np
import OpenImageIO as oiio
import pytest

from hairlook.images.io import write_exr, write_image, write_png


def _read(path, fmt: str = "float") -> tuple[oiio.ImageSpec, np.ndarray]:
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    spec = oiio.ImageSpec(inp.spec())
    px = inp.read_image(0, 0, 0, spec.nchannels, fmt)
    inp.close()
    return spec, np.asarray(px).reshape(spec.height, spec.width, spec.nchannels)


def _formats(spec: oiio.ImageSpec) -> dict[str, str]:
    fmts = list(spec.channelformats) or [spec.format] * spec.nchannels
    return {n: str(f) for n, f in zip(spec.channelnames, fmts, strict=True)}


def _attrs(spec: oiio.ImageSpec) -> dict:
    return {a.name: a.value for a in spec.extra_attribs}


def test_png_round_trip(tmp_path):
    img = np.random.default_rng(1).integers(0, 256, (7, 11, 3), dtype=np.uint8)
    write_png(tmp_path / "a.png", img)
    spec, px = _read(tmp_path / "a.png", "uint8")
    assert (spec.width, spec.height, spec.nchannels, str(spec.format)) == (11, 7, 3, "uint8")
    np.testing.assert_array_equal(px, img)


def test_float_exr_round_trip(tmp_path):
    px = np.random.default_rng(2).normal(size=(5, 6, 4)).astype(np.float32)
    write_exr(tmp_path / "a.exr", px, ["R", "G", "B", "Z"])
    spec, back = _read(tmp_path / "a.exr")
    assert _formats(spec) == dict.fromkeys(("R", "G", "B", "Z"), "float")
    names = list(spec.channelnames)
    np.testing.assert_array_equal(back[..., [names.index(c) for c in "RGBZ"]], px)


def test_per_channel_formats_and_attributes(tmp_path):
    """Half beauty, float depth and ids, header attributes: all as the spec says, read back from the file."""
    names = ("R", "G", "B", "A", "Z", "hair.primitive_id")
    spec = oiio.ImageSpec(9, 4, len(names), oiio.FLOAT)
    spec.channelnames = names
    spec.channelformats = tuple(oiio.TypeDesc(f) for f in [oiio.HALF] * 4 + [oiio.FLOAT] * 2)
    spec.alpha_channel, spec.z_channel = 3, 4
    spec.attribute("hairlook:note", "kept")
    spec.attribute("hairlook:spp", 7)
    px = np.random.default_rng(3).random((4, 9, len(names))).astype(np.float32)
    px[..., 5] = np.arange(36).reshape(4, 9) + 2**22          # an id a half could not hold
    write_image(tmp_path / "m.exr", px, spec)
    got, back = _read(tmp_path / "m.exr")
    assert _formats(got) == {"R": "half", "G": "half", "B": "half", "A": "half", "Z": "float",
                             "hair.primitive_id": "float"}
    assert got.alpha_channel == list(got.channelnames).index("A")
    assert got.z_channel == list(got.channelnames).index("Z")
    a = _attrs(got)
    assert a["hairlook:note"] == "kept" and a["hairlook:spp"] == 7
    order = [list(got.channelnames).index(n) for n in names]
    np.testing.assert_array_equal(back[..., order[5]], px[..., 5])
    np.testing.assert_array_equal(back[..., order[4]], px[..., 4])
    np.testing.assert_array_equal(back[..., order[0]], px[..., 0].astype(np.float16).astype(np.float32))


def test_write_error_names_the_path(tmp_path):
    bad = tmp_path / "no_such_dir" / "x.png"
    with pytest.raises(OSError) as ei:
        write_png(bad, np.zeros((2, 2, 3), np.uint8))
    assert str(bad) in str(ei.value) and "cannot write" in str(ei.value)


def test_denoise_rewrite_keeps_channel_formats_and_attributes(tmp_path):
    pytest.importorskip("pyoidn")
    from hairlook.images.denoise import DENOISED_CHANNELS, denoise_exr, read_denoised

    names = ("R", "G", "B", "A", "albedo.R", "albedo.G", "albedo.B", "N.X", "N.Y", "N.Z", "Z", "hair.primitive_id")
    fmts = [oiio.HALF] * 10 + [oiio.FLOAT] * 2
    spec = oiio.ImageSpec(24, 16, len(names), oiio.FLOAT)
    spec.channelnames = names
    spec.channelformats = tuple(oiio.TypeDesc(f) for f in fmts)
    spec.alpha_channel, spec.z_channel = 3, 10
    spec.attribute("hairlook:note", "kept")
    rng = np.random.default_rng(4)
    px = rng.random((16, 24, len(names))).astype(np.float32)
    px[..., 11] = rng.integers(0, 2**22, (16, 24))
    exr = tmp_path / "render.exr"
    write_image(exr, px, spec)
    before, before_px = _read(exr)
    denoise_exr(exr)
    after, after_px = _read(exr)
    want = _formats(before) | dict.fromkeys(DENOISED_CHANNELS, "half")
    assert _formats(after) == want
    a = _attrs(after)
    assert a["hairlook:note"] == "kept" and "guides=albedo,N" in a["hairlook:denoise"]
    assert a["hairlook:timings_ms:denoise"] > 0
    bn, an = list(before.channelnames), list(after.channelnames)
    for n in names:   # every existing channel keeps its values exactly
        np.testing.assert_array_equal(after_px[..., an.index(n)], before_px[..., bn.index(n)], err_msg=n)
    assert read_denoised(exr).shape == (16, 24, 3)
    assert not list(tmp_path.glob("*.tmp.exr"))
    denoise_exr(exr)   # a second run replaces the denoised channels, it does not add more
    again, _ = _read(exr)
    assert _formats(again) == want
