"""How far the refiner holds on images it did not make: from the truth turned by 10 deg and the range 5 % off, on
flight-like poses, under named conditions that the refiner is not told of.

    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/domain_shift.py [--images 40] \\
        [--conditions default sun camera earth pyrender] [--json FILE.json] [--montage FILE.png]
    PYOPENGL_PLATFORM=egl .venv/bin/python experiments/domain_shift.py --images 40 \
        --datasets $JAXPOSE_CACHE/datasets/flight-1k-s1-seed0 $JAXPOSE_CACHE/datasets/flight-1k-earth-s1-seed0 ...

With ``--datasets`` the images are the first ``--images`` of each folder (the domain-shift recipes of
:mod:`jaxpose.datasets.recipes`: flight-1k's poses under one shift each), with their recorded poses.

The poses: ``flight_set_poses(--images, seed=3, trajectories=--images // 4)``, flight-like rendezvous at 6-14 m
with the target off the boresight by up to a few degrees (not a label grid's). The refiner is
``Refiner(scene.tango())`` with its defaults (the default sun, a black sky, no sensor model beyond the noise it
measures). The conditions, all in one process (each renderer keeps its own EGL display and context):

- ``default``: jaxpose's renderer, the default sun, black sky: the images every report measures (the renderer
  grading itself);
- ``sun``: the same renderer, the sun from another direction in the camera frame and dimmer, a dimmer ambient;
- ``camera``: the default images through a mild camera (``jaxpose.render.effects.PRESETS["mild"]``): Gaussian blur
  0.8 px, gamma 0.8, white noise sigma 0.02 (clipped), JPEG quality 75 (Pillow), each seeded by the image's index;
- ``earth``: the default images over a bright Earth-like disk filling part of the frame (a limb, a brightness
  falling off towards it, smooth cloud bands), laid in where the depth pass sees space;
- ``pyrender``: an independent renderer (pyrender's physically based shading of the packaged ``tango.obj``, a
  directional sun along the default sun's direction and an ambient term): no pixel from jaxpose's shaders;
- ``sun-told`` (not run by default): ``sun``'s images, the refiner given their true lighting;
- ``sun-direction`` (not run by default): ``sun``'s images, the refiner given only the sun's camera-frame direction
  (``Refiner.refine(..., sun=...)``, within ``LightingConfig.tolerance_deg``).

With ``--background never`` the refiner takes the image as it is (``BackgroundConfig(mode="never")``; by default
it cuts the target out of a sky that is not black, :mod:`jaxpose.refine.background`). With ``--geometry-score``
the refiner's score leaves the shading out (``ScoreConfig(shading=False)``: silhouette IoU
x (1 - capped chamfer)), on every condition. With ``--estimate-lighting`` the refiner is still told nothing, and
fits each hypothesis' lighting to the image (``LightingConfig(estimate=True)``, :mod:`jaxpose.refine.lighting`).

Per condition it prints the mean and median E_R (scipy's angle between the true and the refined rotation), the
share within 2 deg, the mean E_T over the range, the converged share and the mean E_R of the converged answers.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

CONDITIONS = ("default", "sun", "camera", "earth", "pyrender")
#: Conditions that are measured but are not a shift the refiner is blind to: ``sun-told`` is ``sun``'s images with
#: the refiner given their true lighting (how much of the sun's damage is the lighting the refiner assumes);
#: ``sun-direction`` the same images with only the sun's camera-frame direction given (``refine(..., sun=...)``:
#: a chaser knows its own attitude), intensity and ambient left to the fit.
TOLD = ("sun-told", "sun-direction")
OTHER_SUN = {"sun": (0.55, -0.45, -0.70), "frame": "camera", "intensity": 1.1, "ambient": 0.05}


def _wxyz(r: Rotation) -> np.ndarray:
    return r.as_quat()[..., [3, 0, 1, 2]]


def earth_background(shape: tuple[int, int], index: int) -> np.ndarray:
    """A bright Earth-like disk (0..1) in part of a frame of ``shape``: its centre below and beside the frame, a
    limb crossing it, brightness falling off towards the limb, smooth cloud bands; placed by ``index``."""
    h, w = shape
    rng = np.random.default_rng([7, index])
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    angle = rng.uniform(0, 2 * np.pi)
    cu, cv = w / 2 + 1.1 * w * np.cos(angle), h / 2 + 1.1 * h * np.sin(angle)
    radius = 1.1 * max(h, w) * rng.uniform(0.75, 0.95)
    r = np.hypot(uu - cu, vv - cv) / radius
    disk = r < 1.0
    clouds = 0.5 + 0.5 * np.sin(uu / rng.uniform(9, 15) + 2 * np.sin(vv / rng.uniform(11, 19)) + rng.uniform(0, 6))
    shade = np.sqrt(np.clip(1.0 - r**2, 0.0, 1.0))  # a sphere lit from the camera: dim at the limb
    return np.where(disk, np.clip(0.35 + 0.35 * clouds, 0, 1) * (0.4 + 0.6 * shade), 0.0)


def over_earth(renderer, q: np.ndarray, t: np.ndarray, images: np.ndarray) -> np.ndarray:
    """``images`` with the Earth-like background laid in wherever the depth pass sees space."""
    depth = renderer.depth(q, t)
    out = images.copy()
    for i in range(len(images)):
        sky = ~np.isfinite(depth[i])
        out[i][sky] = np.rint(255 * earth_background(images.shape[1:], i))[sky].astype(np.uint8)
    return out


def images_for(condition: str, q: np.ndarray, t: np.ndarray, default, camera) -> np.ndarray:
    from jaxpose.render import Lighting, Renderer, scene

    if condition == "default":
        return default.render(q, t)
    if condition == "sun":
        with Renderer(scene.tango(), camera, lighting=Lighting(**OTHER_SUN), samples=4) as other:
            return other.render(q, t)
    if condition == "camera":
        from jaxpose.render.effects import PRESETS

        return PRESETS["mild"].apply(default.render(q, t))
    if condition == "earth":
        return over_earth(default, q, t, default.render(q, t))
    if condition == "pyrender":
        from jaxpose.render.peer import pyrender_images

        return pyrender_images(scene.tango(), q, t, camera)
    raise ValueError(f"unknown condition {condition!r}; choose from {', '.join(CONDITIONS)}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=int, default=40)
    parser.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=CONDITIONS + TOLD)
    parser.add_argument("--json", type=Path, help="write the rows here too")
    parser.add_argument("--montage", type=Path, help="also write a PNG of 4 images under every condition")
    parser.add_argument(
        "--geometry-score",
        action="store_true",
        help="the refiner's score without the shading (ScoreConfig(shading=False))",
    )
    parser.add_argument(
        "--estimate-lighting",
        action="store_true",
        help="the refiner fits each hypothesis' lighting to the image (LightingConfig(estimate=True))",
    )
    parser.add_argument(
        "--background",
        choices=("auto", "never"),
        default="auto",
        help="auto (default): the refiner cuts the target out of a sky that is not black; never: the image as it "
        "is (BackgroundConfig(mode=...))",
    )
    parser.add_argument(
        "--datasets",
        type=Path,
        nargs="+",
        help="instead of --conditions: refine the first --images images of these dataset folders (the suite's "
        "recipes: jaxpose synth flight-1k-earth, ...), each a condition named by its recipe",
    )
    args = parser.parse_args(argv)

    from jaxpose.datasets.trajectory import flight_set_poses
    from jaxpose.pose.camera import PAPER_CAMERA
    from jaxpose.refine import BackgroundConfig, LightingConfig, RefineConfig, Refiner, ScoreConfig
    from jaxpose.render import Lighting, scene

    sets = {}
    if args.datasets:
        from jaxpose.datasets import store

        for folder in args.datasets:
            ds = store.Dataset(folder)
            ids = np.arange(min(args.images, len(ds)))
            sets[ds.manifest["params"]["recipe"]] = (ds.images(ids), ds.poses["q"][ids], ds.poses["t"][ids])
        q, t = next(iter(sets.values()))[1:]
        if any(not (np.array_equal(v[1], q) and np.array_equal(v[2], t)) for v in sets.values()):
            raise SystemExit("--datasets must share their poses (the suite's recipes do, with the same seed)")
        args.conditions = list(sets)
    else:
        poses = flight_set_poses(args.images, seed=3, trajectories=max(1, args.images // 4))
        q, t = np.asarray(poses["q"], np.float64), np.asarray(poses["t"], np.float64)
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(len(q), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    truth = Rotation.from_quat(q[:, [1, 2, 3, 0]])
    q0 = _wxyz(Rotation.from_rotvec(np.radians(10.0) * axes) * truth)
    t0 = t * (1 + rng.choice([-0.05, 0.05], size=(len(q), 1)))
    rows, shown = [], {}
    print("| images | mean / median E_R [deg] | within 2 deg | mean E_T / range | converged (their mean E_R) | s/img |")
    print("|---|---|---|---|---|---|")
    config = RefineConfig(
        score=ScoreConfig(shading=not args.geometry_score),
        lighting=LightingConfig(estimate=args.estimate_lighting),
        background=BackgroundConfig(mode=args.background),
    )
    with Refiner(scene.tango(), config=config) as refiner:
        for condition in args.conditions:
            if condition in sets:
                images = sets[condition][0]
            else:
                images = images_for(condition.split("-")[0], q, t, refiner.renderer, PAPER_CAMERA)
            shown[condition] = images[:4]
            start = time.perf_counter()
            if condition == "sun-told":
                with Refiner(scene.tango(), lighting=Lighting(**OTHER_SUN), config=config) as told:
                    out = [told.refine(images[i], q0[i], t0[i]) for i in range(len(q))]
            elif condition == "sun-direction":
                out = [refiner.refine(images[i], q0[i], t0[i], sun=OTHER_SUN["sun"]) for i in range(len(q))]
            else:
                out = [refiner.refine(images[i], q0[i], t0[i]) for i in range(len(q))]
            seconds = (time.perf_counter() - start) / len(q)
            answered = np.array([np.all(np.isfinite(o.q)) for o in out])
            e_r = np.array(
                [
                    np.degrees((Rotation.from_quat(o.q[[1, 2, 3, 0]]).inv() * truth[i]).magnitude()) if ok else 180.0
                    for i, (o, ok) in enumerate(zip(out, answered, strict=True))
                ]
            )
            e_t = np.array([np.linalg.norm(o.t - t[i]) / np.linalg.norm(t[i]) if ok else 1.0 for i, (o, ok) in
                            enumerate(zip(out, answered, strict=True))])  # fmt: skip
            conv = np.array([o.converged for o in out])
            row = {
                "condition": condition,
                "images": len(q),
                "E_R_mean": float(e_r.mean()),
                "E_R_median": float(np.median(e_r)),
                "within_2deg": float(np.mean(e_r < 2.0)),
                "E_T_over_range_mean": float(e_t.mean()),
                "converged": float(conv.mean()),
                "converged_E_R_mean": float(e_r[conv].mean()) if conv.any() else float("nan"),
                "seconds_per_image": seconds,
            }
            rows.append(row)
            print(
                f"| {condition} | {row['E_R_mean']:.2f} / {row['E_R_median']:.2f} | {100 * row['within_2deg']:.0f} % | "
                f"{100 * row['E_T_over_range_mean']:.2f} % | {100 * row['converged']:.0f} % "
                f"({row['converged_E_R_mean']:.2f}) | {seconds:.1f} |",
                flush=True,
            )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    if args.montage:
        montage(shown, args.montage)
    return 0


def montage(shown: dict, path: Path) -> None:
    """A PNG with one row per condition (its name on the left) and one column per image."""
    from PIL import Image, ImageDraw

    names = list(shown)
    h, w = next(iter(shown.values())).shape[1:]
    label = 90
    sheet = Image.new("L", (label + w * max(len(v) for v in shown.values()), h * len(names)), 0)
    draw = ImageDraw.Draw(sheet)
    for r, name in enumerate(names):
        draw.text((6, r * h + h // 2 - 6), name, fill=255)
        for c, image in enumerate(shown[name]):
            sheet.paste(Image.fromarray(image), (label + c * w, r * h))
    sheet.save(path)


if __name__ == "__main__":
    raise SystemExit(main())
