"""The denoiser against its input: what OIDN cannot filter at a frame's border or in tiny frames is padded."""

from __future__ import annotations

import numpy as np
import pytest

from hairlook.images.denoise import denoise_arrays

SHAPES = [(1, 1), (2, 64), (64, 2), (3, 200), (17, 5), (64, 64), (256, 256)]


@pytest.mark.parametrize("shape", SHAPES, ids=[f"{h}x{w}" for h, w in SHAPES])
def test_constant_frames_come_back_constant(shape):
    c = np.full((*shape, 3), 0.5, np.float32)
    out = denoise_arrays(c)
    assert out.shape == c.shape
    assert np.abs(out - 0.5).max() < 5e-3, (out.min(), out.max())
    albedo, normal = np.full_like(c, 0.8), np.broadcast_to(np.float32([0, 0, 1]), c.shape).copy()
    out = denoise_arrays(c, albedo, normal)
    assert np.abs(out - 0.5).max() < 5e-3, (out.min(), out.max())


@pytest.mark.parametrize("shape", [(8, 8), (96, 40)])
def test_noise_is_removed_and_the_mean_kept(shape):
    rng = np.random.default_rng(7)
    truth = np.full((*shape, 3), 0.3, np.float32)
    noisy = (truth + rng.normal(0.0, 0.05, truth.shape)).astype(np.float32)
    out = denoise_arrays(noisy)
    assert abs(float(out.mean()) - float(noisy.mean())) < 0.01 * float(noisy.mean())
    assert float(np.abs(out - truth).mean()) < 0.5 * float(np.abs(noisy - truth).mean())
