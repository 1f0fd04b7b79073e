"""The package's layers: the pose library imports light, and a wheel built from the tree works on its own."""

import json
import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("moderngl", "trimesh", "flax", "orbax", "optax", "sklearn", "matplotlib", "PIL", "skimage", "scipy")


# One fresh interpreter climbs the layers; after each step it reports every top-level module loaded so far.
_STAGES = {
    "pose": "import jax, jaxpose, jaxpose.pose\nfrom jaxpose.pose import so3, sphere, posegrid, estimate, camera\n"
    "g = jaxpose.PoseGrid.preset('6'); jaxpose.assign_labels(so3.identity((2,)), 3.0, g)",
    "cli": "from jaxpose.cli import build_parser, main\nbuild_parser()\nmain(['grids', '6', '--samples', '100'])",
    "learn names": "import jaxpose.learn, jaxpose.learn.config, jaxpose.learn.metrics",
    "render": "import jaxpose.render, jaxpose.datasets",
    "refine": "import jaxpose.refine",
    "training": "from jaxpose.learn import train, load_run, make_trunk",
}


@pytest.fixture(scope="module")
def loaded():
    probe = ["import sys, json"]
    for name, code in _STAGES.items():
        probe += [code, f"print(json.dumps([{name!r}, sorted({{m.split('.')[0] for m in sys.modules}})]))"]
    out = subprocess.run([sys.executable, "-c", "\n".join(probe)], capture_output=True, text=True, check=True, cwd=ROOT)
    rows = [json.loads(ln) for ln in out.stdout.splitlines() if ln.startswith('["')]
    return {name: set(mods) for name, mods in rows}


def test_the_pose_layer_imports_no_renderer_mesh_or_training_library(loaded):
    assert {"jaxpose", "jax"} <= loaded["pose"]
    assert not [m for m in HEAVY if m in loaded["pose"]], f"the pose layer pulled in {loaded['pose'] & set(HEAVY)}"


def test_the_command_line_parser_and_grids_need_only_the_pose_layer(loaded):
    assert not set(HEAVY) & loaded["cli"]


def test_the_learn_layers_light_modules_load_no_training_stack(loaded):
    """jaxpose.learn's names resolve lazily: its config and metrics load without flax, optax or orbax."""
    assert not {"flax", "optax", "orbax", "moderngl"} & loaded["learn names"]


def test_the_refinement_needs_the_render_extra_only(loaded):
    """jaxpose.refine sits on the render layer: no training stack, no plotting."""
    assert not {"flax", "optax", "orbax", "sklearn", "matplotlib"} & loaded["refine"]


def test_a_command_without_its_extra_names_the_extra(monkeypatch, capsys, tmp_path):
    import builtins

    from jaxpose.cli import main

    real = builtins.__import__

    def no_trimesh(name, *args, **kwargs):
        if name.split(".")[0] == "trimesh":
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_trimesh)
    assert main(["montage", "--out", str(tmp_path / "x.png"), "--locations", "2", "--ranges", "3"]) == 2
    err = capsys.readouterr().err
    assert "needs the [render] extra (pip install 'jaxpose[render]')" in err and "trimesh" in err


def test_each_layer_imports_only_what_it_declares(loaded):
    assert not {"flax", "orbax", "optax", "sklearn", "matplotlib", "moderngl"} & loaded["render"]
    assert {"flax", "optax", "orbax"} <= loaded["training"]
    assert not {"moderngl", "matplotlib"} & loaded["training"]


@pytest.fixture(scope="module")
def wheel_env(tmp_path_factory):
    """A wheel of this tree installed into a new virtual environment that borrows the test environment's
    dependencies (as plain paths: its editable jaxpose is not visible there)."""
    tmp = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp), str(ROOT)],
        check=True,
        capture_output=True,
        cwd=tmp,
    )
    (wheel,) = tmp.glob("jaxpose-*.whl")
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", str(wheel)],
        check=True,
        capture_output=True,
    )
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    (Path(site) / "borrowed-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    env = dict(os.environ, JAXPOSE_CACHE=str(tmp / "cache"), PYOPENGL_PLATFORM="egl")
    return wheel, venv, env


def test_the_wheel_carries_the_tango_and_runs_grids(wheel_env):
    wheel, venv, env = wheel_env
    out = subprocess.run(
        [str(venv / "bin" / "jaxpose"), "grids", "6", "18", "--samples", "500", "--json"],
        capture_output=True,
        text=True,
        check=True,
        env=env,
        cwd=wheel.parent,
    )
    assert [r["labels"] for r in json.loads(out.stdout)] == [6, 18]


def test_a_tiny_render_from_the_installed_wheel(wheel_env):
    wheel, venv, env = wheel_env
    code = """
import json, os, numpy as np, jaxpose
from jaxpose.pose import Camera, so3
from jaxpose.render import Renderer, scene
model = scene.load(scene.TANGO_OBJ)  # the packaged OBJ, MTL and textures
q = np.asarray(so3.look_at(np.array([[2.0, -1.5, 1.5]])))
with Renderer(model, Camera.from_fov(64, 64, 31.5), samples=0) as r:
    img = r.render(q, np.array([[0.0, 0.0, 3.0]]))
print(json.dumps({"file": jaxpose.__file__, "shape": img.shape, "lit": int((img > 0).sum()),
                  "keypoints": len(scene.tango().keypoints)}))
"""
    out = subprocess.run(
        [str(venv / "bin" / "python"), "-c", code], capture_output=True, text=True, env=env, cwd=wheel.parent
    )
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.splitlines()[-1])
    assert got["file"].startswith(str(venv))  # the installed wheel, not this tree
    assert got["shape"] == [1, 64, 64] and got["lit"] > 100 and got["keypoints"] == 11


def test_the_learn_layer_names_resolve_to_what_they_say():
    """Lazy names in jaxpose.learn are the functions and classes, also after every submodule was imported
    (a submodule of the same name would shadow a function)."""
    import importlib
    import pkgutil

    import jaxpose.learn as learn

    for info in pkgutil.iter_modules(learn.__path__):
        importlib.import_module(f"jaxpose.learn.{info.name}")
    for name in learn.__all__:
        assert not isinstance(getattr(learn, name), type(learn)), f"jaxpose.learn.{name} is a module"


# Which of jaxpose's own layers each layer may import (docs/architecture.md's table): every import in the package,
# at module top or inside a function, is read from the source, so a back-arrow fails here, not in review.
_HELPERS = {"_files", "_progress", "_spawn", "compile_cache", "jaxpose"}
_MAY_IMPORT = {
    "pose": {"_files"},
    "render": {"pose"} | _HELPERS,
    "refine": {"pose", "render", "_progress"},
    "datasets": {"pose", "render"} | _HELPERS,
    "learn": {"pose", "datasets"} | _HELPERS,
    "pipeline": {"pose", "render", "refine", "datasets", "learn"} | _HELPERS,
    "paper": {"pose", "render", "refine", "datasets", "learn", "pipeline"} | _HELPERS,
    "_files": set(),
    "_progress": set(),
    "_spawn": set(),
    "compile_cache": {"_files"},
}


def _jaxpose_imports(path: Path) -> set[str]:
    """The jaxpose layers (``pose``, ``refine``, ``_files``, ...) a module's source imports, wherever it does."""
    import ast

    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names if node.module == "jaxpose"]
        found |= {n.split(".")[1] for n in names if n.startswith("jaxpose.")}
        found |= {"jaxpose" for n in names if n == "jaxpose"}
    return found


def test_no_layer_imports_a_layer_above_it():
    package = ROOT / "jaxpose"
    wrong = []
    for path in sorted(package.rglob("*.py")):
        parts = path.relative_to(package).with_suffix("").parts
        layer = parts[0]
        if layer in ("__init__", "cli"):
            continue  # the package's names (pose only, checked above) and the command line (every layer)
        allowed = _MAY_IMPORT[layer] | {layer}
        wrong += [f"{path.relative_to(ROOT)} imports jaxpose.{t}" for t in sorted(_jaxpose_imports(path) - allowed)]
    assert not wrong, "imports against the layer table of docs/architecture.md:\n" + "\n".join(wrong)


def test_the_layer_check_sees_a_back_arrow(tmp_path):
    """The check reads function-level imports too: learn importing refine inside a function is found."""
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from jaxpose.refine import Refiner\n    import jaxpose.pipeline.refined\n")
    assert _jaxpose_imports(bad) == {"refine", "pipeline"}
    assert _jaxpose_imports(bad) - _MAY_IMPORT["learn"] == {"refine", "pipeline"}
