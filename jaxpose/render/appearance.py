"""Appearance randomisation: per image, the lighting, the materials and the background a render is made under.

A classifier or refiner that has only seen one sun, one set of materials and a black sky learns them; a user's
images have others. :class:`AppearanceRandomiser` draws, for each image of a set, from seeded distributions:

- the sun: its direction (toward the sun, camera frame; within ``max_phase_deg`` of the direction toward the
  camera, so the target is not seen from its night side only) and intensity;
- ambient light and an Earth-albedo fill (a dim shadowless light from a random direction);
- the materials: each part's albedo and specular strength multiplied by factors of the image's own;
- the background: ``black``, a ``stars`` field, or a procedural ``earth`` (a disk with a limb, limb darkening, an
  atmosphere's glow and clouds at several scales), each from a seed of its own.

Image ``i`` of a set draws from ``SeedSequence([seed, SALT, i])``, so its appearance depends on the seed and its
index only, never on the batch or the process. The draws are an :class:`Appearance`: arrays with one row per
image that a :class:`~jaxpose.render.Renderer` renders under (``render(q, t, appearance=...)``) and that a dataset
records in its pose table (:meth:`Appearance.columns`, with the sun in the body frame as well: a tumbling target
sees the sun move in its own frame), so every image's conditions are known and reproducible.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxpose.pose.camera import Camera

__all__ = [
    "APPEARANCES",
    "BACKGROUNDS",
    "COLUMNS",
    "Appearance",
    "AppearanceRandomiser",
    "background_image",
    "get_appearance",
]

#: The backgrounds a render can be made over.
BACKGROUNDS = ("black", "stars", "earth")

#: The stream of :class:`AppearanceRandomiser` draws: image ``i`` of a set of seed ``s`` draws from
#: ``SeedSequence([s, SALT, i])`` (the splits and the noise use other streams).
SALT = 0xA77E

#: The pose-table columns an :class:`Appearance` is recorded in, with their numpy types.
COLUMNS = (
    ("sun_camera", "<f8", (3,)),
    ("sun_body", "<f8", (3,)),
    ("intensity", "<f8"),
    ("ambient", "<f8"),
    ("fill", "<f8"),
    ("fill_camera", "<f8", (3,)),
    ("albedo", "<f8"),
    ("specular", "<f8"),
    ("background", "<U5"),
    ("background_seed", "<i8"),
)


def _unit_rows(v: np.ndarray, name: str) -> np.ndarray:
    v = np.asarray(v, np.float64)
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    if v.ndim != 2 or v.shape[1] != 3 or not np.all(np.isfinite(v)) or not np.all(norm > 0):
        raise ValueError(f"Appearance {name} must be finite non-zero directions (N, 3), got shape {v.shape}")
    return v / norm


@dataclasses.dataclass(frozen=True, eq=False)
class Appearance:
    """The conditions of ``N`` images, one row each: ``sun`` (N, 3) unit vectors toward the sun and
    ``fill_direction`` (N, 3) toward the fill light, both in the camera frame (x right, y down, z forward);
    ``intensity``, ``ambient``, ``fill`` (N,) as :class:`~jaxpose.render.Lighting`'s; ``albedo`` and ``specular``
    (N,) factors on every material's; ``background`` (N,) names from :data:`BACKGROUNDS` and ``background_seed``
    (N,) the seed of each image's background. ``shadows`` applies to all."""

    sun: np.ndarray
    intensity: np.ndarray
    ambient: np.ndarray
    fill: np.ndarray
    fill_direction: np.ndarray
    albedo: np.ndarray
    specular: np.ndarray
    background: np.ndarray
    background_seed: np.ndarray
    shadows: bool = True

    def __post_init__(self):
        set_ = object.__setattr__
        set_(self, "sun", _unit_rows(self.sun, "sun"))
        set_(self, "fill_direction", _unit_rows(self.fill_direction, "fill_direction"))
        n = len(self.sun)
        for name in ("intensity", "ambient", "fill", "albedo", "specular"):
            v = np.asarray(getattr(self, name), np.float64)
            if v.shape != (n,) or not np.all(np.isfinite(v)) or np.any(v < 0):
                raise ValueError(f"Appearance {name} must be ({n},) finite values >= 0, got {v!r:.120}")
            set_(self, name, v)
        kinds = np.asarray(self.background, dtype="<U5")
        unknown = sorted(set(kinds.tolist()) - set(BACKGROUNDS))
        if kinds.shape != (n,) or unknown:
            raise ValueError(f"Appearance background must be ({n},) of {BACKGROUNDS}, got {unknown or kinds.shape}")
        set_(self, "background", kinds)
        seeds = np.asarray(self.background_seed)
        if seeds.shape != (n,) or seeds.dtype.kind not in "iu" or np.any(seeds < 0):
            raise ValueError(f"Appearance background_seed must be ({n},) integers >= 0, got {seeds!r:.120}")
        set_(self, "background_seed", seeds.astype(np.int64))
        if len(self.fill_direction) != n:
            raise ValueError(f"Appearance fill_direction must have {n} rows, got {len(self.fill_direction)}")

    def __len__(self) -> int:
        return len(self.sun)

    def __getitem__(self, index) -> Appearance:
        """The appearance of some of the images (a slice, or an array of indices or a mask)."""
        index = index if isinstance(index, slice) else np.atleast_1d(np.asarray(index))
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "shadows"}
        return Appearance(**{k: v[index] for k, v in fields.items()}, shadows=self.shadows)

    def sun_body(self, q: np.ndarray) -> np.ndarray:
        """The sun's directions (N, 3) in the body frame of poses ``q`` (N, 4) wxyz: ``R_BC^T s_C``."""
        from jaxpose.pose.rotations import quat_to_matrix

        return np.einsum("nji,nj->ni", quat_to_matrix(np.asarray(q, np.float64)), self.sun)

    def columns(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """The pose-table columns (:data:`COLUMNS`) of these images seen from attitudes ``q`` (N, 4)."""
        return {
            "sun_camera": self.sun,
            "sun_body": self.sun_body(q),
            "intensity": self.intensity,
            "ambient": self.ambient,
            "fill": self.fill,
            "fill_camera": self.fill_direction,
            "albedo": self.albedo,
            "specular": self.specular,
            "background": self.background,
            "background_seed": self.background_seed,
        }

    @classmethod
    def from_table(cls, table: np.ndarray, shadows: bool = True) -> Appearance:
        """The appearance a pose table records (its :data:`COLUMNS`)."""
        return cls(
            sun=table["sun_camera"],
            intensity=table["intensity"],
            ambient=table["ambient"],
            fill=table["fill"],
            fill_direction=table["fill_camera"],
            albedo=table["albedo"],
            specular=table["specular"],
            background=table["background"],
            background_seed=table["background_seed"],
            shadows=shadows,
        )

    @classmethod
    def of(cls, lighting, n: int, background: str = "black", seed: int = 0) -> Appearance:
        """``n`` images under one camera-frame :class:`~jaxpose.render.Lighting` (its sun, intensity, ambient and
        fill), the model's own materials, over one ``background``."""
        if lighting.frame != "camera":
            raise ValueError("Appearance.of needs a Lighting in the camera frame (frame='camera')")
        return cls(
            sun=np.tile(lighting.sun, (n, 1)),
            intensity=np.full(n, lighting.intensity),
            ambient=np.full(n, lighting.ambient),
            fill=np.full(n, lighting.fill),
            fill_direction=np.tile(lighting.fill_direction, (n, 1)),
            albedo=np.ones(n),
            specular=np.ones(n),
            background=np.full(n, background),
            background_seed=np.full(n, seed, np.int64),
            shadows=lighting.shadows,
        )


def _cone(rng: np.random.Generator, axis: np.ndarray, max_deg: float) -> np.ndarray:
    """A direction drawn uniformly (by solid angle) within ``max_deg`` of unit ``axis``."""
    cos_max = math.cos(math.radians(max_deg))
    z = rng.uniform(cos_max, 1.0)
    phi = rng.uniform(0.0, 2 * math.pi)
    s = math.sqrt(max(0.0, 1.0 - z * z))
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, axis)
    x /= np.linalg.norm(x)
    y = np.cross(axis, x)
    return z * axis + s * (math.cos(phi) * x + math.sin(phi) * y)


@dataclasses.dataclass(frozen=True)
class AppearanceRandomiser:
    """Distributions to draw each image's :class:`Appearance` from: uniform ranges ``(low, high)`` for the sun's
    ``intensity``, ``ambient``, the Earth ``fill`` and the material factors ``albedo`` and ``specular``; the sun
    within ``max_phase_deg`` of the direction toward the camera (0: the sun behind the camera, 90: the target
    lit from the side); the fill from anywhere; ``backgrounds`` the weights of :data:`BACKGROUNDS`."""

    intensity: tuple[float, float] = (0.8, 2.2)
    ambient: tuple[float, float] = (0.0, 0.15)
    fill: tuple[float, float] = (0.0, 0.3)
    albedo: tuple[float, float] = (0.6, 1.4)
    specular: tuple[float, float] = (0.2, 2.0)
    max_phase_deg: float = 100.0
    backgrounds: tuple[tuple[str, float], ...] = (("black", 0.4), ("stars", 0.3), ("earth", 0.3))
    shadows: bool = True
    sun: tuple[float, float, float] | None = None  # one sun for every image instead of a drawn one
    sun_frame: str = "camera"  # the frame of ``sun``: "camera", or "body" (it then moves in the camera's view)

    def __post_init__(self):
        if self.sun_frame not in ("camera", "body"):
            raise ValueError(f"AppearanceRandomiser sun_frame must be 'camera' or 'body', got {self.sun_frame!r}")
        if self.sun is not None:
            v = np.asarray(self.sun, np.float64)
            if v.shape != (3,) or not np.all(np.isfinite(v)) or not np.linalg.norm(v) > 0:
                raise ValueError(f"AppearanceRandomiser sun must be a finite non-zero 3-vector, got {self.sun!r}")
        elif self.sun_frame != "camera":
            raise ValueError("AppearanceRandomiser draws suns in the camera frame; sun_frame='body' needs a sun")
        for name in ("intensity", "ambient", "fill", "albedo", "specular"):
            lo_hi = getattr(self, name)
            if not (
                len(lo_hi) == 2
                and all(isinstance(v, int | float) and math.isfinite(v) for v in lo_hi)
                and 0 <= lo_hi[0] <= lo_hi[1]
            ):
                raise ValueError(f"AppearanceRandomiser {name} must be a range (low, high), 0 <= low <= high")
        if not (isinstance(self.max_phase_deg, int | float) and 0 <= self.max_phase_deg <= 180):
            raise ValueError(f"AppearanceRandomiser max_phase_deg must be 0..180, got {self.max_phase_deg!r}")
        kinds = [k for k, _ in self.backgrounds]
        weights = [w for _, w in self.backgrounds]
        if (
            not kinds
            or set(kinds) - set(BACKGROUNDS)
            or len(set(kinds)) != len(kinds)
            or not all(isinstance(w, int | float) and math.isfinite(w) and w >= 0 for w in weights)
            or sum(weights) <= 0
        ):
            raise ValueError(
                f"AppearanceRandomiser backgrounds must be (name, weight) pairs of {BACKGROUNDS} with weights >= 0 "
                f"and a positive sum, got {self.backgrounds!r}"
            )

    def draw(self, indices, seed: int = 0, q=None) -> Appearance:
        """The appearance of images ``indices`` (N,) of a set drawn with ``seed``: each from its own stream.
        ``q`` (N, 4): the images' attitudes, needed for a ``sun`` fixed in the body frame (seen from each)."""
        indices = np.atleast_1d(np.asarray(indices))
        if indices.ndim != 1 or indices.dtype.kind not in "iu" or np.any(indices < 0):
            raise ValueError(f"indices must be image indices >= 0 (N,), got {indices!r:.80}")
        fixed = None
        if self.sun is not None:
            fixed = np.tile(np.asarray(self.sun, np.float64) / np.linalg.norm(self.sun), (len(indices), 1))
            if self.sun_frame == "body":
                from jaxpose.pose.rotations import quat_to_matrix

                if q is None or np.shape(q) != (len(indices), 4):
                    raise ValueError(f"a sun in the body frame needs the images' attitudes q ({len(indices)}, 4)")
                fixed = np.einsum("nij,nj->ni", quat_to_matrix(np.asarray(q, np.float64)), fixed)
        kinds = [k for k, _ in self.backgrounds]
        p = np.array([w for _, w in self.backgrounds], np.float64)
        p /= p.sum()
        toward_camera = np.array([0.0, 0.0, -1.0])
        rows = []
        for i in indices:
            rng = np.random.default_rng(np.random.SeedSequence([int(seed), SALT, int(i)]))
            sun = _cone(rng, toward_camera, self.max_phase_deg)
            fill_direction = _cone(rng, toward_camera, 180.0)
            scalars = [rng.uniform(*getattr(self, k)) for k in ("intensity", "ambient", "fill", "albedo", "specular")]
            kind = kinds[int(rng.choice(len(kinds), p=p))]
            rows.append((sun, fill_direction, *scalars, kind, int(rng.integers(0, 2**62))))
        if not rows:
            e = np.zeros((0, 3))
            return Appearance(e, *(np.zeros(0),) * 3, e, np.zeros(0), np.zeros(0), np.zeros(0, "<U5"), np.zeros(0, int))
        sun, fill_direction, intensity, ambient, fill, albedo, specular, kind, bg_seed = zip(*rows, strict=True)
        return Appearance(
            sun=np.array(sun) if fixed is None else fixed,
            intensity=np.array(intensity),
            ambient=np.array(ambient),
            fill=np.array(fill),
            fill_direction=np.array(fill_direction),
            albedo=np.array(albedo),
            specular=np.array(specular),
            background=np.array(kind),
            background_seed=np.array(bg_seed, np.int64),
            shadows=self.shadows,
        )


def _default_lighting(**changes) -> AppearanceRandomiser:
    """The renderer's default :class:`~jaxpose.render.Lighting` (its body-frame sun, intensity and ambient, no
    fill), the model's materials and black space, with ``changes``."""
    from jaxpose.render.gl import Lighting

    d = Lighting()
    fields = {
        "sun": tuple(d.sun),
        "sun_frame": d.frame,
        "intensity": (d.intensity,) * 2,
        "ambient": (d.ambient,) * 2,
        "fill": (0.0, 0.0),
        "albedo": (1.0, 1.0),
        "specular": (1.0, 1.0),
        "backgrounds": (("black", 1.0),),
    }
    return AppearanceRandomiser(**(fields | changes))


#: Named randomisers (``jaxpose synth --appearance NAME``); ``fixed`` is none: the renderer's one lighting.
#: ``randomised`` and ``lighting`` are for training; ``other-sun``, ``earth`` and ``materials`` change one thing of
#: the default images each, for the domain-shift recipes (:mod:`jaxpose.datasets.recipes`).
APPEARANCES: dict[str, AppearanceRandomiser | None] = {
    "fixed": None,
    "randomised": AppearanceRandomiser(),
    "lighting": AppearanceRandomiser(albedo=(1.0, 1.0), specular=(1.0, 1.0), backgrounds=(("black", 1.0),)),
    # a sun the default never uses: camera frame, from the upper right and behind the camera, dimmer
    "other-sun": _default_lighting(
        sun=(0.55, -0.45, -0.70), sun_frame="camera", intensity=(1.1, 1.1), ambient=(0.05, 0.05)
    ),
    "earth": _default_lighting(backgrounds=(("earth", 1.0),)),
    "materials": _default_lighting(albedo=(0.6, 1.4), specular=(0.2, 2.0)),
}


def get_appearance(name: str) -> AppearanceRandomiser | None:
    """A named randomiser of :data:`APPEARANCES`, or a ValueError naming the choices."""
    if name not in APPEARANCES:
        raise ValueError(f"unknown appearance {name!r}; choose one of {', '.join(APPEARANCES)}")
    return APPEARANCES[name]


def _fast_size(n: int) -> int:
    """The smallest size >= ``n`` with no prime factor above 5."""
    m = n
    while True:
        k = m
        for p in (2, 3, 5):
            while k % p == 0:
                k //= p
        if k == 1:
            return m
        m += 1


def _fractal(rng: np.random.Generator, shape: tuple[int, int], scales=(2.0, 4.0, 8.0, 16.0, 32.0)) -> np.ndarray:
    """Noise with structure at several ``scales`` (px): white noise filtered, in one FFT, by the sum of Gaussians
    of those widths (each weighted by the square root of its width over its own gain, so wider structure is
    stronger), normalised to zero mean and unit spread."""
    want = shape
    shape = tuple(_fast_size(n) for n in shape)  # made on a size the FFT factors well (227 is prime), then cut
    fy = np.fft.fftfreq(shape[0])[:, None]
    fx = np.fft.rfftfreq(shape[1])[None, :]
    f2 = fx**2 + fy**2
    gain = np.zeros_like(f2)
    for s in scales:
        g = np.exp(-2.0 * (np.pi * s) ** 2 * f2)  # a Gaussian of s px, in frequency
        gain += math.sqrt(s) * g / max(math.sqrt(float(np.mean(g**2))), 1e-12)
    out = np.fft.irfft2(np.fft.rfft2(rng.standard_normal(shape)) * gain, s=shape)[: want[0], : want[1]]
    return (out - out.mean()) / max(float(out.std()), 1e-12)


def background_image(kind: str, seed: int, camera: Camera) -> np.ndarray:
    """The background (H, W) float64 intensities 0..1 of one image, from its ``kind`` and ``seed`` alone.

    ``black``: zeros. ``stars``: a few hundred points per megapixel, brightness falling as a power law, each a
    small Gaussian spot. ``earth``: a disk larger than the frame whose limb crosses it (or that fills it), darker
    toward the limb, a thin glow above the limb, dark oceans and bright clouds with structure at 2-32 px, and a
    terminator that darkens part of it."""
    from scipy import ndimage

    if kind not in BACKGROUNDS:
        raise ValueError(f"background must be one of {BACKGROUNDS}, got {kind!r}")
    h, w = camera.height, camera.width
    if kind == "black":
        return np.zeros((h, w))
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), SALT + 1]))
    if kind == "stars":
        n = rng.poisson(300e-6 * h * w)
        img = np.zeros((h, w))
        rows, cols = rng.integers(0, h, n), rng.integers(0, w, n)
        np.add.at(img, (rows, cols), 0.03 * (1.0 - rng.uniform(0, 1, n)) ** -1.2)
        spot = ndimage.gaussian_filter(img, 0.6)
        return np.clip(spot * (2 * math.pi * 0.36), 0.0, 1.0)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    diag = math.hypot(h, w)
    radius = diag * rng.uniform(1.0, 4.0)
    angle = rng.uniform(0.0, 2 * math.pi)
    limb = diag * rng.uniform(-0.6, 0.4)  # the limb's distance from the frame's centre (< 0: the centre is inside)
    cu = w / 2 + (limb + radius) * math.cos(angle)
    cv = h / 2 + (limb + radius) * math.sin(angle)
    r = np.hypot(uu - cu, vv - cv) / radius
    mu = np.sqrt(np.clip(1.0 - r**2, 0.0, 1.0))
    clouds = np.clip(_fractal(rng, (h, w)) * 0.5 + rng.uniform(-0.4, 0.2), 0.0, 1.0)
    surface = rng.uniform(0.08, 0.2) + rng.uniform(0.03, 0.08) * _fractal(rng, (h, w), (4.0, 16.0))
    albedo = np.clip(surface + (rng.uniform(0.6, 0.95) - surface) * clouds, 0.0, 1.0)
    sun_angle = rng.uniform(0.0, 2 * math.pi)
    along = ((uu - w / 2) * math.cos(sun_angle) + (vv - h / 2) * math.sin(sun_angle)) / diag
    day = np.clip(0.5 + rng.uniform(0.0, 1.5) + 2.0 * along, 0.0, 1.0)  # a terminator across some frames
    brightness = rng.uniform(0.7, 1.1)
    disk = np.where(r < 1.0, brightness * albedo * (0.3 + 0.7 * mu**0.5) * day, 0.0)
    glow = 0.25 * brightness * np.exp(-np.clip(r - 1.0, 0.0, None) * radius / 3.0) * (r >= 1.0) * day
    return np.clip(disk + glow, 0.0, 1.0)
