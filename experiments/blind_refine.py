"""The one-shot ``refine(image, model)`` with no starts: how often the blind start, the flip retry and the global
search find the pose, on the renderer's own default images (not on any shifted condition).

    .venv/bin/python experiments/blind_refine.py [--images 3] [--range 8] [--json FILE.json]

Each image is the procedural Tango at a random attitude (scipy's ``Rotation.random(random_state=i)``) at the
range given, slightly off the boresight, rendered as the datasets are (4x MSAA, the default sun). The error is
scipy's angle between the true and the answered rotation; the seconds include building the refiner.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from jaxpose.refine import refine
from jaxpose.render import Renderer, scene


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=int, default=3)
    parser.add_argument("--range", type=float, default=8.0, help="target range in metres")
    parser.add_argument("--json", type=Path, help="write the rows here too")
    args = parser.parse_args(argv)
    model = scene.tango()
    t = np.array([0.2, -0.1, args.range])
    rows = []
    with Renderer(model) as renderer:
        for i in range(args.images):
            truth = Rotation.random(random_state=i)
            image = renderer.render(truth.as_quat()[[3, 0, 1, 2]][None], t[None])[0]
            t0 = time.perf_counter()
            out = refine(image, model)
            seconds = time.perf_counter() - t0
            e_r = float("nan")  # no answer (no target found)
            if np.all(np.isfinite(out.q)):
                e_r = float(np.degrees((Rotation.from_quat(np.asarray(out.q)[[1, 2, 3, 0]]).inv() * truth).magnitude()))
            row = {
                "image": i,
                "E_R_deg": e_r,
                "E_T_m": float(np.linalg.norm(np.asarray(out.t) - t)),
                "converged": bool(out.converged),
                "source": out.source,
                "seconds": round(seconds, 1),
            }
            rows.append(row)
            print(
                f"image {i}: E_R {e_r:.2f} deg, E_T {row['E_T_m']:.3f} m, converged {row['converged']}, "
                f"from {row['source']}, {row['seconds']} s"
            )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
