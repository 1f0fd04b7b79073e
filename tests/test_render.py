"""The EGL renderer against the pinhole model: markers, silhouettes, roll, sun, repeatability."""

import subprocess
import sys
import tempfile
import textwrap

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial.transform import Rotation

from jaxpose.pose import so3
from jaxpose.pose.camera import PAPER_CAMERA, Camera, project
from jaxpose.render import Lighting, Renderer, RenderPool, render_many, scene

CAMERAS = {
    "paper": PAPER_CAMERA,
    "offcentre-nonsquare": Camera(300, 220, 390.0, 395.0, 160.4, 98.2),
}


def _poses(n, seed, t=(0.1, -0.05, 3.0)):
    q = so3.from_xyzw(Rotation.random(n, random_state=seed).as_quat())
    return np.asarray(q), np.tile(np.asarray(t, float), (n, 1))


@pytest.fixture(scope="module")
def tango():
    return scene.tango()


@pytest.mark.parametrize("name", list(CAMERAS))
def test_keypoint_markers_land_on_the_pinhole_projection(name, tango):
    """Self-lit 3 cm cubes at the 11 Tango keypoints: image centroids within 0.5 px of camera.project."""
    cam = CAMERAS[name]
    model = scene.markers(tango.keypoints, size=0.03)
    q, t = _poses(40, seed=3)
    # keep poses where no two keypoints come within 8 px of each other, so each blob is one marker
    uv = np.asarray(project(cam, tango.keypoints[None], q[:, None], t[:, None]))
    gaps = np.linalg.norm(uv[:, :, None] - uv[:, None], axis=-1) + 1e9 * np.eye(len(tango.keypoints))
    keep = np.flatnonzero(gaps.min(axis=(1, 2)) > 8)[:4]
    assert len(keep) == 4
    q, t = q[keep], t[keep]
    with Renderer(model, cam, samples=4, lighting=Lighting(shadows=False)) as r:
        images = r.render(q, t)
    worst = 0.0
    for img, qi, ti in zip(images, q, t, strict=True):
        expected = np.asarray(project(cam, tango.keypoints, qi, ti))
        labels, count = ndimage.label(img > 0)
        assert count == len(expected)
        centroids = np.array(ndimage.center_of_mass(img.astype(float), labels, range(1, count + 1)))[:, ::-1]
        dist = np.linalg.norm(centroids[:, None] - expected[None], axis=-1)
        assert np.all(np.sort(dist, axis=1)[:, 1] > 3)  # markers are well apart: matching is unambiguous
        worst = max(worst, dist.min(axis=1).max())
    assert worst < 0.5, worst


@pytest.mark.parametrize("name", list(CAMERAS))
def test_silhouette_bounding_box_matches_projected_vertices(name, tango):
    cam = CAMERAS[name]
    q, t = _poses(4, seed=5, t=(-0.2, 0.15, 4.0))
    light = Lighting(intensity=0.0, ambient=1.0, shadows=False)  # every covered pixel is non-zero
    with Renderer(tango, cam, samples=4, lighting=light) as r:
        images = r.render(q, t)
    for img, qi, ti in zip(images, q, t, strict=True):
        uv = np.asarray(project(cam, tango.vertices, qi, ti))
        rows, cols = np.nonzero(img)
        box = np.array([cols.min(), rows.min(), cols.max(), rows.max()])
        expected = np.array([*uv.min(0), *uv.max(0)])
        np.testing.assert_allclose(box, expected, atol=1.0)


def test_positive_roll_turns_the_image_counter_clockwise():
    """A marker right of centre at roll 0 is above centre at roll +90 deg (the convention pinned in test_so3)."""
    model = scene.markers(np.array([[0.3, 0.0, 0.0]]), size=0.04)
    cam = PAPER_CAMERA
    position = np.array([0.0, 0.0, -3.0])  # camera at -z: R = I, body +x is image right
    q = np.asarray(so3.look_at(np.stack([position, position]), np.deg2rad(np.array([0.0, 90.0]))))
    t = np.tile([0.0, 0.0, 3.0], (2, 1))
    with Renderer(model, cam, lighting=Lighting(shadows=False)) as r:
        images = r.render(q, t)
    centres = [np.array(ndimage.center_of_mass(img.astype(float)))[::-1] - (cam.cx, cam.cy) for img in images]
    (u0, v0), (u90, v90) = centres
    assert u0 > 30 and abs(v0) < 0.5  # right of centre
    assert v90 < -30 and abs(u90) < 0.5  # above centre (image rows grow downward)


def test_sun_behind_the_camera_lights_the_visible_side(tango):
    q, t = _poses(6, seed=7, t=(0.0, 0.0, 3.0))
    mask_light = Lighting(intensity=0.0, ambient=1.0, shadows=False)
    with Renderer(tango, lighting=mask_light) as r:
        mask = r.render(q, t) > 0
    means = {}
    for where, sun in (("behind camera", (0.0, 0.0, -1.0)), ("behind target", (0.0, 0.0, 1.0))):
        light = Lighting(sun=sun, frame="camera", ambient=0.0)
        with Renderer(tango, lighting=light) as r:
            img = r.render(q, t).astype(float)
        means[where] = img[mask].mean()
    assert means["behind target"] < 1.0  # only rim light at most, no ambient: essentially black
    assert means["behind camera"] > 40 * max(means["behind target"], 0.5)


def test_self_shadow_darkens_the_body_under_the_panel(tango):
    """With the sun grazing over the panel, the panel's shadow falls on the body's side wall."""
    q, t = _poses(1, seed=0, t=(0.0, 0.0, 3.0))
    q = np.asarray(so3.look_at(np.array([[0.0, -3.0, 0.6]]), np.zeros(1)))  # look at the -y wall
    sun = (0.0, -0.35, 1.0)  # high sun from -y: the panel overhang (0.12 m) shades the wall's top
    images = {}
    for shadows in (True, False):
        with Renderer(tango, lighting=Lighting(sun=sun, ambient=0.0, shadows=shadows)) as r:
            images[shadows] = r.render(q, t)[0].astype(int)
    darker = (images[False] - images[True]) > 10
    assert darker.sum() > 200  # a band of the wall is in shadow
    assert np.all(images[True] <= images[False] + 1)  # shadows only remove light


def test_same_inputs_same_bytes(tango):
    q, t = _poses(24, seed=11)
    with Renderer(tango) as a:
        first = a.render(q, t)
    with Renderer(tango) as b:
        second = b.render(q, t)
        third = b.render(q[::-1], t[::-1])[::-1]  # order does not matter either
    assert first.tobytes() == second.tobytes() == third.tobytes()
    assert first.std() > 1  # and it is not blank


def test_render_many_processes_equal_one_process(tango, tmp_path, monkeypatch):
    q, t = _poses(40, seed=12)
    with Renderer(tango) as r:
        single = r.render(q, t)
    multi = render_many(tango, q, t, processes=2, chunk=16, progress=False)
    assert multi.tobytes() == single.tobytes()
    # a temporary folder of this test's own, so that a pool another test worker opens meanwhile is not counted
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    with RenderPool(tango, processes=1) as pool:
        (setup,) = tmp_path.glob("jaxpose-render-*")
        assert pool.render(q[:3], t[:3]).tobytes() == single[:3].tobytes()
    assert not setup.exists()  # the model's file for the workers goes with the pool


def test_a_script_that_renders_from_its_top_level_gets_an_error_not_a_hang(tmp_path):
    """A spawned worker imports the main script again and dies at its top-level render. The textured Tango is more
    than a pipe holds, so handing it to the worker through its start-up pipe made the parent wait forever."""
    script = tmp_path / "unguarded.py"
    script.write_text(
        textwrap.dedent(
            """
            import numpy as np
            from jaxpose.render import render_many, scene
            q, t = np.tile([1.0, 0, 0, 0], (2, 1)), np.tile([0, 0, 10.0], (2, 1))
            render_many(scene.tango(), q, t, processes=1, progress=False)
            """
        )
    )
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 1
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith("jaxpose.render.pool.RenderPoolError: a render worker process exited"), done.stderr
    assert "if __name__ == '__main__':" in last


def test_supersampling_and_msaa_agree_with_each_other(tango):
    q, t = _poses(3, seed=13)
    with Renderer(tango, samples=4) as r:
        msaa = r.render(q, t).astype(float)
    with Renderer(tango, samples=0, supersample=3) as r:
        ssaa = r.render(q, t).astype(float)
    with Renderer(tango, samples=0) as r:
        none = r.render(q, t).astype(float)
    assert np.abs(msaa - ssaa).mean() < np.abs(none - ssaa).mean()


def test_bad_render_input(tango):
    with Renderer(tango) as r:
        with pytest.raises(ValueError, match="same N"):
            r.render(np.zeros((2, 4)), np.zeros((3, 3)))
        with pytest.raises(ValueError, match="NaN"):
            r.render(np.array([[np.nan, 0, 0, 1.0]]), np.array([[0, 0, 3.0]]))
        with pytest.raises(ValueError, match="out must be"):
            r.render(np.array([[1.0, 0, 0, 0]]), np.array([[0, 0, 3.0]]), out=np.zeros((1, 5, 5), np.uint8))
    with pytest.raises(ValueError, match="samples"):
        Renderer(tango, samples=-1)
    with pytest.raises(ValueError, match="frame"):
        Lighting(frame="world")
    with pytest.raises(ValueError, match="sun"):
        Lighting(sun=(0.0, 0.0, 0.0))


@pytest.mark.parametrize("name", list(CAMERAS))
def test_the_preview_is_the_render_without_shadows_or_msaa(name, tango):
    """``preview`` draws a whole atlas of poses per instanced call: each tile must be the single-sample render of
    its pose, poses cut by the image's edge included (the clip distances keep a pose inside its tile)."""
    cam = CAMERAS[name]
    q, t = _poses(70, seed=17, t=(0.0, 0.0, 4.0))  # more poses than one atlas holds
    t[::3, 0] = 0.9  # a third cut by the image's right edge
    with Renderer(tango, cam, samples=0, lighting=Lighting(shadows=False)) as r:
        reference = r.render(q, t)
        preview = r.preview(q, t)
        small = r.preview(q, t, shrink=3)
        with pytest.raises(ValueError, match="shrink"):
            r.preview(q, t, shrink=0)
    assert (reference[::3, :, -1] > 0).any()  # some poses do cross the edge
    off = np.abs(preview.astype(int) - reference) > 2
    assert off.sum(axis=(1, 2)).max() <= 3  # a pixel on a shared triangle edge may fall either way, no more
    # each shrunk pixel is one sample at the centre of its 3 x 3 block of camera pixels: what it covers is the
    # same (its shade is not: textures are read from a coarser mipmap level at the lower resolution)
    h, w = small.shape[1:]
    assert (h, w) == (cam.height // 3, cam.width // 3)
    centres = reference[:, 1::3, 1::3][:, :h, :w]
    assert (centres > 5).sum() > 1000
    assert np.mean((small > 5) != (centres > 5)) < 1e-3  # rasterisation ties at triangle edges only


def test_depth_at_reads_the_minimum_filtered_depth_pass_at_the_pixels_asked(tango):
    """depth_at(..., reach=1) equals scipy's 3 x 3 minimum filter of the full depth pass sampled at the pixels, on
    the target, off it and on the image's rim; pixel lists of different lengths per pose."""
    from scipy.ndimage import minimum_filter

    q, t = _poses(5, seed=3, t=(0.1, 0.0, 6.0))
    rng = np.random.default_rng(0)
    h, w = PAPER_CAMERA.height, PAPER_CAMERA.width
    n = [40 + 7 * i for i in range(5)]  # rows across the target's middle, columns across the whole image
    pixels = [(rng.integers(h // 2 - 40, h // 2 + 40, k), rng.integers(0, w, k)) for k in n]
    pixels[0] = (np.array([0, h - 1, 0, h // 2]), np.array([0, w - 1, w // 2, 0]))  # the rim
    with Renderer(tango) as r:
        full = minimum_filter(r.depth(q, t), size=(1, 3, 3))
        near = r.depth_at(q, t, pixels, reach=1)
        exact = r.depth_at(q, t, pixels, reach=0)
        plain = r.depth(q, t)
        with pytest.raises(ValueError, match="one \\(rows, columns\\) pair per pose"):
            r.depth_at(q, t, pixels[:2])
    assert sum(np.isfinite(z).sum() for z in near) > 20  # some pixels land on the target
    for i, (rows, cols) in enumerate(pixels):
        np.testing.assert_array_equal(near[i], full[i, rows, cols])
        np.testing.assert_array_equal(exact[i], plain[i, rows, cols])


def test_the_tiled_depth_pass_is_the_one_pose_pass(tango):
    """The depth pass drawn 64 poses per readback equals it drawn one pose at a time, and where it is finite
    covers the pinhole projection of the model's vertices' hull."""
    q, t = _poses(70, seed=19, t=(0.2, -0.1, 5.0))
    with Renderer(tango) as r:
        depth = r.depth(q, t)
        one = np.stack([r.depth(q[i : i + 1], t[i : i + 1])[0] for i in (0, 33, 69)])
    masks = np.isfinite(depth)
    np.testing.assert_array_equal(np.isfinite(one), np.isfinite(depth[[0, 33, 69]]))
    seen = np.isfinite(one)  # equal to float32 rounding of the viewport transform (0.1 mm)
    np.testing.assert_allclose(np.where(seen, one, 0), np.where(seen, depth[[0, 33, 69]], 0), rtol=0, atol=1e-4)
    for m, qi, ti in zip(masks[:5], q[:5], t[:5], strict=True):
        uv = np.asarray(project(PAPER_CAMERA, tango.vertices, qi, ti))
        rows, cols = np.nonzero(m)
        np.testing.assert_allclose(
            [cols.min(), rows.min(), cols.max(), rows.max()], [*uv.min(0), *uv.max(0)], atol=1.5
        )  # pixel centres only: a corner pokes past


def _all_passes(r, q, t):
    """What a renderer draws of poses ``q``, ``t``: the lit render, the preview at two sizes and the depth pass."""
    return r.render(q, t), r.preview(q, t), r.preview(q, t, shrink=3), r.depth(q, t)


def _same(a, b):
    return all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_renderers_in_one_process_leave_each_other_s_images_alone(tango):
    """Renderers of other lightings opened, used and closed while one is open, in any order, and a context of
    moderngl's own left current: each renderer's bytes are those it gives alone."""
    import moderngl

    q, t = _poses(3, seed=11, t=(0.2, -0.1, 7.0))
    lightings = [
        Lighting(),
        Lighting(sun=(0.1, 0.9, 0.2), intensity=0.7),
        Lighting(sun=(-0.6, 0.0, 0.8), frame="camera", fill=0.3),
    ]
    alone = []
    for lighting in lightings:
        with Renderer(tango, PAPER_CAMERA, lighting=lighting) as r:
            alone.append(_all_passes(r, q, t))
    assert not np.array_equal(alone[0][0], alone[1][0])  # the lightings differ, so a leak would show
    first = Renderer(tango, PAPER_CAMERA, lighting=lightings[0])
    assert _same(_all_passes(first, q, t), alone[0])
    second = Renderer(tango, PAPER_CAMERA, lighting=lightings[1])
    for i in range(4):  # others opened, used and closed while the first two stay open
        with Renderer(tango, PAPER_CAMERA, lighting=lightings[2]) as third:
            assert _same(_all_passes(first, q, t), alone[0]), i
            assert _same(_all_passes(third, q, t), alone[2]), i
            assert _same(_all_passes(second, q, t), alone[1]), i
    other = moderngl.create_standalone_context(backend="egl")  # another library's context, left current
    other.simple_framebuffer((8, 8)).use()
    assert _same(_all_passes(second, q, t), alone[1])
    first.close()  # closed out of order
    assert _same(_all_passes(second, q, t), alone[1])
    other.release()
    assert _same(_all_passes(second, q, t), alone[1])
    second.close()


def test_renderer_survives_another_library_terminating_the_default_egl_display(tmp_path):
    """What pyrender's OffscreenRenderer.delete does (eglTerminate of the device display, which every caller of
    eglGetPlatformDisplayEXT shares) leaves an open renderer's images as they were; in a process of its own,
    with pyrender itself where it is installed and the same EGL calls made by hand (ctypes) either way."""
    script = tmp_path / "other_library.py"
    script.write_text(
        textwrap.dedent(
            """
            import ctypes, os, sys
            import numpy as np
            from jaxpose.pose.camera import PAPER_CAMERA
            from jaxpose.render import Renderer, scene

            q, t = np.array([[0.9, 0.1, 0.3, 0.2]]) / 0.9747, np.array([[0.1, -0.1, 8.0]])
            r = Renderer(scene.tango(), PAPER_CAMERA)
            before = r.render(q, t).copy()

            egl = ctypes.CDLL("libEGL.so.1")
            vp = ctypes.c_void_p
            egl.eglGetProcAddress.restype, egl.eglGetProcAddress.argtypes = vp, [ctypes.c_char_p]
            for name, res, args in [("eglInitialize", ctypes.c_uint, [vp, vp, vp]),
                                    ("eglTerminate", ctypes.c_uint, [vp])]:
                getattr(egl, name).restype, getattr(egl, name).argtypes = res, args
            query = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_int, ctypes.POINTER(vp), ctypes.POINTER(ctypes.c_int))(
                egl.eglGetProcAddress(b"eglQueryDevicesEXT"))
            get = ctypes.CFUNCTYPE(vp, ctypes.c_uint, vp, vp)(egl.eglGetProcAddress(b"eglGetPlatformDisplayEXT"))
            devices, n = (vp * 8)(), ctypes.c_int()
            assert query(8, devices, ctypes.byref(n)) and n.value >= 1
            display = get(0x313F, devices[0], None)  # EGL_PLATFORM_DEVICE_EXT, as glcontext and pyrender ask
            assert egl.eglInitialize(display, None, None)
            assert egl.eglTerminate(display)
            assert np.array_equal(r.render(q, t), before), "after eglTerminate"

            try:
                os.environ["PYOPENGL_PLATFORM"] = "egl"
                import pyrender, trimesh
            except Exception:
                print("no pyrender")
            else:
                mesh = pyrender.Mesh.from_trimesh(trimesh.creation.box())
                world = pyrender.Scene()
                world.add(mesh)
                pose = np.eye(4)
                pose[2, 3] = 3.0
                world.add(pyrender.PerspectiveCamera(yfov=1.0), pose=pose)
                world.add(pyrender.DirectionalLight(), pose=pose)
                other = pyrender.OffscreenRenderer(64, 48)
                colour, _ = other.render(world)
                assert colour.max() > 0
                assert np.array_equal(r.render(q, t), before), "while pyrender is open"
                other.delete()
                assert np.array_equal(r.render(q, t), before), "after pyrender's delete"
                print("pyrender checked")
            r.close()
            print("ok")
            """
        )
    )
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().endswith("ok"), out.stdout
