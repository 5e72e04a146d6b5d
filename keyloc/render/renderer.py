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
  (positive volume), and the camera is outside every object's bounding box. Otherwise all faces are drawn
  double-sided. Culling halves the rasterised triangles (1.7x faster on a 100k-face sphere here).
  `cull="never"` always draws double-sided; `cull="always"` trusts the meshes.

Per-trimesh pyrender meshes (and face-id meshes) are cached by object identity and stay on the GPU across frames.
"""

from __future__ import annotations

import atexit
import threading
import weakref
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import trimesh

from keyloc.render import gl

pyrender = gl.import_pyrender()
from pyrender.constants import RenderFlags  # noqa: E402

GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera axes -> OpenGL camera axes (and back)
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
    """A per-frame scene whose `meshes` also names the renderer's cached meshes, so that pyrender's context
    update never deletes (and later re-uploads) a cached mesh that is absent from this frame."""

    def __init__(self, keepalive: set, **kw) -> None:
        super().__init__(**kw)
        self._keepalive = keepalive

    @property
    def meshes(self):
        return {n.mesh for n in self.mesh_nodes} | self._keepalive


def _pose4(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, np.float64)
    T[:3, 3] = np.asarray(t, np.float64).reshape(3)
    return T


def _look_along(direction: np.ndarray, position: np.ndarray) -> np.ndarray:
    """A node pose whose -z axis points along `direction` (pyrender lights shine along their -z)."""
    d = np.asarray(direction, np.float64).reshape(3)
    d = d / np.linalg.norm(d)
    z = -d
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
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

    def _decide_cull(self, objects: list[SceneObject]) -> bool:
        if self.cull != "auto":
            return self.cull == "always"
        for o in objects:
            if not self._is_closed_outward(o.mesh):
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

    def _scene(self, objects, K, meshes, bg_rgba, ambient, lights):
        znear, zfar = self._depth_range(objects)
        scene = _Scene(self._keepalive(), bg_color=bg_rgba, ambient_light=np.asarray(ambient, np.float64))
        scene.add(_CVCamera(K, znear, zfar), pose=GL_FROM_CV)
        nodes = []
        for o, pm in zip(objects, meshes):
            node = pyrender.Node(mesh=pm, matrix=_pose4(o.R, o.t))
            scene.add_node(node)
            nodes.append(node)
        for k, li in enumerate(lights or []):
            color = np.asarray(li.color, np.float64)
            if li.kind == "directional":
                light = pyrender.DirectionalLight(color=color, intensity=li.intensity)
                pose = _look_along(li.direction, np.zeros(3))
            elif li.kind == "point":
                light = pyrender.PointLight(color=color, intensity=li.intensity)
                pose = _pose4(np.eye(3), li.position)
            elif li.kind == "spot":
                light = pyrender.SpotLight(
                    color=color,
                    intensity=li.intensity,
                    innerConeAngle=li.inner_cone_angle,
                    outerConeAngle=li.outer_cone_angle,
                )
                pose = _look_along(li.direction, li.position)
            else:
                raise ValueError(f"light kind must be directional, point or spot, got {li.kind!r}")
            scene.add_node(_OrderedNode(k, light=light, matrix=pose))
        return scene, nodes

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
            if width is not None or height is not None:
                self.resize(width or self.width, height or self.height)
            K = np.asarray(K, np.float64)
            if background is not None and background.shape != (self.height, self.width, 3):
                raise ValueError(f"background must be {self.height}x{self.width}x3, got {background.shape}")
            if lights is None:
                lights = [Light()]
            meshes = [self._pyrender_mesh(o.mesh) for o in objects]
            self._cull_frame = self._decide_cull(objects)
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
                fscene, _ = self._scene(objects, K, fmeshes, [0.0, 0.0, 0.0, 1.0], (0, 0, 0), [])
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
            if width is not None or height is not None:
                self.resize(width or self.width, height or self.height)
            meshes = [self._pyrender_mesh(o.mesh) for o in objects]
            self._cull_frame = self._decide_cull(objects)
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

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
