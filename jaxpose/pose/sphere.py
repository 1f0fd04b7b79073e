"""Camera locations on a sphere: the Thomson problem, icospheres, ``sphere_points``.

The paper ("Synthetic Dataset Creation") spreads n camera locations by
minimising the Thomson energy ``E = sum_{i<j} 1 / |x_i - x_j|`` with gradient
descent, and grows a small relaxed mesh by successive subdivision.

The solver follows jax-md: :func:`thomson_descent` returns ``(init_fn,
step_fn)`` over a frozen, pytree-registered :class:`DescentState`; each step
is a Riemannian gradient step (tangent gradient, then a retraction that
normalises the points back onto the unit sphere) with a Barzilai-Borwein
step length; :func:`relax` runs it inside one ``jit`` with a ``lax``
while-loop, and :func:`solve` runs restarts side by side with ``vmap``.

Energies and gradients are evaluated in row blocks (``lax.map``) and through
``|x_i - x_j|^2 = |x_i|^2 + |x_j|^2 - 2 x_i . x_j``, so memory grows as
``block * n`` (blocks of at most 32 MiB) and no ``n x n x 3`` array is ever
built: relaxing n = 10242 peaks at about 0.4 GiB of process memory.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from jaxpose._files import atomic_save_npy, cache_dir, checksum_holds, record_checksum

__all__ = [
    "DescentState",
    "icosphere",
    "icosphere_level",
    "relax",
    "solve",
    "solve_many",
    "sphere_points",
    "subdivide",
    "thomson_descent",
    "thomson_energy",
    "thomson_energy_and_grad",
]

_BLOCK_ELEMENTS = 1 << 22  # rows x columns of one block of pair terms (32 MiB in float64)


def _block_rows(n: int) -> int:
    return max(1, min(n, _BLOCK_ELEMENTS // max(n, 1)))


def _check_count(n, what: str) -> None:
    if isinstance(n, bool) or int(n) != n or n < 2:
        raise ValueError(f"{what} needs an integer n >= 2 points, got n={n!r}")


def _check_points(x: Array) -> None:
    if x.ndim != 2 or x.shape[-1] != 3 or x.shape[0] < 2:
        raise ValueError(f"points must have shape (n, 3) with n >= 2, got {x.shape}")


def _pair_terms(x: Array, count: Array | int | None = None) -> tuple[Array, Array]:
    """Blockwise energy ``sum_{i<j} 1/d_ij`` and its gradient ``-sum_j (x_i - x_j) / d_ij^3``.

    Only the first ``count`` points take part (default: all): the rest are
    padding, with zero energy and zero gradient, so problems of several sizes
    share one compiled shape.
    """
    n = x.shape[0]
    count = n if count is None else count
    b = _block_rows(n)
    nb = -(-n // b)
    sq = jnp.sum(x * x, axis=-1)
    xp = jnp.pad(x, ((0, nb * b - n), (0, 0)))
    rows = jnp.arange(nb * b).reshape(nb, b)
    cols = jnp.arange(n)

    def block(args):
        xb, idx = args
        d2 = jnp.sum(xb * xb, -1)[:, None] + sq[None, :] - 2.0 * (xb @ x.T)
        valid = (idx[:, None] != cols[None, :]) & (idx[:, None] < count) & (cols[None, :] < count)
        d2 = jnp.where(valid, jnp.maximum(d2, jnp.finfo(x.dtype).tiny), 1.0)
        inv = jnp.where(valid, jax.lax.rsqrt(d2), 0.0)
        w = inv * inv * inv
        grad = -(xb * jnp.sum(w, -1, keepdims=True) - w @ x)
        return jnp.sum(inv, -1), grad

    e_rows, grads = jax.lax.map(block, (xp.reshape(nb, b, 3), rows))
    return 0.5 * jnp.sum(e_rows), grads.reshape(-1, 3)[:n]


def thomson_energy_and_grad(points: Float[ArrayLike, "n 3"]) -> tuple[Float[Array, ""], Float[Array, "n 3"]]:
    """Energy ``sum_{i<j} 1/|x_i - x_j|`` and its Euclidean gradient, in one blockwise pass."""
    x = jnp.asarray(points)
    _check_points(x)
    return _pair_terms(x)


@jax.custom_vjp
def _energy(x: Array) -> Array:
    return thomson_energy_and_grad(x)[0]


_energy.defvjp(lambda x: thomson_energy_and_grad(x), lambda g, ct: (ct * g,))


def thomson_energy(points: Float[ArrayLike, "n 3"]) -> Float[Array, ""]:
    """Thomson energy ``sum_{i<j} 1/|x_i - x_j|`` of ``(n, 3)`` points (the paper's equation 1).

    Differentiable: ``jax.grad`` returns the analytic gradient (custom VJP).
    """
    x = jnp.asarray(points)
    _check_points(x)
    return _energy(x)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DescentState:
    """State of the Riemannian Barzilai-Borwein descent on the sphere."""

    points: Float[Array, "n 3"]
    count: Array  # points taking part; the rest are padding
    energy: Float[Array, ""]
    grad: Float[Array, "n 3"]  # tangent (Riemannian) gradient
    step_size: Float[Array, ""]
    iteration: Array


def _tangent(x: Array, g: Array) -> Array:
    return g - jnp.sum(g * x, -1, keepdims=True) * x


def _retract(x: Array) -> Array:
    return x / jnp.linalg.norm(x, axis=-1, keepdims=True)


def thomson_descent(max_move: float = 0.1):
    """Factory of ``(init_fn, step_fn)`` for gradient descent on the unit sphere.

    ``step_fn`` moves along the negative tangent gradient with a
    Barzilai-Borwein step length, capped so that no point moves more than
    ``max_move`` times the mean point spacing, then retracts onto the sphere.
    """

    def init_fn(points: Float[ArrayLike, "n 3"], count: Array | int | None = None) -> DescentState:
        x = _retract(jnp.asarray(points))
        _check_points(x)
        count = jnp.asarray(x.shape[0] if count is None else count, jnp.int32)
        e, g = _pair_terms(x, count)
        gt = _tangent(x, g)
        spacing = jnp.sqrt(4.0 * jnp.pi / count)
        alpha = 0.1 * spacing / jnp.maximum(jnp.max(jnp.linalg.norm(gt, axis=-1)), 1e-30)
        return DescentState(x, count, e, gt, alpha.astype(x.dtype), jnp.zeros((), jnp.int32))

    def step_fn(state: DescentState) -> DescentState:
        x, gt, alpha = state.points, state.grad, state.step_size
        spacing = jnp.sqrt(4.0 * jnp.pi / state.count)
        gmax = jnp.maximum(jnp.max(jnp.linalg.norm(gt, axis=-1)), 1e-300)
        alpha = jnp.minimum(alpha, max_move * spacing / gmax)
        x_new = _retract(x - alpha * gt)
        e_new, g_new = _pair_terms(x_new, state.count)
        gt_new = _tangent(x_new, g_new)
        s = (x_new - x).reshape(-1)
        y = (gt_new - gt).reshape(-1)
        sy = jnp.abs(jnp.dot(s, y))
        bb = jnp.where(sy > 0, jnp.dot(s, s) / jnp.where(sy > 0, sy, 1.0), 2.0 * alpha)
        return DescentState(x_new, state.count, e_new, gt_new, bb, state.iteration + 1)

    return init_fn, step_fn


@functools.partial(jax.jit, static_argnames=("max_steps",))
def relax(
    points: Float[ArrayLike, "n 3"],
    max_steps: int = 2000,
    gtol: float = 1e-7,
    count: Array | int | None = None,
) -> DescentState:
    """Descend from ``points`` until the largest tangent force is below ``gtol``
    times the energy per point, or ``max_steps`` steps, all in one ``jit``.

    ``count`` (optional, may be traced) relaxes only the first ``count``
    points and leaves the rest as padding.
    """
    init_fn, step_fn = thomson_descent()
    state = init_fn(points, count)

    def cond(s: DescentState):
        fmax = jnp.max(jnp.linalg.norm(s.grad, axis=-1))
        return (s.iteration < max_steps) & (fmax > gtol * s.energy / s.count)

    return jax.lax.while_loop(cond, step_fn, state)


@functools.partial(jax.jit, static_argnames=("n_pad", "restarts", "max_steps"))
def _solve(seed, counts, n_pad: int, restarts: int, max_steps: int, gtol: float) -> DescentState:
    """Relax ``restarts`` random starts for every count in ``counts``: states batched ``(len(counts), restarts)``."""
    dtype = jnp.zeros(()).dtype  # float64 when x64 is enabled

    def one(count, r):
        key = jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), count), r)
        start = _retract(jax.random.normal(key, (n_pad, 3), dtype))
        return relax(start, max_steps=max_steps, gtol=gtol, count=count)

    per_count = jax.vmap(one, in_axes=(None, 0))
    return jax.vmap(per_count, in_axes=(0, None))(counts, jnp.arange(restarts))


def _check_solve_args(ns, restarts: int) -> None:
    for n in ns:
        _check_count(n, "the Thomson problem")
    if restarts < 1:
        raise ValueError(f"restarts must be >= 1, got {restarts}")


def solve(
    n: int, seed: int = 0, restarts: int = 8, max_steps: int = 4000, gtol: float = 1e-7
) -> tuple[np.ndarray, float, DescentState]:
    """Thomson problem for ``n`` points: ``restarts`` random starts relaxed side by
    side (``vmap``), the lowest energy kept.

    Returns ``(points, energy, states)``: the best configuration ``(n, 3)``, its
    energy, and the final states of all restarts (batched over restarts).
    """
    _check_solve_args([n], restarts)
    states = _solve(seed, jnp.array([n], jnp.int32), int(n), restarts, max_steps, gtol)
    states = jax.tree.map(lambda a: a[0], states)
    best = int(jnp.argmin(states.energy))
    return np.asarray(states.points[best]), float(states.energy[best]), states


def solve_many(
    ns, seed: int = 0, restarts: int = 8, max_steps: int = 4000, gtol: float = 1e-7
) -> tuple[list[np.ndarray], np.ndarray, DescentState]:
    """Several Thomson problems at once: every n in ``ns`` is padded to ``max(ns)``
    points (padding takes no part), so one compiled program relaxes
    ``len(ns) x restarts`` starts side by side.

    Returns ``(points, energies, states)``: the best configuration of each n,
    their energies ``(len(ns),)``, and all final states ``(len(ns), restarts)``.
    """
    ns = [int(n) for n in ns]
    _check_solve_args(ns, restarts)
    states = _solve(seed, jnp.array(ns, jnp.int32), max(ns), restarts, max_steps, gtol)
    energies = np.asarray(states.energy)
    best = energies.argmin(axis=1)
    pts = [np.asarray(states.points[i, b, :n]) for i, (b, n) in enumerate(zip(best, ns, strict=True))]
    return pts, energies[np.arange(len(ns)), best], states


def icosphere_level(n: int) -> int | None:
    """Subdivision level k with ``10 * 4**k + 2 == n``, or ``None``."""
    k = 0
    while 10 * 4**k + 2 < n:
        k += 1
    return k if 10 * 4**k + 2 == n else None


#: The icosahedron: 12 unit vertices (cyclic permutations of (0, +-1, +-phi), normalised) and 20 faces, in the
#: order trimesh uses, so sphere points and every label index built on them stay what they were.
_PHI = (1.0 + math.sqrt(5.0)) / 2.0
_ICOSAHEDRON_VERTICES = np.array(
    [
        [-1, _PHI, 0], [1, _PHI, 0], [-1, -_PHI, 0], [1, -_PHI, 0],
        [0, -1, _PHI], [0, 1, _PHI], [0, -1, -_PHI], [0, 1, -_PHI],
        [_PHI, 0, -1], [_PHI, 0, 1], [-_PHI, 0, -1], [-_PHI, 0, 1],
    ]
)  # fmt: skip
_ICOSAHEDRON_FACES = np.array(
    [
        [0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
        [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
        [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
        [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1],
    ]
)  # fmt: skip


def subdivide(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split every triangle into four at its edge midpoints, projected onto the sphere.

    The old vertices keep their indices; one midpoint per edge follows, edges sorted by (higher index, lower
    index); each face ``(a, b, c)`` becomes ``(a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca)``."""
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    edges = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)  # ab, bc, ca of every face
    # sorted by (higher, lower) index: the order trimesh's row hash gives, so the points keep their indices
    unique, inverse = np.unique(edges[:, ::-1], axis=0, return_inverse=True)
    mid = v[unique].mean(axis=1)
    ab, bc, ca = (inverse.reshape(-1, 3) + len(v)).T
    a, b, c = f.T
    new_faces = np.stack([a, ab, ca, ab, b, bc, ca, bc, c, ab, bc, ca], axis=-1).reshape(-1, 3)
    new_v = np.concatenate([v, mid])
    return new_v / np.linalg.norm(new_v, axis=-1, keepdims=True), new_faces


def icosphere(level: int) -> tuple[np.ndarray, np.ndarray]:
    """The icosahedron subdivided ``level`` times: ``10 * 4**level + 2`` unit vertices."""
    if level < 0:
        raise ValueError(f"level must be >= 0, got {level}")
    v = _ICOSAHEDRON_VERTICES / np.linalg.norm(_ICOSAHEDRON_VERTICES, axis=-1, keepdims=True)
    f = _ICOSAHEDRON_FACES.copy()
    for _ in range(level):
        v, f = subdivide(v, f)
    return v, f


def _fibonacci(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)


_SPHERE_POINTS_VERSION = 1  # bump when the recipe below changes


def sphere_points(n: int, seed: int = 0, cache: bool = True) -> np.ndarray:
    """Exactly ``n`` well-spread unit vectors, ``(n, 3)`` float64, deterministic.

    - ``n = 10 * 4**k + 2`` (12, 42, 162, 642, 2562, 10242): the paper's
      recipe: the icosahedron, relaxed, then subdivided and relaxed again at
      every level until n points exist (``seed`` is not used).
    - ``n <= 256`` otherwise: the best of 8 random starts (:func:`solve`).
    - larger n otherwise (e.g. 500, 1601): a Fibonacci spiral, turned by a
      random rotation drawn from ``seed``, then relaxed.

    The label grids' own n = 6 and n = 60 (seed 0) are pinned
    (:mod:`jaxpose.pose._pinned`): n = 6's restarts tie to the last digit, so
    the one the minimum picked, and with it every label of levels 6 and 18,
    depended on the machine. (Elsewhere a tie among restarts is still broken
    by the lowest energy as computed: a dataset's camera locations are stored
    with it, its labels are what a checkpoint predicts.)

    Always computed in float64, whatever ``jax_enable_x64`` says, and kept in
    memory and (``cache=True``) under ``$JAXPOSE_CACHE/sphere`` (the first
    n = 10242 takes seconds: ``bench/bench_sphere_points.py``).
    """
    _check_count(n, "sphere_points")
    from jaxpose.pose._pinned import PINNED

    if (int(n), int(seed)) in PINNED:
        return np.array(PINNED[int(n), int(seed)], np.float64)
    return _sphere_points_cached(int(n), int(seed), bool(cache)).copy()


@functools.lru_cache(maxsize=32)
def _sphere_points_cached(n: int, seed: int, cache: bool) -> np.ndarray:
    path = None
    if cache:
        path = cache_dir("sphere") / f"points_n{n}_seed{seed}_v{_SPHERE_POINTS_VERSION}.npy"
        if path.exists():
            try:
                pts = np.load(path)
                if pts.shape == (n, 3) and np.all(np.isfinite(pts)) and checksum_holds(path):
                    return pts
            except (OSError, ValueError):
                pass  # unreadable cache entry: recompute and overwrite it
    with jax.ensure_compile_time_eval(), jax.enable_x64(True):  # computed now, also when asked inside a trace
        pts = _compute_sphere_points(n, seed)
    if path is not None:
        atomic_save_npy(path, pts)
        record_checksum(path)
    return pts


def _compute_sphere_points(n: int, seed: int) -> np.ndarray:
    level = icosphere_level(n)
    if level is not None:
        v, f = icosphere(0)
        v = np.asarray(relax(jnp.asarray(v)).points)
        for _ in range(level):
            v, f = subdivide(v, f)
            v = np.asarray(relax(jnp.asarray(v)).points)
        return v.astype(np.float64)
    if n <= 256:
        return solve(n, seed=seed, restarts=8)[0].astype(np.float64)
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    start = _fibonacci(n) @ q.T
    return np.asarray(relax(jnp.asarray(start)).points, np.float64)
