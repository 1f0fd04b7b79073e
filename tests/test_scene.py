import shutil

import numpy as np
import pytest
import trimesh

from jaxpose.render import Renderer, scene
from jaxpose.render.scene import SceneError

REFERENCE = np.loadtxt(
    __import__("pathlib").Path(__file__).parent / "reference" / "tango_keypoints.csv",
    delimiter=",",
    comments="#",
    skiprows=6,
    usecols=(1, 2, 3),
)


def test_tango_is_built_on_the_published_keypoints():
    model = scene.tango()
    np.testing.assert_array_equal(model.keypoints, REFERENCE)
    parts = {p.material.name: p for p in model.parts}
    assert set(parts) == {"mli", "solar_cells", "antenna"}
    panel = parts["solar_cells"].positions.reshape(-1, 3)
    body = parts["mli"].positions.reshape(-1, 3)
    rods = parts["antenna"].positions.reshape(-1, 3)
    for k in REFERENCE[0:4]:  # panel top corners are mesh vertices
        assert np.min(np.linalg.norm(panel - k, axis=1)) < 1e-12
    for k in REFERENCE[4:8]:  # body bottom corners are mesh vertices
        assert np.min(np.linalg.norm(body - k, axis=1)) < 1e-12
    for k in REFERENCE[8:11]:  # each rod ends at a tip: its end cap lies within the rod radius of the tip
        d = np.linalg.norm(rods - k, axis=1)
        assert d.min() <= scene._ROD_RADIUS + 1e-9
    # distinct materials: reflective MLI, dark glossy cells, metallic rods
    assert parts["solar_cells"].material.albedo < 0.3 < parts["mli"].material.albedo
    assert parts["solar_cells"].material.shininess > parts["mli"].material.shininess
    assert parts["antenna"].material.specular > 0.8
    assert parts["mli"].material.texture is not None


def test_saved_tango_obj_loads_like_the_procedural_model():
    built = {p.material.name: p for p in scene.tango().parts}
    loaded_model = scene.load(scene.TANGO_OBJ)
    loaded = {p.material.name: p for p in loaded_model.parts}
    assert set(built) == set(loaded)
    for name, part in built.items():
        other = loaded[name]
        np.testing.assert_allclose(other.positions, part.positions, atol=1e-7)
        np.testing.assert_allclose(other.uv, part.uv, atol=1e-7)
        assert other.material.albedo == pytest.approx(part.material.albedo, abs=1e-6)
        assert other.material.specular == pytest.approx(part.material.specular, abs=1e-6)
        assert other.material.shininess == pytest.approx(part.material.shininess)
        if part.material.texture is not None:
            np.testing.assert_allclose(other.material.texture, part.material.texture, atol=1 / 255)


@pytest.mark.parametrize("ext", ["glb", "ply", "stl", "obj"])
def test_other_formats_load_and_render(tmp_path, ext):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.4)
    path = tmp_path / f"ball.{ext}"
    mesh.export(path)
    model = scene.load(path)
    assert model.num_triangles == len(mesh.faces)
    assert model.radius == pytest.approx(0.4, rel=1e-6)
    with Renderer(model) as r:
        img = r.render(np.array([[1.0, 0, 0, 0]]), np.array([[0, 0, 3.0]]))[0]
    # a ball of radius 0.4 m at 3 m: disc radius f * 0.4 / sqrt(9 - 0.16) px
    area = (img > 0).sum()
    expected = np.pi * (402.4 * 0.4 / np.sqrt(9 - 0.16)) ** 2
    assert area == pytest.approx(expected, rel=0.03)


def test_scale_and_origin(tmp_path):
    mesh = trimesh.creation.box((4000.0, 2000.0, 1000.0))
    mesh.apply_translation([1000.0, 0.0, 0.0])
    path = tmp_path / "mm.stl"
    mesh.export(path)
    model = scene.load(path, scale=0.001, origin="center")
    np.testing.assert_allclose(model.bounds, [[-2, -1, -0.5], [2, 1, 0.5]], atol=1e-9)
    with pytest.raises(SceneError, match="units mistake"):
        scene.load(path)  # 4 km across: millimetres read as metres


def _write(path, text):
    path.write_text(text)
    return path


BAD_FILES = {
    "missing": (None, "no such file"),
    "garbage.stl": ("this is not a mesh\n", "no faces|cannot be read"),
    "empty.obj": ("v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no faces"),
    "nan.obj": ("v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "NaN or infinite"),
    "range.obj": ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n", "out of range"),
    "point.obj": ("v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 3\n", "no faces of non-zero area"),
    "line.obj": ("v 0 0 0\nv 1 1 1\nv 2 2 2\nf 1 2 3\n", "no faces of non-zero area"),
    "tiny.obj": ("v 0 0 0\nv 1e-6 0 0\nv 0 1e-6 0\nf 1 2 3\n", "extent"),
    "nomtl.obj": ("mtllib gone.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "material library 'gone.mtl' is missing"),
}


@pytest.mark.parametrize("name", list(BAD_FILES))
@pytest.mark.filterwarnings("ignore:.*zero area:UserWarning")
def test_bad_files_are_refused_with_the_file_and_fault(tmp_path, name):
    text, fault = BAD_FILES[name]
    path = tmp_path / name if text is None else _write(tmp_path / name, text)
    with pytest.raises(SceneError, match=fault) as err:
        scene.load(path)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("damage", ["missing", "corrupt"])
def test_unreadable_texture_is_refused(tmp_path, damage):
    folder = tmp_path / "tango"
    shutil.copytree(scene.TANGO_OBJ.parent, folder)
    texture = folder / "mli.png"
    if damage == "missing":
        texture.unlink()
    else:
        texture.write_bytes(texture.read_bytes()[:100])  # truncated PNG
    with pytest.raises(SceneError, match="texture 'mli.png'"):
        scene.load(folder / "tango.obj")


def test_bad_arrays_from_memory():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    with pytest.raises(SceneError, match="out of range"):
        scene.from_trimesh(trimesh.Trimesh(v, [[0, 1, 5]], process=False))
    with pytest.raises(SceneError, match="NaN"):
        bad = np.array([[0, 0, np.inf], [1, 0, 0], [0, 1, 0.0]])
        scene.from_trimesh(trimesh.Trimesh(bad, [[0, 1, 2]], process=False))
    with pytest.raises(SceneError, match="scale"):
        scene.from_trimesh(trimesh.Trimesh(v, [[0, 1, 2]], process=False), scale=0.0)
    with pytest.raises(SceneError, match="albedo"):
        scene.Material("x", albedo=1.5)


def test_texture_options_with_several_values_are_read_and_bombs_refused(tmp_path):
    """``map_Kd -s 1 1 1 mli.png`` (an option with three values, valid MTL) loads like the plain line; a texture
    that claims 225 megapixels is refused naming it, before trimesh decodes it."""
    from PIL import Image

    folder = tmp_path / "tango"
    shutil.copytree(scene.TANGO_OBJ.parent, folder)
    mtl = next(folder.glob("*.mtl"))
    text = mtl.read_text()
    assert "map_Kd mli.png" in text
    mtl.write_text(text.replace("map_Kd mli.png", "map_Kd -s 1 1 1 -clamp off mli.png"))
    plain, optioned = scene.load(scene.TANGO_OBJ), scene.load(folder / "tango.obj")
    assert [p.material.texture is not None for p in optioned.parts] == [
        p.material.texture is not None for p in plain.parts
    ]
    Image.new("1", (15000, 15000)).save(folder / "mli.png")
    with pytest.raises(SceneError, match=r"texture 'mli.png' .*claims (15000 x 15000|more) pixels"):
        scene.load(folder / "tango.obj")


def test_zero_area_faces_are_left_out_with_a_warning_and_render_nothing(tmp_path):
    """Slivers a CAD export leaves (a repeated corner, three collinear corners) have no normal: they are left out
    with a warning that counts them, and the model renders the same bytes as the mesh without them."""
    box = trimesh.creation.box((1.0, 0.6, 0.4))
    clean = tmp_path / "clean.obj"
    box.export(clean)
    text = clean.read_text()
    n = len(box.vertices)
    slivers = "v 0.1 0.1 0.3\nv 0.2 0.2 0.3\nv 0.3 0.3 0.3\n"  # collinear corners
    slivers += f"f {n + 1} {n + 2} {n + 3}\nf {n + 1} {n + 1} {n + 2}\n"  # and a repeated corner
    dirty = _write(tmp_path / "dirty.obj", text + slivers)
    with pytest.warns(UserWarning, match=r"dirty.obj .*left out 2 of 14 faces that have zero area"):
        model = scene.load(dirty)
    plain = scene.load(clean)
    assert model.num_triangles == plain.num_triangles == 12
    assert np.all(np.isfinite(model.parts[0].normals))
    from jaxpose.pose.camera import Camera

    camera = Camera(fx=300.0, fy=300.0, cx=64.0, cy=64.0, width=128, height=128)
    q, t = np.array([[0.9, 0.3, 0.2, 0.1]]) / np.linalg.norm([0.9, 0.3, 0.2, 0.1]), np.array([[0.0, 0.0, 4.0]])
    with Renderer(plain, camera) as a, Renderer(model, camera) as b:
        want = a.render(q, t)
        assert want.max() > 0
        np.testing.assert_array_equal(b.render(q, t), want)
