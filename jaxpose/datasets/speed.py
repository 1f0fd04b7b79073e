"""Exchange with the SPEED dataset's layout (Kisantal et al., ESA/Stanford pose estimation challenge).

SPEED stores, per image, ``{"filename", "q_vbs2tango", "r_Vo2To_vbs_true"}`` and its public tools project body
points with ``x_cam = quat2dcm(q)^T p + r``, ``quat2dcm`` being their scalar-first direction-cosine matrix.
``quat2dcm(q)^T`` is the Hamilton rotation matrix of ``q``, so ``q_vbs2tango`` equals jaxpose's ``q(R_BC)`` and
``r_Vo2To_vbs_true`` equals ``t_BC``; ``tests/test_speed.py`` checks this with SPEED's own projection formula
rather than by reasoning about conjugates.

Layout written by :func:`export_speed` and read by :func:`import_speed`::

    OUT/camera.json             {"Nu", "Nv", "fx", "fy", "ccx", "ccy", "cameraMatrix", "distCoeffs"} (pixels)
    OUT/<split>.json            [{"filename", "q_vbs2tango", "r_Vo2To_vbs_true"}, ...]
    OUT/images/<split>/imgNNNNNN.png
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from jaxpose._files import inside, read_json
from jaxpose._progress import progress_bar
from jaxpose.datasets import store

__all__ = ["quat2dcm", "export_speed", "import_speed"]


def quat2dcm(q: np.ndarray) -> np.ndarray:
    """SPEED's ``quat2dcm`` (scalar first), transcribed from its public utilities."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q)
    q0, q1, q2, q3 = q
    dcm = np.zeros((3, 3))
    dcm[0, 0] = 2 * q0**2 - 1 + 2 * q1**2
    dcm[1, 1] = 2 * q0**2 - 1 + 2 * q2**2
    dcm[2, 2] = 2 * q0**2 - 1 + 2 * q3**2
    dcm[0, 1] = 2 * q1 * q2 + 2 * q0 * q3
    dcm[0, 2] = 2 * q1 * q3 - 2 * q0 * q2
    dcm[1, 0] = 2 * q1 * q2 - 2 * q0 * q3
    dcm[1, 2] = 2 * q2 * q3 + 2 * q0 * q1
    dcm[2, 0] = 2 * q1 * q3 + 2 * q0 * q2
    dcm[2, 1] = 2 * q2 * q3 - 2 * q0 * q1
    return dcm


def export_speed(dataset: str | Path, out: str | Path, splits=("train", "val", "test")) -> Path:
    """Write a jaxpose dataset as PNG images and SPEED-style JSON label files; returns ``out``."""
    from PIL import Image

    ds = store.Dataset(dataset).check()
    out = Path(out)
    cam = ds.manifest["params"].get("camera", {})
    h, w = ds.image_shape
    k = [[cam.get("fx", 0.0), 0.0, cam.get("cx", 0.0)], [0.0, cam.get("fy", 0.0), cam.get("cy", 0.0)], [0, 0, 1]]
    out.mkdir(parents=True, exist_ok=True)
    camera = {"Nu": w, "Nv": h, "fx": cam.get("fx"), "fy": cam.get("fy"), "ccx": cam.get("cx"), "ccy": cam.get("cy")}
    camera |= {"cameraMatrix": k, "distCoeffs": [0.0] * 5, "units": "pixels"}
    (out / "camera.json").write_text(json.dumps(camera, indent=1) + "\n")
    for split in splits:
        ids = ds.split_ids(split)
        folder = out / "images" / split
        folder.mkdir(parents=True, exist_ok=True)
        records = []
        for s in progress_bar(iterable=range(0, len(ids), 256), desc=f"export {split}", unit="batch"):
            batch = ids[s : s + 256]
            for i, img in zip(batch, ds.images(batch), strict=True):
                name = f"img{int(i):06d}.png"
                Image.fromarray(img).save(folder / name)
                row = ds.poses[int(i)]
                records.append(
                    {
                        "filename": name,
                        "q_vbs2tango": [float(x) for x in row["q"]],
                        "r_Vo2To_vbs_true": [float(x) for x in row["t"]],
                    }
                )
        (out / f"{split}.json").write_text(json.dumps(records, indent=1) + "\n")
    return out


def _pose_of(record: dict, where: str) -> tuple[np.ndarray, np.ndarray]:
    """``q`` (unit, wxyz as SPEED's ``q_vbs2tango``) and ``t`` of a SPEED record, or a StoreError naming it: a
    quaternion must be four finite numbers of norm 1 (to 1e-3; it is then normalised), a translation three finite
    numbers in front of the camera."""
    try:
        q = np.asarray(record["q_vbs2tango"], dtype=np.float64)
        t = np.asarray(record["r_Vo2To_vbs_true"], dtype=np.float64)
    except (TypeError, ValueError):
        raise store.StoreError(f"{where}: q_vbs2tango and r_Vo2To_vbs_true must be lists of numbers") from None
    if q.shape != (4,) or not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1) > 1e-3:
        raise store.StoreError(f"{where}: q_vbs2tango {record['q_vbs2tango']} is not a finite unit quaternion")
    if t.shape != (3,) or not np.all(np.isfinite(t)) or t[2] <= 0:
        raise store.StoreError(
            f"{where}: r_Vo2To_vbs_true {record['r_Vo2To_vbs_true']} is not a finite position in front of the camera"
        )
    return q / np.linalg.norm(q), t


def _open_gray(path: Path) -> np.ndarray:
    """An image file as 8-bit grayscale, or a StoreError naming it (missing, truncated, not an image, not a regular
    file, a decompression bomb)."""
    from jaxpose._files import load_image

    return np.asarray(load_image(path, error=store.StoreError).convert("L"))


def import_speed(
    folder: str | Path, out: str | Path, *, levels=("3000",), seed: int = 0, shard_size: int = 1000
) -> Path:
    """A jaxpose dataset from a SPEED-layout folder: its ``<split>.json`` files and grayscale images.

    Splits come from the file names (train / val / validation / test); labels at ``levels`` by Algorithm 1.
    """
    import jax

    from jaxpose.pose.posegrid import PoseGrid, assign_labels

    folder = Path(folder)
    rows = []
    for split, names in (("train", ("train",)), ("val", ("val", "validation")), ("test", ("test",))):
        for name in names:
            f = folder / f"{name}.json"
            if f.exists():
                records = read_json(f, error=store.StoreError)
                if not isinstance(records, list):
                    raise store.StoreError(f"{f}: not a list of records")
                for k, r in enumerate(records):
                    if not isinstance(r, dict):
                        raise store.StoreError(f"{f}: record {k} is not an object: {r!r:.80}")
                    for key in ("filename", "q_vbs2tango", "r_Vo2To_vbs_true"):
                        if key not in r:
                            raise store.StoreError(f"{f}: record {k} lacks {key!r}: {r}")
                    q_k, t_k = _pose_of(r, f"{f}: record {k} ({r['filename']!r})")
                    what = f"{f}: image filename"
                    path = inside(folder / "images", f"{name}/{r['filename']}", what=what, error=store.StoreError)
                    if not path.exists():
                        path = inside(folder / "images", r["filename"], what=what, error=store.StoreError)
                    if not path.exists():
                        raise store.StoreError(f"{f}: image {r['filename']!r} not found under {folder / 'images'}")
                    rows.append((split, path, q_k, t_k))
    if not rows:
        raise store.StoreError(f"{folder}: no train.json, val.json or test.json with records")
    w, h = _open_gray(rows[0][1]).shape[::-1]
    q = np.array([r[2] for r in rows], dtype=np.float64)
    t = np.array([r[3] for r in rows], dtype=np.float64)
    with jax.enable_x64(True):
        labels = {
            lv: np.asarray(assign_labels(q, np.linalg.norm(t, axis=1), PoseGrid.preset(lv)), np.int32) for lv in levels
        }
    table = store.pose_table(q, t, np.array([r[0] for r in rows]), labels)
    digest = hashlib.sha256()
    for r in rows:
        digest.update(r[1].read_bytes())

    def render(ids):
        images = np.empty((len(ids), h, w), np.uint8)
        for k, i in enumerate(ids):
            img = _open_gray(rows[int(i)][1])
            if img.shape != (h, w):
                raise store.StoreError(f"{rows[int(i)][1]}: {img.shape[::-1]} pixels, the first image has {(w, h)}")
            images[k] = img
        return images

    cam_file = folder / "camera.json"
    params = {
        "recipe": "speed-import",
        "source_sha256": digest.hexdigest(),
        "seed": seed,
        "camera_json": read_json(cam_file, error=store.StoreError) if cam_file.exists() else None,
    }
    levels_info = {lv: {"num_labels": PoseGrid.preset(lv).num_labels} for lv in levels}
    return store.write(out, params, table, (h, w), render, shard_size=shard_size, levels=levels_info, progress=False)
