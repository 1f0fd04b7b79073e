"""Every public function of the pose layer through jax.jit, jax.vmap and jax.grad, at several batch shapes.

For each function: the jitted call equals the plain call; vmap over a leading axis equals the calls one by one;
the gradient of a scalar of its output is finite (also at the singular points: zero rotation, q against itself).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpose.pose import PAPER_CAMERA, PoseGrid, camera, estimate, posegrid, so3, sphere

GRID = PoseGrid((8.0, 10.0), n=12, m=4)


def _quats(key, shape):
    return so3.random_uniform(jax.random.key(key), shape, dtype=jnp.float64)


def _vecs(key, shape, d=3):
    return jax.random.normal(jax.random.key(key), (*shape, d), dtype=jnp.float64)


# name -> (function of arrays, builder of its array arguments for a batch shape, differentiable)
CASES = {
    "so3.normalize": (so3.normalize, lambda s: (2.0 * _quats(0, s),), True),
    "so3.canonicalize": (so3.canonicalize, lambda s: (_quats(1, s),), True),
    "so3.multiply": (so3.multiply, lambda s: (_quats(2, s), _quats(3, s)), True),
    "so3.conjugate": (so3.conjugate, lambda s: (_quats(4, s),), True),
    "so3.rotate": (so3.rotate, lambda s: (_quats(5, s), _vecs(6, s)), True),
    "so3.to_matrix": (so3.to_matrix, lambda s: (_quats(7, s),), True),
    "so3.from_matrix": (so3.from_matrix, lambda s: (so3.to_matrix(_quats(8, s)),), True),
    "so3.from_axis_angle": (so3.from_axis_angle, lambda s: (_vecs(9, s), jnp.ones(s)), True),
    "so3.to_axis_angle": (so3.to_axis_angle, lambda s: (_quats(10, s),), True),
    "so3.from_rotvec": (so3.from_rotvec, lambda s: (_vecs(11, s),), True),
    "so3.as_rotvec": (so3.as_rotvec, lambda s: (_quats(12, s),), True),
    "so3.angle_between": (so3.angle_between, lambda s: (_quats(13, s), _quats(14, s)), True),
    "so3.look_at": (so3.look_at, lambda s: (_vecs(15, s), jnp.full(s, 0.3)), True),
    "so3.mean": (so3.mean, lambda s: (_quats(16, (*s, 5)), jnp.ones((*s, 5))), True),
    "so3.from_xyzw": (so3.from_xyzw, lambda s: (_quats(17, s),), True),
    "so3.as_xyzw": (so3.as_xyzw, lambda s: (_quats(18, s),), True),
    "camera.to_camera": (camera.to_camera, lambda s: (_vecs(19, s), _quats(20, s), _vecs(21, s)), True),
    "camera.project": (
        lambda p, q, t: camera.project(PAPER_CAMERA, p, q, t),
        lambda s: (0.3 * _vecs(22, s), _quats(23, s), jnp.broadcast_to(jnp.array([0.0, 0.0, 5.0]), (*s, 3))),
        True,
    ),
    "sphere.thomson_energy": (sphere.thomson_energy, lambda s: (_vecs(24, (*s, 7)),), True),
    "posegrid.nearest_attitude": (
        lambda q: posegrid.nearest_attitude(q, GRID.attitudes()),
        lambda s: (_quats(25, s),),
        True,
    ),
    "posegrid.nearest_grid_attitude": (
        lambda q: posegrid.nearest_grid_attitude(q, GRID),
        lambda s: (_quats(26, s),),
        True,
    ),
    "posegrid.assign_labels": (
        lambda q, r: posegrid.assign_labels(q, r, GRID),
        lambda s: (_quats(27, s), jnp.full(s, 9.2)),
        False,
    ),
    "estimate.argmax_pose": (
        lambda p: estimate.argmax_pose(p, GRID),
        lambda s: (jax.nn.softmax(_vecs(28, s, GRID.num_labels)),),
        True,
    ),
    "estimate.topk_mean_pose": (
        lambda p: estimate.topk_mean_pose(p, GRID, k=3),
        lambda s: (jax.nn.softmax(_vecs(29, s, GRID.num_labels)),),
        True,
    ),
    "estimate.topk_attitudes": (
        lambda p: estimate.topk_attitudes(p, GRID, k=3),
        lambda s: (jax.nn.softmax(_vecs(32, s, GRID.num_labels)),),
        True,
    ),
    "estimate.topk_attitude_ids": (
        lambda p: estimate.topk_attitude_ids(p, GRID, k=3),
        lambda s: (jax.nn.softmax(_vecs(33, s, GRID.num_labels)),),
        False,
    ),
}

# sphere.thomson_energy takes one point set (n, 3): its batch axes lead that.
SHAPES = [(), (2, 3)]


def _close(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("name", sorted(CASES))
@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: "x".join(map(str, s)) or "scalar")
def test_jit_vmap_grad(name, shape):
    fn, build, differentiable = CASES[name]
    inner = fn  # what one element of the leading axis goes through
    if name == "sphere.thomson_energy":  # one point set per call: its batch axes go through vmap
        for _ in shape[1:]:
            inner = jax.vmap(inner)
        fn = jax.vmap(inner) if shape else inner
    args = build(shape)
    jitted = jax.jit(fn)(*args)
    if not shape:  # the jitted call equals the plain (op-by-op) one
        _close(jitted, fn(*args))
    else:  # vmap over the leading axis equals the calls one by one, and the batched call
        mapped = jax.jit(jax.vmap(inner))(*args)
        one = jax.jit(inner)  # compiled once for every element
        singles = [one(*(a[i] for a in args)) for i in range(shape[0])]
        _close(mapped, jax.tree.map(lambda *xs: jnp.stack(xs), *singles))
        _close(jitted, mapped)
    if differentiable:

        def scalar(*xs):
            out = fn(*xs)
            return sum(
                jnp.sum(jnp.asarray(o, jnp.float64) ** 2)
                for o in jax.tree.leaves(out)
                if jnp.issubdtype(o.dtype, jnp.floating)
            )

        grads = jax.jit(jax.grad(scalar, argnums=tuple(range(len(args)))))(*args)
        for g in grads:
            assert np.all(np.isfinite(np.asarray(g))), f"{name}: non-finite gradient"


@pytest.mark.parametrize(
    "name,args",
    [
        ("as_rotvec", (so3.identity((2,), jnp.float64),)),
        ("to_axis_angle", (so3.identity((2,), jnp.float64),)),
        ("angle_between", (_quats(30, (2,)), _quats(30, (2,)))),
        ("from_rotvec", (jnp.zeros((2, 3)),)),
        ("mean", (jnp.tile(_quats(31, (1, 1)), (2, 4, 1)), jnp.ones((2, 4)))),
    ],
)
def test_gradients_are_finite_at_singular_points(name, args):
    fn = getattr(so3, name)

    def scalar(*xs):
        return sum(jnp.sum(o) for o in jax.tree.leaves(fn(*xs)))

    for g in jax.grad(scalar, argnums=tuple(range(len(args))))(*args):
        assert np.all(np.isfinite(np.asarray(g)))


def test_vmap_over_the_radii_of_a_grid():
    """PoseGrid is a pytree: one compiled search, several grids of the same shape."""
    q = _quats(40, (50,))
    ranges = jnp.linspace(2.0, 13.0, 50)
    radii = jnp.array([[3.0, 5.0, 9.0], [8.0, 10.0, 12.0]])
    got = jax.vmap(lambda r: posegrid.assign_labels(q, ranges, PoseGrid(r, 6, 1)))(radii)
    for row, r in zip(got, radii, strict=True):
        want = posegrid.assign_labels(q, ranges, PoseGrid(tuple(float(x) for x in r), 6, 1))
        np.testing.assert_array_equal(row, want)
    # and a grid passes through jit as an argument
    grid = PoseGrid.preset("18")
    np.testing.assert_array_equal(
        jax.jit(posegrid.assign_labels)(q, ranges, grid), posegrid.assign_labels(q, ranges, grid)
    )


def test_labels_under_a_trace_flag_bad_inputs_with_minus_one():
    q = _quats(41, (4,)).at[1].set(jnp.nan).at[2].set(0.0)
    ranges = jnp.array([9.0, 9.0, 9.0, -1.0])
    got = jax.jit(lambda q, r: posegrid.assign_labels(q, r, GRID))(q, ranges)
    assert got[0] >= 0 and list(np.asarray(got[1:])) == [-1, -1, -1]


def test_a_grid_first_used_inside_jit_works(tmp_path, monkeypatch):
    """A grid whose sphere points and attitudes are computed for the first time inside a trace (its constants
    are evaluated then, not traced)."""
    monkeypatch.setenv("JAXPOSE_CACHE", str(tmp_path))
    posegrid.clear_caches()
    grid = PoseGrid((8.0,), n=14, m=3)  # a shape no other test uses
    q = _quats(50, (5,))
    got = jax.jit(lambda q: posegrid.assign_labels(q, 8.0, grid))(q)
    np.testing.assert_array_equal(got, posegrid.assign_labels(q, 8.0, grid))
