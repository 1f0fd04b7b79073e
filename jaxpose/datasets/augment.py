"""Boresight-roll augmentation: more training images of exactly known pose, made from the images themselves.

Rolling a pinhole camera about its optical axis by an angle ``phi`` moves no point of the scene: every
camera-frame point turns by ``R_z(phi)``, so the target's pose becomes ``q' = q_z(phi) q``, ``t' = R_z(phi) t``
and every pixel turns about the principal point, by ``phi`` when the pixels are square (in general by
``F R_z(phi) F^-1`` with ``F = diag(fx, fy)``). The rolled image is therefore the image the camera would have
taken, not an approximation of it, wherever the target stays inside the frame; the sun stays where it is
because it is fixed to the body (the renderer's default lighting frame). A set lit from the camera frame is
refused: there the roll would turn the sun too, which the set's lighting cannot describe. This is the exact
counterpart of the paper's horizontal flip, which keeps the label of an image that shows another attitude (a
mirrored Tango).

Two things are not exact, and :func:`roll_augment` says so in the manifest: pixels that the roll brings in from
outside the frame are black (right for the black sky, wrong where the target left the frame), and the bilinear
resampling blurs by under a pixel. Sensor noise is resampled with the image, so add noise after rolling
(:func:`jaxpose.render.sensor.gaussian_noise`) rather than rolling a noisy set.

Labels are assigned again at every level of the source by Algorithm 1 (:func:`posegrid.assign_labels`): a roll
moves an attitude across label boundaries, and the range (the range label) stays.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from jaxpose._files import sha256_file
from jaxpose.datasets import store

__all__ = ["roll_augment", "roll_images", "roll_poses", "roll_angles"]


def roll_poses(q: np.ndarray, t: np.ndarray, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses (q (N, 4) w-first, t (N, 3)) seen by the camera rolled by ``phi`` (N,) radians about its +z axis."""
    import jax

    from jaxpose.pose import so3

    q, t, phi = np.asarray(q, np.float64), np.asarray(t, np.float64), np.asarray(phi, np.float64)
    with jax.enable_x64(True):
        roll = so3.from_axis_angle(np.broadcast_to([0.0, 0.0, 1.0], t.shape), phi)
        q_new = np.asarray(so3.canonicalize(so3.multiply(roll, q)))
        t_new = np.asarray(so3.rotate(roll, t))
    return q_new, t_new


def pixel_map(phi: float, fx: float, fy: float) -> np.ndarray:
    """The 2 x 2 map of pixel offsets from the principal point, (du, dv) -> (du', dv'), of a roll by ``phi``."""
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, -s * fx / fy], [s * fy / fx, c]])


def roll_images(images: np.ndarray, phi: np.ndarray, camera) -> np.ndarray:
    """``images`` (N, H, W) uint8 as the camera rolled by ``phi`` (N,) radians would see them (bilinear;
    black where the roll brings in pixels from outside the frame)."""
    images = np.asarray(images)
    n, h, w = images.shape
    if (h, w) != (camera.height, camera.width):
        raise ValueError(f"images are {w} x {h} pixels, the camera's {camera.width} x {camera.height}")
    v, u = np.mgrid[0:h, 0:w]
    d_out = np.stack([u.ravel() - camera.cx, v.ravel() - camera.cy])  # (2, H*W) offsets of the output pixels
    out = np.empty_like(images)
    for k in range(n):
        # each output pixel takes the value of the input pixel that the roll moved onto it
        src = np.linalg.inv(pixel_map(float(phi[k]), camera.fx, camera.fy)) @ d_out
        x, y = src[0] + camera.cx, src[1] + camera.cy
        x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
        fx_, fy_ = x - x0, y - y0
        img = images[k].astype(np.float32)
        acc = np.zeros(h * w, np.float32)
        for dx, dy, weight in ((0, 0, (1 - fx_) * (1 - fy_)), (1, 0, fx_ * (1 - fy_)), (0, 1, (1 - fx_) * fy_)):
            acc += _gather(img, x0 + dx, y0 + dy) * weight
        acc += _gather(img, x0 + 1, y0 + 1) * (fx_ * fy_)
        out[k] = np.clip(np.rint(acc), 0, 255).astype(np.uint8).reshape(h, w)
    return out


def _gather(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``img[y, x]`` where inside the image, 0 (the black sky) outside."""
    h, w = img.shape
    inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    vals = np.zeros(x.shape, np.float32)
    vals[inside] = img[y[inside], x[inside]]
    return vals


def roll_angles(count: int, copies: int, seed: int) -> np.ndarray:
    """(count, copies) roll angles in radians: copy ``k`` of image ``i`` at ``2 pi (k + 1 + u_i) / (copies + 1)``
    with ``u_i`` uniform in [-1/2, 1/2): the copies and the original spread evenly around the boresight."""
    u = np.random.default_rng(np.random.SeedSequence([int(seed), 7011])).uniform(-0.5, 0.5, size=(count, 1))
    return 2 * np.pi * (np.arange(1, copies + 1)[None, :] + u) / (copies + 1)


def roll_augment(
    source: str | Path,
    out: str | Path,
    *,
    copies: int = 6,
    first: int | None = None,
    seed: int = 0,
    shard_size: int = 1000,
    progress: bool = True,
) -> Path:
    """A dataset of ``copies`` rolled copies of each of ``source``'s first ``first`` training images (all of them
    by default), every copy in the train split, labelled at the source's levels. Resumable like any dataset
    folder. Only the train split is rolled: a rolled val or test image would leak its pose into training."""
    import jax

    from jaxpose.pose.posegrid import PoseGrid, assign_labels

    src = store.Dataset(source).check()
    if not (isinstance(copies, int) and not isinstance(copies, bool) and copies >= 1):
        raise ValueError(f"copies must be a whole number >= 1, got {copies!r}")
    ids = src.split_ids("train")
    if first is not None:
        if not (isinstance(first, int) and 1 <= first <= len(ids)):
            raise ValueError(f"first must lie in 1..{len(ids)} ({src.path}'s training images), got {first!r}")
        ids = ids[:first]
    if not len(ids):
        raise ValueError(f"{src.path} has no training images to roll")
    params = src.manifest["params"]
    camera = src.camera()  # a rendered set's or an imported SPEED set's intrinsics
    if isinstance(params.get("lighting"), dict) and params["lighting"].get("frame", "body") != "body":
        raise ValueError(
            f"{src.path} is lit from the {params['lighting']['frame']!r} frame: a roll would turn its sun as well, "
            "so a rolled image is not one of its lighting; render the rolled poses instead"
        )
    if float(params.get("recipe_fields", {}).get("noise_variance", 0.0)) > 0:
        raise ValueError(f"{src.path} has sensor noise: roll the clean set, then add the noise")
    phi = roll_angles(len(ids), copies, seed)  # (n, copies)
    which = np.repeat(ids, copies)  # source id of each new image, copies of one image together
    phi = phi.ravel()
    q, t = roll_poses(src.poses["q"][which], src.poses["t"][which], phi)
    levels = src.manifest["levels"]
    with jax.enable_x64(True):
        labels = {
            lv: np.asarray(assign_labels(q, np.linalg.norm(t, axis=1), PoseGrid.preset(lv)), np.int32) for lv in levels
        }
    table = store.pose_table(q, t, np.full(len(q), "train"), labels)
    out_params = {
        **params,
        "recipe": "roll-augment",
        "roll": {
            "source_manifest_sha256": sha256_file(src.path / "manifest.json"),  # names every shard's checksum
            "source_recipe": params.get("recipe"),
            "copies": copies,
            "first": None if first is None else int(first),
            "seed": int(seed),
            "not_exact": "black where the roll brings in pixels from outside the frame; bilinear resampling",
        },
    }

    def render(new_ids: np.ndarray) -> np.ndarray:
        originals = src.images(which[new_ids])
        return roll_images(originals, phi[new_ids], camera)

    return store.write(
        out,
        out_params,
        table,
        tuple(src.image_shape),
        render,
        shard_size=shard_size,
        levels=levels,
        software=src.manifest.get("software"),
        progress=progress,
    )
