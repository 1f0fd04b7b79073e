import csv
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from scipy.spatial.distance import pdist

from jaxpose.pose import sphere

# A copy of shared/reference/thomson_energies.csv (best-known energies, as published).
REFERENCE = Path(__file__).resolve().parent / "reference" / "thomson_energies.csv"


def published_energies() -> dict[int, float]:
    rows = csv.DictReader(line for line in REFERENCE.read_text().splitlines() if not line.startswith("#"))
    return {int(r["n"]): float(r["energy"]) for r in rows}


def brute_energy(x: np.ndarray) -> float:
    return float(np.sum(1.0 / pdist(x)))


def random_sphere(n: int, seed: int) -> np.ndarray:
    x = np.random.default_rng(seed).normal(size=(n, 3))
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


@pytest.mark.parametrize("n", [2, 7, 100])
def test_energy_and_gradient_match_brute_force(n):
    x = random_sphere(n, n)
    np.testing.assert_allclose(float(sphere.thomson_energy(x)), brute_energy(x), rtol=1e-12)
    diff = x[:, None, :] - x[None, :, :]
    d = np.linalg.norm(diff, axis=-1)
    np.fill_diagonal(d, np.inf)
    want = -np.sum(diff / d[..., None] ** 3, axis=1)
    e, g = sphere.thomson_energy_and_grad(x)
    np.testing.assert_allclose(g, want, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(jax.grad(sphere.thomson_energy)(x), want, rtol=1e-10, atol=1e-12)


def test_blockwise_energy_matches_brute_force_on_many_blocks():
    n = 3000  # more than one block of rows (block * n <= 4M elements)
    assert sphere._block_rows(n) < n
    x = random_sphere(n, 1)
    np.testing.assert_allclose(float(sphere.thomson_energy(x)), brute_energy(x), rtol=1e-11)


def test_energy_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        sphere.thomson_energy(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="n >= 2"):
        sphere.thomson_energy(np.zeros((1, 3)))


@pytest.mark.parametrize("level,count", [(0, 12), (1, 42), (2, 162), (3, 642), (4, 2562), (5, 10242)])
def test_icosphere_vertex_counts(level, count):
    v, f = sphere.icosphere(level)
    assert v.shape == (count, 3) and f.shape == (20 * 4**level, 3)
    np.testing.assert_allclose(np.linalg.norm(v, axis=-1), 1.0, atol=1e-12)
    assert sphere.icosphere_level(count) == level
    # Euler characteristic of a closed triangulated sphere: V - E + F = 2, E = 3F/2.
    assert count - 3 * len(f) // 2 + len(f) == 2


def test_thomson_reaches_published_energies_up_to_64():
    """Every n <= 64 in the reference table within 1e-8 relative (32 restarts each)."""
    ref = published_energies()
    ns = sorted(n for n in ref if n <= 64)
    failures = []
    for g in range(0, len(ns), 16):  # group by size: one compiled program per group of 16
        group = ns[g : g + 16]
        _, energies, _ = sphere.solve_many(group, seed=0, restarts=32, max_steps=3000)
        for n, e in zip(group, energies, strict=True):
            if abs(e - ref[n]) > 1e-8 * ref[n]:
                failures.append((n, e, ref[n]))
    assert not failures, failures


@pytest.mark.parametrize("n,restarts", [(100, 16), (122, 128), (132, 32), (162, 32), (212, 32)])
def test_thomson_reaches_published_energies_for_larger_n(n, restarts):
    ref = published_energies()[n]
    t0 = time.perf_counter()
    points, energy, states = sphere.solve(n, seed=0, restarts=restarts)
    assert abs(energy - ref) <= 1e-5 * ref, (energy, ref, time.perf_counter() - t0)
    np.testing.assert_allclose(np.linalg.norm(points, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(brute_energy(points), energy, rtol=1e-12)
    assert states.energy.shape == (restarts,)


def test_relaxed_icosphere_meshes_meet_the_energy_targets():
    e162 = brute_energy(sphere.sphere_points(162, cache=False))
    e642 = brute_energy(sphere.sphere_points(642, cache=False))
    assert e162 <= 11984.5515
    assert e642 <= 197100.3639
    raw162 = brute_energy(sphere.icosphere(2)[0])
    assert e162 < raw162  # relaxation helped


@pytest.mark.parametrize("n", [6, 60, 500, 1601])
def test_sphere_points_any_n_is_well_spread(n):
    pts = sphere.sphere_points(n, seed=0)
    assert pts.shape == (n, 3) and pts.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(pts, axis=-1), 1.0, atol=1e-12)
    fib = sphere._fibonacci(n)
    assert brute_energy(pts) <= brute_energy(fib)
    # Nearest-neighbour distances are close to uniform: no clumps, no holes.
    d = np.sqrt(np.maximum(2.0 - 2.0 * pts @ pts.T, 0.0))
    np.fill_diagonal(d, np.inf)
    nn = d.min(axis=1)
    assert nn.min() > 0.8 * np.median(nn)


def test_sphere_points_are_the_same_bytes_read_back_from_the_disk_cache_and_recomputed(tmp_path, monkeypatch):
    """n = 500 takes the path of every large n that is not an icosphere count (1601 too): a seeded spiral, relaxed.
    Read back from the disk cache (nothing recomputed) and computed again without it, the bytes are the same."""
    monkeypatch.setenv("JAXPOSE_CACHE", str(tmp_path))
    sphere._sphere_points_cached.cache_clear()
    first = sphere.sphere_points(500, seed=3)
    (entry,) = (tmp_path / "sphere").glob("points_n500_seed3_*.npy")
    sphere._sphere_points_cached.cache_clear()

    def refuse(n, seed):
        raise AssertionError(f"recomputed n = {n}, seed = {seed} although the disk cache holds it")

    with monkeypatch.context() as m:
        m.setattr(sphere, "_compute_sphere_points", refuse)
        np.testing.assert_array_equal(sphere.sphere_points(500, seed=3), first)
    np.testing.assert_array_equal(sphere.sphere_points(500, seed=3, cache=False), first)
    np.testing.assert_array_equal(np.load(entry), first)
    assert not np.array_equal(sphere.sphere_points(500, seed=4, cache=False), first)  # the seed is used


def test_sphere_points_octahedron_for_six():
    pts = sphere.sphere_points(6)
    np.testing.assert_allclose(brute_energy(pts), 9.985281374, rtol=1e-9)
    d = np.sqrt(np.maximum(2.0 - 2.0 * pts @ pts.T, 0.0))
    np.testing.assert_allclose(np.sort(d, axis=1)[:, 1:5], np.sqrt(2.0), atol=1e-6)


@pytest.mark.parametrize("bad", [0, 1, -3, 2.5, True])
def test_sphere_points_rejects_impossible_counts(bad):
    with pytest.raises(ValueError, match="n >= 2"):
        sphere.sphere_points(bad)


def test_solve_rejects_bad_arguments():
    with pytest.raises(ValueError, match="n >= 2"):
        sphere.solve(1)
    with pytest.raises(ValueError, match="restarts"):
        sphere.solve(10, restarts=0)


def test_corrupt_cache_entry_is_recomputed(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXPOSE_CACHE", str(tmp_path))
    sphere._sphere_points_cached.cache_clear()
    good = sphere.sphere_points(42)
    (entry,) = (tmp_path / "sphere").glob("points_n42_*.npy")
    entry.write_bytes(b"not a numpy file")
    sphere._sphere_points_cached.cache_clear()
    np.testing.assert_array_equal(sphere.sphere_points(42), good)
    np.testing.assert_array_equal(np.load(entry), good)


def test_a_cache_entry_without_its_checksum_is_recomputed_not_trusted(tmp_path, monkeypatch):
    """Altered points of the right shape with their .sha256 deleted: nothing vouches for them, so they are computed
    again (and the entry rewritten with its checksum), not used."""
    monkeypatch.setenv("JAXPOSE_CACHE", str(tmp_path))
    sphere._sphere_points_cached.cache_clear()
    good = sphere.sphere_points(42)
    (entry,) = (tmp_path / "sphere").glob("points_n42_*.npy")
    sidecar = entry.with_name(entry.name + ".sha256")
    np.save(entry, good[::-1].copy())  # other points, a valid file
    sidecar.unlink()
    sphere._sphere_points_cached.cache_clear()
    np.testing.assert_array_equal(sphere.sphere_points(42), good)
    np.testing.assert_array_equal(np.load(entry), good)
    assert sidecar.exists()


def test_icospheres_equal_trimeshs_vertex_for_vertex():
    """The icosahedron and its subdivision are jaxpose's own (the pose layer needs no trimesh), in trimesh's
    order: the sphere points, and so every label index built on them, are the ones trimesh gave."""
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.creation.icosahedron()
    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    for level in range(5):
        ours_v, ours_f = sphere.icosphere(level)
        np.testing.assert_allclose(ours_v, v, atol=1e-15)
        np.testing.assert_array_equal(ours_f, f)
        v, f = trimesh.remesh.subdivide(v, f)
        v /= np.linalg.norm(v, axis=-1, keepdims=True)


@pytest.mark.parametrize("n", [6, 60])
def test_the_label_grids_points_are_pinned_minima_that_the_solver_reaches(n, tmp_path, monkeypatch):
    """Levels 6 and 18 (n = 6) and 3000 (n = 60) label on the same points on every machine, whatever the sphere
    cache holds: a Thomson minimum at the published energy with no tangent force, and one of the configurations
    solve() relaxes its restarts to (which of them its minimum picks can turn on the last digit)."""
    import jax.numpy as jnp

    pts = sphere.sphere_points(n)
    np.testing.assert_allclose(brute_energy(pts), published_energies()[n], rtol=1e-10)
    _, g = sphere.thomson_energy_and_grad(jnp.asarray(pts))
    g = np.asarray(g)
    tangent = g - np.sum(g * pts, axis=1, keepdims=True) * pts
    assert np.abs(tangent).max() < 1e-5
    with jax.enable_x64(True):
        _, _, states = sphere.solve(n, seed=0, restarts=8)
    gaps = [np.abs(np.asarray(p) - pts).max() for p in states.points]
    assert min(gaps) < 1e-6
    # a cache entry from a machine whose minimum picked another restart does not move them
    monkeypatch.setenv("JAXPOSE_CACHE", str(tmp_path))
    sphere._sphere_points_cached.cache_clear()
    other = np.asarray(states.points[int(np.argmax(gaps))])
    (tmp_path / "sphere").mkdir()
    entry = tmp_path / "sphere" / f"points_n{n}_seed0_v1.npy"
    np.save(entry, other)
    from jaxpose._files import record_checksum

    record_checksum(entry)
    np.testing.assert_array_equal(sphere.sphere_points(n), pts)
