"""The image's lighting, estimated as a nuisance parameter of the fit: a refiner that is not told the sun.

At a pose hypothesis the renderer's surface pass (:meth:`~jaxpose.render.Renderer.surface`) gives each pixel's
camera-frame normal, albedo and highlight, so the light a sun of intensity 1 from any direction sends back
(:func:`sunlit`: the shader's Lambert and Blinn-Phong terms, no shadows) is numpy arithmetic. The image, smoothed,
is explained over the pixels both silhouettes cover as ``ambient x albedo + intensity x sunlit`` for each candidate
direction: two constrained least-squares weights per direction, in closed form. The direction that leaves the
least residual wins and rings about it are tried at falling steps; the renderer then draws the best few directions
with their shadows, and the shadows choose among them. The result is a camera-frame :class:`~jaxpose.render.Lighting`
(the sun is where it is whatever the target's attitude).

The camera's gain is absorbed by the two weights. A sun direction known in the camera frame (a chaser knows its own
attitude and the sun's) restricts the candidates to a cone of ``LightingConfig.tolerance_deg`` about it. Every
setting is :class:`~jaxpose.refine.config.LightingConfig`'s.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from jaxpose.refine.config import LightingConfig

__all__ = [
    "LightingEstimate",
    "Relighting",
    "candidate_suns",
    "estimate_lighting",
    "sunlit",
    "turned_about",
    "views",
]


@dataclass(frozen=True)
class LightingEstimate:
    """What :func:`estimate_lighting` found: the ``lighting`` (camera frame), the share of the image's energy over
    the silhouettes it leaves unexplained (``residual``, 0..1), and the candidate directions it tried (``tried``)."""

    lighting: object
    residual: float
    tried: int


def candidate_suns(n: int, around=None, tolerance_deg: float = 180.0) -> np.ndarray:
    """``n`` well-spread unit directions (n, 3) on the sphere (a Fibonacci spiral, deterministic); with ``around``
    (3,) only those within ``tolerance_deg`` of it, and ``around`` itself first."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = np.pi * (1.0 + 5**0.5) * k
    r = np.sqrt(1.0 - z * z)
    d = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    if around is None:
        return d
    a = _unit(around)
    near = d[d @ a >= np.cos(np.radians(tolerance_deg))]
    return np.concatenate([a[None], near])


def turned_about(d: np.ndarray, step_deg: float) -> np.ndarray:
    """Direction ``d`` (3,) and the 8 directions ``step_deg`` from it (every 45 deg about it): (9, 3)."""
    d = _unit(d)
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = _unit(np.cross(d, helper))
    y = np.cross(d, x)
    a = np.radians(step_deg)
    turns = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    ring = np.cos(a) * d + np.sin(a) * (np.cos(turns)[:, None] * x + np.sin(turns)[:, None] * y)
    return np.concatenate([d[None], ring])


def _unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    n = np.linalg.norm(v)
    if v.shape != (3,) or not np.isfinite(n) or n == 0:
        raise ValueError(f"a sun direction must be a finite non-zero 3-vector, got {v!r}")
    return v / n


def _fits(even: np.ndarray, lit: np.ndarray, image: np.ndarray, ratio: float, most: float = np.inf):
    """Least squares of ``image`` (M,) as ``a x even`` (M,) ``+ b x lit[j]`` (J, M) for each j, with
    ``0 <= a <= ratio x b`` and ``b <= most``: the weights (J,), (J,) and the residual sums of squares (J,)."""
    ee, ei, ii = even @ even, even @ image, image @ image
    ll, le, li = np.einsum("jm,jm->j", lit, lit), lit @ even, lit @ image

    def rss(a, b):
        return ii - 2 * a * ei - 2 * b * li + a * a * ee + 2 * a * b * le + b * b * ll

    det = ee * ll - le * le
    ok = det > 1e-12 * np.maximum(ee * ll, 1e-30)
    a = np.where(ok, (ei * ll - le * li) / np.where(ok, det, 1.0), 0.0)
    b = np.where(ok, (ee * li - le * ei) / np.where(ok, det, 1.0), 0.0)
    # outside the cone 0 <= a <= ratio b: the best fit on either of its edges, a = 0 or a = ratio b
    b0 = np.maximum(li / np.maximum(ll, 1e-30), 0.0)
    xx = ratio * ratio * ee + 2 * ratio * le + ll
    b1 = np.maximum((ratio * ei + li) / np.maximum(xx, 1e-30), 0.0)
    edge0, edge1 = rss(0.0, b0), rss(ratio * b1, b1)
    inside = ok & (a >= 0) & (a <= ratio * b)
    use0 = edge0 <= edge1
    a = np.where(inside, a, np.where(use0, 0.0, ratio * b1))
    b = np.where(inside, b, np.where(use0, b0, b1))
    over = b > most  # the sun's weight at its cap, the ambient's best within its cone
    a = np.where(over, np.clip((ei - most * le) / max(ee, 1e-30), 0.0, ratio * most), a)
    b = np.where(over, most, b)
    return a, b, rss(a, b)


def estimate_lighting(
    renderer,
    q,
    t,
    image: np.ndarray,
    mask: np.ndarray,
    config: LightingConfig = LightingConfig(),
    *,
    around=None,
) -> list[LightingEstimate]:
    """The camera-frame lighting that best explains ``image`` (H, W, 0..1) at each pose ``q`` (K, 4), ``t`` (K, 3),
    over the pixels where both the pose's silhouette and the image's foreground ``mask`` (H, W) show the target
    (see the module's docstring); one :class:`LightingEstimate` per pose.

    ``config.directions`` candidate suns first (those within ``config.tolerance_deg`` of ``around`` when a
    camera-frame sun direction is given), then a ring about the best at each of ``config.steps`` (deg), then the
    best ``config.finalists`` drawn with their shadows. Shading and image are smoothed by a Gaussian of
    ``config.blur`` px first (a hypothesis off by a few degrees still puts each face's light near its face). The
    ambient is held to at most ``config.ambient_ratio`` times the sun, and the sun to at most ``config.sun_cap``
    times the mean light the target receives (the image over the albedo): a sun that only grazes the visible faces,
    scaled up to explain them, is not a lighting."""
    from scipy.ndimage import gaussian_filter

    from jaxpose.refine.masks import box
    from jaxpose.render import Lighting

    q = np.atleast_2d(np.asarray(q, np.float64))
    t = np.atleast_2d(np.asarray(t, np.float64))
    normals, albedo, gloss = renderer.surface(q, t, gloss=True)
    image = np.asarray(image, np.float64)
    toward = views(renderer.camera)
    blur, ratio = config.blur, config.ambient_ratio
    tolerance = config.tolerance_deg if around is not None else 180.0
    cone = None if around is None else (_unit(around), np.cos(np.radians(tolerance)))
    first = candidate_suns(config.directions, around, tolerance)
    out = []
    for k in range(len(q)):
        seen = albedo[k] > 0
        region = seen & mask
        if region.sum() < 16:  # too little overlap to fit on: the pose's silhouette and the image's together
            region = seen | mask
        if not region.any():
            out.append(LightingEstimate(None, 1.0, 0))
            continue
        rows, cols = box(region, int(4 * blur) + 2)
        inside = region[rows, cols]
        img = gaussian_filter(image[rows, cols], blur)[inside]
        alb = albedo[k][rows, cols].astype(np.float64)
        part = (normals[k][rows, cols], alb, gloss[k][rows, cols], toward[rows, cols])
        even = gaussian_filter(alb, blur)[inside]
        most = config.sun_cap * float(img.sum()) / max(float(even.sum()), 1e-12)

        def fit(lit, inside=inside, img=img, even=even, most=most):
            return _fits(even, gaussian_filter(lit, (0, blur, blur))[:, inside], img, ratio, most)

        def best_of(dirs, a, b, r):
            j = int(np.argmin(r))
            return dirs[j], a[j], b[j], r[j]

        a, b, spread = fit(sunlit(*part, first))
        best, tried = best_of(first, a, b, spread), len(first)
        for step in config.steps:
            ring = turned_about(best[0], step)
            if cone is not None:
                ring = ring[ring @ cone[0] >= cone[1] - 1e-12]
            tried += len(ring)
            best = min(best, best_of(ring, *fit(sunlit(*part, ring))), key=lambda x: x[3])
        if config.finalists > 0:
            # the shadows decide among the best directions: each drawn by the renderer with its shadows
            dirs = np.concatenate([best[0][None], first[np.argsort(spread, kind="stable")[: config.finalists - 1]]])
            unlit = Lighting(frame="camera", intensity=1.0, ambient=0.0, fill=0.0)
            drawn = renderer.render(np.repeat(q[k : k + 1], len(dirs), 0), np.repeat(t[k : k + 1], len(dirs), 0),
                                    lighting=unlit, sun=dirs)  # fmt: skip
            best = best_of(dirs, *fit(drawn[:, rows, cols].astype(np.float64) / 255.0))
        sun, ambient, intensity, rss = best
        energy = float(img @ img)
        lighting = Lighting(
            sun=tuple(float(x) for x in sun), frame="camera", intensity=float(intensity), ambient=float(ambient)
        )
        out.append(LightingEstimate(lighting, float(rss / energy) if energy > 0 else 1.0, tried))
    return out


class Relighting:
    """Renders of hypotheses for an image of unknown lighting: each pose is rendered under the lighting that
    :func:`estimate_lighting` fits to ``image`` (H, W, 0..1, foreground ``mask``) at that pose, with the
    settings of ``config`` (a :class:`~jaxpose.refine.config.LightingConfig`); ``sun``, a camera-frame direction
    toward the sun when it is known, keeps the candidates within ``config.tolerance_deg`` of it. The lightings
    found are kept per pose (:meth:`at`)."""

    def __init__(self, image: np.ndarray, mask: np.ndarray, config, sun=None):
        self.image, self.mask, self.config = np.asarray(image, np.float64), np.asarray(mask, bool), config
        self.sun = None if sun is None else _unit(sun)
        self._found: dict[bytes, object] = {}

    def estimates(self, renderer, q: np.ndarray, t: np.ndarray) -> list:
        """The lighting of each pose ``q`` (K, 4), ``t`` (K, 3) (None where nothing of the target shows)."""
        keys = [np.concatenate([q[k], t[k]]).astype(np.float64).tobytes() for k in range(len(q))]
        todo = [k for k, key in enumerate(keys) if key not in self._found]
        if todo:
            found = estimate_lighting(
                renderer,
                q[todo],
                t[todo],
                self.image,
                self.mask,
                self.config,
                around=self.sun,
            )
            for k, est in zip(todo, found, strict=True):
                self._found[keys[k]] = est.lighting
        return [self._found[key] for key in keys]

    def render(self, renderer, q: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Poses ``q`` (K, 4), ``t`` (K, 3) rendered (K, H, W) uint8, each under its own fitted lighting (with
        its shadows and highlights); black where nothing of the target shows."""
        q, t = np.atleast_2d(np.asarray(q, np.float64)), np.atleast_2d(np.asarray(t, np.float64))
        out = np.zeros((len(q), *self.image.shape), np.uint8)
        for k, lighting in enumerate(self.estimates(renderer, q, t)):
            if lighting is not None:
                renderer.render(q[k : k + 1], t[k : k + 1], lighting=lighting, out=out[k : k + 1])
        return out

    def at(self, renderer, q: np.ndarray, t: np.ndarray):
        """The lighting fitted at one pose ``q`` (4,), ``t`` (3,) (estimated now if it was not yet)."""
        return self.estimates(renderer, np.asarray(q, np.float64)[None], np.asarray(t, np.float64)[None])[0]


@functools.lru_cache(maxsize=8)
def views(camera) -> np.ndarray:
    """Unit vectors (H, W, 3) from each pixel's scene point toward the camera (camera frame): the view directions
    a highlight needs (the reversed ray through the pixel). One read-only array per camera, made once."""
    vv, uu = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
    ray = camera.ray(np.stack([uu, vv], axis=-1))
    out = -ray / np.linalg.norm(ray, axis=-1, keepdims=True)
    out.flags.writeable = False
    return out


def sunlit(normals, albedo, gloss, toward, suns) -> np.ndarray:
    """The light (J, H, W) a sun of intensity 1 from each of ``suns`` (J, 3) (camera frame) sends back from a
    surface pass (``normals`` (H, W, 3), ``albedo`` (H, W), ``gloss`` (H, W, 2): highlight weight and exponent) to
    the camera (``toward`` (H, W, 3), :func:`views`): the renderer's Lambert and Blinn-Phong terms, without its
    shadows."""
    n = np.asarray(normals, np.float64)
    ndl = np.einsum("hwc,jc->jhw", n, suns)
    half = suns[:, None, None, :] + toward[None]
    half /= np.maximum(np.linalg.norm(half, axis=-1, keepdims=True), 1e-12)
    ndh = np.maximum(np.einsum("hwc,jhwc->jhw", n, half), 0.0)
    weight, power = gloss[..., 0].astype(np.float64), gloss[..., 1].astype(np.float64)
    spec = weight[None] * np.power(ndh, power[None])
    return np.where(ndl > 0, albedo[None] * ndl + spec, 0.0)
