"""Sensor effects on rendered images: zero-mean white Gaussian noise of a given variance, deterministic per image.

The paper's noisy sets (gaussian-1/5/10) add noise of variance 0.01, 0.05 and 0.1 to intensities in [0, 1] and
clip; scikit-image's ``util.random_noise(mode="gaussian")`` does exactly that. Each image draws from its own
generator seeded by ``(seed, index)``, so an image's noise does not depend on which batch or process made it.
Off-centre targets are a pose matter (``t = [0.2, 0, 3]``), not a pixel shift: see ``jaxpose.datasets``.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["PAPER_VARIANCES", "gaussian_noise", "image_batch", "image_rng"]

#: Noise variances of gaussian-1, gaussian-5 and gaussian-10.
PAPER_VARIANCES = {"gaussian-1": 0.01, "gaussian-5": 0.05, "gaussian-10": 0.1}


def image_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of image ``index`` under ``seed`` (independent streams, stable across batchings)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


def image_batch(images, indices=None) -> tuple[np.ndarray, np.ndarray]:
    """``images`` checked to be uint8 (N, H, W), and their ids within their dataset (N,) (default ``0..N-1``): what
    every per-image effect is seeded by."""
    images = np.asarray(images)
    if images.dtype != np.uint8 or images.ndim != 3:
        raise ValueError(f"images must be uint8 (N, H, W), got {images.dtype} {images.shape}")
    indices = np.arange(len(images)) if indices is None else np.asarray(indices)
    if indices.shape != (len(images),):
        raise ValueError(f"indices must have shape ({len(images)},), got {indices.shape}")
    return images, indices


def gaussian_noise(
    images: np.ndarray, variance: float, *, seed: int = 0, indices: np.ndarray | None = None
) -> np.ndarray:
    """Add zero-mean Gaussian noise of ``variance`` (intensity in [0, 1]) to uint8 images (N, H, W) and clip.

    ``indices`` (N,) are the images' ids within their dataset (default ``0..N-1``); returns uint8 (N, H, W).
    """
    from skimage.util import random_noise

    if not (isinstance(variance, int | float) and math.isfinite(variance) and variance >= 0):
        raise ValueError(f"noise variance must be a finite number >= 0, got {variance!r}")
    images, indices = image_batch(images, indices)
    out = np.empty_like(images)
    for k, (img, idx) in enumerate(zip(images, indices, strict=True)):
        noisy = random_noise(img.astype(np.float64) / 255.0, mode="gaussian", var=variance, rng=image_rng(seed, idx))
        out[k] = np.rint(noisy * 255.0).astype(np.uint8)
    return out
