"""The paper's datasets (Table "Description of the ten datasets"), built from a recipe into a dataset folder.

=============  ===============================================  ========  ========
recipe         poses                                            labels    images
=============  ===============================================  ========  ========
clean          r = 3, n = 1601, m = 1                           6         1601
clean-18       r in {3, 5, 9}, n = 1601, m = 1                  18        4803
clean-648      r in {8, 9, 10, 11}, n = 10242, m = 1            648       40968
clean-3k       r in {8, ..., 12}, n = 500, m = 50               3000      125000
gaussian-1/5/10  clean + white noise of variance 0.01/0.05/0.1  6         1601
uncentered-1/2/3 clean attitudes, t = [0.2,0,3]/[0,0.2,3]/...   6         1601
imitation-25   flight-like trajectory (stand-in, see trajectory) 3000     25
flight-1k      50 simulated rendezvous, 6-14 m, off-centre      3000     1000
flight-train   2500 other rendezvous, 6-14 m, target centred    3000     50000
flight-1k-*    flight-1k's poses under one shift each (below)   3000     1000
=============  ===============================================  ========  ========

The domain-shift suite (:data:`SHIFT_CONDITIONS`): ``flight-1k-sun`` (a camera-frame sun the default never
uses), ``-earth`` (a procedural Earth behind the target), ``-materials`` (albedo and gloss drawn per image),
``-camera`` (the ``mild`` camera effects: blur, gamma, noise, JPEG), ``-pyrender`` (another renderer's
physically based images of the same model) and ``-randomised`` (every appearance randomised, and the mild
camera). Each records its conditions (per image where drawn) and is resumable and checksummed like every set.

``flight-1k`` is jaxpose's own test set, not the paper's: no pose on a label grid (continuous ranges, free roll,
pointing errors up to a fifth of the image), so its E_T measures a translation estimate and not only the range
class. ``flight-train`` is jaxpose's too: flight-1k's recipe on other orbits (its own random stream, so none of
flight-1k's rendezvous), with the target on the boresight, as the classifier sees a flight image once it is
centred (``jaxpose refine``'s default view). It is a training set for classifiers that should start the
refinement on flight-like images; ``jaxpose synth --images --trajectories`` sizes it.

``scale`` shrinks the number of camera locations ``n`` (never the ranges, rolls or label grids). Every image
carries its pose and its label at every level of the recipe (Algorithm 1, ``posegrid.assign_labels``), and
belongs to exactly one of the train / val / test splits (60 / 20 / 20, a permutation from the seed that depends
only on the seed and the image count, so clean, gaussian-* and uncentered-* put the same pose in the same split).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from pathlib import Path

import numpy as np

from jaxpose._files import as_json, check_disk, check_memory
from jaxpose.pose.camera import PAPER_CAMERA, Camera
from jaxpose.pose.posegrid import PoseGrid, assign_labels
from jaxpose.render import Lighting
from jaxpose.render import scene as scene_mod
from jaxpose.render.appearance import get_appearance

__all__ = [
    "ALIASES",
    "MAX_SPHERE_POINTS",
    "RECIPES",
    "RENDERERS",
    "SHIFT_CONDITIONS",
    "Recipe",
    "check_scale",
    "default_out",
    "get_recipe",
    "model_digest",
    "recipe_poses",
    "scaled_n",
    "synthesize",
]


@dataclasses.dataclass(frozen=True)
class Recipe:
    """How to make one dataset: an image pose grid (or a trajectory), label levels, noise and target offset."""

    name: str
    radii: tuple[float, ...] = (3.0,)
    n: int = 1601
    m: int = 1
    levels: tuple[str, ...] = ("6",)
    noise_variance: float = 0.0
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    trajectory: int = 0  # > 0: this many flight-like poses instead of a grid
    trajectories: int = 1  # > 1: spread them over this many simulated rendezvous (trajectory.flight_set_poses)
    training: bool = False  # rendezvous for training: other orbits than flight-1k's, the target on the boresight
    appearance: str = "fixed"  # "fixed": one lighting over black space; else a name of render.appearance.APPEARANCES
    effects: str = "none"  # a camera's effects after rendering: a name of render.effects.PRESETS
    renderer: str = "jaxpose"  # who renders the images: "jaxpose", or "pyrender" (another renderer, render.peer)

    def __post_init__(self):
        if not (math.isfinite(self.noise_variance) and self.noise_variance >= 0):
            raise ValueError(f"recipe {self.name}: noise variance must be >= 0, got {self.noise_variance!r}")
        if len(self.offset) != 3 or not all(math.isfinite(v) for v in self.offset):
            raise ValueError(f"recipe {self.name}: offset must be a finite 3-vector, got {self.offset!r}")
        for level in self.levels:
            PoseGrid.preset(level)  # raises on an unknown level
        if not self.trajectory:
            PoseGrid(self.radii, self.n, self.m)  # raises on n < 2, m < 1, bad radii
        elif not (isinstance(self.trajectory, int) and self.trajectory > 0):
            raise ValueError(f"recipe {self.name}: trajectory must be a positive count, got {self.trajectory!r}")
        if not (isinstance(self.trajectories, int) and 1 <= self.trajectories <= max(1, self.trajectory)):
            raise ValueError(
                f"recipe {self.name}: trajectories must be an integer from 1 to the image count, "
                f"got {self.trajectories!r}"
            )
        try:
            get_appearance(self.appearance)
        except ValueError as e:
            raise ValueError(f"recipe {self.name}: {e}") from None
        from jaxpose.render.effects import PRESETS

        if self.effects not in PRESETS:
            raise ValueError(f"recipe {self.name}: effects must be one of {', '.join(PRESETS)}, got {self.effects!r}")
        if self.renderer not in RENDERERS:
            raise ValueError(
                f"recipe {self.name}: renderer must be one of {', '.join(RENDERERS)}, got {self.renderer!r}"
            )
        if self.renderer != "jaxpose" and (self.appearance != "fixed" or self.noise_variance):
            raise ValueError(
                f"recipe {self.name}: the {self.renderer} renderer takes the fixed appearance and no noise"
            )
        if self.training and self.trajectories < 2:
            raise ValueError(
                f"recipe {self.name}: training draws simulated rendezvous, so it needs trajectories >= 2, "
                f"got {self.trajectories!r}"
            )

    def fields(self) -> dict:
        """The recipe as JSON for a manifest; ``trajectories`` only when it is not 1, ``training`` only when it is
        set, and ``appearance``, ``effects`` and ``renderer`` only when they are not the defaults (manifests written
        before the fields existed stay valid)."""
        out = as_json(self)
        if self.trajectories == 1:
            out.pop("trajectories")
        if not self.training:
            out.pop("training")
        for key, default in (("appearance", "fixed"), ("effects", "none"), ("renderer", "jaxpose")):
            if out[key] == default:
                out.pop(key)
        return out

    def image_count(self, scale: float = 1.0) -> int:
        return self.trajectory or len(self.radii) * scaled_n(self.n, scale) * self.m


#: Who may render a recipe's images: jaxpose's own renderer, or pyrender (:mod:`jaxpose.render.peer`).
RENDERERS = ("jaxpose", "pyrender")


#: Camera locations per sphere that a recipe may ask for (clean-648 uses 10242; the descent is O(n^2) a step).
MAX_SPHERE_POINTS = 200_000


def check_scale(scale: float) -> None:
    if not (isinstance(scale, int | float) and math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number, got {scale!r}")


def scaled_n(n: int, scale: float) -> int:
    """Camera locations at a scale: ``round(n * scale)``, at least 2 and at most :data:`MAX_SPHERE_POINTS`."""
    check_scale(scale)
    count = max(2, int(round(n * scale)))
    if count > MAX_SPHERE_POINTS:
        raise ValueError(
            f"scale {scale:g} asks for {count} camera locations per sphere; at most {MAX_SPHERE_POINTS} "
            "(each step of the Thomson descent costs n^2)"
        )
    return count


_CLEAN = Recipe("clean")
RECIPES: dict[str, Recipe] = {
    "clean": _CLEAN,
    "clean-18": Recipe("clean-18", radii=(3.0, 5.0, 9.0), levels=("18",)),
    "clean-648": Recipe("clean-648", radii=(8.0, 9.0, 10.0, 11.0), n=10242, levels=("648",)),
    "clean-3k": Recipe("clean-3k", radii=(8.0, 9.0, 10.0, 11.0, 12.0), n=500, m=50, levels=("3000", "15000")),
    "gaussian-1": dataclasses.replace(_CLEAN, name="gaussian-1", noise_variance=0.01),
    "gaussian-5": dataclasses.replace(_CLEAN, name="gaussian-5", noise_variance=0.05),
    "gaussian-10": dataclasses.replace(_CLEAN, name="gaussian-10", noise_variance=0.1),
    "uncentered-1": dataclasses.replace(_CLEAN, name="uncentered-1", offset=(0.2, 0.0, 0.0)),
    "uncentered-2": dataclasses.replace(_CLEAN, name="uncentered-2", offset=(0.0, 0.2, 0.0)),
    "uncentered-3": dataclasses.replace(_CLEAN, name="uncentered-3", offset=(0.2, 0.2, 0.0)),
    "imitation-25": Recipe("imitation-25", radii=(), n=0, levels=("648", "3000", "15000"), trajectory=25),
    "flight-1k": Recipe("flight-1k", radii=(), n=0, levels=("648", "3000", "15000"), trajectory=1000, trajectories=50),
    "flight-train": Recipe(
        "flight-train", radii=(), n=0, levels=("3000", "15000"), trajectory=50000, trajectories=2500, training=True
    ),
}
_FLIGHT = RECIPES["flight-1k"]
#: The domain-shift suite: flight-1k's poses (the same seed gives the same poses) under conditions that no
#: fixed-appearance training set uses, one change each (see docs/domain-shift.md), and all of them at once.
SHIFT_CONDITIONS = {
    "sun": {"appearance": "other-sun"},
    "earth": {"appearance": "earth"},
    "materials": {"appearance": "materials"},
    "camera": {"effects": "mild"},
    "pyrender": {"renderer": "pyrender"},
    "randomised": {"appearance": "randomised", "effects": "mild"},
}
for _condition, _changes in SHIFT_CONDITIONS.items():
    RECIPES[f"flight-1k-{_condition}"] = dataclasses.replace(_FLIGHT, name=f"flight-1k-{_condition}", **_changes)
#: The paper's table calls the off-centre sets "Centered-1..3" and its text "Uncentered-1..3": same sets.
ALIASES = {f"centered-{k}": f"uncentered-{k}" for k in (1, 2, 3)}


def get_recipe(name: str | Recipe, **overrides) -> Recipe:
    """A recipe by name (aliases accepted), with fields overridden (``n``, ``m``, ``radii``, ...) and checked."""
    if isinstance(name, Recipe):
        recipe = name
    else:
        key = ALIASES.get(str(name).lower(), str(name).lower())
        if key not in RECIPES:
            raise ValueError(f"unknown recipe {name!r}; choose one of {', '.join(RECIPES)} (or centered-1..3)")
        recipe = RECIPES[key]
    overrides = {k: v for k, v in overrides.items() if v is not None}
    if "radii" in overrides:
        overrides["radii"] = tuple(float(r) for r in overrides["radii"])
    return dataclasses.replace(recipe, **overrides) if overrides else recipe


def _splits(count: int, seed: int) -> np.ndarray:
    """60 / 20 / 20 train / val / test from a permutation of the ids (depends on seed and count only)."""
    perm = np.random.default_rng(np.random.SeedSequence([int(seed), 602020])).permutation(count)
    n_train, n_val = int(round(0.6 * count)), int(round(0.2 * count))
    split = np.empty(count, dtype="<U5")
    split[perm[:n_train]] = "train"
    split[perm[n_train : n_train + n_val]] = "val"
    split[perm[n_train + n_val :]] = "test"
    return split


def recipe_poses(recipe: Recipe, scale: float = 1.0, seed: int = 0) -> dict[str, np.ndarray]:
    """Poses ``q`` (N, 4), ``t`` (N, 3), labels per level (N,) and the split (N,) of a recipe."""
    if recipe.trajectory:
        from jaxpose.datasets.trajectory import flight_like_poses, flight_set_poses

        if recipe.training:  # stream 1: never flight-1k's orbits; centred, as the classifier's views are
            poses = flight_set_poses(
                recipe.trajectory, seed=seed, trajectories=recipe.trajectories, max_pointing_deg=0.0, stream=1
            )
        elif recipe.trajectories > 1:
            poses = flight_set_poses(recipe.trajectory, seed=seed, trajectories=recipe.trajectories)
        else:
            poses = flight_like_poses(recipe.trajectory, seed=seed)
        q, t = poses["q"], poses["t"]
    else:
        grid = PoseGrid(recipe.radii, scaled_n(recipe.n, scale), recipe.m, seed=seed + 1)
        lab = grid.labels()
        q, t = lab.q, lab.t + np.asarray(recipe.offset)
    import jax

    with jax.enable_x64(True):
        labels = {
            level: np.asarray(assign_labels(q, np.linalg.norm(t, axis=1), PoseGrid.preset(level)), np.int32)
            for level in recipe.levels
        }
    return {"q": np.asarray(q), "t": np.asarray(t), "labels": labels, "split": _splits(len(q), seed)}


def model_digest(model: scene_mod.Model) -> str:
    """sha256 over a model's geometry and materials: a dataset's images depend on nothing else of the model."""
    h = hashlib.sha256()
    for p in model.parts:
        m = p.material
        h.update(repr((p.name, m.name, m.albedo, m.specular, m.shininess, m.emissive)).encode())
        for a in (p.positions, p.normals, p.uv) + (() if m.texture is None else (m.texture,)):
            h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()


def default_out(recipe: Recipe, scale: float, seed: int, model: scene_mod.Model) -> Path:
    """``$JAXPOSE_CACHE/datasets/<recipe>[-<appearance>][-<effects>]-s<scale>-seed<seed>[-<model>]``: outside
    the repository (the appearance and effects named when they are not the named recipe's own)."""
    from jaxpose._files import cache_dir

    tag = "" if model.name == "tango" else f"-{model.name}-{model_digest(model)[:8]}"
    base = RECIPES.get(recipe.name, _CLEAN)  # the appearance and effects are named where they are not the recipe's
    look = "".join(f"-{v}" for v, b in ((recipe.appearance, base.appearance), (recipe.effects, base.effects)) if v != b)
    return cache_dir("datasets") / f"{recipe.name}{look}-s{scale:g}-seed{seed}{tag}"


def synthesize(
    recipe: str | Recipe,
    out: str | Path | None = None,
    *,
    scale: float = 1.0,
    model: scene_mod.Model | str | Path | None = None,
    camera: Camera = PAPER_CAMERA,
    lighting: Lighting = Lighting(),
    samples: int = 4,
    seed: int = 0,
    shard: int = 0,
    num_shards: int = 1,
    shard_size: int = 1000,
    processes: int | None = None,
    progress: bool = True,
    **overrides,
) -> Path:
    """Build (or finish) a dataset folder; returns it. Resumable; see :mod:`jaxpose.datasets.store`."""
    import moderngl

    import jaxpose
    from jaxpose.datasets import store
    from jaxpose.render import RenderPool, sensor

    recipe = get_recipe(recipe, **overrides)
    # what the request needs, refused before any work: camera locations, memory for the poses, disk for images
    check_scale(scale)
    count = recipe.image_count(scale)
    check_memory(count * 400, f"{count} images' poses and labels")
    check_disk(count * camera.height * camera.width, out, f"{count} images of {camera.width} x {camera.height}")
    if model is None:
        model = scene_mod.tango()
    elif not isinstance(model, scene_mod.Model):
        model = scene_mod.load(model)
    poses = recipe_poses(recipe, scale, seed)
    randomiser = get_appearance(recipe.appearance)
    # each image's appearance, from the seed and its index alone (recorded in the pose table: every image's
    # conditions are known, and a resumed or sharded writer renders the same)
    looks = None if randomiser is None else randomiser.draw(np.arange(len(poses["q"])), seed=seed, q=poses["q"])
    columns = None if looks is None else looks.columns(poses["q"])
    table = store.pose_table(poses["q"], poses["t"], poses["split"], poses["labels"], columns)
    params = {
        "recipe": recipe.name,
        "recipe_fields": recipe.fields(),
        "scale": scale,
        "seed": seed,
        "model": {"name": model.name, "sha256": model_digest(model), "triangles": model.num_triangles},
        "camera": as_json(camera),
        "lighting": as_json(lighting),
        "msaa_samples": samples,
    }
    if randomiser is not None:  # the distribution the pose table's appearance columns were drawn from
        params["appearance"] = {"name": recipe.appearance, **as_json(randomiser)}
    levels = {}
    for level in recipe.levels:
        g = PoseGrid.preset(level)
        levels[level] = {"num_labels": g.num_labels, "radii": list(g.radii), "n": g.n, "m": g.m}
    software = {"jaxpose": jaxpose.__version__, "numpy": np.__version__, "moderngl": moderngl.__version__}
    out = Path(out) if out is not None else default_out(recipe, scale, seed, model)
    pool = None

    def render(ids: np.ndarray) -> np.ndarray:
        nonlocal pool
        if pool is None and recipe.renderer == "jaxpose":
            import os

            from jaxpose.render import Renderer

            workers = processes or len(os.sched_getaffinity(0))
            # Worker processes pay a start-up of a second or two each: not worth it for small sets.
            if workers > 1 and len(table) >= 2000:
                pool = RenderPool(model, camera, processes=workers, lighting=lighting, samples=samples)
            else:
                pool = Renderer(model, camera, lighting=lighting, samples=samples)
        if recipe.renderer == "pyrender":
            from jaxpose.render.peer import pyrender_images

            images = pyrender_images(model, table["q"][ids], table["t"][ids], camera, lighting)
        else:
            images = pool.render(table["q"][ids], table["t"][ids], appearance=None if looks is None else looks[ids])
        if recipe.noise_variance > 0:
            images = sensor.gaussian_noise(images, recipe.noise_variance, seed=seed, indices=ids)
        if recipe.effects != "none":
            from jaxpose.render.effects import PRESETS

            images = PRESETS[recipe.effects].apply(images, seed=seed, indices=ids)
        return images

    try:
        return store.write(
            out,
            params,
            table,
            (camera.height, camera.width),
            render,
            shard_size=shard_size,
            shard=shard,
            num_shards=num_shards,
            levels=levels,
            software=software,
            progress=progress,
        )
    finally:
        if pool is not None:
            pool.close()
