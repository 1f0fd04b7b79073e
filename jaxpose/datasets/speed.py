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
    numbers in front of the camera whose range is a finite float too."""
    try:
        q = np.asarray(record["q_vbs2tango"], dtype=np.float64)
        t = np.asarray(record["r_Vo2To_vbs_true"], dtype=np.float64)
    except (TypeError, ValueError, OverflowError):  # OverflowError: an integer beyond any float (400 digits)
        raise store.StoreError(
            f"{where}: q_vbs2tango and r_Vo2To_vbs_true must be lists of numbers that fit a float"
        ) from None
    if q.shape != (4,) or not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1) > 1e-3:
        raise store.StoreError(f"{where}: q_vbs2tango {record['q_vbs2tango']} is not a finite unit quaternion")
    with np.errstate(over="ignore"):
        far = t.shape == (3,) and not np.isfinite(np.linalg.norm(t))  # 1e300: each finite, the range not
    if t.shape != (3,) or not np.all(np.isfinite(t)) or t[2] <= 0 or far:
        raise store.StoreError(
            f"{where}: r_Vo2To_vbs_true {record['r_Vo2To_vbs_true']} is not a finite position in front of the camera"
        )
    return q / np.linalg.norm(q), t


def _number(v) -> float | None:
    """``v`` as a finite float, or None for anything else (a string, a bool, None, an integer beyond any float)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    try:
        f = float(v)
    except OverflowError:
        return None
    return f if np.isfinite(f) else None


#: How far a SPEED ``cameraMatrix`` may be from the nominal ``fx / ppx`` when the focal length is given in metres:
#: SPEED+'s calibrated matrix (2988.6 px) is 0.5 % from its nominal 0.0176 m / 5.86 um (3003.4 px); a matrix in
#: other units, or a pitch in micrometres, is off by orders of magnitude.
NOMINAL_FOCAL_TOLERANCE = 0.02


def check_camera_json(cam, where: Path, image_size: tuple[int, int]) -> dict:
    """``cam`` if it is a SPEED ``camera.json`` that describes these images, else a StoreError naming ``where`` and
    the field: ``Nu`` x ``Nv`` positive integers equal to the images' ``image_size`` (width, height); ``fx``, ``fy``
    positive and ``ccx``, ``ccy`` finite; ``ppx``, ``ppy`` (when present) positive; ``cameraMatrix`` (when present)
    3 x 3 finite numbers with no skew and a last row of 0 0 1 that agrees with the focal lengths and centre in
    pixels; ``distCoeffs`` (when present) 4, 5, 8, 12 or 14 finite numbers (OpenCV's lengths).

    Units, as the SPEED files write them: with ``ppx``/``ppy`` (the pixel pitch, metres per pixel) ``fx``/``fy``
    are the focal length in metres and the pixel focal lengths are ``fx / ppx``, ``fy / ppy`` (a calibrated
    ``cameraMatrix`` is then the truth and need only be within :data:`NOMINAL_FOCAL_TOLERANCE` of them); without
    a pitch ``fx``/``fy`` are pixels (what :func:`export_speed` writes) and the matrix must equal them.
    :func:`pinhole` reads the pixel intrinsics from a checked camera."""
    if not isinstance(cam, dict):
        raise store.StoreError(f"{where}: not a camera (a JSON object), got {type(cam).__name__}")
    for key in ("Nu", "Nv", "fx", "fy", "ccx", "ccy"):
        if key not in cam:
            raise store.StoreError(f"{where}: no {key!r} field")
    for key in ("Nu", "Nv"):
        v = cam[key]
        if isinstance(v, bool) or not isinstance(v, int) or not 0 < v < 1 << 20:
            raise store.StoreError(f"{where}: {key!r} must be a positive number of pixels, got {v!r:.80}")
    pitch = "ppx" in cam or "ppy" in cam
    for key, positive in (("fx", True), ("fy", True), ("ccx", False), ("ccy", False)) + (
        (("ppx", True), ("ppy", True)) if pitch else ()
    ):
        v = _number(cam.get(key))
        if v is None or (positive and v <= 0):
            unit = "metres per pixel" if key in ("ppx", "ppy") else "metres" if pitch and key[0] == "f" else "pixels"
            want = f"a positive number of {unit}" if positive else f"a finite number of {unit}"
            raise store.StoreError(f"{where}: {key!r} must be {want}, got {cam.get(key)!r:.80}")
    if (cam["Nu"], cam["Nv"]) != tuple(image_size):
        raise store.StoreError(
            f"{where}: says the images are {cam['Nu']} x {cam['Nv']} pixels (Nu x Nv), they are "
            f"{image_size[0]} x {image_size[1]}"
        )
    fx, fy = (cam["fx"] / cam["ppx"], cam["fy"] / cam["ppy"]) if pitch else (cam["fx"], cam["fy"])
    if not (np.isfinite(fx) and np.isfinite(fy)):
        raise store.StoreError(f"{where}: fx / ppx, fy / ppy ({fx}, {fy} pixels) are not finite")
    if "cameraMatrix" in cam:
        k = cam["cameraMatrix"]
        rows = k if isinstance(k, list) and len(k) == 3 and all(isinstance(r, list) and len(r) == 3 for r in k) else []
        values = [_number(v) for r in rows for v in r]
        if len(values) != 9 or None in values:
            raise store.StoreError(f"{where}: 'cameraMatrix' must be 3 x 3 finite numbers, got {k!r:.80}")
        m = np.reshape(values, (3, 3))
        if m[0, 1] != 0 or m[1, 0] != 0 or not np.array_equal(m[2], [0, 0, 1]) or m[0, 0] <= 0 or m[1, 1] <= 0:
            raise store.StoreError(
                f"{where}: 'cameraMatrix' {k} is not a pinhole camera's [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] "
                "(positive focal lengths, no skew)"
            )
        centre = np.allclose(m[:2, 2], [cam["ccx"], cam["ccy"]], rtol=1e-6, atol=1e-6)
        if pitch:
            focal = np.allclose(m[[0, 1], [0, 1]], [fx, fy], rtol=NOMINAL_FOCAL_TOLERANCE, atol=0)
        else:
            focal = np.allclose(m[[0, 1], [0, 1]], [fx, fy], rtol=1e-6, atol=1e-6)
        if not (focal and centre):
            said = f"fx / ppx, fy / ppy, ccx, ccy ({fx:.6g}, {fy:.6g}" if pitch else f"fx, fy, ccx, ccy ({fx}, {fy}"
            hint = "" if pitch else " (a focal length in metres needs ppx, ppy: the pixel pitch in metres)"
            raise store.StoreError(
                f"{where}: 'cameraMatrix' {k} disagrees with {said}, {cam['ccx']}, {cam['ccy']} pixels){hint}"
            )
    if "distCoeffs" in cam:
        d = cam["distCoeffs"]
        if not (isinstance(d, list) and len(d) in (4, 5, 8, 12, 14) and all(_number(v) is not None for v in d)):
            raise store.StoreError(f"{where}: 'distCoeffs' must be 4, 5, 8, 12 or 14 finite numbers, got {d!r:.80}")
    return cam


def pinhole(cam: dict) -> dict:
    """The pixel intrinsics ``{fx, fy, cx, cy, width, height}`` (:class:`jaxpose.pose.camera.Camera`'s fields)
    of a camera.json :func:`check_camera_json` accepted: its ``cameraMatrix`` when it has one, else ``fx / ppx``,
    ``fy / ppy`` with a pixel pitch, else ``fx``, ``fy``; the centre ``ccx``, ``ccy``."""
    if "cameraMatrix" in cam:
        (fx, _, cx), (_, fy, cy), _ = cam["cameraMatrix"]
    elif "ppx" in cam or "ppy" in cam:
        fx, fy, cx, cy = cam["fx"] / cam["ppx"], cam["fy"] / cam["ppy"], cam["ccx"], cam["ccy"]
    else:
        fx, fy, cx, cy = cam["fx"], cam["fy"], cam["ccx"], cam["ccy"]
    return {"fx": float(fx), "fy": float(fy), "cx": float(cx), "cy": float(cy), "width": cam["Nu"], "height": cam["Nv"]}


def _open_gray(path: Path) -> np.ndarray:
    """An image file as 8-bit grayscale, or a StoreError naming it (missing, truncated, not an image, not a regular
    file, a decompression bomb)."""
    from jaxpose._files import load_image

    return np.asarray(load_image(path, error=store.StoreError).convert("L"))


def _image_path(folder: Path, split_name: str, filename: str, what: str) -> Path | None:
    """Where a record's image is (``images/<split>/<file>``, else ``images/<file>``), or None; a name that leaves
    the folder, or that the file system cannot look up (too long, a NUL byte), is a StoreError naming it."""
    for relative in (f"{split_name}/{filename}", filename):
        path = inside(folder / "images", relative, what=what, error=store.StoreError)
        try:
            if path.exists():
                return path
        except (OSError, ValueError) as e:
            raise store.StoreError(f"{what} {filename!r:.80} cannot be looked up ({e})") from None
    return None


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
                    if not (isinstance(r["filename"], str) and r["filename"].strip()):
                        raise store.StoreError(f"{f}: record {k} has filename {r['filename']!r:.80}, not a file name")
                    q_k, t_k = _pose_of(r, f"{f}: record {k} ({r['filename']!r})")
                    path = _image_path(folder, name, r["filename"], f"{f}: image filename")
                    if path is None:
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
    camera = None
    if cam_file.exists():
        camera = check_camera_json(read_json(cam_file, error=store.StoreError), cam_file, (w, h))
    params = {"recipe": "speed-import", "source_sha256": digest.hexdigest(), "seed": seed, "camera_json": camera}
    if camera is not None:
        params["camera"] = pinhole(camera)
    levels_info = {lv: {"num_labels": PoseGrid.preset(lv).num_labels} for lv in levels}
    return store.write(out, params, table, (h, w), render, shard_size=shard_size, levels=levels_info, progress=False)
