"""A sky that is not black: the target cut out of an Earth behind it before the refinement sees the image.

References: the same pose rendered over black space (the foreground the cut must recover, found as the refiner
finds it on black space), the truth's pose (what the refiner must come back to, scipy's Rotation for the angle)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxpose.datasets.trajectory import flight_set_poses
from jaxpose.pose.camera import PAPER_CAMERA
from jaxpose.refine import BackgroundConfig, RefineConfig, Refiner, image_edges
from jaxpose.refine.background import _min_cut, cleared, needs_clearing, region
from jaxpose.render import scene
from jaxpose.render.appearance import background_image

#: (pose of flight_set_poses(40, seed=3, trajectories=10), Earth background seed): in each the Earth covers 35-80 %
#: of a 20 px ring about the target's silhouette (a limb near or across it)
PAIRS = ((0, 2), (1, 5), (2, 0), (3, 0), (4, 4), (5, 0))


def _wxyz(r: Rotation) -> np.ndarray:
    return r.as_quat()[..., [3, 0, 1, 2]]


def _iou(a, b) -> float:
    return float(np.sum(a & b) / max(np.sum(a | b), 1))


@pytest.fixture(scope="module")
def views():
    poses = flight_set_poses(40, seed=3, trajectories=10)
    index = [p for p, _ in PAIRS]
    q, t = np.asarray(poses["q"][index], np.float64), np.asarray(poses["t"][index], np.float64)
    # the starts: the truth turned by 10 deg about a fixed axis each, the range 5 % long
    axes = np.random.default_rng(0).normal(size=(len(q), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    q0 = _wxyz(Rotation.from_rotvec(np.radians(10.0) * axes) * Rotation.from_quat(q[:, [1, 2, 3, 0]]))
    with Refiner(scene.tango()) as refiner:
        black = refiner.renderer.render(q, t)
        sky = ~np.isfinite(refiner.renderer.depth(q, t))
        earth = black.copy()
        for k, (_, seed) in enumerate(PAIRS):
            bg = np.rint(255 * background_image("earth", seed, PAPER_CAMERA)).astype(np.uint8)
            earth[k][sky[k]] = bg[sky[k]]
        starts = np.isfinite(refiner.renderer.depth(q0, 1.05 * t))
        yield {"refiner": refiner, "q": q, "t": t, "q0": q0, "black": black, "earth": earth, "starts": starts}


def test_the_target_is_cut_out_of_the_earth_as_it_shows_on_black_space(views):
    ious, raws = [], []
    for k in range(len(PAIRS)):
        feats = image_edges(views["earth"][k])
        out = cleared(views["earth"][k], views["starts"][k : k + 1], feats.mask, feats.level, feats.sigma)
        assert out is not None, f"pair {PAIRS[k]}: the Earth behind the target was not noticed"
        truth = image_edges(views["black"][k]).mask
        ious.append(_iou(out.mask, truth))
        raws.append(_iou(feats.mask, truth))
        # the target's own pixels are handed on unchanged, over black
        both = out.mask & truth
        assert np.median(np.abs(out.image[both] - views["black"][k][both] / 255.0)) == 0.0
        assert np.all(out.image[~out.mask] == 0.0)
    # measured: 0.61-0.96, mean 0.81 (a dark face beside a dark ocean is where the cut errs), the image as it is
    # 0.02-0.07
    assert min(ious) > 0.55 and np.mean(ious) > 0.75, ious
    assert max(raws) < 0.15, raws  # the image's own foreground takes the Earth for the target


def test_on_black_space_nothing_is_cleared_and_the_answers_are_bit_for_bit(views):
    feats = image_edges(views["black"][0])
    distance, reach = region(views["starts"][:1])
    assert not needs_clearing(feats.mask, distance, reach, BackgroundConfig())
    assert cleared(views["black"][0], views["starts"][:1], feats.mask, feats.level, feats.sigma) is None
    refiner = views["refiner"]
    config = refiner.config.without_fallbacks()
    with (
        refiner.with_config(config) as auto,
        refiner.with_config(config.replace(background=BackgroundConfig(mode="never"))) as never,
    ):
        for k in (0, 1):
            a = auto.refine(views["black"][k], views["q0"][k], 1.05 * views["t"][k])
            b = never.refine(views["black"][k], views["q0"][k], 1.05 * views["t"][k])
            assert a.q.tobytes() == b.q.tobytes() and a.t.tobytes() == b.t.tobytes() and a.score == b.score


def test_the_refiner_comes_nearer_over_the_earth_than_with_the_image_as_it_is(views):
    """From 10 deg starts over a textured Earth (clouds and oceans behind the whole target in most pairs): with the
    sky cleared every answer is nearer the truth than without, several times nearer on average, and the answers
    where the Earth's limb, not its clouds, lies behind the target come within 2.5 deg (measured: 1.9-16.3 deg
    cleared, 29-89 deg as it is)."""
    refiner = views["refiner"]
    config = refiner.config.without_fallbacks()
    errors, converged = {"auto": [], "never": []}, []
    with (
        refiner.with_config(config) as auto,
        refiner.with_config(config.replace(background=BackgroundConfig(mode="never"))) as never,
    ):
        for k in range(len(PAIRS)):
            truth = Rotation.from_quat(views["q"][k][[1, 2, 3, 0]])
            for name, r in (("auto", auto), ("never", never)):
                out = r.refine(views["earth"][k], views["q0"][k], 1.05 * views["t"][k])
                ok = np.all(np.isfinite(out.q))
                e = (Rotation.from_quat(out.q[[1, 2, 3, 0]]).inv() * truth).magnitude() if ok else np.pi
                errors[name].append(np.degrees(e))
                if name == "auto":
                    converged.append(out.converged)
    auto, never = np.array(errors["auto"]), np.array(errors["never"])
    assert np.all(auto < never), errors
    # an answer the cut sent astray is not called converged
    assert not np.any(np.array(converged) & (auto > 5.0)), (errors, converged)
    assert auto.mean() < never.mean() / 3, errors
    assert np.sort(auto)[1] < 2.5, errors


def test_bad_background_settings_and_regions_are_refused():
    with pytest.raises(ValueError, match="BackgroundConfig.mode"):
        BackgroundConfig(mode="sometimes")
    with pytest.raises(ValueError, match="BackgroundConfig.reach"):
        BackgroundConfig(reach=-0.1)
    with pytest.raises(ValueError, match="RefineConfig.background"):
        RefineConfig(background="auto")
    with pytest.raises(ValueError, match="BackgroundConfig.methods"):
        BackgroundConfig(methods=("cut", "magic"))
    with pytest.raises(ValueError, match="silhouette"):
        region(np.zeros((1, 16, 16), bool))
    with pytest.raises(ValueError, match="method"):
        cleared(np.zeros((16, 16)), np.ones((1, 16, 16), bool), np.zeros((16, 16), bool), 0.02, 0.0,
                BackgroundConfig(mode="always"), method="magic")  # fmt: skip


@pytest.mark.parametrize("seed", range(6))
def test_the_graph_cut_is_the_labelling_of_least_energy(seed):
    """Against brute force over every labelling of a 3 x 4 grid (4096), with the same integer capacities."""
    rng = np.random.default_rng(seed)
    smooth = rng.uniform(0, 1, (3, 4))
    fg, bg = rng.uniform(0, 3, (3, 4)), rng.uniform(0, 3, (3, 4))
    fg[0, 0] = np.inf  # a pixel that may never be the target's
    weight = 1.5
    cut = _min_cut(smooth, fg, bg, weight)
    h, w = smooth.shape
    pairs = [((v, u), (v + dv, u + du), np.hypot(dv, du)) for v in range(h) for u in range(w)
             for dv, du in ((0, 1), (1, 0), (1, 1), (1, -1)) if 0 <= v + dv < h and 0 <= u + du < w]  # fmt: skip
    d2 = np.array([(smooth[a] - smooth[b]) ** 2 for a, b, _ in pairs])
    beta = 1.0 / (2.0 * d2.mean())
    caps = np.maximum(np.rint(100 * weight * np.exp(-beta * d2) / np.array([p[2] for p in pairs])), 1)

    def energy(label):
        unary = np.where(label, np.where(np.isfinite(fg), np.rint(100 * fg), 2**30), np.rint(100 * bg)).sum()
        return unary + sum(c for (a, b, _), c in zip(pairs, caps, strict=True) if label[a] != label[b])

    n = h * w
    best = min(energy(((k >> np.arange(n)) & 1).astype(bool).reshape(h, w)) for k in range(2**n))
    assert not cut[0, 0]
    assert energy(cut) == best
