"""Offscreen rendering with pyrender, exact to OpenCV's pinhole model: RGB, depth, instance and face-id buffers.

The scene is given in the OpenCV camera frame (objects posed by T_cam_model, metres). This is the only module that
builds pyrender cameras, and it handles the measured pitfalls:

- Half a pixel: OpenCV's pixel (u, v) is the centre of a pixel, GL samples centres at window (u + 0.5, v + 0.5).
  The projection matrix is built with (cx + 0.5, cy + 0.5) (and the skew s), and the GL camera looks down -z with
  y up, so the camera node gets the pose diag(1, -1, -1) in the OpenCV camera frame.
- Multisampling: every ground-truth buffer (depth, instance, face_id) comes from single-sample passes
  (keyloc.render.gl patches pyrender's 4x MSAA storage to 0 samples). `antialias=True` adds a second, 4x MSAA pass
  for the RGB only.
- numpy 2: the `np.infty` shim (keyloc.render.gl) keeps Scene.bounds and shadow mapping working.
- Depth precision: znear/zfar are fitted per frame to the objects' bounding spheres, so the 24-bit depth buffer
  resolves about 1e-7 m at 1 m (pyrender linearises it).
- Back faces: depth must be the first surface along each pixel ray, as in the raycaster, whatever the mesh's
  winding. With `cull="auto"` (default) a frame is drawn with back-face culling only when that cannot change the
  result: every mesh is closed (watertight after merging coincident vertices), consistently wound, outward
  (positive volume), or, where it is not closed (parts meeting in T-junctions, as the demo object's), passes a
  culling test measured once per mesh (Renderer._culling_is_safe: depth from 26 directions with and without
  culling), and the camera is outside every object's bounding box. Otherwise all faces are drawn double-sided.
  Culling halves the rasterised triangles (1.7x faster on a 100k-face sphere here; a demo pool view 1.4x).
  `cull="never"` always draws double-sided; `cull="always"` trusts the meshes.

Per-trimesh pyrender meshes (and face-id meshes) are cached by object identity and stay on the GPU across frames.
The scene is persistent too (one per pass kind): a frame moves the camera, re-poses the object nodes it keeps and
updates its light nodes in place, rather than building a pyrender Scene with new nodes per call (the same pixels:
tests/test_render_cull_scene.py). Single-sample passes are read straight from their framebuffer, and each
shader uniform's location is looked up once per program (the same bytes, cheaper).
"""

from __future__ import annotations

import atexit
import hashlib
import math
import threading
import types
import weakref
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import trimesh

from keyloc.pixels import intrinsics
from keyloc.render import gl

pyrender = gl.import_pyrender()
from pyrender.constants import RenderFlags  # noqa: E402

GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera axes -> OpenGL camera axes (and back)
# the culling test of a mesh that is not closed (Renderer._culling_is_safe): views, their size, and the fraction
# of the object's pixels that may change (a pixel seen through a crack)
CULL_TEST_VIEWS, CULL_TEST_SIDE, CULL_TEST_PIXEL_TOLERANCE = 26, 128, 5e-5
_CULL_SAFE_BY_CONTENT: dict[str, bool] = {}  # the culling test's verdicts by mesh content, for every renderer
MAX_CACHED_MESHES = 32
AA_SAMPLES = 4


@dataclass
class SceneObject:
    mesh: trimesh.Trimesh  # metres
    R: np.ndarray  # (3, 3) T_cam_model rotation
    t: np.ndarray  # (3,) metres
    obj_id: int = 1


@dataclass
class Light:
    kind: str = "directional"  # "directional" | "point" | "spot"
    direction: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))  # cam frame, travel dir
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))  # cam frame, metres (point, spot)
    color: np.ndarray = field(default_factory=lambda: np.ones(3))  # RGB in [0, 1]
    intensity: float = 3.0  # pyrender units: lux for directional, candela for point/spot
    inner_cone_angle: float = 0.0  # spot only, radians
    outer_cone_angle: float = np.pi / 4  # spot only, radians


@dataclass
class RenderResult:
    rgb: np.ndarray | None  # uint8 HxWx3
    depth: np.ndarray  # float32 HxW metres along z, 0 where no surface
    instance: np.ndarray  # int32 HxW, 0 background, i + 1 = objects[i]
    face_id: np.ndarray | None  # int32 HxW, face index in the hit object's mesh, -1 where none


def projection_matrix(K: np.ndarray, width: int, height: int, znear: float, zfar: float) -> np.ndarray:
    """OpenGL projection for OpenCV intrinsics K, with the pixel-centre shift (cx + 0.5, cy + 0.5).

    Derivation: window x = (x_clip / w_clip + 1) * W / 2 must equal u + 0.5, where u = (fx X + s Y) / Z + cx,
    and GL eye coordinates are (X, -Y, -Z); likewise window y (from the bottom) = H - (v + 0.5).
    """
    fx, s, cx = K[0]
    fy, cy = K[1, 1], K[1, 2]
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / width
    P[0, 1] = -2.0 * s / width
    P[0, 2] = 1.0 - 2.0 * (cx + 0.5) / width
    P[1, 1] = 2.0 * fy / height
    P[1, 2] = 2.0 * (cy + 0.5) / height - 1.0
    P[2, 2] = -(zfar + znear) / (zfar - znear)
    P[2, 3] = -2.0 * zfar * znear / (zfar - znear)
    P[3, 2] = -1.0
    return P


class _CVCamera(pyrender.camera.Camera):
    """A pyrender camera whose projection is `projection_matrix` (OpenCV K, skew, pixel-centre shift)."""

    def __init__(self, K: np.ndarray, znear: float, zfar: float) -> None:
        super().__init__(znear=znear, zfar=zfar)
        self.K = np.asarray(K, np.float64)

    def get_projection_matrix(self, width=None, height=None):
        return projection_matrix(self.K, width, height, self.znear, self.zfar)


class _OrderedNode(pyrender.Node):
    """A node whose hash is its place among the frame's lights. pyrender keeps nodes in sets and its shader sums
    the lights in set order; with the default id-based hash that order followed memory addresses, so rare pixels
    rounded differently between runs (seen on the LM-O duck: one grey level on one or two pixels of a pool)."""

    def __init__(self, order: int, **kw) -> None:
        super().__init__(**kw)
        self._order = order

    def __hash__(self) -> int:
        return self._order


class _Scene(pyrender.Scene):
    """The renderer's persistent scene (one per pass kind), whose `meshes` also names the renderer's cached
    meshes, so that pyrender's context update never deletes (and later re-uploads) a cached mesh that is absent
    from this frame. Every node is a root node, so a node's world pose is its own matrix (get_pose skips
    pyrender's graph walk)."""

    def __init__(self, keepalive: set, **kw) -> None:
        super().__init__(**kw)
        self._keepalive = keepalive
        self.camera_node = None
        self.object_nodes: list = []  # the frame's mesh nodes, in the frame's object order
        self.light_slots: dict = {}  # (order, kind) -> light node, in the scene or not

    @property
    def meshes(self):
        return {n.mesh for n in self.mesh_nodes} | self._keepalive

    def get_pose(self, node):
        if node not in self.nodes:
            raise ValueError("Node must already be in scene")
        return node.matrix


def _pose4(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, np.float64)
    T[:3, 3] = np.asarray(t, np.float64).reshape(3)
    return T


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.cross of two 3-vectors, the same products and differences (so the same bits), without its overhead."""
    a0, a1, a2 = (float(v) for v in a)
    b0, b1, b2 = (float(v) for v in b)
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _read_main_framebuffer(self, scene, flags):
    """pyrender.Renderer._read_main_framebuffer without the blit where the passes are single-sample: the
    "multisample" framebuffer then holds plain single-sample storage (keyloc.render.gl), so its colour and depth
    are read directly instead of copied to the resolve framebuffer first, and the depth is linearised in place
    (the same bytes; 10 % of a pool view saved). Multisample passes, and macOS, take pyrender's own path."""
    import sys

    from OpenGL.GL import (
        GL_DEPTH_COMPONENT,
        GL_FLOAT,
        GL_READ_FRAMEBUFFER,
        GL_RGB,
        GL_RGBA,
        GL_UNSIGNED_BYTE,
        glBindFramebuffer,
        glReadPixels,
    )

    if getattr(self, "_keyloc_samples", 0) != 0 or sys.platform == "darwin" or self._main_fb_ms is None:
        return pyrender.renderer.Renderer._read_main_framebuffer(self, scene, flags)
    width, height = self._main_fb_dims[0], self._main_fb_dims[1]
    glBindFramebuffer(GL_READ_FRAMEBUFFER, self._main_fb_ms)
    depth_buf = glReadPixels(0, 0, width, height, GL_DEPTH_COMPONENT, GL_FLOAT)
    depth_im = np.flip(np.frombuffer(depth_buf, dtype=np.float32).reshape((height, width)), axis=0)
    inf_inds = depth_im == 1.0
    z_near = scene.main_camera_node.camera.znear
    z_far = scene.main_camera_node.camera.zfar
    if z_far is None:  # pyrender's code
        depth_im = 2.0 * depth_im - 1.0
        noninf = np.logical_not(inf_inds)
        depth_im[noninf] = 2 * z_near / (1.0 - depth_im[noninf])
    else:
        # pyrender's (2 n f) / (f + n - x (f - n)), x = 2 d - 1, in place on every pixel instead of gathered
        # and scattered through a mask: the same float32 operations on each pixel (the same bits), 4x faster
        depth_im = depth_im * 2.0
        depth_im -= 1.0
        depth_im *= -(z_far - z_near)
        depth_im += z_far + z_near
        np.divide(2.0 * z_near * z_far, depth_im, out=depth_im)
    depth_im[inf_inds] = 0.0
    if flags & RenderFlags.DEPTH_ONLY:
        return depth_im
    if flags & RenderFlags.RGBA:
        color_im = np.frombuffer(glReadPixels(0, 0, width, height, GL_RGBA, GL_UNSIGNED_BYTE), dtype=np.uint8)
        color_im = color_im.reshape((height, width, 4))
    else:
        color_im = np.frombuffer(glReadPixels(0, 0, width, height, GL_RGB, GL_UNSIGNED_BYTE), dtype=np.uint8)
        color_im = color_im.reshape((height, width, 3))
    return np.flip(color_im, axis=0), depth_im


def _set_uniform(self, name, value, unsigned=False):
    """pyrender's ShaderProgram.set_uniform with the uniform's location looked up once per program (a linked
    program's locations never change) instead of on every call: about 20 uniforms a pass, each a PyOpenGL
    glGetUniformLocation round trip. The values set are pyrender's."""
    from OpenGL.GL import glGetUniformLocation, glUniform1f, glUniform1i, glUniform1ui

    try:
        loc = self._keyloc_locations.get(name)
        if loc is None:
            loc = self._keyloc_locations[name] = glGetUniformLocation(self._program_id, name)
        if loc == -1:
            raise ValueError(f"Invalid shader variable: {name}")
        if isinstance(value, np.ndarray):
            if value.ndim == 1:
                if np.issubdtype(value.dtype, np.unsignedinteger) or unsigned:
                    dtype, value = "u", value.astype(np.uint32)
                elif np.issubdtype(value.dtype, np.integer):
                    dtype, value = "i", value.astype(np.int32)
                else:
                    dtype, value = "f", value.astype(np.float32)
                self._FUNC_MAP[(value.shape[0], dtype)](loc, 1, value)
            else:
                self._FUNC_MAP[(value.shape[0], value.shape[1])](loc, 1, True, value)
        elif isinstance(value, float):
            glUniform1f(loc, value)
        elif isinstance(value, int):
            (glUniform1ui if unsigned else glUniform1i)(loc, value)
        else:
            raise ValueError("Invalid data type")
    except Exception:  # as pyrender: a uniform the shader does not use is skipped
        pass


def _cache_uniform_locations(program_cache) -> None:
    """Give every program of one pyrender renderer's cache _set_uniform (that renderer only)."""
    get_program = program_cache.get_program

    def get(*args, **kw):
        program = get_program(*args, **kw)
        if "_keyloc_locations" not in program.__dict__:
            program._keyloc_locations = {}
            program.set_uniform = types.MethodType(_set_uniform, program)
        return program

    program_cache.get_program = get


def _look_along(direction: np.ndarray, position: np.ndarray) -> np.ndarray:
    """A node pose whose -z axis points along `direction` (pyrender lights shine along their -z)."""
    d = np.asarray(direction, np.float64).reshape(3)
    d = d / np.linalg.norm(d)
    z = -d
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = _cross(helper, z)
    x /= np.linalg.norm(x)
    y = _cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = np.asarray(position, np.float64).reshape(3)
    return T


def _face_id_mesh(mesh: trimesh.Trimesh):
    """Unshared-vertex copy of `mesh` whose colour encodes face index + 1 in 24 bits (R low byte), drawn unlit."""
    n = len(mesh.faces)
    if n >= (1 << 24) - 1:
        raise ValueError(f"face-id buffer holds at most 2^24 - 2 faces, mesh has {n}")
    code = np.arange(1, n + 1, dtype=np.int64)
    rgb = np.stack([code & 255, (code >> 8) & 255, (code >> 16) & 255], axis=1).astype(np.float32) / 255.0
    colors = np.repeat(np.column_stack([rgb, np.ones(n, np.float32)]), 3, axis=0)
    positions = np.asarray(mesh.vertices, np.float32)[mesh.faces].reshape(-1, 3)
    material = pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], alphaMode="OPAQUE")
    prim = pyrender.Primitive(
        positions=positions, color_0=colors, material=material, mode=pyrender.constants.GLTF.TRIANGLES
    )
    return pyrender.Mesh(primitives=[prim])


def _decode24(rgb: np.ndarray) -> np.ndarray:
    c = rgb.astype(np.int32)
    return c[..., 0] | (c[..., 1] << 8) | (c[..., 2] << 16)


_LIVE: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _close_all() -> None:
    # Free GL contexts before interpreter shutdown; pyrender's __del__ at shutdown prints PyOpenGL noise.
    for r in list(_LIVE):
        try:
            r.close()
        except Exception:
            pass


class Renderer:
    """One offscreen GL context and its mesh cache, reused across frames (not thread-safe across calls without
    its internal lock, which every public method takes)."""

    def __init__(self, width: int, height: int, *, cull: str = "auto") -> None:
        if cull not in ("auto", "never", "always"):
            raise ValueError(f"cull must be auto, never or always, got {cull!r}")
        self.cull = cull
        self._cull_frame = False
        self._closed: dict[int, tuple[weakref.ref, bool]] = {}
        self._cull_safe: dict[int, tuple[weakref.ref, bool]] = {}  # see _culling_is_safe
        self._cull_test_counts = (0, 0)  # the last culling test's (changed pixels, object pixels)
        self._scenes: dict[str, _Scene] = {}
        self.width, self.height = int(width), int(height)
        self._r = self._new_gl(self.width, self.height)
        self._lock = threading.RLock()
        # id(trimesh) -> (weakref to trimesh, pyrender mesh); LRU order
        self._meshes: OrderedDict[int, tuple[weakref.ref, object]] = OrderedDict()
        self._face_meshes: OrderedDict[int, tuple[weakref.ref, object]] = OrderedDict()
        _LIVE.add(self)

    @staticmethod
    def _new_gl(width: int, height: int):
        gl.preload_torch_compiler()
        r = pyrender.OffscreenRenderer(width, height)
        gl.patch_renderer(r._renderer)
        r._renderer._read_main_framebuffer = types.MethodType(_read_main_framebuffer, r._renderer)
        _cache_uniform_locations(r._renderer._program_cache)
        # pyrender leaves a new context current on the creating thread; release it so that any thread (the
        # service's socket thread or its long-op worker) can make it current for a pass.
        r._platform.make_uncurrent()
        return r

    # --------------------------------------------------------------------------------------------- caches

    def _cached(self, cache: OrderedDict, mesh: trimesh.Trimesh, build):
        key = id(mesh)
        hit = cache.get(key)
        if hit is not None and hit[0]() is mesh:
            cache.move_to_end(key)
            return hit[1]
        pm = build(mesh)
        cache[key] = (weakref.ref(mesh), pm)
        while len(cache) > MAX_CACHED_MESHES:
            cache.popitem(last=False)
        return pm

    def _pyrender_mesh(self, mesh: trimesh.Trimesh):
        return self._cached(
            self._meshes, mesh, lambda m: pyrender.Mesh.from_trimesh(m, smooth=m.visual.kind != "face")
        )

    def _is_closed_outward(self, mesh: trimesh.Trimesh) -> bool:
        key = id(mesh)
        hit = self._closed.get(key)
        if hit is not None and hit[0]() is mesh:
            return hit[1]
        m = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), process=False)
        m.merge_vertices()
        m.update_faces(m.nondegenerate_faces())  # zero-area slivers (sphere poles) draw nothing either way
        ok = bool(m.is_watertight and m.is_winding_consistent and m.volume > 0)
        if len(self._closed) > 4 * MAX_CACHED_MESHES:
            self._closed.clear()
        self._closed[key] = (weakref.ref(mesh), ok)
        return ok

    def _culling_is_safe(self, mesh: trimesh.Trimesh) -> bool:
        """Whether culling back faces leaves what the camera sees of `mesh` unchanged, for a mesh that is not
        closed (e.g. parts meeting in T-junctions): measured once per mesh by rendering its depth from
        CULL_TEST_VIEWS directions all round, at 2.5 bounding radii, 128x128, with and without culling. Safe
        where culling changes at most 5e-5 of the object's pixels (the silhouette, or the depth by more than
        1e-4 of itself): an open side or a hole shows the background or a farther surface on many (one
        missing face of the demo object's 121, the smallest: 36 of 106,745 pixels; an open box 23 %), while
        the cracks of T-junctions let through a pixel now and then, seen in neither mode correctly.
        Measured on the demo object (0 of 106,745 in the test) over 300 so3 pool views: 4 of 5.9 million
        object pixels showed a farther surface through a crack, 3 silhouette pixels and 64 colour pixels
        changed (where a back face tied in depth with the front face it lies behind, culling shows the front
        face, the surface really seen). Cached by identity and by content (a scaled copy of a mesh, as
        distractor meshes are, is the same test)."""
        key = id(mesh)
        hit = self._cull_safe.get(key)
        if hit is not None and hit[0]() is mesh:
            return hit[1]
        v = np.asarray(mesh.vertices, np.float64)
        f = np.asarray(mesh.faces)
        lo, span = v.min(axis=0), float(np.ptp(v, axis=0).max()) or 1.0
        content = hashlib.sha1(np.round((v - lo) / span, 6).tobytes() + f.tobytes()).hexdigest()
        ok = _CULL_SAFE_BY_CONTENT.get(content)
        if ok is None:
            ok = self._measure_culling(mesh)
            if len(_CULL_SAFE_BY_CONTENT) > 256:
                _CULL_SAFE_BY_CONTENT.clear()
            _CULL_SAFE_BY_CONTENT[content] = ok
        if len(self._cull_safe) > 4 * MAX_CACHED_MESHES:
            self._cull_safe.clear()
        self._cull_safe[key] = (weakref.ref(mesh), ok)
        return ok

    def _measure_culling(self, mesh: trimesh.Trimesh) -> bool:
        v = np.asarray(mesh.vertices, np.float64)
        c = 0.5 * (v.min(axis=0) + v.max(axis=0))
        r = float(np.linalg.norm(v - c, axis=1).max())
        if not r > 0:
            return False
        side = CULL_TEST_SIDE
        d = 2.5 * r
        f = 0.45 * side * math.sqrt(d * d - r * r) / r  # the bounding sphere fills 90 % of the image
        K = intrinsics(f, f, (side - 1) / 2.0, (side - 1) / 2.0)
        n = CULL_TEST_VIEWS
        k = np.arange(n) + 0.5  # a Fibonacci sphere of view directions
        zs = 1.0 - 2.0 * k / n
        phi = k * math.pi * (3.0 - math.sqrt(5.0))
        dirs = np.stack([np.sqrt(1 - zs * zs) * np.cos(phi), np.sqrt(1 - zs * zs) * np.sin(phi), zs], axis=1)
        w0, h0, cull0 = self.width, self.height, self._cull_frame
        n_obj = n_diff = 0
        try:
            self.resize(side, side)  # a fixed size: the verdict must not depend on the frame that asked first
            for zdir in dirs:  # the camera looks along zdir (model frame) at the centre
                up = np.array([0.0, 0.0, 1.0]) if abs(zdir[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
                x = np.cross(up, zdir)
                x /= np.linalg.norm(x)
                R = np.stack([x, np.cross(zdir, x), zdir])  # rows: camera axes in the model frame
                t = np.array([0.0, 0.0, d]) - R @ c
                obj = [SceneObject(mesh=mesh, R=R, t=t)]
                scene, _ = self._scene(
                    obj, K, [self._pyrender_mesh(mesh)], [0.0, 0.0, 0.0, 1.0], (0, 0, 0), []
                )
                depths = []
                for cull in (False, True):
                    self._cull_frame = cull
                    depths.append(np.array(self._pass(scene, RenderFlags.DEPTH_ONLY, 0), dtype=np.float32))
                a, b = depths
                n_obj += int(np.count_nonzero(a > 0))
                # pixels where culling changes what is seen: the silhouette, or a farther surface behind
                n_diff += int(np.count_nonzero(((a > 0) != (b > 0)) | (np.abs(a - b) > 1e-4 * a)))
            self._cull_test_counts = (n_diff, n_obj)
            return n_diff <= CULL_TEST_PIXEL_TOLERANCE * n_obj
        finally:
            self._cull_frame = cull0
            self.resize(w0, h0)

    def _decide_cull(self, objects: list[SceneObject]) -> bool:
        if self.cull != "auto":
            return self.cull == "always"
        for o in objects:
            if not (self._is_closed_outward(o.mesh) or self._culling_is_safe(o.mesh)):
                return False
            cam_in_model = -np.asarray(o.R, np.float64).T @ np.asarray(o.t, np.float64).reshape(3)
            b = np.asarray(o.mesh.bounds, np.float64)
            if np.all(cam_in_model >= b[0]) and np.all(cam_in_model <= b[1]):
                return False
        return True

    def _keepalive(self) -> set:
        return {v[1] for v in self._meshes.values()} | {v[1] for v in self._face_meshes.values()}

    # --------------------------------------------------------------------------------------------- passes

    def resize(self, width: int, height: int) -> None:
        """Change the output size; framebuffers of the new size are made on the next render."""
        with self._lock:
            width, height = int(width), int(height)
            if (width, height) != (self.width, self.height):
                self.width, self.height = width, height
                if self._r._platform.supports_framebuffers():
                    self._r.viewport_width, self._r.viewport_height = width, height
                else:
                    # OSMesa: the context's own buffer has the size; pyrender would re-create the context
                    # under meshes still bound to the old one, so start afresh (meshes re-upload once).
                    self._r.delete()
                    self._meshes.clear()
                    self._face_meshes.clear()
                    self._scenes.clear()
                    self._r = self._new_gl(width, height)

    def _depth_range(self, objects: list[SceneObject]) -> tuple[float, float]:
        zmin, zmax = np.inf, -np.inf
        for o in objects:
            b = np.asarray(o.mesh.bounds, np.float64)
            c = (b[0] + b[1]) / 2
            r = float(np.linalg.norm(b[1] - b[0]) / 2)
            zc = float((np.asarray(o.R, np.float64) @ c + np.asarray(o.t, np.float64).reshape(3))[2])
            zmin, zmax = min(zmin, zc - r), max(zmax, zc + r)
        if not np.isfinite(zmax) or zmax <= 0:
            return 0.05, 100.0
        zfar = zmax * 1.01 + 1e-4
        znear = zmin * 0.99 if zmin > 1e-3 else max(1e-3, zfar * 1e-4)
        return znear, zfar

    def _scene(self, objects, K, meshes, bg_rgba, ambient, lights, kind: str = "main"):
        """The persistent scene of pass kind `kind` ("main", or "flat" for face ids) set to this frame: the
        camera's K and depth range, one node per object (kept, re-posed in place, while its mesh stays the
        same) and the lights (one node per place and kind, kept and updated in place). Returns (scene, the
        objects' nodes). The same frame gives the same scene as building it anew would: the lights' nodes hash
        by their place, so pyrender's sets iterate them in the frame's order whatever came before."""
        znear, zfar = self._depth_range(objects)
        scene = self._scenes.get(kind)
        if scene is None:
            scene = _Scene(set(), bg_color=bg_rgba, ambient_light=np.asarray(ambient, np.float64))
            cam = _CVCamera(K, znear, zfar)
            scene.camera_node = scene.add(cam, pose=GL_FROM_CV)
            self._scenes[kind] = scene
        scene._keepalive = self._keepalive()
        scene.bg_color = bg_rgba
        scene.ambient_light = np.asarray(ambient, np.float64)
        cam = scene.camera_node.camera
        cam.K = np.asarray(K, np.float64)
        cam.znear, cam.zfar = znear, zfar
        nodes = scene.object_nodes
        for i, (o, pm) in enumerate(zip(objects, meshes)):
            if i < len(nodes) and nodes[i].mesh is pm:
                scene.set_pose(nodes[i], _pose4(o.R, o.t))
                continue
            node = pyrender.Node(mesh=pm, matrix=_pose4(o.R, o.t))
            if i < len(nodes):
                scene.remove_node(nodes[i])
                nodes[i] = node
            else:
                nodes.append(node)
            scene.add_node(node)
        for node in nodes[len(objects) :]:
            scene.remove_node(node)
        del nodes[len(objects) :]
        wanted = set()
        for k, li in enumerate(lights or []):
            color = np.asarray(li.color, np.float64)
            if li.kind == "directional":
                pose = _look_along(li.direction, np.zeros(3))
            elif li.kind == "point":
                pose = _pose4(np.eye(3), li.position)
            elif li.kind == "spot":
                pose = _look_along(li.direction, li.position)
            else:
                raise ValueError(f"light kind must be directional, point or spot, got {li.kind!r}")
            key = (k, li.kind)
            wanted.add(key)
            node = scene.light_slots.get(key)
            if node is None:
                if li.kind == "directional":
                    light = pyrender.DirectionalLight(color=color, intensity=li.intensity)
                elif li.kind == "point":
                    light = pyrender.PointLight(color=color, intensity=li.intensity)
                else:
                    light = pyrender.SpotLight(color=color, intensity=li.intensity)
                node = scene.light_slots[key] = _OrderedNode(k, light=light, matrix=pose)
            light = node.light
            light.color, light.intensity = color, li.intensity
            if li.kind == "spot":  # outer first: pyrender checks inner <= outer
                light.outerConeAngle = li.outer_cone_angle
                light.innerConeAngle = li.inner_cone_angle
            if node in scene.nodes:
                scene.set_pose(node, pose)
            else:
                node._matrix = pose
                scene.add_node(node)
        for key, node in scene.light_slots.items():
            if key not in wanted and node in scene.nodes:
                scene.remove_node(node)
        return scene, list(nodes)

    def _pass(self, scene, flags: int, samples: int, seg_node_map=None):
        gl.set_samples(self._r._renderer, samples)
        if self._cull_frame:
            return self._r.render(scene, flags, seg_node_map=seg_node_map)
        with gl.no_cull():
            return self._r.render(scene, flags | RenderFlags.SKIP_CULL_FACES, seg_node_map=seg_node_map)

    def render(
        self,
        objects: list[SceneObject],
        K: np.ndarray,
        *,
        lights: list[Light] | None = None,
        ambient=(0.3, 0.3, 0.3),
        background: np.ndarray | None = None,
        bg_color=(0, 0, 0),
        rgb: bool = True,
        antialias: bool = False,
        shadows: bool = False,
        want_face_id: bool = False,
        width: int | None = None,
        height: int | None = None,
    ) -> RenderResult:
        """Render `objects` (posed in the OpenCV camera frame) with intrinsics K.

        lights None = one white directional headlight along +z (intensity 3). bg_color: RGB 0..255 behind the
        objects, or `background` (uint8 HxWx3, the output size) composited behind them. width/height resize first.
        """
        with self._lock:
            self._cull_frame = self._decide_cull(objects)  # first: a mesh's first culling test resizes
            if width is not None or height is not None:
                self.resize(width or self.width, height or self.height)
            K = np.asarray(K, np.float64)
            if background is not None and background.shape != (self.height, self.width, 3):
                raise ValueError(f"background must be {self.height}x{self.width}x3, got {background.shape}")
            if lights is None:
                lights = [Light()]
            meshes = [self._pyrender_mesh(o.mesh) for o in objects]
            bg = np.asarray(bg_color, np.float64) / 255.0
            scene, nodes = self._scene(objects, K, meshes, [*bg, 1.0], ambient, lights)
            shadow_flags = (RenderFlags.SHADOWS_DIRECTIONAL | RenderFlags.SHADOWS_SPOT) if shadows else 0

            color = None
            if rgb and not antialias:
                color, depth = self._pass(scene, RenderFlags.NONE | shadow_flags, 0)
            else:
                depth = self._pass(scene, RenderFlags.DEPTH_ONLY, 0)
            depth = np.array(depth, dtype=np.float32)

            if len(objects) <= 1:
                instance = (depth > 0).astype(np.int32)
            else:
                seg_map = {n: [(i + 1) & 255, ((i + 1) >> 8) & 255, 0] for i, n in enumerate(nodes)}
                seg, _ = self._pass(scene, RenderFlags.SEG, 0, seg_node_map=seg_map)
                instance = _decode24(seg)
                instance[depth <= 0] = 0

            face_id = None
            if want_face_id:
                face_id = np.full((self.height, self.width), -1, np.int32)
                fmeshes = [self._cached(self._face_meshes, o.mesh, _face_id_mesh) for o in objects]
                fscene, _ = self._scene(objects, K, fmeshes, [0.0, 0.0, 0.0, 1.0], (0, 0, 0), [], kind="flat")
                fcol, _ = self._pass(fscene, RenderFlags.FLAT, 0)
                code = _decode24(fcol)
                face_id[instance > 0] = code[instance > 0] - 1

            if rgb and antialias:
                # With a background, clear to (0, 0, 0, 0): the resolved colour is then premultiplied by
                # coverage, and out = c + background * (1 - alpha).
                scene.bg_color = np.zeros(4) if background is not None else np.array([*bg, 1.0])
                rgba, _ = self._pass(scene, RenderFlags.RGBA | shadow_flags, AA_SAMPLES)
                if background is not None:
                    a = rgba[..., 3:4].astype(np.float32) / 255.0
                    out = rgba[..., :3].astype(np.float32) + background.astype(np.float32) * (1.0 - a)
                    color = np.clip(np.rint(out), 0, 255).astype(np.uint8)
                else:
                    color = np.ascontiguousarray(rgba[..., :3])
            elif rgb and background is not None:
                color = np.where((instance > 0)[..., None], color, background)
            if color is not None:
                color = np.ascontiguousarray(color, dtype=np.uint8)
            return RenderResult(rgb=color, depth=depth, instance=instance, face_id=face_id)

    def render_depth(
        self,
        objects: list[SceneObject],
        K: np.ndarray,
        *,
        width: int | None = None,
        height: int | None = None,
    ) -> np.ndarray:
        """Single-sample depth (float32 metres, 0 = no surface) of `objects`, e.g. one object's full mask."""
        with self._lock:
            self._cull_frame = self._decide_cull(objects)  # first: a mesh's first culling test resizes
            if width is not None or height is not None:
                self.resize(width or self.width, height or self.height)
            meshes = [self._pyrender_mesh(o.mesh) for o in objects]
            scene, _ = self._scene(
                objects, np.asarray(K, np.float64), meshes, [0.0, 0.0, 0.0, 1.0], (0, 0, 0), []
            )
            return np.array(self._pass(scene, RenderFlags.DEPTH_ONLY, 0), dtype=np.float32)

    def close(self) -> None:
        with self._lock:
            if self._r is not None:
                self._r.delete()
                self._r = None
            self._meshes.clear()
            self._face_meshes.clear()
            self._scenes.clear()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
