"""Figures: image montages with captions (the paper's montage figures), written as PNG with matplotlib (Agg)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["montage", "pose_caption"]


def pose_caption(q: np.ndarray, t: np.ndarray, label: int | None = None) -> str:
    """Short caption: the quaternion (w, x, y, z), the range, and a label when given."""
    q = np.asarray(q, dtype=float)
    text = f"q=({q[0]:+.2f},{q[1]:+.2f},{q[2]:+.2f},{q[3]:+.2f})\nr={float(np.linalg.norm(t)):.1f} m"
    return text if label is None else f"{text}  label {label}"


def montage(
    images: np.ndarray,
    captions: Sequence[str],
    path: str | Path,
    *,
    cols: int = 6,
    title: str | None = None,
    tile_inches: float = 1.9,
) -> Path:
    """Save a grid of grayscale images (N, H, W) with one caption under each to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    images = np.asarray(images)
    if images.ndim != 3 or len(images) == 0:
        raise ValueError(f"montage needs images (N, H, W) with N >= 1, got shape {images.shape}")
    if len(captions) != len(images):
        raise ValueError(f"montage needs one caption per image: {len(captions)} captions for {len(images)} images")
    cols = max(1, min(cols, len(images)))
    rows = -(-len(images) // cols)
    fig, axes = plt.subplots(
        rows, cols, figsize=(cols * tile_inches, rows * (tile_inches + 0.45)), squeeze=False, facecolor="white"
    )
    for ax in axes.ravel():
        ax.axis("off")
    for ax, img, cap in zip(axes.ravel(), images, captions, strict=False):
        ax.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="nearest")
        ax.set_title(cap, fontsize=6.5, y=-0.22, family="monospace")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
