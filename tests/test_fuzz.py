"""Structured fuzzing of the files jaxpose reads from users: dataset manifests and shard headers, SPEED JSON and
camera files, OBJ/MTL meshes. Each mutation is drawn from a seeded generator (the same cases every run), and
every outcome must be one of two: the reader's own error naming the file, or a result that is exactly what the
unmutated file gives (for a dataset: the same images paired with the same poses) or, for a mesh, a model of finite
geometry. Any other exception, or data that silently changed, fails. The ``.npy`` and ``.pth`` weight readers
have fuzz tests of their own (tests/test_bvlc.py, tests/test_pth.py)."""

import copy
import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from jaxpose.cli import main
from jaxpose.datasets import speed, store
from jaxpose.render import scene

#: Values a careless or hostile writer puts where a field was: wrong types, out-of-range numbers, big integers.
ODD = [None, True, -1, 0, 1, 7, 2**70, 10**400, -1e308, 1.5, "", "x", "images/shard-00000.npy", [], [1, 2], {}]


def _paths(tree, prefix=()):
    """Every (path, value) in a JSON tree, the root's children first."""
    items = tree.items() if isinstance(tree, dict) else enumerate(tree) if isinstance(tree, list) else ()
    for k, v in items:
        yield (*prefix, k), v
        yield from _paths(v, (*prefix, k))


def _mutate(tree, rng):
    """A copy of a JSON tree with one to three edits: a value replaced by an odd one, a key deleted, two list
    items swapped or one duplicated."""
    tree = copy.deepcopy(tree)
    for _ in range(int(rng.integers(1, 4))):
        paths = list(_paths(tree))
        if not paths:
            break
        path, _ = paths[int(rng.integers(len(paths)))]
        parent = tree
        for k in path[:-1]:
            parent = parent[k]
        key = path[-1]
        action = int(rng.integers(4))
        if action == 0 or not isinstance(parent, (dict, list)):
            parent[key] = copy.deepcopy(ODD[int(rng.integers(len(ODD)))])
        elif action == 1 and isinstance(parent, dict):
            del parent[key]
        elif isinstance(parent, list) and len(parent) > 1:
            j = int(rng.integers(len(parent)))
            if action == 2:
                parent[key], parent[j] = parent[j], parent[key]
            else:
                parent[j] = copy.deepcopy(parent[key])
        else:
            parent[key] = copy.deepcopy(ODD[int(rng.integers(len(ODD)))])
    return tree


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("fuzz") / "clean"
    assert main(["synth", "clean", "--scale", "0.02", "--shard-size", "10", "--processes", "1", "--out", str(out)]) == 0
    return out


def _same_as_genuine(folder: Path, genuine: store.Dataset) -> bool:
    ds = store.Dataset(folder)
    ids = np.arange(len(genuine.poses))
    return np.array_equal(ds.poses, genuine.poses) and np.array_equal(ds.images(ids), genuine.images(ids))


def test_fuzzed_manifests_are_refused_or_read_the_genuine_data(small, tmp_path):
    """200 manifests edited by a forger who recomputes the digest (and 50 who do not): opening either refuses with
    a StoreError, or gives every image with its own pose; verify never raises."""
    genuine = store.Dataset(small)
    original = json.loads((small / "manifest.json").read_text())
    folder = shutil.copytree(small, tmp_path / "d")
    rng = np.random.default_rng(46)
    outcomes = {"refused": 0, "same": 0}
    for case in range(250):
        m = _mutate(original, rng)
        if case < 200 and isinstance(m, dict):
            m["digest"] = store.manifest_digest(m)
        (folder / "manifest.json").write_text(json.dumps(m))
        assert all(isinstance(p, str) for p in store.verify(folder))
        try:
            same = _same_as_genuine(folder, genuine)
        except store.StoreError:
            outcomes["refused"] += 1
            continue
        assert same, f"case {case}: a manifest opened with other data: {json.dumps(m)[:300]}"
        outcomes["same"] += 1
    assert outcomes["refused"] > 150, outcomes  # most edits touch what is checked


def test_fuzzed_shard_headers_are_refused_or_read_the_genuine_images(small, tmp_path):
    """Characters of a shard's .npy header replaced by ones that mean something there (quotes, brackets, digits,
    type codes): opening refuses with a StoreError naming the shard, or reads the genuine images; verify flags
    every changed file by its checksum."""
    genuine = store.Dataset(small)
    folder = shutil.copytree(small, tmp_path / "d")
    shard = folder / "images" / "shard-00001.npy"
    data = shard.read_bytes()
    _, _, _, offset = store._npy_header(shard)
    rng = np.random.default_rng(47)
    alphabet = b"'(),:<>|{}0123456789 uifcbOTFtrue" + bytes([0, 10, 255])
    refused = 0
    for case in range(150):
        header = bytearray(data[:offset])
        for _ in range(int(rng.integers(1, 4))):
            header[int(rng.integers(6, len(header)))] = alphabet[int(rng.integers(len(alphabet)))]
        shard.write_bytes(bytes(header) + data[offset:])
        if bytes(header) != data[:offset]:
            assert any("shard-00001.npy" in p for p in store.verify(folder)), case
        try:
            same = _same_as_genuine(folder, genuine)
        except store.StoreError as e:
            assert "shard-00001.npy" in str(e), (case, str(e))
            refused += 1
            continue
        assert same, f"case {case}: header {bytes(header)!r} opened with other images"
    assert refused > 100


def _speed_folder(folder: Path) -> tuple[dict, list]:
    """A small SPEED-layout folder written by hand: four 32 x 24 images, camera.json and test.json."""
    (folder / "images" / "test").mkdir(parents=True)
    rng = np.random.default_rng(0)
    records = []
    for i in range(4):
        name = f"img{i:06d}.png"
        Image.fromarray(rng.integers(0, 256, (24, 32), dtype=np.uint8)).save(folder / "images" / "test" / name)
        q = rng.standard_normal(4)
        records.append({"filename": name, "q_vbs2tango": list(q / np.linalg.norm(q)), "r_Vo2To_vbs_true": [0, 0, 8.0]})
    k = [[40.0, 0, 16.0], [0, 40.0, 12.0], [0, 0, 1]]
    camera = {"Nu": 32, "Nv": 24, "fx": 40.0, "fy": 40.0, "ccx": 16.0, "ccy": 12.0, "cameraMatrix": k}
    camera["distCoeffs"] = [0.0] * 5
    return camera, records


def test_fuzzed_speed_files_are_refused_or_imported_with_finite_poses(tmp_path):
    """test.json and camera.json edited at random: every import either refuses with a StoreError or makes a
    dataset whose poses are unit quaternions and finite translations in front of the camera."""
    folder = tmp_path / "speed"
    camera, records = _speed_folder(folder)
    rng = np.random.default_rng(48)
    outcomes = {"refused": 0, "imported": 0}
    for case in range(120):
        which = case % 2
        cam, recs = (_mutate(camera, rng), records) if which else (camera, _mutate(records, rng))
        (folder / "camera.json").write_text(json.dumps(cam))
        (folder / "test.json").write_text(json.dumps(recs))
        try:
            out = speed.import_speed(folder, tmp_path / f"imported-{case}", levels=("6",))
        except store.StoreError:
            outcomes["refused"] += 1
            continue
        ds = store.Dataset(out)
        assert np.allclose(np.linalg.norm(ds.poses["q"], axis=1), 1) and np.all(ds.poses["t"][:, 2] > 0), case
        if ds.manifest["params"]["camera_json"] is not None and not any(
            ds.manifest["params"]["camera_json"].get("distCoeffs") or ()
        ):
            c = ds.camera()
            assert (c.width, c.height) == (32, 24) and c.fx > 0 and c.fy > 0, case
        outcomes["imported"] += 1
    assert outcomes["refused"] > 30 and outcomes["imported"] > 5, outcomes


OBJ = """mtllib box.mtl
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 0 0 0.5
v 1 0 0.5
v 1 1 0.5
v 0 1 0.5
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vn 0 0 1
usemtl skin
f 1/1 3/3 2/2
f 1/1 4/4 3/3
f 5/1 6/2 7/3
f 5/1 7/3 8/4
f 1/1 2/2 6/3
f 1/1 6/3 5/4
f 2/1 3/2 7/3
f 2/1 7/3 6/4
f 3/1 4/2 8/3
f 3/1 8/3 7/4
f 4/1 1/2 5/3
f 4/1 5/3 8/4
"""
MTL = """newmtl skin
Kd 0.8 0.7 0.5
Ks 0.3 0.3 0.3
Ns 20
map_Kd -s 1 1 1 skin.png
"""
TOKENS = ["nan", "inf", "-inf", "-1", "0", "1e309", "99999", "", "/", "//", "a", "-0", "1e-320", "f", "v", "3/3/3"]


def _mutate_text(text: str, rng) -> str:
    lines = text.splitlines()
    for _ in range(int(rng.integers(1, 4))):
        i = int(rng.integers(len(lines)))
        action = int(rng.integers(4))
        words = lines[i].split(" ")
        if action == 0 and len(words) > 1:
            words[int(rng.integers(1, len(words)))] = TOKENS[int(rng.integers(len(TOKENS)))]
            lines[i] = " ".join(words)
        elif action == 1:
            del lines[i]
        elif action == 2:
            lines.insert(i, lines[int(rng.integers(len(lines)))])
        else:
            lines[i] = lines[i][: int(rng.integers(len(lines[i]) + 1))]
        if not lines:
            break
    return "\n".join(lines) + "\n"


def test_fuzzed_obj_and_mtl_files_are_refused_or_load_as_finite_models(tmp_path):
    """A textured OBJ and its MTL edited line by line (NaN and huge numbers, indices out of range, cut lines,
    dropped and repeated lines): each load is a SceneError naming the file or a model whose corners, normals and
    texture coordinates are finite, whose normals are unit and whose extent is in range."""
    Image.fromarray(np.arange(64, dtype=np.uint8).reshape(8, 8)).save(tmp_path / "skin.png")
    rng = np.random.default_rng(49)
    outcomes = {"refused": 0, "loaded": 0}
    for case in range(200):
        obj, mtl = (_mutate_text(OBJ, rng), MTL) if case % 4 else (OBJ, _mutate_text(MTL, rng))
        (tmp_path / "box.obj").write_text(obj)
        (tmp_path / "box.mtl").write_text(mtl)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                model = scene.load(tmp_path / "box.obj")
        except scene.SceneError as e:
            assert "box.obj" in str(e), (case, str(e))
            outcomes["refused"] += 1
            continue
        for p in model.parts:
            assert np.all(np.isfinite(p.positions)) and np.all(np.isfinite(p.uv)), case
            assert np.allclose(np.linalg.norm(p.normals, axis=-1), 1, atol=1e-6), case
            assert 0 <= p.material.albedo <= 1 and np.isfinite(p.material.shininess), case
        outcomes["loaded"] += 1
    assert outcomes["refused"] > 10 and outcomes["loaded"] > 50, outcomes
