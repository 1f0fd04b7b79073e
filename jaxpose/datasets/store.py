"""The on-disk dataset: a folder that numpy and json alone can read, written resumably, checked by checksums.

Layout of a dataset folder::

    manifest.json               what it is: recipe, parameters, versions, seed, counts, shards and their sha256,
                                and ``digest``: the sha256 of the rest of the manifest (an edit shows)
    poses.npy                   structured array, one row per image: id, q (w, x, y, z), t (m), range (m),
                                split ("train" / "val" / "test"), label_<level> for every label level; a set
                                rendered with a randomised appearance also each image's sun_camera, sun_body,
                                intensity, ambient, fill, fill_camera, albedo, specular, background and
                                background_seed (jaxpose.render.appearance.COLUMNS; Dataset.appearance)
    images/shard-00000.npy      uint8 (count, H, W), memory-mappable (np.load(..., mmap_mode="r"))
    parts/part-I-of-K.json      progress of each writer (``--shard I --num-shards K``)

Writing never leaves a half-written file under a final name: every file goes to a temporary name, is flushed,
then renamed. Each finished shard is recorded with its sha256 in the writer's part file, so a killed writer
(``kill -9``) resumes where it stopped, and the finished folder is byte-identical to an uninterrupted run (no
timestamps anywhere). When every part is complete the parts merge into ``manifest.json``.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from jaxpose._files import (
    atomic_save_npy,
    atomic_write_bytes,
    inside,
    json_bytes,
    read_json,
    remove_dead_temporaries,
    sha256_file,
    sha256_matches,
)
from jaxpose._progress import progress_bar

__all__ = ["FORMAT", "StoreError", "Dataset", "write", "verify", "pose_table", "manifest_digest", "SPLITS"]

FORMAT = "jaxpose-dataset/1"
SPLITS = ("train", "val", "test")


class StoreError(ValueError):
    """A dataset folder that is missing, incomplete, corrupted or of other parameters; names the file."""


def pose_table(q, t, split, labels: dict[str, np.ndarray], columns: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """The structured pose table (N,) from its columns (``labels``: level name to (N,) label ids; ``columns``:
    more per-image columns, such as the appearance each image was rendered under,
    :meth:`jaxpose.render.appearance.Appearance.columns`)."""
    q, t = np.asarray(q, np.float64), np.asarray(t, np.float64)
    n = len(q)
    fields = [("id", "<i8"), ("q", "<f8", (4,)), ("t", "<f8", (3,)), ("range", "<f8"), ("split", "<U5")]
    fields += [(f"label_{k}", "<i4") for k in labels]
    columns = {k: np.asarray(v) for k, v in (columns or {}).items()}
    fields += [(k, v.dtype.str, v.shape[1:]) if v.ndim > 1 else (k, v.dtype.str) for k, v in columns.items()]
    table = np.zeros(n, dtype=fields)
    for k, v in columns.items():
        table[k] = v
    table["id"] = np.arange(n)
    table["q"], table["t"] = q, t
    table["range"] = np.linalg.norm(t, axis=1)
    table["split"] = split
    for k, v in labels.items():
        table[f"label_{k}"] = v
    return table


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def check_manifest(m, where: Path) -> dict:
    """``m`` if it is a manifest of this format with every field of the right type, else :class:`StoreError`
    naming ``where`` and the field."""
    if not isinstance(m, dict):
        raise StoreError(f"{where}: not a manifest (a JSON object), got {type(m).__name__}")
    if m.get("format") != FORMAT:
        raise StoreError(f"{where}: format {m.get('format')!r}, expected {FORMAT!r}")

    def shape(v):
        return isinstance(v, list) and len(v) == 2 and all(_is_int(x) and x > 0 for x in v)

    def poses(v):
        return isinstance(v, dict) and isinstance(v.get("file"), str) and isinstance(v.get("sha256"), str)

    def levels(v):
        return isinstance(v, dict) and all(
            isinstance(x, dict) and _is_int(x.get("num_labels")) and x["num_labels"] > 0 for x in v.values()
        )

    for key, ok, want in (
        ("count", lambda v: _is_int(v) and v >= 0, "a count >= 0"),
        ("image_shape", shape, "[H, W]"),
        ("shard_size", lambda v: _is_int(v) and v > 0, "a count > 0"),
        ("shards", lambda v: isinstance(v, list), "a list"),
        ("poses", poses, '{"file", "sha256"}'),
        ("splits", lambda v: isinstance(v, dict) and all(_is_int(v.get(k)) for k in SPLITS), "train/val/test counts"),
        ("levels", levels, "{level: {num_labels}}"),
    ):
        if key not in m:
            raise StoreError(f"{where}: no {key!r} field")
        if not ok(m[key]):
            raise StoreError(f"{where}: {key!r} must be {want}, got {m[key]!r:.80}")
    for i, sh in enumerate(m["shards"]):
        if not (
            isinstance(sh, dict)
            and isinstance(sh.get("file"), str)
            and isinstance(sh.get("sha256"), str)
            and _is_int(sh.get("start"))
            and _is_int(sh.get("count"))
            and sh["count"] >= 0
        ):
            raise StoreError(f"{where}: shard {i} must be {{file, start, count, sha256}}, got {sh!r:.80}")
    plan = _plan(m["count"], m["shard_size"])
    if len(m["shards"]) != len(plan):
        raise StoreError(
            f"{where}: {len(m['shards'])} shard entries, but {m['count']} images in shards of {m['shard_size']} "
            f"make {len(plan)}"
        )
    for (i, start, n), sh in zip(plan, m["shards"], strict=True):
        if (sh["file"], sh["start"], sh["count"]) != (_shard_name(i), start, n):
            inside(where.parent, sh["file"], what=f"{where}: shard file", error=StoreError)  # a path that leaves
            raise StoreError(
                f"{where}: shard {i} must be {_shard_name(i)} holding images {start}..{start + n - 1}, the entry "
                f"says {sh['file']} from {sh['start']} ({sh['count']} images): entries swapped, duplicated or edited"
            )
    if m.get("image_dtype", "uint8") != "uint8":
        raise StoreError(f"{where}: 'image_dtype' must be 'uint8' got {m['image_dtype']!r:.80}")
    if "num_shards" in m and not (_is_int(m["num_shards"]) and m["num_shards"] >= 1):
        raise StoreError(f"{where}: 'num_shards' must be a count > 0, got {m['num_shards']!r:.80}")
    _check_levels(m["levels"], where)
    _check_params(m.get("params"), m["image_shape"], where)
    if "digest" in m and m["digest"] != manifest_digest(m):
        raise StoreError(f"{where}: its digest does not match its content (the manifest was edited or damaged)")
    return m


def _check_levels(levels: dict, where: Path) -> None:
    """Each level's label count fits a label id (int32), and a level named as a preset grid is that grid."""
    from jaxpose.pose.posegrid import PRESETS

    for level, info in levels.items():
        if info["num_labels"] >= 1 << 31:
            raise StoreError(f"{where}: level {level!r} has {info['num_labels']!r:.20} labels: over an int32")
        grid = PRESETS.get(level)
        if grid is None:
            continue
        want = {"num_labels": grid.num_labels, "n": grid.n, "m": grid.m, "radii": list(grid.radii)}
        for key, value in want.items():
            if key in info and info[key] != value:
                raise StoreError(
                    f"{where}: level {level!r} says {key} = {info[key]!r:.80}, the preset grid {level!r} has {value!r}"
                )


def _check_params(params, image_shape, where: Path) -> None:
    """The parameters the images were made with, where later steps read them: a rendered set's camera (of the
    images' size) and lighting must be valid, or the manifest is refused now rather than when they are used."""
    if not isinstance(params, dict):
        raise StoreError(f"{where}: 'params' must be an object, got {params!r:.80}")
    if "camera" in params:
        from jaxpose.pose.camera import Camera

        try:
            camera = Camera(**params["camera"])
        except (TypeError, ValueError, OverflowError) as e:
            raise StoreError(f"{where}: 'params.camera' is not a camera ({e})") from None
        if [camera.height, camera.width] != list(image_shape):
            raise StoreError(
                f"{where}: 'params.camera' is {camera.width} x {camera.height} pixels, the images are "
                f"{image_shape[1]} x {image_shape[0]}"
            )
    if "lighting" in params:
        from jaxpose.render.gl import Lighting

        fields = params["lighting"]
        try:
            fields = {k: tuple(v) if k in ("sun", "fill_direction") else v for k, v in dict(fields).items()}
            Lighting(**fields)
        except (TypeError, ValueError, OverflowError) as e:
            raise StoreError(f"{where}: 'params.lighting' is not a lighting ({e})") from None
    if "appearance" in params:
        from jaxpose.render.appearance import AppearanceRandomiser

        fields = params["appearance"]
        try:
            fields = {k: v for k, v in dict(fields).items() if k != "name"}
            tuples = {
                k: tuple(tuple(x) if isinstance(x, list) else x for x in v)
                for k, v in fields.items()
                if isinstance(v, list)
            }
            AppearanceRandomiser(**(fields | tuples))
        except (TypeError, ValueError, OverflowError) as e:
            raise StoreError(f"{where}: 'params.appearance' is not an appearance randomiser ({e})") from None


def manifest_digest(m: dict) -> str:
    """The sha256 of a manifest's content without its ``digest`` field (key-sorted JSON): what ``digest`` holds."""
    return hashlib.sha256(json_bytes({k: v for k, v in m.items() if k != "digest"})).hexdigest()


def check_poses(table: np.ndarray, levels: dict, where: Path) -> None:
    """Refuse a pose table with a non-finite or non-unit quaternion, a non-finite translation or a label outside
    its level's range, naming the first bad record."""
    need = {"id", "q", "t", "split"}
    if table.dtype.names is None or not need <= set(table.dtype.names):
        raise StoreError(f"{where}: not a jaxpose pose table (needs the fields {sorted(need)})")
    ids = table["id"]
    wrong = np.flatnonzero(ids != np.arange(len(table)))
    if len(wrong):
        i = int(wrong[0])
        raise StoreError(f"{where}: record {i} has id {ids[i]}; a pose table's ids are its row numbers 0..N-1")
    q, t = table["q"], table["t"]
    norm = np.linalg.norm(q, axis=-1)
    for bad, what in (
        (~np.all(np.isfinite(q), axis=-1) | (np.abs(norm - 1) > 1e-6), "a quaternion that is not unit and finite"),
        (~np.all(np.isfinite(t), axis=-1), "a translation that is not finite"),
    ):
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise StoreError(f"{where}: record {int(table['id'][i])} has {what}: q {q[i]}, t {t[i]}")
    if "sun_camera" in table.dtype.names:
        _check_appearance(table, where)
    for level, info in levels.items():
        col = f"label_{level}"
        if col in table.dtype.names:
            y = table[col]
            bad = (y < 0) | (y >= info["num_labels"])
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise StoreError(
                    f"{where}: record {int(table['id'][i])} has label {int(y[i])} at level {level}, outside "
                    f"0..{info['num_labels'] - 1}"
                )


def _check_appearance(table: np.ndarray, where: Path) -> None:
    """Refuse a pose table whose recorded appearance (:data:`jaxpose.render.appearance.COLUMNS`) is missing a
    column, or has a direction that is not unit, a body-frame sun that is not the camera-frame one seen from the
    record's attitude, a negative or non-finite strength, an unknown background or a negative seed, naming the
    first bad record."""
    from jaxpose.pose.rotations import quat_to_matrix
    from jaxpose.render.appearance import BACKGROUNDS, COLUMNS

    names = table.dtype.names
    missing = [c[0] for c in COLUMNS if c[0] not in names]
    if missing:
        raise StoreError(f"{where}: records an appearance without its columns {missing}")
    wrong = [c[0] for c in COLUMNS if np.dtype((c[1], c[2]) if len(c) > 2 else c[1]) != table.dtype[c[0]]]
    if wrong:
        raise StoreError(
            f"{where}: appearance columns {wrong} are not of the types {dict((c[0], c[1:]) for c in COLUMNS)}"
        )
    with np.errstate(all="ignore"):
        sun_body = np.einsum("nji,nj->ni", quat_to_matrix(table["q"]), table["sun_camera"])
        checks = [
            (~(np.abs(np.linalg.norm(table[c], axis=-1) - 1) <= 1e-6), f"a {c} direction that is not unit and finite")
            for c in ("sun_camera", "sun_body", "fill_camera")
        ]
        checks.append(
            (
                np.any(~(np.abs(sun_body - table["sun_body"]) <= 1e-6), axis=-1),
                "a sun_body that is not R_BC^T sun_camera",
            )
        )
        for c in ("intensity", "ambient", "fill", "albedo", "specular"):
            checks.append((~(np.isfinite(table[c]) & (table[c] >= 0)), f"an {c} that is not finite and >= 0"))
    checks.append((~np.isin(table["background"], BACKGROUNDS), f"a background not among {BACKGROUNDS}"))
    checks.append((table["background_seed"] < 0, "a negative background_seed"))
    for bad, what in checks:
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise StoreError(f"{where}: record {i} has {what}")


def _npy_header(path: Path) -> tuple[tuple, bool, np.dtype, int]:
    """A ``.npy`` file's shape, Fortran order, dtype and the offset of its data."""
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read(f)
        return shape, fortran, dtype, f.tell()


def _shard_fault(f: Path, entry: dict, image_shape) -> str | None:
    """What is wrong with shard file ``f`` against its manifest ``entry``, judged by its header and size (not its
    bytes): None when it holds uint8 (count, H, W) in C order and is exactly that long."""
    try:
        shape, fortran, dtype, offset = _npy_header(f)
    except Exception as e:  # noqa: BLE001 - any header fault is reported, not raised
        return f"{f}: unreadable .npy header ({e})"
    want = (entry["count"], *image_shape)
    if shape != want or dtype != np.uint8 or fortran:
        order = "Fortran-ordered " if fortran else ""
        return f"{f}: holds {order}{dtype} {shape}, the manifest says C-ordered uint8 {want}"
    size, expected = f.stat().st_size, offset + int(np.prod(want))
    if size != expected:
        return f"{f}: truncated or padded: {size} bytes, expected {expected}"
    return None


def _shard_name(i: int) -> str:
    return f"images/shard-{i:05d}.npy"


def _plan(count: int, shard_size: int) -> list[tuple[int, int, int]]:
    return [(i, s, min(shard_size, count - s)) for i, s in enumerate(range(0, count, shard_size))]


def write(
    out: str | Path,
    params: dict,
    table: np.ndarray,
    image_shape: tuple[int, int],
    render: Callable[[np.ndarray], np.ndarray],
    *,
    shard_size: int = 1000,
    shard: int = 0,
    num_shards: int = 1,
    levels: dict | None = None,
    software: dict | None = None,
    progress: bool = True,
) -> Path:
    """Write (or resume writing) a dataset: ``render(ids)`` returns uint8 images (len(ids), H, W).

    ``params`` identifies the dataset: an existing folder with other parameters is refused. This writer makes
    the shards ``i`` with ``i % num_shards == shard``; whichever writer completes the set writes the manifest.
    Returns the folder.
    """
    out = Path(out)
    if not (isinstance(num_shards, int) and num_shards >= 1 and isinstance(shard, int) and 0 <= shard < num_shards):
        raise StoreError(f"need 0 <= shard < num_shards, got shard={shard!r}, num_shards={num_shards!r}")
    if not (isinstance(shard_size, int) and shard_size >= 1):
        raise StoreError(f"shard_size must be a positive integer, got {shard_size!r}")
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "parts").mkdir(exist_ok=True)
    for folder in (out, out / "images", out / "parts"):
        remove_dead_temporaries(folder)  # a killed writer's unfinished files; live writers' files stay
    count = len(table)
    header = {
        "format": FORMAT,
        "params": params,
        "count": count,
        "image_shape": list(image_shape),
        "image_dtype": "uint8",
        "shard_size": shard_size,
        "num_shards": num_shards,
        "levels": levels or {},
        "splits": {s: int((table["split"] == s).sum()) for s in SPLITS},
        "software": software or {},
    }
    # Same parameters, or stop: never mix two datasets in one folder.
    for existing in [out / "manifest.json", *sorted((out / "parts").glob("part-*.json"))]:
        if existing.exists():
            try:
                old = read_json(existing, error=StoreError)
            except StoreError as e:
                raise StoreError(f"{e}; delete it to rebuild that part") from None
            if old.get("params") != params or old.get("count") != count or old.get("shard_size") != shard_size:
                raise StoreError(
                    f"{out} holds another dataset ({existing.name}: recipe {old.get('params', {}).get('recipe')!r}, "
                    f"{old.get('count')} images); use another --out or delete the folder"
                )
    poses_path = out / "poses.npy"
    buf = _npy_buffer(table)
    if poses_path.exists():
        if sha256_file(poses_path) != hashlib.sha256(buf).hexdigest():
            raise StoreError(f"{poses_path}: differs from the poses these parameters give (another version?)")
    else:
        atomic_write_bytes(poses_path, buf)
    poses_sha = hashlib.sha256(buf).hexdigest()
    part_path = out / "parts" / f"part-{shard}-of-{num_shards}.json"
    part = read_json(part_path, error=StoreError) if part_path.exists() else {**header, "shard": shard, "done": {}}
    part["poses_sha256"] = poses_sha  # so that a merge can tell parts of another pose table
    done: dict = part["done"]
    plan = [p for p in _plan(count, shard_size) if p[0] % num_shards == shard]
    h, w = image_shape
    bar = progress_bar(
        progress, total=sum(c for _, _, c in plan), unit="img", desc=f"{params.get('recipe', 'dataset')}"
    )
    for i, start, n in plan:
        path = out / _shard_name(i)
        # A shard is adopted only when its record says so and its bytes still have the recorded checksum; a file
        # without a record (killed between its rename and the record) or altered since is rendered again.
        if str(i) in done and path.exists() and sha256_file(path) == done[str(i)]:
            bar.update(n)
            continue
        done.pop(str(i), None)
        images = np.asarray(render(np.arange(start, start + n)))
        if images.shape != (n, h, w) or images.dtype != np.uint8:
            raise StoreError(f"render returned {images.dtype} {images.shape} for shard {i}, expected uint8 {(n, h, w)}")
        atomic_save_npy(path, images)
        done[str(i)] = sha256_file(path)
        atomic_write_bytes(part_path, json_bytes(part))
        bar.update(n)
    bar.close()
    _try_merge(out, header, poses_sha)
    return out


def _npy_buffer(array: np.ndarray) -> bytes:
    import io

    f = io.BytesIO()
    np.save(f, array, allow_pickle=False)
    return f.getvalue()


#: the fields of a part file that are not the dataset's header
_PART_OWN = ("shard", "done", "poses_sha256")


def _read_parts(out: Path, header: dict, poses_sha: str) -> dict:
    """Every part file's ``done`` record, merged, after checking that each part belongs to this dataset: the same
    header (parameters, counts, shard layout, levels, software), the same pose table, its own name and shards."""
    num = header["num_shards"]
    done: dict = {}
    for p in sorted((out / "parts").glob("part-*.json")):
        part = read_json(p, error=StoreError)
        if not isinstance(part, dict) or not isinstance(part.get("done"), dict):
            raise StoreError(f"{p}: not a part file (a JSON object with a 'done' record)")
        theirs = {k: v for k, v in part.items() if k not in _PART_OWN}
        differ = sorted(k for k in {*theirs, *header} if theirs.get(k) != header.get(k))
        if differ:
            k = differ[0]
            raise StoreError(
                f"{p}: a part of another dataset: its {k!r} is {theirs.get(k)!r:.80}, this dataset's is "
                f"{header.get(k)!r:.80}; gather only the parts of one synth command"
            )
        shard = part.get("shard")
        if not (_is_int(shard) and 0 <= shard < num and p.name == f"part-{shard}-of-{num}.json"):
            raise StoreError(f"{p}: says it is writer {shard!r} of {num}, which its file name does not match")
        if part.get("poses_sha256", poses_sha) != poses_sha:
            raise StoreError(
                f"{p}: written against another pose table than {out / 'poses.npy'} (sha256 "
                f"{str(part['poses_sha256'])[:12]}..., this one {poses_sha[:12]}...); gather only the parts of one "
                "synth command"
            )
        for key, sha in part["done"].items():
            if not (key.isdigit() and int(key) % num == shard and isinstance(sha, str)):
                raise StoreError(f"{p}: records shard {key!r}, which is not one of writer {shard}'s of {num}")
        done.update(part["done"])
    return done


def _try_merge(out: Path, header: dict, poses_sha: str) -> bool:
    """Write manifest.json once every shard of every part is done (idempotent: same bytes from any writer).

    Every part is checked to belong to this dataset and every shard file against its part's checksum first: a
    gathered folder that mixes two datasets, or a shard altered on its way, gets no manifest."""
    plan = _plan(header["count"], header["shard_size"])
    done = _read_parts(out, header, poses_sha)
    if any(str(i) not in done for i, _, _ in plan):
        return False
    missing = [_shard_name(i) for i, _, _ in plan if not (out / _shard_name(i)).exists()]
    if missing:
        raise StoreError(
            f"{out}: the parts say done, but {len(missing)} shard file(s) are missing: {', '.join(missing[:3])}"
        )
    shape = header["image_shape"]
    for i, s, c in plan:
        f = out / _shard_name(i)
        fault = _shard_fault(f, {"count": c}, shape) if f.is_file() else f"{f}: not a regular file"
        if fault is None and sha256_file(f) != done[str(i)]:
            fault = f"{f}: its bytes differ from the checksum its writer recorded (altered or copied incompletely)"
        if fault is not None:
            raise StoreError(f"{fault}; no manifest written: run its writer again (--shard {i % header['num_shards']})")
    manifest = {
        **header,
        "poses": {"file": "poses.npy", "sha256": poses_sha},
        "shards": [{"file": _shard_name(i), "start": s, "count": c, "sha256": done[str(i)]} for i, s, c in plan],
    }
    manifest["digest"] = manifest_digest(manifest)
    atomic_write_bytes(out / "manifest.json", json_bytes(manifest))
    return True


def merge(out: str | Path) -> Path:
    """Merge the part files of a folder into which every writer's shards were gathered (e.g. by rsync).

    Refuses parts of different datasets (another seed, recipe, scale, shard layout or pose table) and any shard
    whose bytes differ from its writer's checksum, naming the file; nothing is written then."""
    out = Path(out)
    parts = sorted((out / "parts").glob("part-*.json"))
    if not parts:
        raise StoreError(f"{out}: no parts/part-*.json to merge")
    first = read_json(parts[0], error=StoreError)
    if not isinstance(first, dict):
        raise StoreError(f"{parts[0]}: not a part file (a JSON object)")
    header = {k: v for k, v in first.items() if k not in _PART_OWN}
    for key in ("count", "shard_size", "num_shards"):
        if not (_is_int(header.get(key)) and header[key] >= (0 if key == "count" else 1)):
            raise StoreError(f"{parts[0]}: {key!r} must be a positive integer, got {header.get(key)!r:.80}")
    if not (isinstance(header.get("image_shape"), list) and len(header["image_shape"]) == 2):
        raise StoreError(f"{parts[0]}: 'image_shape' must be [H, W], got {header.get('image_shape')!r:.80}")
    poses = out / "poses.npy"
    if not poses.is_file():
        raise StoreError(f"{poses}: missing (gather it with the parts and the shards)")
    if not _try_merge(out, header, sha256_file(poses)):
        raise StoreError(f"{out}: some shards are not finished yet; run the missing --shard writers first")
    return out


def verify(path: str | Path) -> list[str]:
    """Every problem of a dataset folder, by file: missing, truncated, altered, miscounted. Empty when sound."""
    path = Path(path)
    manifest_path = path / "manifest.json"
    if not manifest_path.exists():
        parts = list((path / "parts").glob("part-*.json")) if (path / "parts").exists() else []
        why = "unfinished: writers left parts/ but no manifest" if parts else "not a dataset folder"
        return [f"{manifest_path}: missing ({why})"]
    try:
        m = check_manifest(read_json(manifest_path, error=StoreError), manifest_path)
    except StoreError as e:
        return [str(e)]
    problems = []
    h, w = m["image_shape"]
    total = 0
    for s in m["shards"]:
        try:
            f = inside(path, s["file"], what=f"{manifest_path}: shard file", error=StoreError)
        except StoreError as e:
            problems.append(str(e))
            continue
        if not f.exists():
            problems.append(f"{f}: missing")
            continue
        fault = _shard_fault(f, s, (h, w))
        if fault is not None:
            problems.append(fault)
        elif sha256_file(f) != s["sha256"]:
            problems.append(f"{f}: checksum differs from the manifest (altered)")
        total += s["count"]
    if total != m["count"]:
        problems.append(f"{manifest_path}: shards hold {total} images, the manifest says {m['count']}")
    try:
        poses = inside(path, m["poses"]["file"], what=f"{manifest_path}: poses file", error=StoreError)
    except StoreError as e:
        return [*problems, str(e)]
    if not poses.exists():
        problems.append(f"{poses}: missing")
    elif sha256_file(poses) != m["poses"]["sha256"]:
        problems.append(f"{poses}: checksum differs from the manifest (altered)")
    else:
        table = np.load(poses, allow_pickle=False)
        try:
            check_poses(table, m["levels"], poses)
        except StoreError as e:
            problems.append(str(e))
        if len(table) != m["count"]:
            problems.append(f"{poses}: {len(table)} rows, the manifest says {m['count']}")
        counts = {s: int((table["split"] == s).sum()) for s in SPLITS}
        if counts != m["splits"]:
            problems.append(f"{poses}: split sizes {counts}, the manifest says {m['splits']}")
    return problems


#: (folder, pose table checksum, level) whose labels :func:`labels_fit_grid` has found on the grid, this process
_LABELS_FIT: set[tuple[str, str, str]] = set()


def labels_fit_grid(poses: np.ndarray, level: str, samples: int = 64) -> tuple[int, int]:
    """``(wrong, checked)``: of up to ``samples`` records spread over a pose table, how many have a ``level``
    label that is not their nearest on the preset grid (nearest range, then the label attitude nearest their
    attitude, q and -q alike, by brute force: Algorithm 1's answer up to ties); ``(0, 0)`` for a level that is not
    a preset."""
    from jaxpose.pose.posegrid import PRESETS

    grid = PRESETS.get(level)
    if grid is None or len(poses) == 0:
        return 0, 0
    ids = np.unique(np.linspace(0, len(poses) - 1, min(samples, len(poses))).astype(np.int64))
    q = np.asarray(poses["q"][ids], np.float64)
    r = np.linalg.norm(np.asarray(poses["t"][ids], np.float64), axis=1)
    labels = np.asarray(poses[f"label_{level}"][ids], np.int64)
    per = grid.attitudes_per_range
    dots = np.abs(q @ grid.attitudes().T)  # (k, n m): cosines of half the angles to the label attitudes
    own = dots[np.arange(len(ids)), labels % per]
    nearest_range = np.argmin(np.abs(r[:, None] - np.asarray(grid.radii)[None]), axis=1)  # ties: the smaller
    wrong = (own < dots.max(axis=1) - 1e-9) | (labels // per != nearest_range)
    return int(wrong.sum()), len(ids)


class Dataset:
    """A finished dataset folder: its manifest, pose table, memory-mapped images and batches for training.

    Opening checks that every shard is present and of the right size (cheap); :func:`verify` checks checksums.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        mp = self.path / "manifest.json"
        if not mp.exists():
            raise StoreError(f"{mp}: missing; {self.path} is not a finished dataset (run jaxpose synth again)")
        self.manifest = check_manifest(read_json(mp, error=StoreError), mp)
        self.image_shape = tuple(self.manifest["image_shape"])
        self.shard_size = int(self.manifest["shard_size"])
        poses = self._file(self.manifest["poses"]["file"], "poses file")
        try:
            self.poses = np.load(poses, allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            raise StoreError(f"{poses}: unreadable pose table ({e})") from None
        check_poses(self.poses, self.manifest["levels"], poses)
        if len(self.poses) != self.manifest["count"]:
            raise StoreError(f"{poses}: {len(self.poses)} records, the manifest says {self.manifest['count']}")
        for s in self.manifest["shards"]:
            f = self._file(s["file"], "shard file")
            if not f.exists():
                raise StoreError(f"{f}: missing")
            fault = _shard_fault(f, s, self.image_shape)
            if fault is not None:
                raise StoreError(fault)
        self._maps: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return int(self.manifest["count"])

    def check(self) -> Dataset:
        """Check every shard's and the pose table's bytes against the manifest's checksums (once per process for
        the same files: a later call with unchanged files is free); a :class:`StoreError` names the first file
        that differs. Training, evaluation and export call it before they trust the data."""
        entries = [(self.manifest["poses"], "poses file"), *((sh, "shard file") for sh in self.manifest["shards"])]
        for entry, what in entries:
            f = self._file(entry["file"], what)
            if not sha256_matches(f, entry["sha256"]):
                raise StoreError(f"{f}: checksum differs from the manifest (altered); jaxpose verify {self.path}")
        return self

    def camera(self):
        """The intrinsics the images were taken with (:class:`jaxpose.pose.camera.Camera`): a rendered set's
        ``params.camera``; an imported SPEED set's is its camera.json's pixel intrinsics (``params.camera``, kept
        beside the file's own fields in ``params.camera_json``), refused when that file has lens distortion."""
        from jaxpose.pose.camera import Camera

        params = self.manifest["params"]
        cam = params.get("camera_json")
        if isinstance(cam, dict) and any(float(c) != 0 for c in cam.get("distCoeffs") or ()):
            raise StoreError(
                f"{self.path / 'manifest.json'}: its camera.json has lens distortion (distCoeffs "
                f"{cam['distCoeffs']}), which the pinhole camera here does not model: undistort the images "
                "first (cv2.undistort with that camera) and import them with distCoeffs of zeros"
            )
        if isinstance(params.get("camera"), dict):
            return Camera(**params["camera"])
        if isinstance(cam, dict) and all(k in cam for k in ("fx", "fy", "ccx", "ccy", "Nu", "Nv")):
            from jaxpose.datasets.speed import pinhole  # an import made before params.camera was written

            return Camera(**pinhole(cam))
        raise StoreError(
            f"{self.path / 'manifest.json'}: no camera (params.camera, or a SPEED camera.json in params.camera_json)"
        )

    @property
    def levels(self) -> list[str]:
        return [n[len("label_") :] for n in self.poses.dtype.names if n.startswith("label_")]

    def appearance(self, ids=None):
        """The :class:`~jaxpose.render.appearance.Appearance` images ``ids`` (all by default) were rendered under,
        as the pose table records it (sun, fill, material factors, background of each image); None for a set
        rendered under one lighting (``params.lighting``) over black space."""
        if "sun_camera" not in self.poses.dtype.names:
            return None
        from jaxpose.render.appearance import Appearance

        rows = self.poses if ids is None else self.poses[self._checked_ids(ids)]
        shadows = bool(self.manifest["params"].get("appearance", {}).get("shadows", True))
        return Appearance.from_table(rows, shadows=shadows)

    def split_ids(self, split: str) -> np.ndarray:
        if split not in SPLITS and split != "all":
            raise StoreError(f"unknown split {split!r}; choose from {SPLITS + ('all',)}")
        return self.poses["id"] if split == "all" else self.poses["id"][self.poses["split"] == split]

    def labels(self, level: str) -> np.ndarray:
        """The label of every image at ``level``; the first call per level checks that they are this jaxpose's
        label grid's (:func:`labels_fit_grid`)."""
        if f"label_{level}" not in self.poses.dtype.names:
            raise StoreError(f"{self.path}: no labels at level {level!r}; it has {self.levels}")
        labels = self.poses[f"label_{level}"]
        key = (str(self.path.absolute()), self.manifest["poses"]["sha256"], level)
        if key not in _LABELS_FIT:
            wrong, checked = labels_fit_grid(self.poses, level)
            if wrong:
                raise StoreError(
                    f"{self.path}: its level-{level} labels are not on this jaxpose's label grid ({wrong} of {checked} "
                    "poses checked have another nearest label). It was labelled on another grid: before the grids "
                    "of levels 6, 18 and 3000 were pinned, they could come out turned on another machine. Make the "
                    "dataset again (jaxpose synth, same arguments, a new --out); nothing here was changed"
                )
            _LABELS_FIT.add(key)
        return labels

    def _file(self, name, what: str) -> Path:
        return inside(self.path, name, what=f"{self.path / 'manifest.json'}: {what}", error=StoreError)

    def _shard(self, i: int) -> np.ndarray:
        if i not in self._maps:
            self._maps[i] = np.load(self._file(self.manifest["shards"][i]["file"], "shard file"), mmap_mode="r")
        return self._maps[i]

    def _checked_ids(self, ids) -> np.ndarray:
        """``ids`` as int64 (N,) image ids, or a StoreError naming the first that is not an id of this set."""
        raw = np.asarray(ids)
        if raw.size and raw.dtype.kind not in "iu":
            raise StoreError(f"{self.path}: image ids must be integers, got {raw.dtype}")
        ids = raw.astype(np.int64).reshape(-1)
        bad = (ids < 0) | (ids >= len(self))
        if bad.any():
            raise StoreError(f"{self.path}: no image {int(ids[bad][0])}; its ids are 0..{len(self) - 1}")
        return ids

    def images(self, ids) -> np.ndarray:
        """uint8 images (len(ids), H, W) of the given ids, in that order (read from the memory maps)."""
        ids = self._checked_ids(ids)
        out = np.empty((len(ids), *self.image_shape), np.uint8)
        shard = ids // self.shard_size
        for i in np.unique(shard):
            sel = np.flatnonzero(shard == i)
            offsets = ids[sel] - i * self.shard_size
            order = np.argsort(offsets)
            out[sel[order]] = self._shard(int(i))[offsets[order]]
        return out

    def batches(
        self,
        split: str,
        batch_size: int,
        *,
        level: str | None = None,
        shuffle: bool = True,
        seed: int = 0,
        epoch: int = 0,
        drop_remainder: bool = False,
    ) -> Iterator[dict[str, np.ndarray]]:
        """Batches of ``{"ids", "images", "q", "t", "labels"}`` of a split; shuffled by ``(seed, epoch)``."""
        ids = self.split_ids(split)
        if shuffle:
            ids = np.random.default_rng(np.random.SeedSequence([int(seed), int(epoch)])).permutation(ids)
        labels = None if level is None else self.labels(level)
        for s in range(0, len(ids), batch_size):
            b = ids[s : s + batch_size]
            if drop_remainder and len(b) < batch_size:
                break
            batch = {"ids": b, "images": self.images(b), "q": self.poses["q"][b], "t": self.poses["t"][b]}
            if labels is not None:
                batch["labels"] = labels[b]
            yield batch
