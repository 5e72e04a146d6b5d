"""Headless OpenGL for pyrender: platform choice, the numpy-2 shim and the single-sample framebuffer patch.

Import this module (or `keyloc.render.renderer`, which imports it) before anything that imports OpenGL:
PyOpenGL binds its platform once, at its first import, from the PYOPENGL_PLATFORM environment variable.

Platform choice (`select_platform`):
- If PYOPENGL_PLATFORM is already set, it is kept (set `PYOPENGL_PLATFORM=osmesa` to force OSMesa).
- Otherwise EGL is tried first (Mesa's EGL works without a display or a GPU), then OSMesa.
  Each candidate is probed by loading its shared library with ctypes, without importing OpenGL.
- A machine with neither gets one RuntimeError naming the Debian/Ubuntu packages to install:
  `libegl1 libegl-mesa0 libgl1-mesa-dri` for EGL, `libosmesa6` for OSMesa.

Why PyOpenGL 3.1.10: OSMesa needs PyOpenGL >= 3.1.4, which pyrender 0.1.45's `PyOpenGL==3.1.0` pin forbids, so
pyrender is installed with `--no-deps` and its dependencies (freetype-py, imageio, networkx, numpy, Pillow,
pyglet<2, PyOpenGL, scipy, six, trimesh) are listed in requirements.lock. 3.1.10 works for both EGL and OSMesa.

Two patches, both applied by `import_pyrender()`:
1. numpy 2 removed the `np.infty` alias; pyrender 0.1.45 uses it in `Mesh.bounds`, which `Scene.bounds` and
   every shadow-mapping pass call. We restore the alias (`np.infty = np.inf`, only when missing). This is the
   only change to numpy's namespace, and it restores a numpy-1 name with numpy-1's value.
2. pyrender allocates its offscreen colour and depth renderbuffers with 4x MSAA on every platform that supports
   framebuffers. The resolved depth is then one of the four samples (about (u - 0.125, v + 0.375) on Mesa), not
   the pixel centre: 2-6 mm of error at 1 m on a tilted surface. `set_samples(renderer, n)` makes the renderer
   allocate `n` samples (0 = plain single-sample storage, the ground-truth setting); pyrender's
   `_configure_main_framebuffer` is replaced on that one renderer instance by a copy that keeps one framebuffer
   set per (width, height, samples), so switching between a ground-truth pass and an anti-aliased RGB pass
   costs nothing after the first frame.
3. pyrender always culls back faces in its DEPTH_ONLY and SEG passes (RenderFlags.SKIP_CULL_FACES only reaches
   the colour passes). keyloc draws faces double-sided in every pass, so that depth, instance and colour agree
   and depth is the first surface along the ray, as in the raycaster. `no_cull()` is a context manager during
   which pyrender.renderer's `glEnable(GL_CULL_FACE)` is ignored (other users of pyrender are unaffected).
4. pyrender's EGLPlatform.delete_context calls eglTerminate on the display, which every EGL context of the
   process shares: closing one renderer broke all others (EGL_BAD_DISPLAY). The patched delete_context
   destroys only its own context and leaves the display initialised. And its make_uncurrent is a no-op, so a
   context stayed current on the thread that last rendered and no other thread could use it (EGL_BAD_ACCESS);
   the patched one releases it, so a renderer can serve the socket thread and the long-op worker in turn.

OSMesa has no framebuffer objects in pyrender (it renders into the context's own single-sample buffer), so
patch 2 does not apply there, and a size change re-creates the context (see render.Renderer.resize).
"""

from __future__ import annotations

import contextlib
import ctypes.util
import os
import threading
from collections.abc import MutableMapping

import numpy as np

EGL_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri"
OSMESA_PACKAGES = "libosmesa6"

_PROBES = {
    # platform -> shared libraries that PyOpenGL loads for it
    "egl": ("EGL", "GL"),
    "osmesa": ("OSMesa",),
}


def _loadable(lib: str) -> bool:
    path = ctypes.util.find_library(lib)
    candidates = [path] if path else []
    candidates += [f"lib{lib}.so", f"lib{lib}.so.1", f"lib{lib}.so.8", f"lib{lib}.so.6"]
    for c in candidates:
        try:
            ctypes.CDLL(c)
            return True
        except OSError:
            continue
    return False


def platform_available(name: str) -> bool:
    """True when the shared libraries of headless GL platform `name` ("egl" or "osmesa") can be loaded."""
    return all(_loadable(lib) for lib in _PROBES[name])


# One thread per library per process: on a shared 2-core machine, spinning worker threads of llvmpipe (LP_),
# OpenMP and BLAS slow every co-located process down (docs/guide/control.md, protocol/threads.py).
THREAD_VARS = (
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "LP_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)


def default_platform(env: MutableMapping[str, str] | None = None) -> None:
    """Default PYOPENGL_PLATFORM to "egl" in env (os.environ when None) where it is unset: for this process or
    a child before OpenGL is imported (select_platform, at the first render, probes and may pick OSMesa)."""
    (os.environ if env is None else env).setdefault("PYOPENGL_PLATFORM", "egl")


def one_thread_env(
    env: MutableMapping[str, str] | None = None, overwrite: bool = False, keyloc_threads: bool = True
) -> None:
    """KEYLOC_THREADS=1 (unless keyloc_threads is False), one thread for every library of THREAD_VARS and the GL
    platform default in env (os.environ when None), each kept where already set unless overwrite. Call before
    OpenGL, OpenCV or torch are imported."""
    env = os.environ if env is None else env
    for var in (("KEYLOC_THREADS",) if keyloc_threads else ()) + THREAD_VARS:
        if overwrite:
            env[var] = "1"
        else:
            env.setdefault(var, "1")
    default_platform(env)


def select_platform() -> str:
    """Set PYOPENGL_PLATFORM (EGL first, then OSMesa) unless already set, and return it.

    Raises RuntimeError naming the packages to install when neither platform is present.
    """
    chosen = os.environ.get("PYOPENGL_PLATFORM")
    if chosen:
        return chosen
    for name in ("egl", "osmesa"):
        if platform_available(name):
            os.environ["PYOPENGL_PLATFORM"] = name
            return name
    raise RuntimeError(
        "keyloc renders headless with EGL or OSMesa, and neither is installed. "
        f"Install EGL (apt-get install -y {EGL_PACKAGES}) or OSMesa (apt-get install -y {OSMESA_PACKAGES}), "
        "then retry; set PYOPENGL_PLATFORM=egl or =osmesa to force one."
    )


def apply_numpy2_shim() -> None:
    """Restore `np.infty` (removed in numpy 2.0), which pyrender 0.1.45's Mesh.bounds uses."""
    if "infty" not in np.__dict__:
        np.infty = np.inf  # type: ignore[attr-defined]


_pyrender = None


class _NoCull(threading.local):
    active = False


_NO_CULL = _NoCull()


@contextlib.contextmanager
def no_cull():
    """Within this block (on this thread), pyrender passes draw both sides of every face."""
    prev = _NO_CULL.active
    _NO_CULL.active = True
    try:
        yield
    finally:
        _NO_CULL.active = prev


def preload_torch_compiler() -> None:
    """In a process that already uses torch, import its compiler stack before the first GL context.

    torch's dynamo/triton bundle their own LLVM; imported after Mesa's llvmpipe has loaded (the first optimizer
    step does it lazily), the process segfaults (measured here, rc 139). Imported first, both work. A process
    without torch (the scene service) is left alone: importing torch there would only cost time and memory.
    """
    import sys

    if "torch" in sys.modules:
        import torch._dynamo  # noqa: F401
        import torchvision  # noqa: F401


def import_pyrender():
    """Select the platform, apply the numpy shim, and return the pyrender module."""
    global _pyrender
    if _pyrender is None:
        select_platform()
        apply_numpy2_shim()
        import pyrender
        import pyrender.renderer as _prr

        _real_enable = _prr.glEnable

        def _gl_enable(cap):
            if cap == _prr.GL_CULL_FACE and _NO_CULL.active:
                # disable rather than skip: culling may still be on from an earlier (culled) frame
                return _prr.glDisable(cap)
            return _real_enable(cap)

        _prr.glEnable = _gl_enable

        if os.environ.get("PYOPENGL_PLATFORM") == "egl":
            from pyrender.platforms import egl as _egl

            def _delete_context(self):
                from OpenGL.EGL import eglDestroyContext, eglMakeCurrent

                if self._egl_display is not None and self._egl_context is not None:
                    from OpenGL.EGL import EGL_NO_CONTEXT, EGL_NO_SURFACE

                    eglMakeCurrent(self._egl_display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)
                    eglDestroyContext(self._egl_display, self._egl_context)
                    self._egl_context = None
                self._egl_display = None  # shared by every context: not terminated

            def _make_uncurrent(self):
                from OpenGL.EGL import EGL_NO_CONTEXT, EGL_NO_SURFACE, eglMakeCurrent

                if self._egl_display is not None:
                    eglMakeCurrent(self._egl_display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)

            _egl.EGLPlatform.delete_context = _delete_context
            _egl.EGLPlatform.make_uncurrent = _make_uncurrent
        _pyrender = pyrender
    return _pyrender


def _configure_main_framebuffer(self) -> None:
    """pyrender.Renderer._configure_main_framebuffer with a selectable sample count (self._keyloc_samples).

    One framebuffer set (resolve fb + multisample fb) is kept per (width, height, samples). With samples = 0 the
    "multisample" storage is ordinary single-sample storage, so the depth and colour are those of the pixel
    centre, and the blit in _read_main_framebuffer is a plain copy.
    """
    from OpenGL import GL

    samples = getattr(self, "_keyloc_samples", 0)
    key = (self.viewport_width, self.viewport_height, samples)
    cache = self.__dict__.setdefault("_keyloc_fbs", {})
    if key not in cache:
        if len(cache) >= 6:  # many sizes over time: free the framebuffers of the other sizes
            for fb, cb, db, fb_ms, cb_ms, db_ms in cache.values():
                GL.glDeleteFramebuffers(2, [fb, fb_ms])
                GL.glDeleteRenderbuffers(4, [cb, db, cb_ms, db_ms])
            cache.clear()
        w, h = self.viewport_width, self.viewport_height
        cb, db, cb_ms, db_ms = GL.glGenRenderbuffers(4)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, cb)
        GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_RGBA, w, h)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, db)
        GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_DEPTH_COMPONENT24, w, h)
        fb = GL.glGenFramebuffers(1)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, fb)
        GL.glFramebufferRenderbuffer(GL.GL_DRAW_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_RENDERBUFFER, cb)
        GL.glFramebufferRenderbuffer(GL.GL_DRAW_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT, GL.GL_RENDERBUFFER, db)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, cb_ms)
        GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, samples, GL.GL_RGBA, w, h)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, db_ms)
        GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, samples, GL.GL_DEPTH_COMPONENT24, w, h)
        fb_ms = GL.glGenFramebuffers(1)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, fb_ms)
        GL.glFramebufferRenderbuffer(
            GL.GL_DRAW_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_RENDERBUFFER, cb_ms
        )
        GL.glFramebufferRenderbuffer(
            GL.GL_DRAW_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT, GL.GL_RENDERBUFFER, db_ms
        )
        cache[key] = (fb, cb, db, fb_ms, cb_ms, db_ms)
    (self._main_fb, self._main_cb, self._main_db, self._main_fb_ms, self._main_cb_ms, self._main_db_ms) = (
        cache[key]
    )
    self._main_fb_dims = (self.viewport_width, self.viewport_height)


def _delete_main_framebuffer(self) -> None:
    from OpenGL import GL

    for fb, cb, db, fb_ms, cb_ms, db_ms in self.__dict__.get("_keyloc_fbs", {}).values():
        GL.glDeleteFramebuffers(2, [fb, fb_ms])
        GL.glDeleteRenderbuffers(4, [cb, db, cb_ms, db_ms])
    self.__dict__["_keyloc_fbs"] = {}
    self._main_fb = self._main_cb = self._main_db = None
    self._main_fb_ms = self._main_cb_ms = self._main_db_ms = None
    self._main_fb_dims = (None, None)


def patch_renderer(gl_renderer) -> None:
    """Install the selectable-sample framebuffer on one pyrender.Renderer instance (default: 0 samples)."""
    import types

    gl_renderer._keyloc_samples = 0
    gl_renderer._configure_main_framebuffer = types.MethodType(_configure_main_framebuffer, gl_renderer)
    gl_renderer._delete_main_framebuffer = types.MethodType(_delete_main_framebuffer, gl_renderer)


def set_samples(gl_renderer, samples: int) -> None:
    """Choose the MSAA sample count of the next passes of a patched pyrender.Renderer (0 = single sample)."""
    gl_renderer._keyloc_samples = int(samples)
