"""Appearance randomisation: per-image lighting, materials and backgrounds, drawn reproducibly and recorded."""

import json

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial.transform import Rotation

from jaxpose._files import sha256_file
from jaxpose.cli import main
from jaxpose.datasets import store
from jaxpose.datasets.trajectory import flight_set_poses
from jaxpose.pose.camera import PAPER_CAMERA
from jaxpose.render import Lighting, Renderer, RenderPool, scene
from jaxpose.render.appearance import (
    BACKGROUNDS,
    Appearance,
    AppearanceRandomiser,
    background_image,
    get_appearance,
)


@pytest.fixture(scope="module")
def poses():
    p = flight_set_poses(12, seed=5, trajectories=4)
    return p["q"], p["t"]


@pytest.fixture(scope="module")
def renderer():
    with Renderer(scene.tango(), lighting=Lighting()) as r:
        yield r


def test_each_images_appearance_renders_as_its_own_lighting_does(renderer, poses):
    """A batch with a sun, intensity, ambient and fill of its own per image gives, image by image, the bytes of
    that image rendered alone under the equivalent Lighting; the renderer's own lighting is untouched after."""
    q, t = poses
    before = renderer.render(q, t)
    looks = AppearanceRandomiser(backgrounds=(("black", 1.0),), albedo=(1, 1), specular=(1, 1)).draw(range(12), 4)
    batch = renderer.render(q, t, appearance=looks)
    for i in range(len(q)):
        lit = Lighting(
            sun=tuple(looks.sun[i]),
            frame="camera",
            intensity=float(looks.intensity[i]),
            ambient=float(looks.ambient[i]),
            fill=float(looks.fill[i]),
            fill_direction=tuple(looks.fill_direction[i]),
        )
        np.testing.assert_array_equal(batch[i], renderer.render(q[i], t[i], lighting=lit)[0])
    assert not np.array_equal(batch, before)
    np.testing.assert_array_equal(renderer.render(q, t), before)
    one = Lighting(sun=(0.2, -0.3, -0.9), frame="camera", intensity=1.2, ambient=0.1)
    same = renderer.render(q, t, appearance=Appearance.of(one, len(q)))
    np.testing.assert_array_equal(same, renderer.render(q, t, lighting=one))


def test_material_factors_scale_the_light_a_surface_sends_back(renderer, poses):
    """Under ambient light only (no sun), a surface sends back albedo x ambient: half the albedo factor gives
    half the intensity, to the 8-bit readout's rounding."""
    q, t = poses
    dark = Lighting(sun=(0.0, 0.0, -1.0), frame="camera", intensity=0.0, ambient=0.6, shadows=False)
    full = Appearance.of(dark, len(q))
    half = Appearance.of(dark, len(q))
    object.__setattr__(half, "albedo", np.full(len(q), 0.5))
    a = renderer.render(q, t, appearance=full).astype(float)
    b = renderer.render(q, t, appearance=half).astype(float)
    assert a.max() > 60
    assert np.abs(b - a / 2).max() <= 1.0


def test_a_background_fills_space_and_blends_with_the_target_only_at_its_outline(renderer, poses):
    """Where the depth pass sees space (away from the outline) the image is the background's 8-bit reading (to
    one level: the background goes to the GPU in float32);
    inside the silhouette it is the black-sky render's; at the outline a pixel is the black-sky render plus the
    uncovered share of the background (between the two, as a camera pixel straddling the edge is)."""
    q, t = poses
    looks = AppearanceRandomiser(backgrounds=(("earth", 1.0),)).draw(range(12), seed=2)
    black = Appearance(**{**_fields(looks), "background": np.full(len(q), "black")})
    over = renderer.render(q, t, appearance=looks).astype(float)
    alone = renderer.render(q, t, appearance=black).astype(float)
    depth = renderer.depth(q, t)
    seen = 0
    for i in range(len(q)):
        bg = 255 * background_image("earth", int(looks.background_seed[i]), PAPER_CAMERA)
        target = np.isfinite(depth[i])
        # space: neither the depth pass (one sample a pixel) nor the multisampled black-sky render sees the target
        # (thin antennas the depth pass misses cover part of some pixels' samples)
        sky = ~ndimage.binary_dilation(target | (alone[i] > 0), iterations=2)
        inner = ndimage.binary_erosion(target, iterations=2)
        off = np.abs(over[i][sky] - np.rint(bg[sky]))  # 1 where float32's value sits on a rounding boundary
        assert off.max() <= 1 and np.mean(off == 0) > 0.999
        np.testing.assert_array_equal(over[i][inner], alone[i][inner])
        extra = over[i] - alone[i]
        assert np.all(extra >= -1) and np.all(extra <= bg + 1)
        seen += int((bg[sky] > 10).any())
    assert seen >= 6  # the Earth shows in most frames


def _fields(a: Appearance) -> dict:
    return {k: getattr(a, k) for k in a.__dataclass_fields__}


def test_draws_are_reproducible_per_image_and_respect_their_ranges(poses):
    """Image i's appearance depends on the seed and i only; the sun lies within max_phase_deg of the direction
    toward the camera, every strength in its range, backgrounds at their weights; the body-frame sun is scipy's
    rotation of the camera-frame one."""
    r = AppearanceRandomiser(max_phase_deg=60.0)
    many = r.draw(np.arange(3000), seed=9)
    for k in ("sun", "intensity", "fill_direction", "albedo", "background", "background_seed"):
        np.testing.assert_array_equal(getattr(r.draw([7, 1234], seed=9), k), getattr(many, k)[[7, 1234]])
    assert not np.array_equal(r.draw([7], seed=10).sun, many.sun[[7]])
    phase = np.degrees(np.arccos(np.clip(-many.sun[:, 2], -1, 1)))
    assert phase.max() <= 60.0 + 1e-9 and phase.max() > 55.0
    # uniform by solid angle: the cosine of the phase is uniform on [cos 60, 1]
    assert abs(np.mean(np.cos(np.radians(phase))) - (1 + 0.5) / 2) < 0.01
    for k in ("intensity", "ambient", "fill", "albedo", "specular"):
        lo, hi = getattr(r, k)
        v = getattr(many, k)
        assert v.min() >= lo and v.max() <= hi and v.max() - v.min() > 0.9 * (hi - lo)
    share = {k: float(np.mean(many.background == k)) for k in BACKGROUNDS}
    for k, w in r.backgrounds:
        assert abs(share[k] - w) < 0.03
    q = poses[0]
    looks = r.draw(np.arange(len(q)), seed=1)
    want = Rotation.from_quat(np.roll(q, -1, axis=1)).inv().apply(looks.sun)
    np.testing.assert_allclose(looks.sun_body(q), want, atol=1e-12)


def test_backgrounds_are_functions_of_their_seed():
    """The same seed gives the same background, another seed another; intensities 0..1; stars are sparse
    points, the Earth a disk whose limb crosses some frames."""
    for kind in BACKGROUNDS:
        a, b = background_image(kind, 3, PAPER_CAMERA), background_image(kind, 3, PAPER_CAMERA)
        np.testing.assert_array_equal(a, b)
        assert a.shape == (227, 227) and a.min() >= 0 and a.max() <= 1
    assert not background_image("black", 3, PAPER_CAMERA).any()
    stars = background_image("stars", 3, PAPER_CAMERA)
    assert 0 < np.mean(stars > 0.05) < 0.02
    earth = [background_image("earth", s, PAPER_CAMERA) for s in range(20)]
    assert not np.array_equal(earth[0], earth[1])
    lit = [np.mean(e > 0.02) for e in earth]
    assert max(lit) > 0.9 and sum(0.1 < x < 0.9 for x in lit) >= 5


def test_a_worker_pool_renders_an_appearance_as_one_renderer_does(renderer, poses):
    q, t = poses
    looks = get_appearance("randomised").draw(np.arange(len(q)), seed=3)
    with RenderPool(scene.tango(), processes=2, lighting=Lighting()) as pool:
        np.testing.assert_array_equal(
            pool.render(q, t, appearance=looks, chunk=5), renderer.render(q, t, appearance=looks)
        )


def test_bad_appearances_are_refused_naming_the_field(renderer, poses):
    q, t = poses
    good = _fields(get_appearance("randomised").draw(np.arange(3), seed=0))
    for field, value, message in (
        ("sun", np.zeros((3, 3)), "sun must be finite non-zero directions"),
        ("intensity", np.array([1.0, -1.0, 1.0]), "intensity must be"),
        ("albedo", np.array([1.0, np.nan, 1.0]), "albedo must be"),
        ("background", np.array(["black", "moon", "black"]), "background must be"),
        ("background_seed", np.array([1, -2, 3]), "background_seed must be"),
        ("ambient", np.ones(2), "ambient must be \\(3,\\)"),
    ):
        with pytest.raises(ValueError, match=message):
            Appearance(**{**good, field: value})
    with pytest.raises(ValueError, match="appearance must be .* of 2 images"):
        renderer.render(q[:2], t[:2], appearance=Appearance(**good))
    with pytest.raises(ValueError, match="give an appearance, or a lighting"):
        renderer.render(q[:3], t[:3], appearance=Appearance(**good), lighting=Lighting(ambient=0.2))
    for bad in ({"intensity": (2.0, 1.0)}, {"max_phase_deg": 200}, {"backgrounds": (("moon", 1.0),)}):
        with pytest.raises(ValueError, match="AppearanceRandomiser"):
            AppearanceRandomiser(**bad)
    with pytest.raises(ValueError, match="unknown appearance 'sunny'"):
        get_appearance("sunny")


def test_a_randomised_dataset_records_every_images_appearance(tmp_path, capsys):
    """synth --appearance randomised: the pose table records each image's appearance (and the manifest its
    distribution); rendering a pose under its recorded appearance gives its image again; a second writer with the
    same seed writes the same bytes; a record whose sun is edited is refused on opening, naming it."""
    args = ["synth", "flight-1k", "--images", "24", "--trajectories", "3", "--appearance", "randomised"]
    args += ["--shard-size", "10", "--processes", "1"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    assert main(args + ["--out", str(tmp_path / "b")]) == 0
    a, b = store.Dataset(tmp_path / "a"), store.Dataset(tmp_path / "b")
    np.testing.assert_array_equal(a.images(np.arange(24)), b.images(np.arange(24)))
    assert a.manifest["params"]["appearance"]["name"] == "randomised"
    assert a.manifest["params"]["recipe_fields"]["appearance"] == "randomised"
    looks = a.appearance()
    assert len(looks) == 24 and len(set(looks.background.tolist())) >= 2
    ids = np.array([0, 7, 19])
    with Renderer(scene.tango(), a.camera()) as r:
        again = r.render(a.poses["q"][ids], a.poses["t"][ids], appearance=a.appearance(ids))
    np.testing.assert_array_equal(again, a.images(ids))
    want = Rotation.from_quat(np.roll(a.poses["q"], -1, axis=1)).inv().apply(a.poses["sun_camera"])
    np.testing.assert_allclose(a.poses["sun_body"], want, atol=1e-9)
    assert main(["verify", str(tmp_path / "a")]) == 0
    # a fixed set has no appearance columns and none to give
    assert main(["synth", "clean", "--scale", "0.002", "--out", str(tmp_path / "c"), "--processes", "1"]) == 0
    assert store.Dataset(tmp_path / "c").appearance() is None
    # an edited record (its checksums and digest mended, so only the record check can see it) is refused
    folder = tmp_path / "a"
    table = np.load(folder / "poses.npy")
    table["sun_camera"][5] = [0.0, 0.0, 2.0]
    np.save(folder / "poses.npy", table)
    m = json.loads((folder / "manifest.json").read_text())
    m["poses"]["sha256"] = sha256_file(folder / "poses.npy")
    m["digest"] = store.manifest_digest(m)
    (folder / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(store.StoreError, match=r"poses.npy: record 5 has a sun_camera direction that is not unit"):
        store.Dataset(folder)
    capsys.readouterr()


def test_montage_shows_a_randomised_appearance(tmp_path, capsys):
    """jaxpose montage --appearance randomised: the same poses under drawn appearances, a different picture."""
    from PIL import Image

    base = ["montage", "--locations", "3", "--ranges", "6", "--size", "64", "--seed", "2"]
    assert main(base + ["--out", str(tmp_path / "fixed.png")]) == 0
    assert main(base + ["--out", str(tmp_path / "random.png"), "--appearance", "randomised"]) == 0
    with Image.open(tmp_path / "fixed.png") as a, Image.open(tmp_path / "random.png") as b:
        assert b.height > a.height  # a caption line more: the sun and the background of each image
    capsys.readouterr()


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """flight-1k's first 8 poses (2 rendezvous), default images, and the folder maker for its shifted recipes."""
    root = tmp_path_factory.mktemp("shift")

    def make(recipe):
        out = root / recipe
        argv = ["synth", recipe, "--images", "8", "--trajectories", "2", "--processes", "1", "--out", str(out)]
        assert main(argv) == 0
        return store.Dataset(out)

    return make("flight-1k"), make


def test_every_shift_recipe_has_flight_1ks_poses():
    """The suite's recipes change the images, never the poses: the same seed gives flight-1k's table."""
    from jaxpose.datasets.recipes import RECIPES, SHIFT_CONDITIONS, recipe_poses

    base = recipe_poses(RECIPES["flight-1k"], seed=4)
    for condition in SHIFT_CONDITIONS:
        shifted = recipe_poses(RECIPES[f"flight-1k-{condition}"], seed=4)
        for k in ("q", "t", "split"):
            np.testing.assert_array_equal(shifted[k], base[k])


def test_the_camera_condition_is_flight_1k_through_the_mild_camera(flight):
    from jaxpose.render.effects import PRESETS

    base, make = flight
    camera = make("flight-1k-camera")
    ids = np.arange(8)
    want = PRESETS["mild"].apply(base.images(ids), seed=0, indices=ids)
    np.testing.assert_array_equal(camera.images(ids), want)
    assert camera.manifest["params"]["recipe_fields"]["effects"] == "mild"


def test_the_earth_condition_changes_only_the_background(flight):
    """flight-1k-earth: the default lighting (its body-frame sun, recorded per image in the camera frame too),
    the same target pixels as flight-1k (to a level: the sun goes to the camera frame and back), an Earth where
    the depth pass sees space."""
    base, make = flight
    earth = make("flight-1k-earth")
    ids = np.arange(8)
    looks = earth.appearance()
    assert set(looks.background.tolist()) == {"earth"}
    sun = np.asarray(Lighting().sun) / np.linalg.norm(Lighting().sun)
    np.testing.assert_allclose(earth.poses["sun_body"], np.tile(sun, (8, 1)), atol=1e-12)
    with Renderer(scene.tango()) as r:
        depth = r.depth(base.poses["q"], base.poses["t"])
    a, b = base.images(ids).astype(int), earth.images(ids).astype(int)
    inner = np.stack([ndimage.binary_erosion(np.isfinite(d), iterations=2) for d in depth])
    assert np.abs(a - b)[inner].max() <= 1
    assert (b[~np.isfinite(depth)] > 0).mean() > 0.2


def test_the_pyrender_condition_is_another_renderers_picture_of_the_same_geometry(flight):
    """flight-1k-pyrender: pyrender's images put the target where jaxpose's depth pass does (silhouette IoU over
    0.8, centroids within half a pixel, and none offset on average) with other shading (the grey levels differ by
    more than a few levels on average)."""
    base, make = flight
    other = make("flight-1k-pyrender")
    ids = np.arange(8)
    with Renderer(scene.tango()) as r:
        depth = r.depth(base.poses["q"], base.poses["t"])
    a, b = base.images(ids).astype(int), other.images(ids).astype(int)
    shift = []
    for i in ids:  # small targets (about 1000 pixels): the two rasterisers differ on the outline's pixels
        mine, theirs = np.isfinite(depth[i]), b[i] > 0
        assert (mine & theirs).sum() / (mine | theirs).sum() > 0.8
        shift.append(np.subtract(ndimage.center_of_mass(theirs), ndimage.center_of_mass(mine)))
    # no offset between the two pixel conventions (pyrender's principal point is from the corner: 0.5 px)
    assert np.abs(np.mean(shift, axis=0)).max() < 0.15 and np.abs(shift).max() < 0.5
    target = np.isfinite(depth)
    assert np.abs(a - b)[target].mean() > 5
    assert other.manifest["params"]["recipe_fields"]["renderer"] == "pyrender"
