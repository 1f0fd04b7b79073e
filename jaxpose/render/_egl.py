"""Headless OpenGL contexts on an EGL display of jaxpose's own, for moderngl.

moderngl's own EGL backend (glcontext) opens the default device display, ``eglGetPlatformDisplayEXT(DEVICE, d0)``.
EGL hands every caller in the process the same display for the same arguments, so another library that opens
and then terminates it (pyrender's ``OffscreenRenderer.delete`` calls ``eglTerminate``) destroys every jaxpose
context with it, and the renderer then reads back memory it never drew. Here each context lives on a display
that no other library asks for: Mesa's surfaceless platform where it exists (llvmpipe on a CPU machine), else the
device platform with the display-reference attribute where the driver offers it (the NVIDIA driver), else the
plain device display. Entering a context makes it current and leaving restores whatever was current before, so
a caller's (or another library's) context is left as it was found.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import threading

__all__ = ["EGLError", "create"]

_PLATFORM_DEVICE = 0x313F
_PLATFORM_SURFACELESS_MESA = 0x31DD
_TRACK_REFERENCES = 0x3352
_NONE = 0x3038
_RENDERABLE_TYPE, _OPENGL_BIT, _SURFACE_TYPE = 0x3040, 0x0008, 0x3033
_OPENGL_API = 0x30A2
_MAJOR, _MINOR, _PROFILE_MASK, _CORE = 0x3098, 0x30FB, 0x30FD, 0x1
_DRAW, _READ = 0x3059, 0x305A
_EXTENSIONS = 0x3055

_lock = threading.Lock()
_lib = None
_displays: dict = {}  # device index -> (display, config): opened once per process and never terminated


class EGLError(RuntimeError):
    """No EGL display or context could be had this way."""


def _egl():
    global _lib
    if _lib is None:
        name = ctypes.util.find_library("EGL") or "libEGL.so.1"
        try:
            lib = ctypes.CDLL(name)
        except OSError as e:
            raise EGLError(f"libEGL could not be loaded ({e})") from None
        vp, u, i = ctypes.c_void_p, ctypes.c_uint, ctypes.c_int
        for fn, res, args in [
            ("eglGetProcAddress", vp, [ctypes.c_char_p]),
            ("eglQueryString", ctypes.c_char_p, [vp, i]),
            ("eglGetError", i, []),
            ("eglInitialize", u, [vp, vp, vp]),
            ("eglBindAPI", u, [u]),
            ("eglChooseConfig", u, [vp, vp, vp, i, vp]),
            ("eglCreateContext", vp, [vp, vp, vp, vp]),
            ("eglDestroyContext", u, [vp, vp]),
            ("eglMakeCurrent", u, [vp, vp, vp, vp]),
            ("eglGetCurrentContext", vp, []),
            ("eglGetCurrentDisplay", vp, []),
            ("eglGetCurrentSurface", vp, [i]),
        ]:
            f = getattr(lib, fn)
            f.restype, f.argtypes = res, args
        _lib = lib
    return _lib


def _proc(lib, name: str, restype, *argtypes):
    address = lib.eglGetProcAddress(name.encode())
    if not address:
        raise EGLError(f"this EGL has no {name}")
    return ctypes.CFUNCTYPE(restype, *argtypes)(address)


def _open_display(device_index: int):
    """A display of this process's own for the device, initialised, with a config for OpenGL without surfaces."""
    lib = _egl()
    vp = ctypes.c_void_p
    extensions = (lib.eglQueryString(None, _EXTENSIONS) or b"").decode().split()
    get_display = _proc(lib, "eglGetPlatformDisplayEXT", vp, ctypes.c_uint, vp, ctypes.POINTER(ctypes.c_int))
    tries = []
    if device_index == 0 and "EGL_MESA_platform_surfaceless" in extensions:
        tries.append(lambda: get_display(_PLATFORM_SURFACELESS_MESA, None, None))
    if "EGL_EXT_platform_device" in extensions:
        query = _proc(
            lib, "eglQueryDevicesEXT", ctypes.c_uint, ctypes.c_int, ctypes.POINTER(vp), ctypes.POINTER(ctypes.c_int)
        )
        count, devices = ctypes.c_int(), (vp * 16)()
        if query(16, devices, ctypes.byref(count)) and device_index < count.value:
            device = devices[device_index]
            if "EGL_KHR_display_reference" in extensions:
                tracked = (ctypes.c_int * 3)(_TRACK_REFERENCES, 1, _NONE)
                tries.append(lambda: get_display(_PLATFORM_DEVICE, device, tracked))
            tries.append(lambda: get_display(_PLATFORM_DEVICE, device, None))
    for attempt in tries:
        display = attempt()
        major, minor = ctypes.c_int(), ctypes.c_int()
        if not display or not lib.eglInitialize(display, ctypes.byref(major), ctypes.byref(minor)):
            continue
        attrs = (ctypes.c_int * 5)(_RENDERABLE_TYPE, _OPENGL_BIT, _SURFACE_TYPE, 0, _NONE)
        config, found = ctypes.c_void_p(), ctypes.c_int()
        if lib.eglChooseConfig(display, attrs, ctypes.byref(config), 1, ctypes.byref(found)) and found.value:
            return display, config
    raise EGLError(f"no EGL display with an OpenGL config for device {device_index} (EGL error {lib.eglGetError():#x})")


class _Context:
    """One OpenGL 3.3+ core context on the process's own display: moderngl's loader interface (functions by name,
    ``__enter__`` / ``__exit__`` to make it current and restore the caller's, ``release``)."""

    def __init__(self, device_index: int, major: int, minor: int):
        lib = _egl()
        with _lock:
            if device_index not in _displays:
                _displays[device_index] = _open_display(device_index)
            self._display, config = _displays[device_index]
            if not lib.eglBindAPI(_OPENGL_API):
                raise EGLError(f"eglBindAPI(OpenGL) failed (EGL error {lib.eglGetError():#x})")
            attrs = (ctypes.c_int * 7)(_MAJOR, major, _MINOR, minor, _PROFILE_MASK, _CORE, _NONE)
            self._context = lib.eglCreateContext(self._display, config, None, attrs)
        if not self._context:
            raise EGLError(f"eglCreateContext failed (EGL error {lib.eglGetError():#x})")
        self._saved: list = []
        self.__enter__()  # current from here on, as moderngl expects of a new context (it loads functions next)

    def load_opengl_function(self, name: str) -> int:
        return _egl().eglGetProcAddress(name.encode()) or 0

    def __enter__(self):
        lib = _egl()
        if self._context is None:
            raise EGLError("this OpenGL context was released")
        self._saved.append(
            (
                lib.eglGetCurrentDisplay(),
                lib.eglGetCurrentSurface(_DRAW),
                lib.eglGetCurrentSurface(_READ),
                lib.eglGetCurrentContext(),
            )
        )
        if self._saved[-1][3] == self._context:
            return  # current already: making it current again would flush its work
        if not lib.eglMakeCurrent(self._display, None, None, self._context):
            self._saved.pop()
            raise EGLError(f"eglMakeCurrent failed (EGL error {lib.eglGetError():#x})")

    def __exit__(self, *exc):
        lib = _egl()
        display, draw, read, context = self._saved.pop() if self._saved else (None, None, None, None)
        if context and context != self._context:
            if not lib.eglMakeCurrent(display, draw, read, context):
                lib.eglMakeCurrent(self._display, None, None, None)  # the caller's context is gone: leave none
        elif not context:
            lib.eglMakeCurrent(self._display, None, None, None)

    def release(self):
        lib = _egl()
        if self._context is not None:
            if lib.eglGetCurrentContext() == self._context:
                lib.eglMakeCurrent(self._display, None, None, None)
            lib.eglDestroyContext(self._display, self._context)
            self._context = None


def create(require: int = 330, device_index: int = 0):
    """A standalone moderngl context of at least OpenGL ``require`` (330: 3.3) on jaxpose's own EGL display."""
    import moderngl

    loader = _Context(device_index, require // 100, (require // 10) % 10)
    try:
        return moderngl.create_context(require=require, context=loader)
    except Exception:
        loader.release()
        raise
