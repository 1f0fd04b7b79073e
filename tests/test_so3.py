import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from scipy.stats import kstest

from jaxpose.pose import so3

RNG = np.random.default_rng(0)


def random_rotations(k: int, seed: int = 0) -> Rotation:
    return Rotation.random(k, random_state=seed)


def wxyz(r: Rotation) -> np.ndarray:
    return r.as_quat(scalar_first=True)


def same_rotation(q1, q2, atol=1e-10):
    """q and -q are the same rotation: compare up to sign."""
    q1, q2 = np.asarray(q1), np.asarray(q2)
    d = np.abs(np.sum(q1 * q2, axis=-1))
    np.testing.assert_allclose(d, 1.0, atol=atol)


def test_dtype_is_float64():
    assert so3.identity().dtype == jnp.float64


def test_multiply_matches_scipy():
    a, b = random_rotations(200, 1), random_rotations(200, 2)
    got = so3.multiply(wxyz(a), wxyz(b))
    same_rotation(got, wxyz(a * b))


def test_to_matrix_and_rotate_match_scipy():
    r = random_rotations(200, 3)
    v = RNG.normal(size=(200, 3))
    np.testing.assert_allclose(so3.to_matrix(wxyz(r)), r.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(so3.rotate(wxyz(r), v), r.apply(v), atol=1e-12)


def test_from_matrix_matches_scipy_including_180_degrees():
    r = random_rotations(300, 4)
    axes = RNG.normal(size=(50, 3))
    half_turns = Rotation.from_rotvec(np.pi * axes / np.linalg.norm(axes, axis=-1, keepdims=True))
    coordinate_half_turns = Rotation.from_rotvec(np.pi * np.eye(3))
    near_half = Rotation.from_rotvec((np.pi - 1e-9) * axes / np.linalg.norm(axes, axis=-1, keepdims=True))
    for rr in (r, half_turns, coordinate_half_turns, near_half, Rotation.identity(3)):
        q = so3.from_matrix(rr.as_matrix())
        same_rotation(q, wxyz(rr), atol=1e-9)
        np.testing.assert_allclose(so3.to_matrix(q), rr.as_matrix(), atol=1e-9)
        assert np.all(np.asarray(q)[..., 0] >= 0)


def test_axis_angle_and_rotvec_match_scipy():
    r = random_rotations(200, 5)
    rv = r.as_rotvec()
    np.testing.assert_allclose(so3.as_rotvec(wxyz(r)), rv, atol=1e-10)
    same_rotation(so3.from_rotvec(rv), wxyz(r))
    axis, angle = so3.to_axis_angle(wxyz(r))
    np.testing.assert_allclose(np.asarray(axis) * np.asarray(angle)[:, None], rv, atol=1e-10)
    same_rotation(so3.from_axis_angle(axis, angle), wxyz(r))
    # Tiny rotations use the series branch.
    small = 1e-9 * RNG.normal(size=(10, 3))
    np.testing.assert_allclose(so3.as_rotvec(so3.from_rotvec(small)), small, rtol=1e-6, atol=1e-20)


def test_angle_between_is_the_papers_E_R_and_matches_scipy():
    a, b = random_rotations(300, 6), random_rotations(300, 7)
    want = (a * b.inv()).magnitude()
    got = so3.angle_between(wxyz(a), wxyz(b))
    np.testing.assert_allclose(got, want, atol=1e-10)
    # The paper's formula, E_R = 2 acos(|z_s|), z = q_true * conj(q_est).
    z = so3.multiply(wxyz(a), so3.conjugate(wxyz(b)))
    np.testing.assert_allclose(got, 2 * np.arccos(np.clip(np.abs(np.asarray(z)[:, 0]), 0, 1)), atol=1e-7)
    # q and -q are the same rotation.
    np.testing.assert_allclose(so3.angle_between(-wxyz(a), wxyz(b)), want, atol=1e-10)
    np.testing.assert_allclose(so3.angle_between(wxyz(a), wxyz(a)), 0.0, atol=1e-7)


def test_xyzw_converters_match_scipy_layout():
    r = random_rotations(20, 8)
    np.testing.assert_allclose(so3.from_xyzw(r.as_quat()), wxyz(r))
    np.testing.assert_allclose(so3.as_xyzw(wxyz(r)), r.as_quat())


def test_random_uniform_is_haar_distributed():
    q = np.asarray(so3.random_uniform(jax.random.key(0), (20000,)))
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    # Rotation angles of Haar-random rotations have CDF (t - sin t) / pi on [0, pi].
    angle = Rotation.from_quat(q, scalar_first=True).magnitude()
    assert kstest(angle, lambda t: (t - np.sin(t)) / np.pi).pvalue > 1e-3
    # Rotated vectors are uniform on the sphere: their mean is near zero.
    v = so3.rotate(q, jnp.array([0.0, 0.0, 1.0]))
    assert np.all(np.abs(np.asarray(v).mean(0)) < 0.03)
    # Same seed, same bytes.
    np.testing.assert_array_equal(q, so3.random_uniform(jax.random.key(0), (20000,)))


def test_mean_matches_scipy_markley_mean_and_ignores_signs():
    r = random_rotations(1, 9)
    noise = Rotation.from_rotvec(0.3 * RNG.normal(size=(50, 3)))
    samples = noise * r
    w = RNG.uniform(0.1, 1.0, size=50)
    q = wxyz(samples) * RNG.choice([-1.0, 1.0], size=(50, 1))
    got = so3.mean(q, w)
    same_rotation(got, wxyz(samples.mean(weights=w)), atol=1e-10)
    # Batched: a leading axis of sets.
    batch = so3.mean(np.stack([q, q[::-1]]), np.stack([w, w[::-1]]))
    same_rotation(batch, np.stack([got, got]), atol=1e-10)


def test_look_at_pins_the_papers_pose_convention():
    r = 7.0
    cam = np.array([0.0, 0.0, -r])
    q = so3.look_at(cam)
    np.testing.assert_allclose(q, [1.0, 0.0, 0.0, 0.0], atol=1e-12)
    t_bc = -np.asarray(so3.rotate(q, cam))  # x_C = R_BC x_B + t_BC and the camera sits at x_C = 0
    np.testing.assert_allclose(t_bc, [0.0, 0.0, r], atol=1e-12)


def test_look_at_points_the_boresight_at_the_target_for_all_directions():
    p = RNG.normal(size=(500, 3)) * RNG.uniform(1, 20, size=(500, 1))
    p = np.concatenate([p, [[0, 5.0, 0], [0, -5.0, 0], [3.0, 0, 0]]])  # the reference-switch directions too
    roll = RNG.uniform(0, 2 * np.pi, size=len(p))
    q = so3.look_at(p, roll)
    m = np.asarray(so3.to_matrix(q))
    np.testing.assert_allclose(m @ np.swapaxes(m, -1, -2), np.broadcast_to(np.eye(3), m.shape), atol=1e-10)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-10)
    t = -np.einsum("nij,nj->ni", m, p)  # the target centre in camera coordinates
    np.testing.assert_allclose(t[:, :2], 0.0, atol=1e-9)
    np.testing.assert_allclose(t[:, 2], np.linalg.norm(p, axis=-1), rtol=1e-10)


def test_positive_roll_turns_image_content_counter_clockwise():
    """A body point right of the image centre (camera +x) moves above it (camera -y) at +90 deg roll."""
    cam = np.array([0.0, 0.0, -5.0])
    point = np.array([0.5, 0.0, 0.0])  # right of centre at zero roll
    for roll, want in [(0.0, [0.5, 0.0]), (np.pi / 2, [0.0, -0.5]), (np.pi, [-0.5, 0.0])]:
        q = so3.look_at(cam, roll)
        x_c = np.asarray(so3.rotate(q, point)) - np.asarray(so3.rotate(q, cam))
        np.testing.assert_allclose(x_c[:2], want, atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, np.pi, np.pi - 1e-12])
def test_gradients_are_finite_at_identity_and_half_turn(angle):
    axis = np.array([0.3, -0.5, 0.8])
    q0 = so3.from_axis_angle(axis, jnp.asarray(angle))
    fns = {
        "angle_between": lambda q: so3.angle_between(q, q0),
        "angle_between_self": lambda q: so3.angle_between(q, q),
        "as_rotvec": lambda q: jnp.sum(so3.as_rotvec(q)),
        "to_axis_angle": lambda q: jnp.sum(so3.to_axis_angle(q)[0]) + so3.to_axis_angle(q)[1],
        "from_matrix": lambda q: jnp.sum(so3.from_matrix(so3.to_matrix(q)) * jnp.array([1.0, 2.0, 3.0, 4.0])),
        "normalize": lambda q: jnp.sum(so3.normalize(q)),
        "mean": lambda q: jnp.sum(jnp.abs(so3.mean(jnp.stack([q, q0, q0])))),
    }
    for name, f in fns.items():
        g = jax.grad(f)(q0)
        assert np.all(np.isfinite(np.asarray(g))), name
    g = jax.grad(lambda v: jnp.sum(so3.from_rotvec(v)))(angle * axis / np.linalg.norm(axis))
    assert np.all(np.isfinite(np.asarray(g)))
    g = jax.grad(lambda v: jnp.sum(so3.from_rotvec(v)))(jnp.zeros(3))
    np.testing.assert_allclose(g, [0.5, 0.5, 0.5])
    g = jax.grad(lambda p: jnp.sum(so3.look_at(p, 0.3)))(jnp.array([0.0, 0.0, -4.0]))
    assert np.all(np.isfinite(np.asarray(g)))


def test_functions_work_under_jit_and_vmap():
    r = random_rotations(16, 10)
    q = jnp.asarray(wxyz(r))
    f = jax.jit(jax.vmap(lambda a, b: so3.angle_between(so3.multiply(a, b), b)))
    np.testing.assert_allclose(f(q, q[::-1]), so3.angle_between(q, so3.identity((16,))), atol=1e-9)


quats = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 1e-3)


@settings(max_examples=60, deadline=None)
@given(quats, quats, quats)
def test_group_axioms(a, b, c):
    a, b, c = (np.asarray(so3.normalize(np.array(v))) for v in (a, b, c))
    same_rotation(so3.multiply(so3.multiply(a, b), c), so3.multiply(a, so3.multiply(b, c)))
    same_rotation(so3.multiply(a, so3.identity()), a)
    same_rotation(so3.multiply(a, so3.conjugate(a)), so3.identity())
    # Round trips.
    same_rotation(so3.from_matrix(so3.to_matrix(a)), a, atol=1e-9)
    same_rotation(so3.from_rotvec(so3.as_rotvec(a)), a, atol=1e-9)
    np.testing.assert_allclose(so3.from_xyzw(so3.as_xyzw(a)), a)
    # Composition of matrices is the matrix of the product.
    np.testing.assert_allclose(so3.to_matrix(so3.multiply(a, b)), so3.to_matrix(a) @ so3.to_matrix(b), atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.integers(1, 3), min_size=0, max_size=3))
def test_batch_shapes_broadcast(shape):
    """Shapes only (``jax.eval_shape``: traced, not compiled, so many shapes stay fast)."""
    shape = tuple(shape)
    q = jax.ShapeDtypeStruct((*shape, 4), jnp.float64)
    v = jax.ShapeDtypeStruct((*shape, 3), jnp.float64)
    m = jax.ShapeDtypeStruct((*shape, 3, 3), jnp.float64)
    one = jax.ShapeDtypeStruct((4,), jnp.float64)
    shapes = {
        "multiply": (jax.eval_shape(so3.multiply, q, one), (*shape, 4)),
        "to_matrix": (jax.eval_shape(so3.to_matrix, q), (*shape, 3, 3)),
        "from_matrix": (jax.eval_shape(so3.from_matrix, m), (*shape, 4)),
        "rotate": (jax.eval_shape(so3.rotate, q, v), (*shape, 3)),
        "angle_between": (jax.eval_shape(so3.angle_between, q, one), shape),
        "as_rotvec": (jax.eval_shape(so3.as_rotvec, q), (*shape, 3)),
        "from_rotvec": (jax.eval_shape(so3.from_rotvec, v), (*shape, 4)),
        "look_at": (jax.eval_shape(so3.look_at, v), (*shape, 4)),
        "random_uniform": (jax.eval_shape(lambda k: so3.random_uniform(k, shape), jax.random.key(0)), (*shape, 4)),
    }
    for name, (got, want) in shapes.items():
        assert got.shape == want, name
    if shape:
        k = jax.ShapeDtypeStruct((*shape, 4), jnp.float64)
        assert jax.eval_shape(so3.mean, k).shape == (*shape[:-1], 4)


def test_mean_gradient_matches_finite_differences():
    base = wxyz(random_rotations(5, 11))
    w = jnp.asarray(RNG.uniform(0.5, 1.0, size=5))
    probe = jnp.array([0.1, -0.4, 0.7, 0.2])

    def f(weights):
        return jnp.dot(so3.mean(base, weights), probe)

    g = jax.grad(f)(w)
    eps = 1e-6
    fd = [(f(w.at[i].add(eps)) - f(w.at[i].add(-eps))) / (2 * eps) for i in range(5)]
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-8)
