"""Figures: image montages with captions (the paper's montage figures), written as PNG with matplotlib (Agg)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["bar_chart", "discretisation", "montage", "pose_caption", "tsne_by_range"]


def pyplot():
    """matplotlib.pyplot on the Agg backend (files only, no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, path: str | Path, dpi: int, tight: bool = True) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if tight:
        fig.tight_layout()
    fig.savefig(path, dpi=dpi, bbox_inches="tight", pad_inches=0.08)  # nothing cut off, captions included
    pyplot().close(fig)
    return path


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
    outlines: np.ndarray | None = None,
    crop: int | None = None,
) -> Path:
    """Save a grid of grayscale images (N, H, W) with one caption under each to ``path`` (PNG).

    ``outlines`` (N, H, W) bool draws each mask's outline in green over its image; ``crop`` shows only the
    ``2 crop + 1`` pixels around the image's bright pixels (small targets), the same window for both."""
    plt = pyplot()

    images = np.asarray(images)
    if images.ndim != 3 or len(images) == 0:
        raise ValueError(f"montage needs images (N, H, W) with N >= 1, got shape {images.shape}")
    if len(captions) != len(images):
        raise ValueError(f"montage needs one caption per image: {len(captions)} captions for {len(images)} images")
    if outlines is not None and np.shape(outlines) != images.shape:
        raise ValueError(f"montage outlines must match the images' shape {images.shape}, got {np.shape(outlines)}")
    cols = max(1, min(cols, len(images)))
    rows = -(-len(images) // cols)
    lines = max(len(c.splitlines()) for c in captions)
    below = 0.12 * lines + 0.08  # inches of caption under each tile
    fig, axes = plt.subplots(
        rows,
        cols,
        figsize=(cols * tile_inches, rows * (tile_inches + below) + (0.4 if title else 0)),
        squeeze=False,
        facecolor="white",
        gridspec_kw={"hspace": below / tile_inches + 0.05, "wspace": 0.05},
    )
    for ax in axes.ravel():
        ax.axis("off")
    for i, (ax, img, cap) in enumerate(zip(axes.ravel(), images, captions, strict=False)):
        ax.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="nearest")
        if outlines is not None and outlines[i].any():
            ax.contour(outlines[i].astype(float), levels=[0.5], colors="lime", linewidths=0.7)
        if crop is not None:
            bright = np.argwhere(img > 8)
            cv, cu = bright.mean(axis=0) if len(bright) else (img.shape[0] / 2, img.shape[1] / 2)
            ax.set_xlim(cu - crop, cu + crop)
            ax.set_ylim(cv + crop, cv - crop)
        ax.text(0.5, -0.03, cap, transform=ax.transAxes, ha="center", va="top", fontsize=6.5, family="monospace")
    if title:
        fig.suptitle(title, fontsize=10)
    return save(fig, path, dpi=110, tight=False)  # the grid's spacing leaves room for the captions


def tsne_by_range(
    features: np.ndarray, ranges: np.ndarray, path: str | Path, *, seed: int = 0, title: str = ""
) -> Path:
    """The paper's t-SNE figure: 2-D embedding (scikit-learn TSNE) of penultimate features, coloured by range."""
    plt = pyplot()
    from sklearn.manifold import TSNE

    features = np.asarray(features, dtype=np.float64)
    if len(features) < 5:
        raise ValueError(f"t-SNE needs at least 5 points, got {len(features)}")
    perplexity = float(min(30.0, (len(features) - 1) / 3))
    xy = TSNE(2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(features)
    fig, ax = plt.subplots(figsize=(5, 4.2))
    for r in np.unique(np.round(ranges, 2)):
        sel = np.round(ranges, 2) == r
        ax.scatter(xy[sel, 0], xy[sel, 1], s=6, label=f"{r:g} m")
    ax.legend(title="range", fontsize=8)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title or "t-SNE of the penultimate layer", fontsize=9)
    return save(fig, path, dpi=120)


def bar_chart(
    values: dict[str, dict[str, float]], path: str | Path, *, ylabel: str = "accuracy", title: str = ""
) -> Path:
    """Grouped bars: ``values[group][series]`` (e.g. accuracy per dataset per network), as the paper's figure."""
    plt = pyplot()

    groups = list(values)
    series = sorted({s for g in values.values() for s in g})
    width = 0.8 / max(len(series), 1)
    fig, ax = plt.subplots(figsize=(1.1 * len(groups) + 2, 3.6))
    for k, s in enumerate(series):
        ax.bar(
            np.arange(len(groups)) + (k - (len(series) - 1) / 2) * width,
            [values[g].get(s, np.nan) for g in groups],
            width,
            label=s,
        )
    ax.set_xticks(np.arange(len(groups)), groups, rotation=20, fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_ylim(0, 1.0)
    ax.legend(fontsize=7, ncol=min(len(series), 5))
    if title:
        ax.set_title(title, fontsize=9)
    return save(fig, path, dpi=120)


def discretisation(
    path: str | Path, *, locations: int = 10242, labels: int = 162, spheres: int = 2, per_sphere: int = 10
):
    """The paper's two discretisation figures side by side: ``spheres`` concentric spheres with ``per_sphere``
    Thomson camera locations each (every location looks at the target at the centre), and ``locations`` camera
    locations on the unit sphere coloured by the nearest of ``labels`` label locations (black)."""
    plt = pyplot()
    from jaxpose.pose.sphere import sphere_points

    fig = plt.figure(figsize=(10, 4.8))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    pts = sphere_points(per_sphere)
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 40), np.linspace(0, np.pi, 20))
    for k in range(1, spheres + 1):
        ax.plot_wireframe(k * np.cos(u) * np.sin(v), k * np.sin(u) * np.sin(v), k * np.cos(v), lw=0.2, color="0.7")
        ax.scatter(*(k * pts).T, s=18, color=f"C{k - 1}", depthshade=False, label=f"sphere {k}: {per_sphere} cameras")
        for p in k * pts:
            ax.plot(*np.stack([p, 0.82 * p]).T, color=f"C{k - 1}", lw=1.2)  # the camera's boresight, at the centre
    ax.scatter([0], [0], [0], s=40, marker="*", color="k", label="target")
    ax.set_title(f"{spheres} spheres, {per_sphere} camera locations each", fontsize=9)
    ax.legend(fontsize=7, loc="lower left")
    ax.set_box_aspect((1, 1, 1))
    ax.set_axis_off()

    ax = fig.add_subplot(1, 2, 2, projection="3d")
    cams, labs = sphere_points(locations), sphere_points(labels)
    nearest = np.argmax(cams @ labs.T, axis=1)
    colours = plt.get_cmap("hsv")(np.random.default_rng(0).permutation(labels) / labels)
    front = cams @ np.array([1.0, 1.0, 1.0]) > 0  # the visible hemisphere, so colours do not show through
    ax.scatter(*cams[front].T, s=2, c=colours[nearest[front]], depthshade=False)
    lf = labs @ np.array([1.0, 1.0, 1.0]) > 0
    ax.scatter(*labs[lf].T * 1.01, s=16, color="k", depthshade=False)
    ax.view_init(elev=35.26, azim=45)  # looking along (1, 1, 1)
    ax.set_title(f"{locations} camera locations coloured by their nearest of {labels} labels (black)", fontsize=9)
    ax.set_box_aspect((1, 1, 1))
    ax.set_axis_off()
    return save(fig, path, dpi=120)
