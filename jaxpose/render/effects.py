"""A camera's effects on an image, as pure JAX functions that jit and vmap: blur (Gaussian, defocus, motion),
exposure and gamma, shot and read noise, bloom, random erasing, and the 8-bit readout; JPEG (Pillow, numpy) last.

Every function takes one grayscale image ``(H, W)`` of intensities in 0..1 (float) and returns one; batch with
``jax.vmap``. Random effects take a ``jax.random`` key. Kernel sizes are static (``radius``, in pixels), the
effects' strengths are arguments, so one compiled program serves every strength.

:class:`SensorStack` chains them with each strength drawn per image from a range, reproducibly: image ``i`` of a
set draws from ``fold_in(key(seed), i)``, so its effects do not depend on the batch or the process that made it.
:data:`PRESETS` names stacks: ``none``; ``mild`` (the mild camera of the domain-shift measurements: blur 0.8 px,
gamma 0.8, noise 0.02, JPEG 75); ``strong`` (a wide randomisation of the kind the SPEC2021 winners trained with).
"""

from __future__ import annotations

import dataclasses
import io
import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "PRESETS",
    "SensorStack",
    "bloom",
    "defocus_blur",
    "exposure_gamma",
    "gaussian_blur",
    "jpeg",
    "motion_blur",
    "quantise",
    "random_erase",
    "sensor_noise",
]


def _pad(image, radius: int):
    """``image`` padded by ``radius`` pixels, mirrored about the edge pixels' outer border (scipy's ``reflect``)."""
    return jnp.pad(image, radius, mode="symmetric")


def _conv(image, kernel):
    """``image`` (H, W) correlated with ``kernel`` (2r+1, 2r+1), the border mirrored: the same size out."""
    r = kernel.shape[0] // 2
    padded = _pad(image, r)[None, None]
    out = jax.lax.conv_general_dilated(padded, kernel[None, None].astype(padded.dtype), (1, 1), "VALID")
    return out[0, 0]


def gaussian_blur(image, sigma, radius: int = 6):
    """A Gaussian of standard deviation ``sigma`` px (0: the image as it is), truncated at ``radius`` px, separable;
    the border mirrored as scipy's ``gaussian_filter(mode="reflect")`` has it."""
    x = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
    s = jnp.maximum(jnp.asarray(sigma, jnp.float32), 1e-6)
    w = jnp.exp(-0.5 * (x / s) ** 2)
    w = jnp.where(sigma > 0, w / jnp.sum(w), (x == 0).astype(jnp.float32))
    padded = _pad(jnp.asarray(image, jnp.float32), radius)[None, None]
    rows = jax.lax.conv_general_dilated(padded, w[None, None, :, None], (1, 1), "VALID")
    return jax.lax.conv_general_dilated(rows, w[None, None, None, :], (1, 1), "VALID")[0, 0]


def defocus_blur(image, blur_radius, radius: int = 6):
    """A defocused lens: the mean over a disk of ``blur_radius`` px (anti-aliased at its rim; 0: unchanged)."""
    v, u = jnp.mgrid[-radius : radius + 1, -radius : radius + 1]
    d = jnp.hypot(u, v).astype(jnp.float32)
    k = jnp.clip(jnp.asarray(blur_radius, jnp.float32) + 0.5 - d, 0.0, 1.0)
    k = jnp.where(blur_radius > 0, k / jnp.sum(k), (d == 0).astype(jnp.float32))
    return _conv(jnp.asarray(image, jnp.float32), k)


def motion_blur(image, length, angle, radius: int = 6):
    """Motion during the exposure: the mean along a segment of ``length`` px centred on each pixel, at ``angle``
    (radians from the u axis towards v); sampled 4 times per pixel of length (0: unchanged)."""
    v, u = jnp.mgrid[-radius : radius + 1, -radius : radius + 1]
    n = 8 * radius + 1
    s = jnp.linspace(-0.5, 0.5, n) * jnp.asarray(length, jnp.float32)
    pu, pv = s * jnp.cos(angle), s * jnp.sin(angle)
    # each sample spread bilinearly over the four pixels around it
    wu = jnp.clip(1.0 - jnp.abs(u[None] - pu[:, None, None]), 0.0, 1.0)
    wv = jnp.clip(1.0 - jnp.abs(v[None] - pv[:, None, None]), 0.0, 1.0)
    k = jnp.sum(wu * wv, axis=0)
    k = jnp.where(length > 0, k / jnp.sum(k), ((u == 0) & (v == 0)).astype(jnp.float32))
    return _conv(jnp.asarray(image, jnp.float32), k)


def exposure_gamma(image, exposure=1.0, gamma=1.0):
    """``clip(exposure x image, 0, 1) ** gamma``: a longer or shorter exposure, then the response curve."""
    return jnp.clip(jnp.asarray(image, jnp.float32) * exposure, 0.0, 1.0) ** gamma


def sensor_noise(image, key, full_well=1000.0, read_sigma=0.01):
    """Shot noise (a signal of ``full_well`` electrons at intensity 1: variance ``image / full_well``, Gaussian
    approximation) and read noise of ``read_sigma`` (intensity units), clipped to 0..1."""
    k1, k2 = jax.random.split(key)
    x = jnp.asarray(image, jnp.float32)
    shot = jnp.sqrt(jnp.maximum(x, 0.0) / full_well) * jax.random.normal(k1, x.shape)
    return jnp.clip(x + shot + read_sigma * jax.random.normal(k2, x.shape), 0.0, 1.0)


def bloom(image, threshold=0.9, strength=0.0, sigma=3.0, radius: int = 12):
    """Light spilling from near-saturated pixels: ``strength`` times the Gaussian of ``sigma`` px of what lies above
    ``threshold``, added and clipped (strength 0: unchanged)."""
    x = jnp.asarray(image, jnp.float32)
    return jnp.clip(x + strength * gaussian_blur(jnp.maximum(x - threshold, 0.0), sigma, radius), 0.0, 1.0)


def random_erase(image, key, probability=0.0, max_share=0.1):
    """With ``probability``, a rectangle of up to ``max_share`` of the image (each side drawn) set to one random
    level: an occluder, a dead region, a reflection."""
    h, w = jnp.shape(image)
    k = jax.random.split(key, 6)
    side = jnp.sqrt(max_share)
    eh = jnp.floor(jax.random.uniform(k[0], (), minval=0.2, maxval=1.0) * side * h)
    ew = jnp.floor(jax.random.uniform(k[1], (), minval=0.2, maxval=1.0) * side * w)
    r0 = jax.random.uniform(k[2], ()) * (h - eh)
    c0 = jax.random.uniform(k[3], ()) * (w - ew)
    vv, uu = jnp.mgrid[0:h, 0:w]
    inside = (vv >= r0) & (vv < r0 + eh) & (uu >= c0) & (uu < c0 + ew)
    on = jax.random.uniform(k[4], ()) < probability
    return jnp.where(inside & on, jax.random.uniform(k[5], ()), jnp.asarray(image, jnp.float32))


def quantise(image):
    """The 8-bit readout: intensities 0..1 to uint8 (rounded, clipped)."""
    return jnp.clip(jnp.round(jnp.asarray(image) * 255.0), 0, 255).astype(jnp.uint8)


def jpeg(images: np.ndarray, quality) -> np.ndarray:
    """uint8 images (N, H, W) through Pillow's JPEG at ``quality`` (one per image, or one for all): numpy, not
    traced (no JAX codec)."""
    from PIL import Image

    images = np.asarray(images)
    if images.dtype != np.uint8 or images.ndim != 3:
        raise ValueError(f"jpeg needs uint8 images (N, H, W), got {images.dtype} {images.shape}")
    qualities = np.broadcast_to(np.asarray(quality), (len(images),))
    out = np.empty_like(images)
    for i, (image, q) in enumerate(zip(images, qualities, strict=True)):
        if not (1 <= int(q) <= 95):
            raise ValueError(f"JPEG quality must be 1..95, got {q!r}")
        buf = io.BytesIO()
        Image.fromarray(image).save(buf, format="JPEG", quality=int(q))
        out[i] = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("L"))
    return out


def _span(name: str, value) -> tuple[float, float]:
    lo, hi = (value, value) if isinstance(value, int | float) else tuple(value)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise ValueError(f"SensorStack.{name} must be a number or a (low, high) range, got {value!r}")
    return float(lo), float(hi)


@dataclasses.dataclass(frozen=True)
class SensorStack:
    """A chain of camera effects, each strength a number or a ``(low, high)`` range drawn uniformly per image.

    In order: Gaussian blur ``blur_sigma`` (px), defocus ``defocus`` (px), motion ``motion`` (px, at a uniform
    angle), ``exposure``, ``gamma``, bloom ``bloom`` (strength above intensity 0.9), shot noise at ``full_well``
    electrons (0: none) and read noise ``read_sigma``, random erasing with ``erase`` probability, the 8-bit readout,
    then JPEG at ``jpeg_quality`` (None: none). Blur kernels reach 6 px, so strengths above 2 px are refused."""

    blur_sigma: float | tuple[float, float] = 0.0
    defocus: float | tuple[float, float] = 0.0
    motion: float | tuple[float, float] = 0.0
    exposure: float | tuple[float, float] = 1.0
    gamma: float | tuple[float, float] = 1.0
    bloom: float | tuple[float, float] = 0.0
    full_well: float = 0.0
    read_sigma: float | tuple[float, float] = 0.0
    erase: float = 0.0
    jpeg_quality: int | tuple[int, int] | None = None

    def __post_init__(self):
        for name in ("blur_sigma", "defocus", "motion", "exposure", "gamma", "bloom", "read_sigma"):
            lo, hi = _span(name, getattr(self, name))
            limit = {"blur_sigma": 2.0, "defocus": 6.0, "motion": 12.0}.get(name, math.inf)
            if lo < 0 or hi > limit or (name in ("exposure", "gamma") and lo <= 0):
                raise ValueError(f"SensorStack.{name} must lie in (0 or more)..{limit:g}, got {getattr(self, name)!r}")
        if not (0 <= self.erase <= 1 and self.full_well >= 0):
            raise ValueError(f"SensorStack.erase must be 0..1 and full_well >= 0, got {self.erase}, {self.full_well}")
        if self.jpeg_quality is not None:
            lo, hi = _span("jpeg_quality", self.jpeg_quality)
            if not 1 <= lo <= hi <= 95:
                raise ValueError(f"SensorStack.jpeg_quality must lie in 1..95, got {self.jpeg_quality!r}")

    def ranges(self) -> np.ndarray:
        """The (low, high) of each drawn strength (7, 2), in the order of :data:`_DRAWN`."""
        return np.array([_span(n, getattr(self, n)) for n in _DRAWN], np.float32)

    def one(self, image, key):
        """One image (H, W) 0..1 through the stack's effects up to the 8-bit readout (uint8); jit and vmap."""
        return _one(image, key, jnp.asarray(self.ranges()), self.full_well, self.erase)

    def apply(self, images: np.ndarray, seed: int = 0, indices=None) -> np.ndarray:
        """uint8 images (N, H, W) through the stack: image ``indices[i]`` (default ``i``) draws from
        ``fold_in(key(seed), indices[i])``; JPEG last, at a quality drawn from the same stream."""
        from jaxpose.render.sensor import image_batch

        images, indices = image_batch(images, indices)
        keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(int(seed)), i))(jnp.asarray(indices))
        x = jnp.asarray(images, jnp.float32) / 255.0
        out = np.asarray(_batch(x, keys, jnp.asarray(self.ranges()), float(self.full_well), float(self.erase)))
        if self.jpeg_quality is None:
            return out
        lo, hi = _span("jpeg_quality", self.jpeg_quality)
        rng = [np.random.default_rng([int(seed), int(i), 95]) for i in indices]
        return jpeg(out, [int(r.integers(lo, hi + 1)) for r in rng])


#: The strengths a :class:`SensorStack` draws per image, in order.
_DRAWN = ("blur_sigma", "defocus", "motion", "exposure", "gamma", "bloom", "read_sigma")


def _one(image, key, ranges, full_well, erase):
    """The stack's chain on one image: strengths drawn uniformly within ``ranges`` (7, 2) with ``key``."""
    keys = jax.random.split(key, 4)
    u = jax.random.uniform(keys[0], (len(_DRAWN),))
    blur, defocus, motion, exposure, gamma, spill, read = ranges[:, 0] + u * (ranges[:, 1] - ranges[:, 0])
    x = gaussian_blur(image, blur)
    x = defocus_blur(x, defocus)
    x = motion_blur(x, motion, jax.random.uniform(keys[1], (), maxval=2 * jnp.pi))
    x = bloom(exposure_gamma(x, exposure, gamma), strength=spill)
    x = sensor_noise(x, keys[2], jnp.where(full_well > 0, full_well, jnp.inf), read)
    return quantise(random_erase(x, keys[3], erase))


#: Every stack's chain over a batch: one program per image shape, whatever the strengths.
_batch = jax.jit(jax.vmap(_one, in_axes=(0, 0, None, None, None)))


#: Named stacks. ``mild``: the camera of the domain-shift measurements (experiments/domain_shift.py); ``strong``: a
#: wide randomisation for training (blur, defocus and motion up to a few pixels, exposure 0.5-1.5, gamma 0.6-1.6,
#: bloom, shot and read noise, occluders, JPEG 40-95).
PRESETS = {
    "none": SensorStack(),
    "mild": SensorStack(blur_sigma=0.8, gamma=0.8, read_sigma=0.02, jpeg_quality=75),
    "strong": SensorStack(
        blur_sigma=(0.0, 1.5),
        defocus=(0.0, 2.0),
        motion=(0.0, 4.0),
        exposure=(0.5, 1.5),
        gamma=(0.6, 1.6),
        bloom=(0.0, 0.5),
        full_well=2000.0,
        read_sigma=(0.0, 0.04),
        erase=0.2,
        jpeg_quality=(40, 95),
    ),
}
