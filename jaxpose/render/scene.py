"""Target models: load and check any mesh file trimesh reads, materials in grayscale, the procedural Tango.

A :class:`Model` is a triangle soup per material (positions, normals and texture coordinates per corner), in the
body frame, metres. It is what the renderer draws and what tests project. Every loader checks what it read and
raises :class:`SceneError` naming the file and the fault, so that nothing bad reaches OpenGL.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

import numpy as np

__all__ = [
    "SceneError",
    "Material",
    "Part",
    "Model",
    "load",
    "from_trimesh",
    "tango",
    "tango_keypoints",
    "markers",
    "combine",
    "save_obj",
    "TANGO_OBJ",
]

#: Linear luminance weights (Rec. 709) that turn RGB albedo into the grayscale the paper's camera sees.
LUMA = np.array([0.2126, 0.7152, 0.0722])
#: Extents (largest side of the bounding box, metres) outside this range are taken as a units mistake.
EXTENT_RANGE = (1e-3, 1e3)
#: Corners whose vertex normal is further than this from the face normal use the face normal (crisp edges).
SMOOTH_ANGLE_DEG = 30.0

#: The procedural Tango saved as OBJ + MTL + PNG textures, package data of ``jaxpose.render`` (so a wheel carries
#: it); ``python -m jaxpose.render.scene`` writes it.
TANGO_OBJ = Path(str(resources.files(__package__) / "tango" / "tango.obj"))
_KEYPOINTS_CSV = resources.files(__package__) / "tango" / "tango_keypoints.csv"


class SceneError(ValueError):
    """A model file or model array that cannot be rendered; the message names the input and the fault."""


@dataclass(frozen=True, eq=False)
class Material:
    """Grayscale reflectance of one surface: Blinn-Phong with an optional albedo texture.

    ``albedo`` is the diffuse reflectance in [0, 1] (multiplied by ``texture``, an (H, W) float32 array in
    [0, 1] sampled at the corners' UVs); ``specular`` and ``shininess`` are the Blinn-Phong highlight's weight
    and exponent; ``emissive`` is light the surface gives off by itself (markers use it).
    """

    name: str
    albedo: float = 0.6
    specular: float = 0.0
    shininess: float = 16.0
    emissive: float = 0.0
    texture: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self):
        for key in ("albedo", "specular", "emissive"):
            value = getattr(self, key)
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise SceneError(f"material {self.name!r}: {key} must be in [0, 1], got {value!r}")
        if not (math.isfinite(self.shininess) and self.shininess >= 0):
            raise SceneError(f"material {self.name!r}: shininess must be finite and >= 0, got {self.shininess!r}")
        if self.texture is not None:
            tex = np.asarray(self.texture)
            if tex.ndim != 2 or tex.size == 0 or not np.all(np.isfinite(tex)):
                raise SceneError(f"material {self.name!r}: texture must be a finite (H, W) array, got {tex.shape}")


@dataclass(frozen=True, eq=False)
class Part:
    """Triangles sharing one material: ``positions``, ``normals`` (F, 3, 3) and ``uv`` (F, 3, 2) per corner."""

    name: str
    positions: np.ndarray
    normals: np.ndarray
    uv: np.ndarray
    material: Material

    @property
    def num_triangles(self) -> int:
        return len(self.positions)


@dataclass(frozen=True, eq=False)
class Model:
    """A renderable target in its body frame (metres): parts, optional named keypoints, and where it came from."""

    name: str
    parts: tuple[Part, ...]
    keypoints: np.ndarray | None = None
    source: str = ""

    @property
    def num_triangles(self) -> int:
        return sum(p.num_triangles for p in self.parts)

    @property
    def vertices(self) -> np.ndarray:
        """All corner positions, (3 F, 3)."""
        return np.concatenate([p.positions.reshape(-1, 3) for p in self.parts])

    @property
    def bounds(self) -> np.ndarray:
        v = self.vertices
        return np.stack([v.min(0), v.max(0)])

    @property
    def radius(self) -> float:
        """Distance from the body origin to the farthest vertex: the model fits in a sphere this big."""
        return float(np.linalg.norm(self.vertices, axis=1).max())


def _check_geometry(where: str, vertices: np.ndarray, faces: np.ndarray) -> None:
    if faces.size == 0 or len(faces) == 0:
        raise SceneError(f"{where}: the model has no faces")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise SceneError(f"{where}: faces must be triangles (F, 3), got shape {faces.shape}")
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise SceneError(f"{where}: vertices must be points in 3D (V, 3), got shape {vertices.shape}")
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        raise SceneError(
            f"{where}: {int(bad.sum())} vertices have NaN or infinite coordinates (first: vertex {int(np.argmax(bad))})"
        )
    out = (faces < 0) | (faces >= len(vertices))
    if out.any():
        f = int(np.argmax(out.any(axis=1)))
        raise SceneError(
            f"{where}: face {f} has vertex index {faces[f].tolist()} out of range for {len(vertices)} vertices"
        )


def _check_extent(where: str, model_vertices: np.ndarray, scale: float) -> None:
    extent = float(np.ptp(model_vertices, axis=0).max())
    lo, hi = EXTENT_RANGE
    if not (lo <= extent <= hi):
        raise SceneError(
            f"{where}: the model's extent is {extent:.3g} m after scale={scale:g}, outside [{lo:g}, {hi:g}] m; "
            "a degenerate model, or a units mistake (pass scale=, e.g. 0.001 for millimetres)"
        )


def _gray(rgba) -> float:
    c = np.asarray(rgba, dtype=np.float64).reshape(-1)[:3]
    if c.max() > 1.0:
        c = c / 255.0
    return float(np.clip(c @ LUMA, 0.0, 1.0))


def _texture_gray(image) -> np.ndarray:
    a = np.asarray(image.convert("RGB"), dtype=np.float32) / 255.0
    # Image rows run top to bottom; UV v runs bottom to top: flip once so that texture[0] is v = 0.
    return np.ascontiguousarray((a @ LUMA.astype(np.float32))[::-1])


def _material_from_trimesh(visual, name: str) -> tuple[Material, np.ndarray | None]:
    """Our grayscale Material and per-vertex albedo factors (or None) from a trimesh visual."""
    from trimesh.visual.material import PBRMaterial, SimpleMaterial

    kind = getattr(visual, "kind", None)
    if kind == "texture" or hasattr(visual, "material"):
        m = visual.material
        mname = getattr(m, "name", None) or name
        if isinstance(m, PBRMaterial):
            # glTF metal-roughness to Blinn-Phong: base colour as albedo, specular from metalness (0.04 for
            # dielectrics), exponent from roughness (Walter's 2 / alpha^2 - 2 with alpha = roughness^2).
            base = m.baseColorFactor if m.baseColorFactor is not None else [255, 255, 255, 255]
            metal = 0.0 if m.metallicFactor is None else float(m.metallicFactor)
            rough = 1.0 if m.roughnessFactor is None else float(m.roughnessFactor)
            alpha = max(rough, 0.05) ** 2
            image = m.baseColorTexture
            mat = Material(
                mname,
                albedo=_gray(base),
                specular=float(np.clip(0.04 + 0.9 * metal, 0, 1)),
                shininess=float(min(2.0 / alpha**2 - 2.0, 1000.0)),
                texture=None if image is None else _texture_gray(image),
            )
        elif isinstance(m, SimpleMaterial):
            ks = _gray(m.specular) if m.specular is not None else 0.0
            ns = float(m.glossiness) if m.glossiness is not None else 16.0
            image = m.image
            mat = Material(
                mname,
                albedo=_gray(m.diffuse) if m.diffuse is not None else 0.6,
                specular=ks,
                shininess=ns,
                texture=None if image is None else _texture_gray(image),
            )
        else:
            mat = Material(mname)
        return mat, None
    if kind in ("vertex", "face"):
        colors = np.asarray(visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0
        return Material(name, albedo=1.0), np.clip(colors @ LUMA, 0, 1)
    return Material(name), None


def _corner_normals(mesh, smooth_angle_deg: float) -> np.ndarray:
    fn = np.asarray(mesh.face_normals, dtype=np.float64)
    vn = np.asarray(mesh.vertex_normals, dtype=np.float64)[mesh.faces]
    keep = np.einsum("fcd,fd->fc", vn, fn) > math.cos(math.radians(smooth_angle_deg))
    return np.where(keep[..., None], vn, fn[:, None, :])


def _zero_area(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Which faces have no area (repeated or collinear corners, to 1e-10 of the part's extent squared): they have
    no normal to shade with and cover no pixel."""
    corners = vertices[faces]
    doubled = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    extent = float(np.ptp(vertices[faces.reshape(-1)], axis=0).max())
    return doubled <= 1e-10 * max(extent, 1e-300) ** 2


def _part_from_trimesh(mesh, name: str, where: str, smooth_angle_deg: float) -> Part | None:
    """The part of one trimesh mesh; its zero-area faces are left out (with a warning naming how many), and a mesh
    of nothing else gives None."""
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    _check_geometry(f"{where} (part {name!r})", vertices, faces)
    flat = _zero_area(vertices, faces)
    if flat.any():
        import warnings

        warnings.warn(
            f"{where} (part {name!r}): left out {int(flat.sum())} of {len(faces)} faces that have zero area",
            stacklevel=4,
        )
        if flat.all():
            return None
        mesh = mesh.submesh([np.flatnonzero(~flat)], append=True, only_watertight=False)
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64)
    try:
        material, vertex_albedo = _material_from_trimesh(mesh.visual, name)
    except (SceneError, TypeError, ValueError, OverflowError) as e:
        raise SceneError(f"{where} (part {name!r}): {e}") from None
    uv = getattr(mesh.visual, "uv", None)
    if uv is not None and len(uv) == len(vertices) and material.texture is not None:
        uv = np.asarray(uv, dtype=np.float64)[faces]
        bad = ~np.isfinite(uv).all(axis=(1, 2))
        if bad.any():
            raise SceneError(
                f"{where} (part {name!r}): {int(bad.sum())} faces have NaN or infinite texture coordinates (first: "
                f"face {int(np.argmax(bad))})"
            )
    else:
        uv = np.zeros((len(faces), 3, 2))
    if vertex_albedo is not None:
        # Per-vertex colours become a texture-free albedo stored in uv[..., 0] with a 1 x 256 ramp texture.
        ramp = np.linspace(0.0, 1.0, 256, dtype=np.float32)[None, :]
        material = replace(material, texture=ramp)
        uv = np.stack([vertex_albedo[faces] * (255 / 256) + 0.5 / 256, np.full(faces.shape, 0.5)], axis=-1)
    return Part(
        name=name,
        positions=vertices[faces],
        normals=_corner_normals(mesh, smooth_angle_deg),
        uv=uv,
        material=material,
    )


def from_trimesh(
    obj,
    *,
    name: str = "model",
    scale: float = 1.0,
    origin: str | Sequence[float] = "file",
    keypoints: np.ndarray | None = None,
    smooth_angle_deg: float = SMOOTH_ANGLE_DEG,
    where: str | None = None,
) -> Model:
    """A checked :class:`Model` from a ``trimesh.Trimesh`` or ``trimesh.Scene``.

    ``scale`` multiplies coordinates (file units to metres); ``origin`` is the body-frame origin: ``"file"``
    keeps the file's, ``"center"`` moves it to the bounding-box centre, or give a point (in file units, before
    scaling) that becomes the origin. Keypoints (in file units) follow the same transform.
    """
    import trimesh

    where = where or name
    if not (isinstance(scale, int | float) and math.isfinite(scale) and scale > 0):
        raise SceneError(f"{where}: scale must be a positive finite number, got {scale!r}")
    if isinstance(obj, trimesh.Scene):
        meshes = []
        for node in obj.graph.nodes_geometry:
            transform, geometry_name = obj.graph[node]
            geometry = obj.geometry[geometry_name]
            if isinstance(geometry, trimesh.Trimesh):
                g = geometry.copy()
                g.apply_transform(transform)
                meshes.append((str(geometry_name), g))
    elif isinstance(obj, trimesh.Trimesh):
        meshes = [(name, obj)]
    elif isinstance(obj, trimesh.parent.Geometry):  # a point cloud or a path: vertices without triangles
        meshes = []
    else:
        raise SceneError(f"{where}: expected a trimesh Trimesh or Scene, got {type(obj).__name__}")
    if not meshes:
        raise SceneError(f"{where}: the model has no faces (no triangle mesh in the file)")
    parts = [p for n, m in meshes if (p := _part_from_trimesh(m, n, where, smooth_angle_deg)) is not None]
    if not parts:
        raise SceneError(f"{where}: the model has no faces of non-zero area")
    all_vertices = np.concatenate([p.positions.reshape(-1, 3) for p in parts])
    if isinstance(origin, str):
        if origin == "file":
            shift = np.zeros(3)
        elif origin == "center":
            shift = (all_vertices.min(0) + all_vertices.max(0)) / 2
        else:
            raise SceneError(f"{where}: origin must be 'file', 'center' or a point, got {origin!r}")
    else:
        shift = np.asarray(origin, dtype=np.float64)
        if shift.shape != (3,) or not np.all(np.isfinite(shift)):
            raise SceneError(f"{where}: origin must be a finite 3-vector, got {origin!r}")
    parts = [replace(p, positions=(p.positions - shift) * scale) for p in parts]
    model_vertices = (all_vertices - shift) * scale
    _check_extent(where, model_vertices, scale)
    if keypoints is not None:
        keypoints = (np.asarray(keypoints, dtype=np.float64) - shift) * scale
        if keypoints.ndim != 2 or keypoints.shape[1] != 3 or not np.all(np.isfinite(keypoints)):
            raise SceneError(f"{where}: keypoints must be a finite (K, 3) array, got shape {keypoints.shape}")
    return Model(name=name, parts=tuple(parts), keypoints=keypoints, source=where)


_MTLLIB = re.compile(r"^\s*mtllib\s+(.+?)\s*$", re.MULTILINE)
#: ``map_Kd [options] file``: an option is ``-name`` and one to three values (numbers, on/off, a channel letter, a
#: projection type), as ``-s 1 1 1``, ``-mm 0 1``, ``-clamp on``, ``-imfchan r`` or ``-type sphere``.
_MAP = re.compile(
    r"^\s*map_Kd\s+(?:-[A-Za-z_]+(?:\s+(?:[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|on|off|[rgbmlz]|sphere|cube_\w+))+"
    r"\s+)*(.+?)\s*$",
    re.MULTILINE,
)


def _check_obj_references(path: Path) -> None:
    """trimesh drops a missing material library or texture with only a log line; we refuse it instead (and a
    texture that is a pipe, a device or a decompression bomb, before trimesh would read it)."""
    from jaxpose._files import load_image

    text = path.read_text(errors="replace")
    for lib in _MTLLIB.findall(text):
        mtl = path.parent / lib
        if not mtl.is_file():
            raise SceneError(f"{path}: material library {lib!r} is missing (looked for {mtl})")
        for tex in _MAP.findall(mtl.read_text(errors="replace")):
            try:
                load_image(mtl.parent / tex, error=SceneError)
            except SceneError as e:
                raise SceneError(f"{path}: texture {tex!r} named in {mtl.name} cannot be read ({e})") from None


def _mtl_resolver(path: Path):
    """trimesh's resolver for an OBJ's folder, handing it each material library with the texture lines' options
    removed (``map_Kd -s 1 1 1 mli.png`` becomes ``map_Kd mli.png``): trimesh reads the word after ``map_Kd`` as
    the file, so it dropped an optioned texture with only a log line."""
    from trimesh.resolvers import FilePathResolver

    class OptionFree(FilePathResolver):
        def get(self, name):
            data = super().get(name)
            if str(name).lower().endswith(".mtl"):
                text = data.decode("utf-8", errors="replace")
                data = _MAP.sub(lambda m: f"map_Kd {m.group(1)}", text).encode()
            return data

    return OptionFree(path)


def load(
    path: str | Path,
    *,
    scale: float = 1.0,
    origin: str | Sequence[float] = "file",
    keypoints: np.ndarray | None = None,
    name: str | None = None,
    smooth_angle_deg: float = SMOOTH_ANGLE_DEG,
) -> Model:
    """Load and check a mesh file (OBJ with MTL and textures, glTF/GLB, PLY, STL, ...) as a :class:`Model`."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: no such file")
    options = {}
    if path.suffix.lower() == ".obj":
        _check_obj_references(path)
        options["resolver"] = _mtl_resolver(path)
    try:
        obj = trimesh.load(str(path), process=False, **options)
    except IndexError as e:
        raise SceneError(f"{path}: face indices out of range ({e})") from None
    except Exception as e:  # trimesh raises many types for unreadable files
        raise SceneError(f"{path}: cannot be read as a mesh ({type(e).__name__}: {e})") from None
    return from_trimesh(
        obj,
        name=name or path.stem,
        scale=scale,
        origin=origin,
        keypoints=keypoints,
        smooth_angle_deg=smooth_angle_deg,
        where=str(path),
    )


def combine(name: str, *models: Model) -> Model:
    """One model holding the parts of several (keypoints of the first that has them)."""
    keypoints = next((m.keypoints for m in models if m.keypoints is not None), None)
    return Model(name=name, parts=tuple(p for m in models for p in m.parts), keypoints=keypoints, source=name)


def markers(points: np.ndarray, size: float = 0.02, name: str = "markers") -> Model:
    """Self-lit cubes of side ``size`` centred at ``points`` (K, 3): targets for projection tests."""
    import trimesh

    points = np.asarray(points, dtype=np.float64)
    cubes = [trimesh.creation.box((size, size, size)) for _ in points]
    for c, p in zip(cubes, points, strict=True):
        c.apply_translation(p)
    mesh = trimesh.util.concatenate(cubes)
    mesh.visual = trimesh.visual.TextureVisuals(material=trimesh.visual.material.SimpleMaterial(name=name))
    model = from_trimesh(mesh, name=name, keypoints=points, smooth_angle_deg=0.0)
    mat = Material(name, albedo=0.0, emissive=1.0)
    return replace(model, parts=tuple(replace(p, material=mat) for p in model.parts))


# --------------------------------------------------------------------------------------------------------------
# The procedural Tango


def tango_keypoints() -> np.ndarray:
    """The 11 published Tango landmarks (metres, body frame), rows in the order of the reference CSV."""
    rows = [ln.split(",") for ln in _KEYPOINTS_CSV.read_text().splitlines() if ln and not ln.startswith(("#", "id"))]
    return np.array([[float(r[1]), float(r[2]), float(r[3])] for r in rows])


#: Body height (published 295 mm), panel underside, rod radius (not published: chosen).
_BODY_TOP = 0.295
_ROD_RADIUS = 0.006


def _planar_uv(mesh, size: float) -> np.ndarray:
    """Per-vertex UVs by projecting each vertex on the two axes across its dominant normal (box faces)."""
    n = np.abs(mesh.vertex_normals)
    axis = n.argmax(1)
    uv = np.empty((len(mesh.vertices), 2))
    for a in range(3):
        sel = axis == a
        others = [i for i in range(3) if i != a]
        uv[sel] = mesh.vertices[sel][:, others] / size
    return uv


def _tango_textures() -> tuple[np.ndarray, np.ndarray]:
    """Deterministic 8-bit textures: crinkled multi-layer insulation, and a grid of solar cells."""
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(20180303)
    noise = gaussian_filter(rng.standard_normal((256, 256)), 3.0, mode="wrap")
    mli = 0.78 + 0.22 * noise / np.abs(noise).max()
    cells = np.full((256, 256), 0.55)
    cells[(np.arange(256) % 32) < 2, :] = 1.0
    cells[:, (np.arange(256) % 32) < 2] = 1.0
    return (np.clip(mli, 0, 1) * 255).astype(np.uint8), (cells * 255).astype(np.uint8)


def _tango_trimesh():
    import trimesh
    from PIL import Image
    from trimesh.visual.material import SimpleMaterial

    k = tango_keypoints()
    body_lo = np.array([k[4:8, 0].min(), k[4:8, 1].min(), 0.0])
    body_hi = np.array([k[4:8, 0].max(), k[4:8, 1].max(), _BODY_TOP])
    body = trimesh.creation.box(bounds=np.stack([body_lo, body_hi]))
    body.unmerge_vertices()  # one vertex per face corner: flat faces and per-face texture coordinates
    panel_lo = np.array([k[0:4, 0].min(), k[0:4, 1].min(), _BODY_TOP])
    panel_hi = np.array([k[0:4, 0].max(), k[0:4, 1].max(), k[0:4, 2].max()])
    panel = trimesh.creation.box(bounds=np.stack([panel_lo, panel_hi]))
    panel.unmerge_vertices()
    mli_tex, cell_tex = _tango_textures()
    body.visual = trimesh.visual.TextureVisuals(
        uv=_planar_uv(body, 0.8),
        material=SimpleMaterial(
            name="mli",
            image=Image.fromarray(mli_tex).convert("RGB"),
            diffuse=[230, 200, 120, 255],
            specular=[150, 150, 150, 255],
            glossiness=12.0,
        ),
    )
    panel_uv = (panel.vertices[:, :2] - panel_lo[:2]) / (panel_hi[:2] - panel_lo[:2])
    panel.visual = trimesh.visual.TextureVisuals(
        uv=panel_uv,
        material=SimpleMaterial(
            name="solar_cells",
            image=Image.fromarray(cell_tex).convert("RGB"),
            diffuse=[40, 45, 70, 255],
            specular=[200, 200, 200, 255],
            glossiness=80.0,
        ),
    )
    # Antenna roots: inside the nearest side wall at the tip's height, so each rod leaves the body sideways.
    rods = []
    for tip in k[8:11]:
        root = np.array([np.clip(tip[0], body_lo[0] + 0.07, body_hi[0] - 0.07), 0.0, tip[2]])
        root[1] = body_hi[1] - 0.02 if tip[1] > 0 else body_lo[1] + 0.02
        rods.append(trimesh.creation.cylinder(radius=_ROD_RADIUS, segment=np.stack([root, tip]), sections=12))
    antenna = trimesh.util.concatenate(rods)
    antenna.visual = trimesh.visual.TextureVisuals(
        material=SimpleMaterial(
            name="antenna", diffuse=[170, 170, 170, 255], specular=[230, 230, 230, 255], glossiness=60.0
        )
    )
    geometry = {"body": body, "panel": panel, "antenna": antenna}
    return trimesh.Scene(geometry)


def tango() -> Model:
    """The procedural PRISMA Tango: body box (MLI), solar panel on top (glossy cells), three antenna rods.

    Built from the published landmarks (``tango_keypoints``): the panel's top corners are landmarks 1-4, the
    body's bottom corners 5-8 and the rods end at the antenna tips 9-11. The same model is saved under
    ``jaxpose/render/tango/`` as OBJ (``TANGO_OBJ``) so it loads like any user's file.
    """
    return from_trimesh(_tango_trimesh(), name="tango", keypoints=tango_keypoints(), where="tango()")


def save_obj(obj, path: str | Path) -> Path:
    """Write a trimesh scene as OBJ + MTL + PNG textures next to each other."""
    import trimesh

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    trimesh.exchange.export.export_mesh(obj, str(path), mtl_name=path.stem + ".mtl")
    return path


if __name__ == "__main__":  # python -m jaxpose.render.scene : regenerate jaxpose/render/tango/tango.obj
    print(save_obj(_tango_trimesh(), TANGO_OBJ))
