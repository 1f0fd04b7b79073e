"""Headless OpenGL rendering of a :class:`~jaxpose.render.scene.Model`: poses in, 8-bit grayscale images out.

One standalone moderngl context with ``backend="egl"`` (Mesa's llvmpipe on a CPU machine, the NVIDIA driver on a
GPU) holds every resource, created once: vertex buffers, textures, the shadow map, multisampled and resolve
framebuffers. Each image costs a few uniform writes, one draw per material and one readback into preallocated
memory. The sun is a directional light (given in the body frame by default, so the shadow map is drawn once),
surfaces are Blinn-Phong per material with albedo textures, the model shadows itself, the background is black.

Pixels agree with :func:`jaxpose.pose.camera.project` (the matrices are :mod:`jaxpose.render.gl`'s); the same
inputs give the same bytes. :mod:`jaxpose.render.pool` runs one renderer per core.
"""

from __future__ import annotations

import functools

import numpy as np

from jaxpose._progress import progress_bar
from jaxpose.pose.camera import PAPER_CAMERA, Camera
from jaxpose.pose.rotations import quat_to_matrix
from jaxpose.render.gl import Lighting, frame_uniforms, light_matrix
from jaxpose.render.scene import Model

__all__ = ["Renderer", "RenderError", "render"]


class RenderError(RuntimeError):
    """The OpenGL context could not be created or used."""


_VERTEX = """
#version 330
uniform mat4 mvp;
in vec3 in_position;
in vec3 in_normal;
in vec2 in_uv;
out vec3 v_position;
out vec3 v_normal;
out vec2 v_uv;
void main() {
    v_position = in_position;
    v_normal = in_normal;
    v_uv = in_uv;
    gl_Position = mvp * vec4(in_position, 1.0);
}
"""

_FRAGMENT = """
#version 330
uniform vec3 eye;            // camera centre in the body frame
uniform vec3 sun;            // unit vector toward the sun, body frame
uniform vec3 fill_dir;       // unit vector toward the fill light, body frame
uniform float sun_intensity;
uniform float ambient;
uniform float fill;
uniform float albedo;
uniform float specular;
uniform float shininess;
uniform float emissive;
uniform bool use_shadow;
uniform mat4 light_mvp;
uniform float normal_offset;
uniform float depth_bias;
uniform sampler2D albedo_map;
uniform sampler2DShadow shadow_map;
in vec3 v_position;
in vec3 v_normal;
in vec2 v_uv;
out float frag;
void main() {
    vec3 n = normalize(v_normal);
    vec3 v = normalize(eye - v_position);
    if (dot(n, v) < 0.0) n = -n;   // two-sided surfaces
    float a = albedo * texture(albedo_map, v_uv).r;
    float c = emissive + a * ambient + a * fill * max(dot(n, fill_dir), 0.0);
    float ndl = dot(n, sun);
    if (ndl > 0.0) {
        float lit = 1.0;
        if (use_shadow) {
            vec4 s = light_mvp * vec4(v_position + n * normal_offset, 1.0);
            vec3 p = s.xyz * 0.5 + 0.5;
            lit = texture(shadow_map, vec3(p.xy, p.z - depth_bias));
        }
        vec3 h = normalize(sun + v);
        float spec = specular * pow(max(dot(n, h), 0.0), shininess);
        c += lit * sun_intensity * (a * ndl + spec);
    }
    frag = clamp(c, 0.0, 1.0);
}
"""

# The preview draws a whole atlas of poses per part in one instanced call: each instance's projection is squeezed
# into its tile, and clip distances cut what would fall outside the tile. The shading is _FRAGMENT's, with the
# per-pose vectors arriving from the vertex shader instead of uniforms.
_INSTANCED_VERTEX = """
#version 330
uniform vec2 tiles;          // atlas columns and rows
in vec3 in_position;
in vec3 in_normal;
in vec2 in_uv;
in mat4 i_mvp;
in vec3 i_eye;
in vec3 i_sun;
in vec3 i_fill;
in vec2 i_tile;              // this pose's tile (column, row)
out vec3 v_position;
out vec3 v_normal;
out vec2 v_uv;
flat out vec3 eye;
flat out vec3 sun;
flat out vec3 fill_dir;
out float gl_ClipDistance[4];
void main() {
    v_position = in_position;
    v_normal = in_normal;
    v_uv = in_uv;
    eye = i_eye;
    sun = i_sun;
    fill_dir = i_fill;
    vec4 p = i_mvp * vec4(in_position, 1.0);
    gl_ClipDistance[0] = p.w + p.x;
    gl_ClipDistance[1] = p.w - p.x;
    gl_ClipDistance[2] = p.w + p.y;
    gl_ClipDistance[3] = p.w - p.y;
    p.x = (p.x + p.w * (1.0 + 2.0 * i_tile.x)) / tiles.x - p.w;
    p.y = (p.y + p.w * (1.0 + 2.0 * i_tile.y)) / tiles.y - p.w;
    gl_Position = p;
}
"""
_INSTANCED_FRAGMENT = (
    _FRAGMENT.replace("uniform vec3 eye;", "flat in vec3 eye;")
    .replace("uniform vec3 sun;", "flat in vec3 sun;")
    .replace("uniform vec3 fill_dir;", "flat in vec3 fill_dir;")
)
_GL_CLIP_DISTANCE0 = 0x3000
_PER_POSE = 16 + 3 + 3 + 3 + 2  # floats per instance: mvp, eye, sun, fill, tile

#: Depth passes are drawn into an atlas of (columns, rows) viewports and read back once per atlas.
DEPTH_TILES = (8, 8)

# The surface pass: per pixel the camera-frame unit normal facing the viewer and the albedo (coverage-weighted
# under MSAA), for relighting a render under lightings fitted to an image (jaxpose.refine.lighting).
_SURFACE_FRAGMENT = """
#version 330
uniform vec3 eye;            // camera centre in the body frame
uniform mat3 rot;            // body to camera
uniform float albedo;
uniform float specular;
uniform float shininess;
uniform bool gloss;          // the second pass: the highlight's weight and exponent instead
uniform sampler2D albedo_map;
in vec3 v_position;
in vec3 v_normal;
in vec2 v_uv;
out vec4 frag;
void main() {
    vec3 n = normalize(v_normal);
    if (dot(n, eye - v_position) < 0.0) n = -n;
    if (gloss) frag = vec4(specular, shininess, 0.0, 1.0);
    else frag = vec4(rot * n, albedo * texture(albedo_map, v_uv).r);
}
"""

# A background behind the target: one triangle over the whole frame at the far plane, each pixel the background
# texel of its camera pixel (a supersampled frame reads each camera pixel's texel for its whole block). Drawn
# before the target without depth writes, so the target's samples replace it and the MSAA resolve blends the two
# at the outline by coverage, as a camera's pixel does.
_BACKGROUND_VERTEX = """
#version 330
void main() {
    vec2 p = vec2((gl_VertexID << 1) & 2, gl_VertexID & 2);
    gl_Position = vec4(p * 2.0 - 1.0, 1.0, 1.0);
}
"""
_BACKGROUND_FRAGMENT = """
#version 330
uniform sampler2D background;
uniform int scale;
out float frag;
void main() {
    frag = texelFetch(background, ivec2(gl_FragCoord.xy) / scale, 0).r;
}
"""

_DEPTH_VERTEX = """
#version 330
uniform mat4 mvp;
in vec3 in_position;
void main() { gl_Position = mvp * vec4(in_position, 1.0); }
"""

_DEPTH_FRAGMENT = """
#version 330
void main() {}
"""


def _create_context(backend: str, device_index: int):
    """A standalone OpenGL 3.3 context: with ``backend="egl"`` on an EGL display of jaxpose's own
    (:mod:`jaxpose.render._egl`: no other library's ``eglTerminate`` reaches it), else, or where that cannot be
    had, moderngl's own standalone context of that backend."""
    import moderngl

    if backend == "egl":
        from jaxpose.render import _egl

        try:
            return _egl.create(330, device_index)
        except _egl.EGLError:
            pass  # moderngl's own EGL context below: its error says what is missing
    try:
        return moderngl.create_standalone_context(require=330, backend=backend, device_index=device_index)
    except Exception as e:
        raise RenderError(
            f"could not create a headless OpenGL 3.3 context with backend={backend!r} ({type(e).__name__}: {e}); "
            "on Debian/Ubuntu install libegl1 and libgl1-mesa-dri (Mesa llvmpipe) or the NVIDIA driver"
        ) from None


def _current(method):
    """Run ``method`` with this renderer's OpenGL context current, and the one current before restored after.

    moderngl issues every call to whichever context is current, and object names (programs, buffers, textures)
    are per-context integers that repeat across contexts: without this, a renderer opened later (or another
    library's context, such as pyrender's) takes the calls of one opened earlier, which then writes its uniforms
    into the other's program and draws with the other's lighting."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        if self.ctx is None:
            raise RenderError("this Renderer is closed")
        with self.ctx:
            return method(self, *args, **kwargs)

    return wrapper


class Renderer:
    """Renders a model from batches of poses into ``uint8`` images ``(N, H, W)``.

    ``samples`` is the MSAA sample count (0 or 1: none); ``supersample`` renders ``s`` times larger and averages
    ``s x s`` blocks. Use as a context manager or call :meth:`close`. Each renderer owns its OpenGL context and
    makes it current for every call (restoring the caller's after), so any number of renderers, and other
    libraries' contexts, can live in one process and thread: a renderer's bytes never depend on what else was
    opened, used or closed before it. One renderer is not to be used from two threads at once.
    """

    def __init__(
        self,
        model: Model,
        camera: Camera = PAPER_CAMERA,
        *,
        lighting: Lighting = Lighting(),
        samples: int = 4,
        supersample: int = 1,
        shadow_size: int = 2048,
        backend: str = "egl",
        device_index: int = 0,
    ):
        import moderngl

        if not isinstance(samples, int) or samples not in (0, 1, 2, 4, 8, 16):
            raise ValueError(f"samples must be one of 0, 1, 2, 4, 8, 16 (MSAA samples per pixel), got {samples!r}")
        if not isinstance(supersample, int) or supersample < 1:
            raise ValueError(f"supersample must be an integer >= 1, got {supersample!r}")
        self.model, self.camera, self.lighting = model, camera, lighting
        self.samples, self.supersample = (samples if samples > 1 else 0), supersample
        self.ctx = ctx = _create_context(backend, device_index)
        self.device = ctx.info.get("GL_RENDERER", "?")
        if self.samples > ctx.max_samples:
            raise ValueError(f"samples={samples} exceeds this OpenGL driver's maximum of {ctx.max_samples}")
        s = supersample
        self._size = (camera.width * s, camera.height * s)
        most = int(ctx.info.get("GL_MAX_RENDERBUFFER_SIZE", 16384))
        if max(self._size) > most:
            self.close()
            raise ValueError(
                f"images of {self._size[0]} x {self._size[1]} pixels (camera {camera.width} x {camera.height}, "
                f"supersample {s}) exceed this OpenGL driver's largest framebuffer side, {most}"
            )
        self._render_camera = Camera(
            camera.width * s,
            camera.height * s,
            camera.fx * s,
            camera.fy * s,
            (camera.cx + 0.5) * s - 0.5,
            (camera.cy + 0.5) * s - 0.5,
        )
        self._radius = max(model.radius, 1e-6) * 1.02
        self.program = ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
        self.depth_program = ctx.program(vertex_shader=_DEPTH_VERTEX, fragment_shader=_DEPTH_FRAGMENT)
        self._draws = []
        self._buffers = []  # each part's vertex and index buffers (the instanced preview draws from them too)
        self._instanced = None  # the preview's instanced program and vertex arrays, made when first used
        white = ctx.texture((1, 1), 1, np.ones(1, np.float32).tobytes(), dtype="f4")
        for part in model.parts:
            data = np.concatenate([part.positions, part.normals, part.uv], axis=-1, dtype=np.float32).reshape(-1, 8)
            # Corners with equal position, normal and uv share one vertex: the vertex shader runs once for them.
            unique, index = np.unique(data, axis=0, return_inverse=True)
            vbo = ctx.buffer(np.ascontiguousarray(unique).tobytes())
            ibo = ctx.buffer(index.reshape(-1).astype(np.uint32).tobytes())
            vao = ctx.vertex_array(
                self.program, [(vbo, "3f 3f 2f", "in_position", "in_normal", "in_uv")], index_buffer=ibo
            )
            dvao = ctx.vertex_array(self.depth_program, [(vbo, "3f 20x", "in_position")], index_buffer=ibo)
            tex = white
            if part.material.texture is not None:
                t = np.ascontiguousarray(part.material.texture, dtype=np.float32)
                tex = ctx.texture((t.shape[1], t.shape[0]), 1, t.tobytes(), dtype="f4")
                tex.build_mipmaps()
                tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
            self._draws.append((vao, dvao, tex, part.material))
            self._buffers.append((vbo, ibo))
        self.shadow = ctx.depth_texture((shadow_size, shadow_size))
        self.shadow.compare_func = "<="
        self.shadow.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self.shadow.repeat_x = self.shadow.repeat_y = False
        self.shadow_fbo = ctx.framebuffer(depth_attachment=self.shadow)
        self._shadow_texel = 2.0 * self._radius / shadow_size
        self._shadow_sun = None
        w, h = self._size
        self.ms_fbo, self.fbo = self._targets(1, "f1")
        self._scratch = np.empty((h, w), np.uint8) if s > 1 else None
        self._atlas: dict = {}  # the tiled passes' framebuffers (depth, and lit), made when first used
        self._surface = None  # the surface pass's program, vertex arrays and framebuffers, made when first used
        self._backdrop = None  # the background's program, vertex array and texture, made when first used
        p = self.program
        p["albedo_map"].value = 0
        p["shadow_map"].value = 1
        self._use_lighting(lighting)
        p["normal_offset"].value = 1.5 * self._shadow_texel
        p["depth_bias"].value = 1.0 / shadow_size

    # ----------------------------------------------------------------------------------------------------------
    def close(self) -> None:
        ctx = getattr(self, "ctx", None)
        if ctx is not None:
            self.ctx = None
            ctx.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    # ----------------------------------------------------------------------------------------------------------
    def _poses(self, q, t, what: str) -> tuple[np.ndarray, np.ndarray]:
        """``q`` (N, 4) and ``t`` (N, 3) as float64, checked; ``what`` names the caller in the message."""
        if self.ctx is None:
            raise RenderError("this Renderer is closed")
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        t = np.atleast_2d(np.asarray(t, dtype=np.float64))
        if q.shape[-1] != 4 or t.shape[-1] != 3 or q.ndim != 2 or t.ndim != 2 or len(q) != len(t):
            raise ValueError(f"{what} needs q (N, 4) and t (N, 3) with the same N, got {q.shape} and {t.shape}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
            raise ValueError(f"{what}: poses contain NaN or infinite values")
        return q, t

    def _draw_shadow(self, sun_body: np.ndarray) -> None:
        if self._shadow_sun is not None and np.array_equal(self._shadow_sun, sun_body):
            return
        import moderngl

        light = light_matrix(sun_body, self._radius)
        self.depth_program["mvp"].write(light.T.astype(np.float32).tobytes())
        self.program["light_mvp"].write(light.T.astype(np.float32).tobytes())
        self.shadow_fbo.use()
        self.shadow_fbo.clear(depth=1.0)
        self.ctx.enable(moderngl.DEPTH_TEST)
        for _, dvao, _, _ in self._draws:
            dvao.render(moderngl.TRIANGLES)
        self._shadow_sun = sun_body.copy()

    @_current
    def render(
        self,
        q: np.ndarray,
        t: np.ndarray,
        *,
        sun: np.ndarray | None = None,
        lighting: Lighting | None = None,
        out: np.ndarray | None = None,
        progress: bool = False,
        appearance=None,
    ) -> np.ndarray:
        """Images ``(N, H, W)`` uint8 of poses ``q`` (N, 4) wxyz and ``t`` (N, 3) metres (``x_C = R x_B + t``).

        ``lighting`` replaces the renderer's own :class:`~jaxpose.render.gl.Lighting` for this call (the next
        call without it renders with the renderer's again); ``sun`` overrides the direction of the lighting in
        use, one (3,) or per image (N, 3), in that lighting's frame. ``appearance``
        (:class:`~jaxpose.render.appearance.Appearance`, one row per image) renders each image under its own
        lighting, material factors and background instead (neither ``lighting`` nor ``sun`` then). ``out`` is an
        optional preallocated ``(N, H, W)`` uint8 array to fill.
        """
        q, t = self._poses(q, t, "render")
        if appearance is not None:
            from jaxpose.render.appearance import Appearance

            if not isinstance(appearance, Appearance) or len(appearance) != len(q):
                raise ValueError(
                    f"appearance must be a jaxpose.render.appearance.Appearance of {len(q)} images (one per pose), "
                    f"got {appearance!r:.80}"
                )
            if lighting is not None or sun is not None:
                raise ValueError("give an appearance, or a lighting and sun: the appearance holds each image's own")
            lit = Lighting(frame="camera", shadows=appearance.shadows)
            try:
                return self._render(q, t, lit, appearance.sun, out, progress, appearance)
            finally:
                self._use_lighting(self.lighting)
        if lighting is None or lighting == self.lighting:
            return self._render(q, t, self.lighting, sun, out, progress)
        if not isinstance(lighting, Lighting):
            raise ValueError(f"lighting must be a jaxpose.render.Lighting, got {lighting!r}")
        self._use_lighting(lighting)
        try:
            return self._render(q, t, lighting, sun, out, progress)
        finally:
            self._use_lighting(self.lighting)

    def _use_lighting(self, lighting: Lighting) -> None:
        """Write ``lighting``'s scalars into the shading program's uniforms (directions go per image)."""
        p = self.program
        p["sun_intensity"].value = lighting.intensity
        p["ambient"].value = lighting.ambient
        p["fill"].value = lighting.fill
        p["use_shadow"].value = bool(lighting.shadows)

    def _background(self, kind: str, seed: int) -> None:
        """Draw one background (:func:`~jaxpose.render.appearance.background_image`) over the bound frame."""
        import moderngl

        from jaxpose.render.appearance import background_image

        if self._backdrop is None:
            prog = self.ctx.program(vertex_shader=_BACKGROUND_VERTEX, fragment_shader=_BACKGROUND_FRAGMENT)
            cam = self.camera
            tex = self.ctx.texture((cam.width, cam.height), 1, dtype="f4")
            tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
            prog["background"].value = 2
            prog["scale"].value = self.supersample
            self._backdrop = (prog, self.ctx.vertex_array(prog, []), tex)
        prog, vao, tex = self._backdrop
        tex.write(np.ascontiguousarray(background_image(kind, seed, self.camera), np.float32).tobytes())
        tex.use(location=2)
        self.ctx.disable(moderngl.DEPTH_TEST)  # no depth test: no depth writes, the target is drawn over it
        vao.render(moderngl.TRIANGLES, vertices=3)

    def _render(self, q, t, lighting: Lighting, sun, out, progress, appearance=None) -> np.ndarray:
        import moderngl

        n = len(q)
        cam = self.camera
        if out is None:
            out = np.empty((n, cam.height, cam.width), np.uint8)
        elif out.shape != (n, cam.height, cam.width) or out.dtype != np.uint8 or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous uint8 array of shape {(n, cam.height, cam.width)}")
        fill = None if appearance is None else appearance.fill_direction
        u = frame_uniforms(self._render_camera, q, t, self._radius, lighting, sun, fill)
        mvp, eye32, sun_body = u.mvp, u.eye, u.sun_body
        sun32, fill32 = u.sun_body.astype(np.float32), u.fill_body.astype(np.float32)
        flat = out.reshape(-1)
        stride = cam.height * cam.width
        ctx, p = self.ctx, self.program
        bar = progress_bar(progress, total=n, unit="img", desc="render")
        for i in range(n):
            if lighting.shadows:
                self._draw_shadow(sun_body[i])
            target = self.ms_fbo or self.fbo
            target.use()
            target.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            albedo = specular = 1.0
            if appearance is not None:
                p["sun_intensity"].value = appearance.intensity[i]
                p["ambient"].value = appearance.ambient[i]
                p["fill"].value = appearance.fill[i]
                albedo, specular = float(appearance.albedo[i]), float(appearance.specular[i])
                if appearance.background[i] != "black":
                    self._background(str(appearance.background[i]), int(appearance.background_seed[i]))
            ctx.enable(moderngl.DEPTH_TEST)
            p["mvp"].write(mvp[i].tobytes())
            p["eye"].write(eye32[i].tobytes())
            p["sun"].write(sun32[i].tobytes())
            p["fill_dir"].write(fill32[i].tobytes())
            self.shadow.use(location=1)
            for vao, _, tex, mat in self._draws:
                tex.use(location=0)
                p["albedo"].value = mat.albedo * albedo
                p["specular"].value = mat.specular * specular
                p["shininess"].value = mat.shininess
                p["emissive"].value = mat.emissive
                vao.render(moderngl.TRIANGLES)
            if self.ms_fbo is not None:
                ctx.copy_framebuffer(self.fbo, self.ms_fbo)
            if self._scratch is None:
                self.fbo.read_into(flat, components=1, alignment=1, dtype="f1", write_offset=i * stride)
            else:
                self.fbo.read_into(self._scratch, components=1, alignment=1, dtype="f1")
                s = self.supersample
                block = self._scratch.reshape(cam.height, s, cam.width, s).astype(np.float32).mean(axis=(1, 3))
                out[i] = np.rint(block).astype(np.uint8)
            bar.update(1)
        bar.close()
        return out

    def _tiles(self, q: np.ndarray, t: np.ndarray, lit: bool, cam: Camera | None = None):
        """Poses ``q``, ``t`` drawn into atlases of up to :data:`DEPTH_TILES` viewports (more for a small ``cam``),
        one readback per atlas (the readback's wait, not the drawing, is what costs). Yields ``(start, raw)`` for
        poses ``start .. start + n``: with ``lit``, shaded images (n, H, W) uint8 (no shadows, one sample per
        pixel); otherwise the window depths (n, H, W) float32 in 0..1 (1 where nothing is drawn). ``cam`` is the
        camera drawn with (this renderer's by default)."""
        import moderngl

        cam = self.camera if cam is None else cam
        cols, rows = DEPTH_TILES
        grow = max(1, int(np.sqrt(self.camera.width * self.camera.height / (cam.width * cam.height))))
        cols, rows = cols * grow, rows * grow
        whole = (0, 0, cam.width * cols, cam.height * rows)
        key = (lit, cam.width, cam.height)
        if self._atlas.get(key) is None:
            depth = self.ctx.depth_texture(whole[2:])
            color = [self.ctx.renderbuffer(whole[2:], 1, dtype="f1")] if lit else []
            self._atlas[key] = self.ctx.framebuffer(color_attachments=color, depth_attachment=depth)
        fbo = self._atlas[key]
        u = frame_uniforms(cam, q, t, self._radius, self.lighting)
        fbo.use()
        self.ctx.enable(moderngl.DEPTH_TEST)
        if lit:
            program, vaos, instances = self._instanced_arrays(cols * rows)
            program["tiles"].value = (float(cols), float(rows))
            j = np.arange(len(q)) % (cols * rows)
            per_pose = np.concatenate(
                [
                    u.mvp.reshape(len(q), 16),
                    u.eye.reshape(len(q), 3),
                    u.sun_body.reshape(len(q), 3),
                    u.fill_body.reshape(len(q), 3),
                    np.stack([j % cols, j // cols], axis=1),
                ],
                axis=1,
                dtype=np.float32,
            )
            for c in range(4):
                self.ctx.enable_direct(_GL_CLIP_DISTANCE0 + c)
        try:
            for start in range(0, len(q), cols * rows):
                n = min(cols * rows, len(q) - start)
                fbo.viewport = whole
                fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
                if lit:
                    instances.write(np.ascontiguousarray(per_pose[start : start + n]).tobytes())
                    for vao, (_, _, tex, mat) in zip(vaos, self._draws, strict=True):
                        tex.use(location=0)
                        program["albedo"].value = mat.albedo
                        program["specular"].value = mat.specular
                        program["shininess"].value = mat.shininess
                        program["emissive"].value = mat.emissive
                        vao.render(moderngl.TRIANGLES, instances=n)
                else:
                    for j in range(n):
                        fbo.viewport = ((j % cols) * cam.width, (j // cols) * cam.height, cam.width, cam.height)
                        self.depth_program["mvp"].write(u.mvp[start + j].tobytes())
                        for _, dvao, _, _ in self._draws:
                            dvao.render(moderngl.TRIANGLES)
                used = -(-n // cols)  # atlas rows drawn: read only those
                fbo.viewport = whole
                view = (0, 0, cam.width * cols, cam.height * used)
                if lit:
                    data, dtype = fbo.read(viewport=view, components=1, alignment=1, dtype="f1"), np.uint8
                else:
                    data = fbo.read(viewport=view, components=1, attachment=-1, alignment=4, dtype="f4")
                    dtype = np.float32
                atlas = np.frombuffer(data, dtype).reshape(used, cam.height, cols, cam.width)
                yield start, atlas.transpose(0, 2, 1, 3).reshape(-1, cam.height, cam.width)[:n]
        finally:
            fbo.viewport = whole
            if lit:
                for c in range(4):
                    self.ctx.disable_direct(_GL_CLIP_DISTANCE0 + c)
            else:
                self._shadow_sun = None  # the depth program's mvp was overwritten: redraw the shadow map next time

    def _instanced_arrays(self, most: int):
        """The preview's program, one instanced vertex array per part, and the per-pose buffer (room for
        ``most`` poses), made once."""
        if self._instanced is None or self._instanced[2].size < most * _PER_POSE * 4:
            if self._instanced is None:
                program = self.ctx.program(vertex_shader=_INSTANCED_VERTEX, fragment_shader=_INSTANCED_FRAGMENT)
                program["albedo_map"].value = 0
                program["shadow_map"].value = 1
                program["use_shadow"].value = False
                for name in ("sun_intensity", "ambient", "fill"):
                    program[name].value = self.program[name].value
            else:
                program = self._instanced[0]
            instances = self.ctx.buffer(reserve=most * _PER_POSE * 4)
            vaos = [
                self.ctx.vertex_array(
                    program,
                    [
                        (vbo, "3f 3f 2f", "in_position", "in_normal", "in_uv"),
                        (instances, "16f 3f 3f 3f 2f/i", "i_mvp", "i_eye", "i_sun", "i_fill", "i_tile"),
                    ],
                    index_buffer=ibo,
                )
                for vbo, ibo in self._buffers
            ]
            self._instanced = (program, vaos, instances)
        return self._instanced

    @_current
    def preview(self, q: np.ndarray, t: np.ndarray, shrink: int = 1) -> np.ndarray:
        """Quick images ``(N, H // shrink, W // shrink)`` uint8 of poses ``q`` (N, 4), ``t`` (N, 3): shaded as
        :meth:`render` shades them but without shadows or multisampling, many per readback (for searches over
        many poses). With ``shrink`` k > 1 each pixel is one sample at the centre of a k x k block of the camera's
        pixels (block ``(i, j)`` covers rows ``k i .. k i + k - 1`` and columns ``k j .. k j + k - 1``)."""
        q, t = self._poses(q, t, "preview")
        if not (isinstance(shrink, int) and 1 <= shrink <= min(self.camera.width, self.camera.height)):
            raise ValueError(f"shrink must be an integer from 1 to the image's size, got {shrink!r}")
        c, k = self.camera, shrink
        cam = Camera(c.width // k, c.height // k, c.fx / k, c.fy / k, (c.cx + 0.5) / k - 0.5, (c.cy + 0.5) / k - 0.5)
        out = np.empty((len(q), cam.height, cam.width), np.uint8)
        for start, raw in self._tiles(q, t, lit=True, cam=cam):
            out[start : start + len(raw)] = raw
        return out

    @_current
    def surface(self, q: np.ndarray, t: np.ndarray, gloss: bool = False):
        """What shading a pose's image needs, per pixel: the camera-frame normals (N, H, W, 3) float32 of the
        surfaces seen (turned toward the camera; their length falls below 1 where MSAA averages across an edge)
        and their albedo (N, H, W) float32 (the material's times its texture; 0 where no surface is seen, a
        coverage-weighted mean on the silhouette's rim), with this renderer's MSAA. A Lambertian image under a sun
        ``s`` (camera frame) is ``albedo * max(normals @ s, 0)``; see :mod:`jaxpose.refine.lighting`. With
        ``gloss`` a third array (N, H, W, 2): each pixel's highlight weight and exponent (the materials' specular
        and shininess, coverage-weighted like the albedo), from a second pass."""
        import moderngl

        q, t = self._poses(q, t, "surface")
        if self._surface is None:
            self._surface = self._surface_pass()
        program, vaos, ms_fbo, fbo = self._surface
        cam, s = self.camera, self.supersample
        w, h = self._size
        u = frame_uniforms(self._render_camera, q, t, self._radius, self.lighting)
        rot = quat_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))
        normals = np.empty((len(q), cam.height, cam.width, 3), np.float32)
        albedo = np.empty((len(q), cam.height, cam.width), np.float32)
        shine = np.empty((len(q), cam.height, cam.width, 2), np.float32) if gloss else None
        raw = np.empty((h, w, 4), np.float32)
        for i in range(len(q)):
            program["mvp"].write(u.mvp[i].tobytes())
            program["eye"].write(u.eye[i].tobytes())
            program["rot"].write(rot[i].T.astype(np.float32).tobytes())  # column-major
            for second in (False, True) if gloss else (False,):
                target = ms_fbo or fbo
                target.use()
                target.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
                self.ctx.enable(moderngl.DEPTH_TEST)
                program["gloss"].value = second
                for vao, (_, _, tex, mat) in zip(vaos, self._draws, strict=True):
                    tex.use(location=0)
                    program["albedo"].value = mat.albedo
                    program["specular"].value = mat.specular
                    program["shininess"].value = mat.shininess
                    vao.render(moderngl.TRIANGLES)
                if ms_fbo is not None:
                    self.ctx.copy_framebuffer(fbo, ms_fbo)
                fbo.read_into(raw, components=4, dtype="f4")
                block = raw.reshape(cam.height, s, cam.width, s, 4).mean(axis=(1, 3)) if s > 1 else raw
                if second:
                    shine[i] = block[..., :2]
                else:
                    normals[i], albedo[i] = block[..., :3], block[..., 3]
        return (normals, albedo, shine) if gloss else (normals, albedo)

    def _surface_pass(self):
        """The surface pass's program, one vertex array per part, and its framebuffers (multisampled and resolved)."""
        ctx = self.ctx
        program = ctx.program(vertex_shader=_VERTEX, fragment_shader=_SURFACE_FRAGMENT)
        program["albedo_map"].value = 0
        vaos = [
            ctx.vertex_array(program, [(vbo, "3f 3f 2f", "in_position", "in_normal", "in_uv")], index_buffer=ibo)
            for vbo, ibo in self._buffers
        ]
        return (program, vaos, *self._targets(4, "f4"))

    def _targets(self, components: int, dtype: str):
        """``(ms_fbo, fbo)`` at this renderer's size: a multisampled framebuffer with depth and the one it resolves
        into, or (None, one framebuffer with depth) without MSAA; ``components`` channels of ``dtype`` each."""
        ctx, size = self.ctx, self._size
        if not self.samples:
            return None, ctx.framebuffer(
                color_attachments=[ctx.renderbuffer(size, components, dtype=dtype)],
                depth_attachment=ctx.depth_renderbuffer(size),
            )
        ms_fbo = ctx.framebuffer(
            color_attachments=[ctx.renderbuffer(size, components, samples=self.samples, dtype=dtype)],
            depth_attachment=ctx.depth_renderbuffer(size, samples=self.samples),
        )
        return ms_fbo, ctx.framebuffer(color_attachments=[ctx.renderbuffer(size, components, dtype=dtype)])

    def _depth_range(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The projection's ``a``, ``b`` (N,) of poses at ``t`` (N, 3) (see :func:`_metres`)."""
        dist = np.linalg.norm(t, axis=1)
        near = np.maximum(dist - 1.05 * self._radius, 1e-3 * np.maximum(dist, 1.0))
        far = dist + 1.05 * self._radius
        return (far + near) / (far - near), -2.0 * far * near / (far - near)

    @_current
    def depth(self, q: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Camera-frame depth ``z`` (N, H, W) float32 in metres of poses ``q`` (N, 4), ``t`` (N, 3); ``inf`` where
        no surface is seen. One sample per pixel centre at the camera's resolution (no MSAA, no supersampling):
        what visibility tests and silhouette masks need."""
        q, t = self._poses(q, t, "depth")
        cam = self.camera
        out = np.empty((len(q), cam.height, cam.width), np.float32)
        a, b = self._depth_range(t)
        for start, raw in self._tiles(q, t, lit=False):
            i = slice(start, start + len(raw))
            out[i] = _metres(raw, a[i, None, None], b[i, None, None])
        return out

    @_current
    def depth_at(self, q: np.ndarray, t: np.ndarray, pixels, reach: int = 0) -> list[np.ndarray]:
        """:meth:`depth` read only at some pixels: for each pose ``q[i]``, ``t[i]`` and its pixels ``pixels[i]``
        (rows, columns), the depth (float32, m) of the nearest surface within ``reach`` pixels of each (the
        minimum over its (2 reach + 1)^2 window, clamped at the image's rim), ``inf`` where none is. The same
        numbers as a minimum filter of :meth:`depth` sampled there, without converting the whole image."""
        q, t = self._poses(q, t, "depth")
        if len(pixels) != len(q):
            raise ValueError(f"depth_at needs one (rows, columns) pair per pose, got {len(pixels)} for {len(q)}")
        h, w = self.camera.height, self.camera.width
        a, b = self._depth_range(t)
        out = []
        for start, raw in self._tiles(q, t, lit=False):
            for j in range(len(raw)):
                i = start + j
                rows, cols = (np.asarray(x, np.intp) for x in pixels[i])
                d = np.full(rows.shape, np.inf, np.float32)
                for dr in range(-reach, reach + 1):
                    rr = np.clip(rows + dr, 0, h - 1)
                    for dc in range(-reach, reach + 1):
                        np.minimum(d, raw[j, rr, np.clip(cols + dc, 0, w - 1)], out=d)
                out.append(_metres(d, a[i], b[i]).astype(np.float32))
        return out


def _metres(raw: np.ndarray, a, b) -> np.ndarray:
    """Window depths ``raw`` (0..1, 1 where nothing is drawn) as camera depths ``z = b / (2 raw - 1 - a)`` in metres
    (``inf`` where nothing is drawn), for a projection's ``a``, ``b``."""
    with np.errstate(divide="ignore"):
        z = b / (2.0 * raw.astype(np.float64) - 1.0 - a)
    return np.where(raw < 1.0, z, np.inf)


def render(model: Model, q: np.ndarray, t: np.ndarray, camera: Camera = PAPER_CAMERA, **kwargs) -> np.ndarray:
    """One-shot convenience: a :class:`Renderer` for these images, then closed."""
    sun = kwargs.pop("sun", None)
    with Renderer(model, camera, **kwargs) as r:
        return r.render(q, t, sun=sun)
