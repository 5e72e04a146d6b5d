"""The Generate flow's ops on the scene service: load_mesh, render, raycast, project, seed.

Thin adapters from the wire to keyloc.mesh / render / generate.*; fields are specified in PROTOCOL.md.
Loaded meshes live in state.meshes[mesh_id] (a mesh.LoadedMesh), mesh_id = "<first 16 hex of the file's
sha256>-<units>", so loading the same file with the same units twice gives the same id. One Renderer, kept in
state.extras["generate.renderer"], serves every op (it serialises GL work with its own lock).
"""

from __future__ import annotations

import math

import numpy as np

from protocol import validate as V
from protocol.errors import OpError
from protocol.service import Image, Service
from scene_server.state import SceneState

RENDERER_KEY = "generate.renderer"
MAX_SIZE = 8192


def _rows_or_none(a: np.ndarray) -> list:
    """(N, k) array as a list of rows, with NaN/inf as null (JSON has no NaN)."""
    return [[float(c) if math.isfinite(c) else None for c in row] for row in a.tolist()]


class GenerateOps:
    def __init__(self, state: SceneState) -> None:
        self.state = state

    # ----------------------------------------------------------------------------------------- helpers

    def renderer(self, width: int, height: int):
        from keyloc.render.renderer import Renderer

        with self.state.lock:
            r = self.state.extras.get(RENDERER_KEY)
            if r is None:
                r = Renderer(width, height)
                self.state.extras[RENDERER_KEY] = r
            return r

    def mesh(self, args: dict, field: str = "mesh_id"):
        mesh_id = V.get_str(args, field)
        with self.state.lock:
            lm = self.state.meshes.get(mesh_id)
        if lm is None:
            raise OpError("bad_request", f"{field}: unknown mesh {mesh_id!r}; call load_mesh first", field)
        return mesh_id, lm

    @staticmethod
    def pose(args: dict) -> tuple[np.ndarray, np.ndarray]:
        R = V.get_rotation(args, "R")
        t = V.get_matrix(args, "t", (3,))
        return R, t

    def objects(self, args: dict) -> list:
        """The scene: `objects: [{mesh_id, R, t}, ...]`, or one object from top-level mesh_id, R, t."""
        from keyloc.render.renderer import SceneObject

        specs = args.get("objects")
        if specs is None:
            _, lm = self.mesh(args)
            R, t = self.pose(args)
            return [SceneObject(lm.mesh, R, t)], [lm]
        if not isinstance(specs, list) or not specs or not all(isinstance(s, dict) for s in specs):
            raise OpError("bad_request", "objects: must be a non-empty list of {mesh_id, R, t}", "objects")
        objs, lms = [], []
        for i, s in enumerate(specs):
            try:
                _, lm = self.mesh(s)
                R, t = self.pose(s)
            except OpError as e:
                raise OpError("bad_request", f"objects[{i}].{e.message}", f"objects[{i}].{e.field}") from None
            objs.append(SceneObject(lm.mesh, R, t, obj_id=i + 1))
            lms.append(lm)
        return objs, lms

    # ----------------------------------------------------------------------------------------- ops

    def load_mesh(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        from keyloc.mesh import UNITS, MeshLoadError, load_mesh

        path = V.get_str(args, "path")
        units = V.get_str(args, "units", "auto", choices=UNITS)
        try:
            lm = load_mesh(path, units=units)
        except MeshLoadError as e:
            raise OpError("bad_request", str(e), "path") from None
        mesh_id = f"{lm.sha256[:16]}-{lm.units_chosen}"
        with self.state.lock:
            self.state.meshes[mesh_id] = lm
        return {"mesh_id": mesh_id, **lm.stats()}, {}

    def render(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        from keyloc.render.renderer import Light

        K = V.get_K(args)
        width = V.get_int(args, "width", lo=1, hi=MAX_SIZE)
        height = V.get_int(args, "height", lo=1, hi=MAX_SIZE)
        objs, _ = self.objects(args)
        opts = args.get("options") or {}
        if not isinstance(opts, dict):
            raise OpError("bad_request", "options: must be an object", "options")
        rgb = V.get_bool(opts, "rgb", True)
        antialias = V.get_bool(opts, "antialias", False)
        shadows = V.get_bool(opts, "shadows", False)
        face_id = V.get_bool(opts, "face_id", False)
        encoding = V.get_str(opts, "encoding", "png", choices=("png", "raw"))
        ambient = V.get_matrix(opts, "ambient", (3,), default=[0.3, 0.3, 0.3])
        bg_color = V.get_matrix(opts, "bg_color", (3,), default=[0, 0, 0])
        lights = None
        if "lights" in opts:
            if not isinstance(opts["lights"], list):
                raise OpError("bad_request", "options.lights: must be a list", "options.lights")
            lights = []
            for i, li in enumerate(opts["lights"]):
                f = f"options.lights[{i}]"
                if not isinstance(li, dict):
                    raise OpError("bad_request", f"{f}: must be an object", f)
                try:
                    lights.append(
                        Light(
                            kind=V.get_str(
                                li, "kind", "directional", choices=("directional", "point", "spot")
                            ),
                            direction=V.get_matrix(li, "direction", (3,), default=[0, 0, 1]),
                            position=V.get_matrix(li, "position", (3,), default=[0, 0, 0]),
                            color=V.get_matrix(li, "color", (3,), default=[1, 1, 1]),
                            intensity=V.get_float(li, "intensity", 3.0, lo=0.0),
                        )
                    )
                except OpError as e:
                    raise OpError("bad_request", f"{f}.{e.message}", f"{f}.{e.field}") from None
                if np.linalg.norm(lights[-1].direction) == 0:
                    raise OpError("bad_request", f"{f}.direction: must be non-zero", f"{f}.direction")
        background = V.get_array(buffers, "background", ("uint8",), (height, width, 3), required=False)
        res = self.renderer(width, height).render(
            objs,
            K,
            lights=lights,
            ambient=tuple(ambient),
            background=background,
            bg_color=tuple(bg_color),
            rgb=rgb,
            antialias=antialias,
            shadows=shadows,
            want_face_id=face_id,
            width=width,
            height=height,
        )
        out: dict = {"depth": res.depth, "mask": (res.instance > 0).astype(np.uint8)}
        if len(objs) > 1:
            out["instance"] = res.instance
        if res.rgb is not None:
            out["rgb"] = Image(res.rgb, "png") if encoding == "png" else res.rgb
        if res.face_id is not None:
            out["face_id"] = res.face_id
        return {
            "width": width,
            "height": height,
            "n_objects": len(objs),
            "mask_pixels": int(out["mask"].sum()),
        }, out

    def _uv(self, args: dict, buffers: dict) -> tuple[np.ndarray, str]:
        """uv from args ([u, v] -> "single", [[u, v], ...] -> "list") or from the uv buffer ("buffer")."""
        if "uv" in buffers:
            return V.get_array(buffers, "uv", ("float64", "float32"), (None, 2)).astype(np.float64), "buffer"
        raw = args.get("uv")
        if isinstance(raw, list) and len(raw) == 2 and all(isinstance(c, int | float) for c in raw):
            return V.get_matrix(args, "uv", (2,)).reshape(1, 2), "single"
        return V.get_matrix(args, "uv", (None, 2)), "list"

    def raycast(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        from keyloc.generate.raycast import raycast

        _, lm = self.mesh(args)
        K = V.get_K(args)
        R, t = self.pose(args)
        uv, kind = self._uv(args, buffers)
        rc = raycast(lm.mesh, K, R, t, uv)
        if kind == "single":
            if not rc.hit[0]:
                return {"hit": False, "xyz": None, "normal": None, "face": None, "z": None}, {}
            return {
                "hit": True,
                "xyz": rc.xyz[0].tolist(),
                "normal": rc.normal[0].tolist(),
                "face": int(rc.face[0]),
                "z": float(rc.z[0]),
            }, {}
        if kind == "list":
            return {
                "hit": rc.hit.tolist(),
                "xyz": [p.tolist() if h else None for p, h in zip(rc.xyz, rc.hit)],
                "normal": [p.tolist() if h else None for p, h in zip(rc.normal, rc.hit)],
                "face": [int(f) if h else None for f, h in zip(rc.face, rc.hit)],
                "z": [float(z) if h else None for z, h in zip(rc.z, rc.hit)],
            }, {}
        return {"n": len(uv), "n_hit": int(rc.hit.sum())}, {
            "hit": rc.hit,
            "xyz": rc.xyz,
            "normal": rc.normal,
            "face": rc.face.astype(np.int32),
            "z": rc.z,
        }

    def project(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        from keyloc.generate.project import depth_tolerance, project_keypoints
        from keyloc.render.renderer import SceneObject

        K = V.get_K(args)
        R, t = self.pose(args)
        width = V.get_int(args, "width", lo=1, hi=MAX_SIZE)
        height = V.get_int(args, "height", lo=1, hi=MAX_SIZE)
        as_buffer = "points" in buffers
        if as_buffer:
            pts = V.get_array(buffers, "points", ("float64",), (None, 3))
        else:
            pts = V.get_matrix(args, "points", (None, 3))
        tol = None
        if args.get("mesh_id") is not None:
            _, lm = self.mesh(args)
            tol = V.get_float(args, "tol_m", depth_tolerance(lm.diameter), lo=0.0)
            me = SceneObject(lm.mesh, R, t)
            others = []
            for i, s in enumerate(args.get("others") or []):
                if not isinstance(s, dict):
                    raise OpError("bad_request", f"others[{i}]: must be an object", f"others[{i}]")
                try:
                    _, olm = self.mesh(s)
                    oR, ot = self.pose(s)
                except OpError as e:
                    raise OpError(
                        "bad_request", f"others[{i}].{e.message}", f"others[{i}].{e.field}"
                    ) from None
                others.append(SceneObject(olm.mesh, oR, ot))
            r = self.renderer(width, height)
            depth_self = r.render_depth([me], K, width=width, height=height)
            if others:
                full = r.render([me, *others], K, rgb=False, width=width, height=height)
                depth, instance = full.depth, full.instance
            else:
                depth, instance = depth_self, (depth_self > 0).astype(np.int32)
            uv, z, vis = project_keypoints(pts, K, R, t, depth, instance, 1, tol, depth_self=depth_self)
        else:
            uv, z, vis = project_keypoints(pts, K, R, t, width=width, height=height)
        if as_buffer:
            return {"n": len(pts), "tol_m": tol}, {"uv": uv, "z": z, "vis": vis.astype(np.int32)}
        return {"uv": _rows_or_none(uv), "z": z.tolist(), "vis": vis.tolist(), "tol_m": tol}, {}

    def seed(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        from keyloc.generate.seed import METHODS, VIEW_SIZE, SeedError, keypoint_spread, seed_keypoints
        from keyloc.keypoints import save_keypoints

        _, lm = self.mesh(args)
        method = V.get_str(args, "method", choices=METHODS)
        n = V.get_int(args, "n", lo=1, hi=1000)
        seed = V.get_int(args, "seed", 0)
        views = V.get_int(args, "views", 24, lo=1, hi=500)
        spacing = args.get("min_spacing_m")
        if spacing is not None:
            spacing = V.get_float(args, "min_spacing_m", lo=1e-9)
        out_path = args.get("out")
        if out_path is not None:
            out_path = V.get_str(args, "out")
        try:
            ks = seed_keypoints(
                lm,
                method,
                n,
                seed=seed,
                views=views,
                min_spacing_m=spacing,
                renderer=self.renderer(VIEW_SIZE, VIEW_SIZE),
            )
        except SeedError as e:
            raise OpError("bad_request", str(e), "min_spacing_m" if "spacing" in str(e) else "n") from None
        if out_path:
            save_keypoints(ks, out_path)
        return {
            "keypoints": ks.to_json(),
            "warnings": ks.warnings,
            "path": out_path,
            "spread": keypoint_spread(ks.xyz, lm.diameter),
        }, {}


def register(svc: Service, state: SceneState) -> None:
    ops = GenerateOps(state)
    svc.register("load_mesh", ops.load_mesh, idempotent=True, long=True)
    svc.register("render", ops.render, idempotent=True, long=False)
    svc.register("raycast", ops.raycast, idempotent=True, long=False)
    svc.register("project", ops.project, idempotent=True, long=False)
    svc.register("seed", ops.seed, idempotent=True, long=True)
