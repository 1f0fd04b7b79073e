"""Rendering speed: jaxpose.render (moderngl, EGL) against pyrender on the same mesh, size and machine.

    .venv/bin/pip install pyrender        # benchmark-only peer (make bench-render does this)
    PYOPENGL_PLATFORM=egl .venv/bin/python bench/bench_render.py [--images 1000] [--tris 10000]

Both render 227 x 227 images of the same trimesh scene (the procedural Tango, and the same Tango subdivided to
about ``--tris`` triangles) from the same random poses at 3 m, a directional sun, and return grayscale uint8 per
image (pyrender's RGB is converted, inside the timing). pyrender's offscreen renderer uses 4x MSAA; it is
compared with jaxpose at 4x MSAA, with and without shadows on both sides. The last column projects a
125,000-image set (clean-3k) from the best jaxpose configuration.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np
from scipy.spatial.transform import Rotation

from jaxpose.pose import so3
from jaxpose.render import Lighting, Renderer, RenderPool, scene


def _subdivided(tm, tris):
    """The same scene with every triangle split in four until there are at least ``tris`` triangles."""
    import math

    import trimesh

    total = sum(len(g.faces) for g in tm.geometry.values())
    times = max(0, math.ceil(math.log(tris / total, 4)))
    out = {}
    for name, g in tm.geometry.items():
        uv = getattr(g.visual, "uv", None)
        attrs = {} if uv is None else {"uv": np.asarray(uv)}
        v, f = g.vertices, g.faces
        for _ in range(times):
            v, f, attrs = trimesh.remesh.subdivide(v, f, vertex_attributes=attrs)
        mesh = trimesh.Trimesh(v, f, process=False)
        mesh.visual = trimesh.visual.TextureVisuals(uv=attrs.get("uv"), material=g.visual.material)
        out[name] = mesh
    return trimesh.Scene(out)


def _pyrender(tm, q, t, shadows):
    if not hasattr(np, "infty"):
        np.infty = np.inf  # pyrender 0.1.45's shadow pass still uses the alias NumPy 2 removed
    import pyrender

    sc = pyrender.Scene.from_trimesh_scene(tm, bg_color=[0, 0, 0, 0], ambient_light=[0.08] * 3)
    cam = pyrender.IntrinsicsCamera(402.4, 402.4, 113.0, 113.0, znear=1.5, zfar=5.0)
    cam_node = sc.add(cam, pose=np.eye(4))
    sun = np.asarray(Lighting().sun) / np.linalg.norm(Lighting().sun)
    light_pose = np.eye(4)
    z = sun
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    light_pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)  # pyrender lights shine along -z
    sc.add(pyrender.DirectionalLight(intensity=3.0), pose=light_pose)
    r = pyrender.OffscreenRenderer(227, 227)
    flags = pyrender.RenderFlags.SHADOWS_DIRECTIONAL if shadows else pyrender.RenderFlags.NONE
    rot = Rotation.from_quat(np.asarray(so3.as_xyzw(q))).as_matrix()
    flip = np.diag([1.0, -1.0, -1.0, 1.0])  # computer-vision camera axes to OpenGL's
    out = np.empty((len(q), 227, 227), np.uint8)
    r.render(sc, flags=flags)  # warm up
    t0 = time.perf_counter()
    for i in range(len(q)):
        pose = np.eye(4)
        pose[:3, :3] = rot[i].T
        pose[:3, 3] = -rot[i].T @ t[i]
        sc.set_pose(cam_node, pose @ flip)
        color, _ = r.render(sc, flags=flags)
        out[i] = (color.astype(np.float32) @ np.array([0.2126, 0.7152, 0.0722], np.float32)).astype(np.uint8)
    dt = time.perf_counter() - t0
    r.delete()
    return len(q) / dt, out


def _ours(model, q, t, **kwargs):
    with Renderer(model, **kwargs) as r:
        r.render(q[:4], t[:4])
        t0 = time.perf_counter()
        out = r.render(q, t)
        return len(q) / (time.perf_counter() - t0), out


def _ours_parallel(model, q, t, processes, **kwargs):
    with RenderPool(model, processes=processes, **kwargs) as pool:
        pool.render(q[: 4 * processes], t[: 4 * processes], chunk=4)  # start-up (spawn, shaders) apart
        t0 = time.perf_counter()
        pool.render(q, t)
        return len(q) / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=1000)
    parser.add_argument("--tris", type=int, default=10000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    q = np.asarray(so3.from_xyzw(Rotation.random(args.images, random_state=args.seed).as_quat()))
    t = np.tile([0.0, 0.0, 3.0], (args.images, 1))
    processes = len(os.sched_getaffinity(0))
    base = scene._tango_trimesh()
    meshes = {"tango": base, f"tango-{args.tris // 1000}k": _subdivided(base, args.tris)}
    print(f"{args.images} images of 227 x 227, {processes} cores")
    print("| mesh | triangles | renderer | anti-aliasing | shadows | images/s | vs pyrender (same AA, shadows) |")
    print("|---|---|---|---|---|---|---|")
    best = 0.0
    for name, tm in meshes.items():
        model = scene.from_trimesh(tm, name=name)
        tris = model.num_triangles
        peer = {s: _pyrender(tm, q, t, s)[0] for s in (False, True)}
        for s in (False, True):
            print(f"| {name} | {tris} | pyrender 0.1.45 | MSAA 4 | {'yes' if s else 'no'} | {peer[s]:.0f} | 1.0x |")
        settings = (
            ("none", {"samples": 0}),
            ("MSAA 4", {"samples": 4}),
            ("SSAA 2x2", {"supersample": 2, "samples": 0}),
        )
        for aa, kw in settings:
            for s in (False, True):
                ips = _ours(model, q, t, lighting=Lighting(shadows=s), **kw)[0]
                ratio = f"{ips / peer[s]:.1f}x" if aa == "MSAA 4" else ""
                print(f"| {name} | {tris} | jaxpose, 1 process | {aa} | {'yes' if s else 'no'} | {ips:.0f} | {ratio} |")
        for s in (False, True):
            ips = _ours_parallel(model, q, t, processes, lighting=Lighting(shadows=s), samples=4)
            if name == "tango" and s:
                best = ips
            print(
                f"| {name} | {tris} | jaxpose, {processes} processes | MSAA 4 | {'yes' if s else 'no'} | {ips:.0f} "
                f"| {ips / peer[s]:.1f}x |"
            )
    print(f"\nclean-3k (125,000 images, Tango, MSAA 4, shadows) at {best:.0f} images/s: {125000 / best / 60:.1f} min")


if __name__ == "__main__":
    main()
