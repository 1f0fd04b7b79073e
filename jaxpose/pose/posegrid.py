"""Pose labels: the discretised pose space and Algorithm 1 of the paper.

A :class:`PoseGrid` is ``len(radii)`` spheres of ``n`` camera locations
(:func:`jaxpose.pose.sphere.sphere_points`) with ``m`` boresight rolls each. Every
label is a camera on a sphere looking at the target centre: attitude
``q(R_BC) = so3.look_at(p, roll)`` and translation ``t_BC = (0, 0, r)``.

Rolls are ``360 k / m`` degrees, ``k = 0..m-1`` (the paper's "m - 1
intervals" would count 0 and 360 twice; see ``docs/paper_readings.md``). Label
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

from jaxpose.pose import so3
from jaxpose.pose.sphere import sphere_points

__all__ = [
    "PRESETS",
    "LabelPoses",
    "PoseGrid",
    "assign_labels",
    "candidate_table",
    "clear_caches",
    "nearest_attitude",
    "nearest_grid_attitude",
    "grid_floors",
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
    (:func:`jaxpose.pose.sphere.sphere_points`). A pytree whose leaves are the radii (``n``, ``m`` and ``seed``
    set shapes, so they are static): a grid passes through ``jax.jit``, and ``jax.vmap`` runs over radii, e.g.
    ``jax.vmap(lambda r: assign_labels(q, ranges, PoseGrid(r, 60, 10)))(radii_batch)``. Radii that are traced
    are taken as they are (checked only when concrete; they must still be increasing).
    """

    radii: tuple[float, ...]
    n: int
    m: int = 1
    seed: int = 0

    def __post_init__(self):
        for name, value, least in (("n", self.n, 2), ("m", self.m, 1)):
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < least:
                raise ValueError(f"PoseGrid {name} must be an integer >= {least}, got {value!r}")
        object.__setattr__(self, "n", int(self.n))
        object.__setattr__(self, "m", int(self.m))
        radii = self.radii
        if isinstance(radii, jax.core.Tracer) or (
            isinstance(radii, tuple | list) and any(isinstance(r, jax.core.Tracer) for r in radii)
        ):
            radii = jnp.asarray(radii)
            if radii.ndim != 1 or radii.shape[0] < 1:
                raise ValueError(f"PoseGrid radii must be one range or a 1-d list of ranges, got shape {radii.shape}")
            object.__setattr__(self, "radii", radii)
            return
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
        object.__setattr__(self, "radii", radii)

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


def _grid_flatten(grid: PoseGrid):
    return (grid.radii,), (grid.n, grid.m, grid.seed)


def _grid_unflatten(aux, children) -> PoseGrid:
    # Leaves may be tracers, batched or placeholder objects: rebuilt as they are, without the checks.
    grid = object.__new__(PoseGrid)
    for name, value in zip(("radii", "n", "m", "seed"), (*children, *aux), strict=True):
        object.__setattr__(grid, name, value)
    return grid


jax.tree_util.register_pytree_node(PoseGrid, _grid_flatten, _grid_unflatten)


PRESETS: dict[str, PoseGrid] = {
    "6": PoseGrid((3.0,), 6, 1),
    "18": PoseGrid((3.0, 5.0, 9.0), 6, 1),
    "648": PoseGrid((8.0, 9.0, 10.0, 11.0), 162, 1),
    "3000": PoseGrid((8.0, 9.0, 10.0, 11.0, 12.0), 60, 10),
    "15000": PoseGrid((8.0, 9.0, 10.0, 11.0, 12.0), 300, 10),
}


def clear_caches() -> None:
    """Forget the grids' attitudes and the sphere points held in memory (the next use computes them again, or reads
    the sphere points from the disk cache): frees the memory, and makes a grid's first use a first use again."""
    from jaxpose.pose.sphere import _sphere_points_cached

    _attitudes.cache_clear()
    _sphere_points_cached.cache_clear()


@functools.lru_cache(maxsize=32)
def _attitudes(n: int, m: int, seed: int) -> np.ndarray:
    pts = sphere_points(n, seed)
    rolls = 2.0 * np.pi * np.arange(m) / m
    # Constants, also when first asked inside a trace; one compiled call, not an eager compile per operation
    with jax.ensure_compile_time_eval(), jax.enable_x64(True):
        q = jax.jit(so3.look_at)(np.repeat(pts, m, axis=0), np.tile(rolls, n))
        return np.asarray(q, np.float64)


def _flat_map(kernel, q: Array, chunk: int, *extra):
    """``kernel(q (B, 4), *extra)`` over the flattened leading axes of ``q`` in chunks of ``chunk`` rows (memory
    ``chunk * A`` whatever the batch), results reshaped back to ``q.shape[:-1]``."""
    batch = q.shape[:-1]
    flat = q.reshape(-1, 4)
    count = flat.shape[0]
    if count <= chunk:
        outs = kernel(flat, *extra)
    else:
        pad = -count % chunk
        padded = jnp.concatenate([flat, jnp.ones((pad, 4), flat.dtype)]).reshape(-1, chunk, 4)
        outs = jax.lax.map(lambda qc: kernel(qc, *extra), padded)
        outs = tuple(o.reshape(-1)[:count] for o in outs)
    return tuple(o.reshape(batch) for o in outs)


def _check_quaternions(q: Array) -> None:
    if q.ndim < 1 or q.shape[-1] != 4:
        raise ValueError(f"q must have shape (*batch, 4), got {q.shape}")


@functools.partial(jax.jit, static_argnames=("chunk",))
def nearest_attitude(
    q: Float[ArrayLike, "*batch 4"], attitudes: Float[ArrayLike, "A 4"], chunk: int = 4096
) -> tuple[Int[Array, " *batch"], Float[Array, " *batch"]]:
    """Index of the nearest of any set of ``attitudes`` (smallest rotation angle, by brute force) and that angle
    (rad), for each of ``q``.

    Smallest angle is largest ``|<q, a>|``; ties go to the lowest index, as the strict ``<`` of Algorithm 1 does.
    For a :class:`PoseGrid`'s own attitudes :func:`nearest_grid_attitude` is faster.
    """
    q = jnp.asarray(q)
    _check_quaternions(q)
    a = so3.normalize(jnp.asarray(attitudes, q.dtype))

    def kernel(qc, a):
        d = jnp.abs(so3.normalize(qc) @ a.T)
        i = jnp.argmax(d, axis=-1)
        return i.astype(jnp.int32), _angle_from_dot(jnp.take_along_axis(d, i[:, None], axis=-1)[:, 0])

    return _flat_map(kernel, q, chunk, a)


def _angle_from_dot(dot: Array) -> Array:
    """Rotation angle between unit quaternions from ``|<q1, q2>|``."""
    return 2.0 * jnp.arccos(jnp.clip(dot, 0.0, 1.0))


def _best_of(dots: Array, index: Array) -> tuple[Array, Array]:
    """Per row, the largest of ``dots`` (B, C) and its ``index`` (B, C); ties go to the lowest index."""
    top = jnp.max(dots, axis=-1, keepdims=True)
    big = jnp.iinfo(jnp.int32).max
    return jnp.min(jnp.where(dots == top, index, big), axis=-1), top[:, 0]


#: Attitudes of a grid without a table up to which the search is an unrolled running best (beyond: one reduction;
#: the unrolled loop runs faster, the reduction compiles faster).
_UNROLLED = 64

#: Bins per cube face of the boresight lookup table (6 * 24**2 = 3456 cells, each about 3 degrees across).
_CUBE_BINS = 24


def _cube_directions(face_axis, face_sign, u, v) -> np.ndarray:
    """Unit directions of cube-face coordinates ``(u, v)`` in [-1, 1] on the face ``face_sign * e_axis``."""
    x = np.zeros((*np.shape(u), 3))
    others = [a for a in range(3) if a != face_axis]
    x[..., face_axis], x[..., others[0]], x[..., others[1]] = face_sign, u, v
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _cube_cells(bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Centres (6 bins^2, 3) and angular radii (rad) of the cells of a cube map, in :func:`_cube_cell` order."""
    mid = (np.arange(bins) + 0.5) / bins * 2 - 1
    edge = np.arange(bins + 1) / bins * 2 - 1
    iu, iv = np.meshgrid(np.arange(bins), np.arange(bins), indexing="ij")
    centres, radii = [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            c = _cube_directions(axis, sign, mid[iu], mid[iv])
            # the farthest point of a cell from its centre lies on its boundary: corners and edge midpoints
            rim = [(edge[iu + a], edge[iv + b]) for a in (0, 1) for b in (0, 1)]
            rim += [(edge[iu + a], mid[iv]) for a in (0, 1)] + [(mid[iu], edge[iv + b]) for b in (0, 1)]
            r = np.max(
                [np.arccos(np.clip(np.sum(c * _cube_directions(axis, sign, u, v), -1), -1, 1)) for u, v in rim], 0
            )
            centres.append(c.reshape(-1, 3))
            radii.append(r.reshape(-1))
    return np.concatenate(centres), np.concatenate(radii)


def _cube_cell(b: Array, bins: int) -> Array:
    """Cell index of directions ``b`` (..., 3): face (axis, sign), then the bins of the other two coordinates
    (selects, not gathers: this runs once per image)."""
    a = jnp.abs(b)
    on0 = (a[..., 0] >= a[..., 1]) & (a[..., 0] >= a[..., 2])
    on1 = ~on0 & (a[..., 1] >= a[..., 2])
    on2 = ~on0 & ~on1
    axis = jnp.where(on0, 0, jnp.where(on1, 1, 2))
    major = jnp.where(on0, b[..., 0], jnp.where(on1, b[..., 1], b[..., 2]))
    first = jnp.where(on0, b[..., 1], b[..., 0])  # the lower of the two other axes
    second = jnp.where(on2, b[..., 1], b[..., 2])  # the higher
    scale = 1.0 / jnp.abs(major)
    iu = jnp.clip(jnp.floor((first * scale + 1) * (bins / 2)).astype(jnp.int32), 0, bins - 1)
    iv = jnp.clip(jnp.floor((second * scale + 1) * (bins / 2)).astype(jnp.int32), 0, bins - 1)
    return ((axis * 2 + (major < 0)) * bins + iu) * bins + iv


@functools.lru_cache(maxsize=32)
def candidate_table(n: int, m: int, seed: int) -> np.ndarray | None:
    """For each cube-map cell of image boresight directions, the sphere points that can hold the nearest label
    (``(cells, K)`` int32, padded with the cell's first point), or None where pruning cannot pay (m = 1, or
    candidates for more than half the points).

    A label's boresight is ``-p_j``. For an image boresight ``b`` in a cell of centre ``c`` and radius
    ``rho``, the angle ``beta_j`` between ``b`` and ``-p_j`` is within ``rho`` of its value at ``c``. The
    best roll of a point reaches ``A_j cos(pi / 2m)``, ``A_j = cos(beta_j / 2)`` bounds every roll of it
    (see :func:`_grid_kernel`), so a point with ``cos(max(beta_j(c) - rho, 0) / 2) <
    cos((beta_min(c) + rho) / 2) cos(pi / 2m)`` can never win anywhere in the cell; every other point is kept.
    """
    if m == 1:
        return None
    centres, radii = _cube_cells(_CUBE_BINS)
    bore = -sphere_points(n, seed)
    rho = radii[:, None] * (1 + 1e-4) + 1e-5  # room for the rounding of b and of the cell search
    rows, width = [], 0
    for s in range(0, len(centres), 256):  # memory 256 * n
        beta = np.arccos(np.clip(centres[s : s + 256] @ bore.T, -1.0, 1.0))
        r = rho[s : s + 256]
        keep = np.cos(np.maximum(beta - r, 0) / 2) >= np.cos((beta.min(1, keepdims=True) + r) / 2) * math.cos(
            math.pi / (2 * m)
        )
        for b, k in zip(beta, keep, strict=True):
            js = np.flatnonzero(k)
            rows.append(js[np.argsort(b[js], kind="stable")])
            width = max(width, len(js))
    if 2 * width > n:
        return None
    table = np.empty((len(rows), width), np.int32)
    for i, js in enumerate(rows):
        table[i, : len(js)], table[i, len(js) :] = js, js[0]
    return table


def _boresight_partners(base: Array) -> Array:
    """``(-p_z, -p_y, p_x, p_w)`` of each base attitude ``p``: ``<q, that> = d_z`` of ``d = q * conj(p)``."""
    return jnp.stack([-base[:, 3], -base[:, 2], base[:, 1], base[:, 0]], axis=-1)


def _grid_kernel(q: Array, base: Array, table: Array | None, packed: Array | None, m: int) -> tuple[Array, Array]:
    """Nearest of the ``n * m`` attitudes ``look_at(p_j, 2 pi k / m)`` for a batch ``q`` (B, 4).

    A roll turns a label about the camera boresight: ``q_jk = qz(-phi_k) * q_j`` with ``q_j = base[j]`` (roll 0).
    With ``d = q * conj(q_j)``, ``<q, q_jk> = d_w cos(phi_k / 2) - d_z sin(phi_k / 2)``, so every roll of a
    sphere point costs two products once ``d_w = <q, q_j>`` and ``d_z`` are known. And ``A_j = |(d_w, d_z)| =
    cos(beta_j / 2)``, ``beta_j`` the angle between the image's and the label's boresight directions, bounds
    every roll's ``|dot|`` (the attitude angle bounds the direction angle), while the best roll of the point of
    largest ``A`` reaches at least ``A_max cos(pi / 2m)``. :func:`candidate_table` turns that bound into a
    short list of points per cell of boresight directions: an image looks up its cell and searches the rolls
    of those points only. Without a table (m = 1, or a grid where pruning cannot pay) every point is searched.
    """
    qn = so3.normalize(q)
    if table is None:
        pz = _boresight_partners(base)
        j = jnp.broadcast_to(jnp.arange(base.shape[0], dtype=jnp.int32), (qn.shape[0], base.shape[0]))
        if base.shape[0] * m > _UNROLLED:  # a large grid without a table: one reduction over every attitude
            dw, dz = qn @ base.T, qn @ pz.T  # (B, n)
            half = jnp.pi * jnp.arange(m, dtype=qn.dtype) / m  # phi_k / 2
            dots = jnp.abs(dw[..., None] * jnp.cos(half) - dz[..., None] * jnp.sin(half)).reshape(qn.shape[0], -1)
            idx, dot = _best_of(dots, (j[..., None] * m + jnp.arange(m, dtype=jnp.int32)).reshape(dots.shape))
            return idx.astype(jnp.int32), _angle_from_dot(dot)
        cand = jnp.broadcast_to(jnp.concatenate([base, pz], axis=-1), (qn.shape[0], base.shape[0], 8))
    else:
        w, x, y, z = jnp.moveaxis(qn, -1, 0)
        boresight = jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1)  # R^T e_z
        cell = _cube_cell(boresight, _CUBE_BINS)
        j, cand = table[cell], packed[cell]  # (B, K) point indices; (B, K, 8) their q_j and (-p_z, -p_y, p_x, p_w)
    # A running best over the K candidates and their m rolls, unrolled: XLA fuses it into one loop over the
    # images (a reduction over a short minor axis runs several times slower on a CPU).
    best_dot = jnp.full(qn.shape[0], -1.0, qn.dtype)
    best_label = jnp.zeros(qn.shape[0], jnp.int32)
    for c in range(j.shape[1]):
        dw = sum(qn[:, i] * cand[:, c, i] for i in range(4))
        dz = sum(qn[:, i] * cand[:, c, 4 + i] for i in range(4))
        for k in range(m):
            dot = jnp.abs(dw * math.cos(math.pi * k / m) - dz * math.sin(math.pi * k / m)) if m > 1 else jnp.abs(dw)
            label = j[:, c] * m + k
            better = (dot > best_dot) | ((dot == best_dot) & (label < best_label))  # ties: the lowest label
            best_dot, best_label = jnp.where(better, dot, best_dot), jnp.where(better, label, best_label)
    return best_label, _angle_from_dot(best_dot)


def _pack(base: Array, table: Array | None) -> Array | None:
    """Each cell's candidate attitudes and their boresight-turned partners, ``(cells, K, 8)``: one gather a image."""
    if table is None:
        return None
    pz = _boresight_partners(base)
    return jnp.concatenate([base[table], pz[table]], axis=-1)


def _nearest_grid_arrays(q: Array, base: Array, table: Array | None, m: int, chunk: int) -> tuple[Array, Array]:
    packed = _pack(base, table)
    return _flat_map(lambda qc, b, t, pk: _grid_kernel(qc, b, t, pk, m), q, chunk, base, table, packed)


_nearest_grid = jax.jit(_nearest_grid_arrays, static_argnames=("m", "chunk"))


@functools.partial(jax.jit, static_argnames=("m", "chunk"))
def _assign(q, ranges, radii, base, table, m: int, chunk: int) -> Array:
    att_idx, _ = _nearest_grid_arrays(q, base, table, m, chunk)
    r_idx = _nearest_range_index(ranges, radii)
    norm2 = jnp.sum(q * q, axis=-1)  # NaN or inf for a non-finite quaternion, 0 for a zero one
    valid = jnp.isfinite(ranges) & (ranges > 0) & jnp.isfinite(norm2) & (norm2 > 0)
    return jnp.where(valid, r_idx * (base.shape[0] * m) + att_idx, -1)


def _grid_arrays(grid: PoseGrid, dtype) -> tuple[Array, Array | None]:
    base = jnp.asarray(grid.attitudes()[:: grid.m], dtype)  # roll 0 of every sphere point
    table = candidate_table(grid.n, grid.m, grid.seed)
    return base, None if table is None else jnp.asarray(table)


def nearest_grid_attitude(
    q: Float[ArrayLike, "*batch 4"], grid: PoseGrid, chunk: int = 131072
) -> tuple[Int[Array, " *batch"], Float[Array, " *batch"]]:
    """Index within one sphere (``point * m + roll``) and angle (rad) of each attitude's nearest label attitude
    on ``grid``, without visiting all ``n * m`` of them (see :func:`_grid_kernel`). Ties go to the lowest index."""
    q = jnp.asarray(q)
    _check_quaternions(q)
    base, table = _grid_arrays(grid, q.dtype)
    return _nearest_grid(q, base, table, grid.m, chunk)


def _nearest_range_index(ranges: Array, radii: Array) -> Array:
    """Index of the nearest of increasing ``radii`` (ties to the smaller): how many midpoints lie below."""
    mids = (radii[1:] + radii[:-1]) / 2
    return jnp.sum(ranges[..., None] > mids, axis=-1, dtype=jnp.int32)


def assign_labels(
    q: Float[ArrayLike, "*batch 4"], ranges: Float[ArrayLike, " *batch"], grid: PoseGrid, chunk: int = 131072
) -> Int[Array, " *batch"]:
    """Algorithm 1, vectorised: the label of each image ``(q, range)`` on ``grid``.

    ``q`` are image attitudes ``q(R_BC)`` with any leading batch axes, ``ranges`` their ``|t_BC|`` in metres
    (broadcast against them; a scalar is fine). Off-grid ranges take the nearest grid range (ties to the smaller
    radius). A pure array function: it composes with ``jax.jit`` and ``jax.vmap`` (also over a grid's radii:
    ``PoseGrid`` is a pytree). Concrete ranges that are not finite and > 0 are refused with ``ValueError``;
    under a trace such an image, or a zero or non-finite quaternion, gets the label -1.
    """
    q = jnp.asarray(q)
    _check_quaternions(q)
    ranges = jnp.broadcast_to(jnp.asarray(ranges, q.dtype), q.shape[:-1])
    if not isinstance(ranges, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(ranges) & (ranges > 0))):
        raise ValueError("ranges must be finite and > 0 m")
    base, table = _grid_arrays(grid, q.dtype)
    return _assign(q, ranges, jnp.asarray(grid.radii, q.dtype), base, table, grid.m, chunk)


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
    _, ang = nearest_grid_attitude(q, grid)
    deg = np.degrees(np.asarray(ang, np.float64))
    return {
        "mean_deg": float(deg.mean()),
        "median_deg": float(np.median(deg)),
        "p99_deg": float(np.percentile(deg, 99)),
        "max_deg": float(deg.max()),
    }


def grid_floors(name: str | int, samples: int = 100_000, seed: int = 0) -> dict:
    """One row of ``jaxpose grids``: preset ``name``'s shape (labels, radii, n, m) and its E_R floors from
    :func:`quantisation_error`: the mean and maximum over uniform attitudes, and the mean over roll-0 ones."""
    grid = PoseGrid.preset(name)
    uniform = quantisation_error(grid, samples=samples, seed=seed)
    roll_free = quantisation_error(grid, samples=samples, seed=seed, roll_free=True)
    return {
        "level": str(name),
        "labels": grid.num_labels,
        "radii_m": [float(r) for r in grid.radii],
        "n": grid.n,
        "m": grid.m,
        "floor_uniform_mean_deg": uniform["mean_deg"],
        "floor_uniform_max_deg": uniform["max_deg"],
        "floor_roll0_mean_deg": roll_free["mean_deg"],
    }
