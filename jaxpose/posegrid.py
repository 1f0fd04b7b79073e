"""Pose labels: the discretised pose space and Algorithm 1 of the paper.

A :class:`PoseGrid` is ``len(radii)`` spheres of ``n`` camera locations
(:func:`jaxpose.sphere.sphere_points`) with ``m`` boresight rolls each. Every
label is a camera on a sphere looking at the target centre: attitude
``q(R_BC) = so3.look_at(p, roll)`` and translation ``t_BC = (0, 0, r)``.

Rolls are ``360 k / m`` degrees, ``k = 0..m-1`` (the paper's "m - 1
intervals" would count 0 and 360 twice; see ``PAPER_NOTES.md``). Label
index order is range-major, then sphere point, then roll::

    label = (range_index * n + point_index) * m + roll_index

Algorithm 1 (the paper) picks, among the labels at the image's range, the one
with the smallest rotation angle to the image's attitude. Every sphere shares
the same attitudes, so :func:`assign_labels` finds the nearest attitude once
(a chunked ``|Q A^T|`` product, under ``jit``) and adds the range offset;
images off the grid's ranges use the nearest grid range.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from jaxpose import so3
from jaxpose.sphere import sphere_points

__all__ = [
    "PRESETS",
    "LabelPoses",
    "PoseGrid",
    "assign_labels",
    "nearest_attitude",
    "quantisation_error",
]


@dataclasses.dataclass(frozen=True)
class LabelPoses:
    """The poses of a grid's labels, one row per label (``L = len(radii) * n * m``)."""

    q: np.ndarray  # (L, 4) q(R_BC), w >= 0
    t: np.ndarray  # (L, 3) t_BC = (0, 0, r)
    radius: np.ndarray  # (L,)
    range_index: np.ndarray  # (L,) int
    point_index: np.ndarray  # (L,) int
    roll_index: np.ndarray  # (L,) int


@dataclasses.dataclass(frozen=True)
class PoseGrid:
    """A discretisation of the pose space: ``radii`` (m), ``n`` locations per sphere, ``m`` rolls.

    ``seed`` picks the sphere points where their recipe is random
    (:func:`jaxpose.sphere.sphere_points`).
    """

    radii: tuple[float, ...]
    n: int
    m: int = 1
    seed: int = 0

    def __post_init__(self):
        radii = self.radii
        if np.isscalar(radii):
            radii = (radii,)
        try:
            radii = tuple(float(r) for r in radii)
        except (TypeError, ValueError) as err:
            raise ValueError(f"PoseGrid radii must be numbers, got {self.radii!r}") from err
        if not radii:
            raise ValueError("PoseGrid radii must hold at least one range, got none")
        for r in radii:
            if not (math.isfinite(r) and r > 0):
                raise ValueError(f"PoseGrid radii must be finite and > 0 m, got {r!r} in {radii}")
        if len(set(radii)) != len(radii):
            raise ValueError(f"PoseGrid radii must be distinct, got {radii}")
        if list(radii) != sorted(radii):
            raise ValueError(f"PoseGrid radii must be in increasing order, got {radii}")
        for name, value, least in (("n", self.n, 2), ("m", self.m, 1)):
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < least:
                raise ValueError(f"PoseGrid {name} must be an integer >= {least}, got {value!r}")
        object.__setattr__(self, "radii", radii)
        object.__setattr__(self, "n", int(self.n))
        object.__setattr__(self, "m", int(self.m))

    @classmethod
    def preset(cls, name: str | int) -> PoseGrid:
        """The paper's discretisation levels: ``"6"``, ``"18"``, ``"648"``, ``"3000"``, ``"15000"``.

        ``"3000"`` is radii 8..12 m, n = 60, m = 10 (3000 labels); ``"15000"`` is
        the paper's table row read literally (n = 300, m = 10, 15000 labels).
        """
        key = str(name)
        if key not in PRESETS:
            raise ValueError(f"unknown pose-grid preset {name!r}; choose one of {sorted(PRESETS, key=int)}")
        return PRESETS[key]

    @property
    def num_labels(self) -> int:
        return len(self.radii) * self.n * self.m

    @property
    def attitudes_per_range(self) -> int:
        return self.n * self.m

    def points(self) -> np.ndarray:
        """Unit sphere points ``(n, 3)``: camera directions in the body frame."""
        return sphere_points(self.n, self.seed)

    def attitudes(self) -> np.ndarray:
        """Label attitudes of one sphere, ``(n * m, 4)``, point-major then roll."""
        return _attitudes(self.n, self.m, self.seed).copy()

    def labels(self) -> LabelPoses:
        """Every label's pose and indices, in label order."""
        att = _attitudes(self.n, self.m, self.seed)
        nr, a = len(self.radii), self.attitudes_per_range
        radius = np.repeat(np.asarray(self.radii), a)
        idx = np.arange(self.num_labels)
        t = np.zeros((self.num_labels, 3))
        t[:, 2] = radius
        return LabelPoses(
            q=np.tile(att, (nr, 1)),
            t=t,
            radius=radius,
            range_index=idx // a,
            point_index=(idx // self.m) % self.n,
            roll_index=idx % self.m,
        )

    def camera_positions(self) -> np.ndarray:
        """Camera positions in the body frame, ``(L, 3)``: ``r * p`` for each label."""
        lab = self.labels()
        return lab.radius[:, None] * self.points()[lab.point_index]


PRESETS: dict[str, PoseGrid] = {
    "6": PoseGrid((3.0,), 6, 1),
    "18": PoseGrid((3.0, 5.0, 9.0), 6, 1),
    "648": PoseGrid((8.0, 9.0, 10.0, 11.0), 162, 1),
    "3000": PoseGrid((8.0, 9.0, 10.0, 11.0, 12.0), 60, 10),
    "15000": PoseGrid((8.0, 9.0, 10.0, 11.0, 12.0), 300, 10),
}


@functools.lru_cache(maxsize=32)
def _attitudes(n: int, m: int, seed: int) -> np.ndarray:
    pts = sphere_points(n, seed)
    rolls = 2.0 * np.pi * np.arange(m) / m
    with jax.enable_x64(True):
        q = so3.look_at(jnp.repeat(pts, m, axis=0), jnp.tile(rolls, n))
        return np.asarray(q, np.float64)


@functools.partial(jax.jit, static_argnames=("chunk",))
def nearest_attitude(
    q: Float[ArrayLike, "N 4"], attitudes: Float[ArrayLike, "A 4"], chunk: int = 4096
) -> tuple[Int[Array, " N"], Float[Array, " N"]]:
    """Index of the nearest attitude (smallest rotation angle) and that angle (rad).

    Smallest angle is largest ``|<q, a>|``; ties go to the lowest index, as the
    strict ``<`` of Algorithm 1 does. ``chunk`` images are compared at a time,
    so memory is ``chunk * A`` whatever N is.
    """
    q = so3.normalize(jnp.asarray(q))
    a = so3.normalize(jnp.asarray(attitudes, q.dtype))

    def one(qi):
        d = jnp.abs(a @ qi)
        i = jnp.argmax(d)
        return i.astype(jnp.int32), d[i]

    idx, dot = jax.lax.map(one, q, batch_size=chunk)
    return idx, _angle_from_dot(dot)


def _angle_from_dot(dot: Array) -> Array:
    """Rotation angle between unit quaternions from ``|<q1, q2>|``."""
    return 2.0 * jnp.arccos(jnp.clip(dot, 0.0, 1.0))


def _nearest_label_attitude(q: Array, grid: PoseGrid, chunk: int = 4096) -> tuple[Array, Array]:
    """Index (within one sphere) and angle of each attitude's nearest label attitude on ``grid``."""
    base = jnp.asarray(grid.attitudes()[:: grid.m], q.dtype)  # roll 0 of every sphere point
    return _nearest_grid_attitude(q, base, grid.m, chunk)


@functools.partial(jax.jit, static_argnames=("m", "chunk"))
def _nearest_grid_attitude(q: Array, base: Array, m: int, chunk: int) -> tuple[Array, Array]:
    """Nearest of the ``n * m`` attitudes ``look_at(p_j, 2 pi k / m)`` without visiting all of them.

    A roll turns a label about the camera boresight: ``q_jk = qz(-phi_k) * q_j``
    with ``q_j = base[j]`` (roll 0). With ``d = q * conj(q_j)``,
    ``<q, q_jk> = d_w cos(phi_k / 2) - d_z sin(phi_k / 2) = A cos(phi_k / 2 + psi)``,
    ``A = |(d_w, d_z)|``, ``psi = atan2(d_z, d_w)``: the best roll is the grid
    angle nearest ``-psi`` (modulo pi) and its ``|dot|`` is ``A cos(offset)``.
    So the search costs ``n`` pairs per image, not ``n * m``. Ties between
    sphere points go to the lower index; an image exactly half-way between
    two rolls takes the even rounding of ``-psi m / pi``.
    """
    # d_w = <q, p> and d_z = <q, (-p_z, -p_y, p_x, p_w)> for every base attitude p.
    pz = jnp.stack([-base[:, 3], -base[:, 2], base[:, 1], base[:, 0]], axis=-1)

    def one(qi):
        dw, dz = base @ qi, pz @ qi  # (n,)
        if m == 1:
            dots, k = jnp.abs(dw), jnp.zeros_like(dw, dtype=jnp.int32)
        else:
            u = -jnp.arctan2(dz, dw) * (m / jnp.pi)  # the continuous best roll, in roll steps
            r = jnp.round(u)
            dots = jnp.hypot(dw, dz) * jnp.cos((u - r) * (jnp.pi / m))
            k = jnp.mod(r.astype(jnp.int32), m)
        j = jnp.argmax(dots)
        return (j * m + k[j]).astype(jnp.int32), dots[j]

    idx, dot = jax.lax.map(one, so3.normalize(q), batch_size=chunk)
    return idx, _angle_from_dot(dot)


def _nearest_range_index(ranges: Array, radii: Array) -> Array:
    return jnp.argmin(jnp.abs(ranges[:, None] - radii[None, :]), axis=-1).astype(jnp.int32)


def assign_labels(
    q: Float[ArrayLike, "N 4"], ranges: Float[ArrayLike, " N"], grid: PoseGrid, chunk: int = 4096
) -> Int[Array, " N"]:
    """Algorithm 1, vectorised: the label of each image ``(q, range)`` on ``grid``.

    ``q`` are image attitudes ``q(R_BC)``, ``ranges`` their ``|t_BC|`` in metres
    (a scalar broadcasts). Off-grid ranges take the nearest grid range (ties
    to the smaller radius).
    """
    q = jnp.asarray(q)
    if q.ndim != 2 or q.shape[-1] != 4:
        raise ValueError(f"q must have shape (N, 4), got {q.shape}")
    ranges = jnp.broadcast_to(jnp.asarray(ranges, q.dtype), q.shape[:1])
    if not bool(jnp.all(jnp.isfinite(ranges) & (ranges > 0))):
        raise ValueError("ranges must be finite and > 0 m")
    att_idx, _ = _nearest_label_attitude(q, grid, chunk)
    r_idx = _nearest_range_index(ranges, jnp.asarray(grid.radii, q.dtype))
    return r_idx * grid.attitudes_per_range + att_idx


def quantisation_error(
    grid: PoseGrid, samples: int = 100_000, seed: int = 0, roll_free: bool = False
) -> dict[str, float]:
    """Angle (degrees) from random attitudes to their nearest label: the floor on
    E_R that pure classification on ``grid`` can reach.

    Attitudes are uniform on SO(3), or with ``roll_free=True`` cameras at
    uniformly random directions with zero roll (what ``m = 1`` datasets such
    as clean-648 contain).

    The search is the one :func:`assign_labels` uses, a ``vmap`` over the
    samples (``lax.map`` in chunks); the grid sets the shape, so sweep levels with a Python loop::

        for name in ["6", "18", "648", "3000", "15000"]:
            print(name, quantisation_error(PoseGrid.preset(name)))
    """
    key = jax.random.key(seed)
    if roll_free:
        d = jax.random.normal(key, (samples, 3))
        q = so3.look_at(d / jnp.linalg.norm(d, axis=-1, keepdims=True))
    else:
        q = so3.random_uniform(key, (samples,))
    _, ang = _nearest_label_attitude(q, grid)
    deg = np.degrees(np.asarray(ang, np.float64))
    return {
        "mean_deg": float(deg.mean()),
        "median_deg": float(np.median(deg)),
        "p99_deg": float(np.percentile(deg, 99)),
        "max_deg": float(deg.max()),
    }
