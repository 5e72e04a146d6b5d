"""The Control flow's ops on the scene service: render_pool (views for the pool) and feed (the scene service
streams training data to an NN service, as Unity did in the thesis). Fields: PROTOCOL.md."""

from __future__ import annotations

import json
import threading

import numpy as np

from protocol import keyloc_version
from protocol import validate as V
from protocol.errors import OpError
from protocol.service import Service
from scene_server.state import SceneState

MAX_INLINE_VIEWS = 32  # views returned as buffers by one render_pool call without `out`
VIEW_RENDERER_KEY = "control.view_renderer"
FEEDER_KEY = "control.feeder"


def keypoint_set_arg(args: dict, lm, field: str = "keypoints"):
    """The `keypoints` arg (a keyloc.keypoints v1 object) parsed and checked against the mesh."""
    from keyloc.keypoints import KeypointFileError, from_json, validate_against_mesh

    d = args.get(field)
    if not isinstance(d, dict):
        raise OpError("bad_request", f"{field}: must be a keyloc.keypoints object", field)
    try:
        ks = from_json(d)
        validate_against_mesh(ks, lm)
    except KeypointFileError as e:
        raise OpError("bad_request", f"{field}: {e}", field) from None
    return ks


def randomization_arg(args: dict, mesh, field: str = "config"):
    """The `config` arg (RandomizationConfig fields; missing ones take their defaults), with the object's
    bounding sphere filled in from the mesh."""
    from keyloc.control.randomize import RandomizationConfig, for_mesh

    d = args.get(field) or {}
    if not isinstance(d, dict):
        raise OpError("bad_request", f"{field}: must be an object of RandomizationConfig fields", field)
    d = {k: v for k, v in d.items() if k not in ("object_center_m", "object_radius_m")}
    try:
        return for_mesh(RandomizationConfig.from_json(d), mesh)
    except (ValueError, TypeError) as e:
        raise OpError("bad_request", f"{field}: {e}", field) from None


def symmetries_arg(args: dict, lm, field: str = "symmetries"):
    """The symmetries the view labels follow (docs/formats.md, the keyloc.symmetries declaration): the request's
    `symmetries` (a declaration object; null: none) if given, else the sidecar next to the mesh on this
    service's disk (keyloc.generate.symmetry.find_declaration), else None."""
    from keyloc.generate.symmetry import (
        SymmetryError,
        as_symmetries,
        find_declaration,
        parse_declaration,
    )

    try:
        if field in args:
            d = args[field]
            if d is not None and not isinstance(d, dict):
                raise OpError(
                    "bad_request", f"{field}: must be a keyloc.symmetries declaration or null", field
                )
            return None if d is None else as_symmetries(parse_declaration(d, where=field))
        return find_declaration(lm)
    except (SymmetryError, ValueError, TypeError) as e:
        raise OpError("bad_request", f"{field}: {e}", field) from None


class ControlOps:
    def __init__(self, state: SceneState) -> None:
        self.state = state
        self._vr_lock = threading.Lock()

    def _mesh(self, args: dict):
        mesh_id = V.get_str(args, "mesh_id")
        with self.state.lock:
            lm = self.state.meshes.get(mesh_id)
        if lm is None:
            raise OpError(
                "bad_request", f"mesh_id: unknown mesh {mesh_id!r}; call load_mesh first", "mesh_id"
            )
        return lm

    def _view_renderer(self, lm, ks, cfg, seed: int, sym=None):
        """One cached ViewRenderer per (mesh, keypoints, randomization, seed, symmetries): the GL context is
        kept."""
        from keyloc.control.pool import ViewRenderer

        sym_key = None if sym is None else json.dumps(sym.transforms_json(), sort_keys=True)
        key = (lm.sha256, ks.sha256, json.dumps(cfg.to_json(), sort_keys=True), int(seed), sym_key)
        with self._vr_lock:
            cur = self.state.extras.get(VIEW_RENDERER_KEY)
            if cur is not None and cur[0] == key:
                return cur[1]
            if cur is not None:
                cur[1].close()
            vr = ViewRenderer(lm.mesh, ks.xyz, cfg, seed, symmetries=sym)
            self.state.extras[VIEW_RENDERER_KEY] = (key, vr)
            return vr

    # ------------------------------------------------------------------------------------------ render_pool

    def render_pool(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        from keyloc.control.pool import PoolSpec, pool_manifest, render_shards
        from keyloc.formats.pool import PoolError, clear_temporaries, n_shards, write_manifest

        lm = self._mesh(args)
        ks = keypoint_set_arg(args, lm)
        cfg = randomization_arg(args, lm.mesh)
        seed = V.get_int(args, "seed", 0, lo=0)
        sym = symmetries_arg(args, lm)
        vr = self._view_renderer(lm, ks, cfg, seed, sym)
        out = args.get("out")
        if out is None:
            start = V.get_int(args, "start", lo=0)
            stop = V.get_int(args, "stop", start + 1, lo=start + 1)
            if stop - start > MAX_INLINE_VIEWS:
                raise OpError(
                    "bad_request",
                    f"stop: at most {MAX_INLINE_VIEWS} views per call without `out`, got {stop - start}",
                    "stop",
                )
            records, bufs = [], {}
            for i in range(start, stop):
                v = vr.view(i)
                records.append(v.record())
                bufs[f"rgba.{i}"] = np.ascontiguousarray(v.rgba)
            return {"views": records, "seed": seed}, bufs
        out = V.get_str(args, "out")
        n_views = V.get_int(args, "n_views", lo=1, hi=10_000_000)
        total = n_shards(n_views)
        shards = args.get("shards")
        if shards is None:
            shards = list(range(total))
        elif not (
            isinstance(shards, list)
            and all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < total for s in shards)
        ):
            raise OpError("bad_request", f"shards: must be a list of shard numbers 0..{total - 1}", "shards")
        spec = PoolSpec(
            lm.sha256,
            lm.units_chosen,
            ks.sha256,
            cfg.to_json(),
            seed,
            None if sym is None else sym.transforms_json(),
        )
        kp_json = ks.to_json()
        try:
            write_manifest(out, pool_manifest(spec, n_views, lm, kp_json, keyloc_version()), kp_json)
        except PoolError as e:
            raise OpError("bad_request", f"out: {e}", "out") from None
        except OSError as e:
            raise OpError("bad_request", f"out: cannot write {out}: {e}", "out") from None
        clear_temporaries(out)
        summary = render_shards(vr, out, shards, n_views)
        summary.update(
            out=out,
            n_views=n_views,
            views_per_s=summary["views"] / summary["seconds"] if summary["seconds"] > 0 else 0.0,
        )
        return summary, {}

    # ------------------------------------------------------------------------------------------ feed

    def feed(self, args: dict, buffers: dict) -> tuple[dict, dict]:
        action = V.get_str(args, "action", "status", choices=("start", "stop", "status"))
        if action == "start":
            nn = V.get_str(args, "nn")
            cur = start_feeder(self.state, nn, V.get_str(args, "name", "") or None)
        else:
            with self.state.lock:
                cur = self.state.extras.get(FEEDER_KEY)
            if action == "stop" and cur is not None:
                cur.stop(timeout=0.5)  # a short op: the feeder finishes its frame in flight on its own
        if cur is None:
            return {"feeding": False, "nn": None}, {}
        return cur.status(), {}


def start_feeder(state: SceneState, nn: str, name: str | None = None):
    """Start (or keep) this service's feeder for the NN service at `nn`."""
    from scene_server.feeder import Feeder

    with state.lock:
        cur = state.extras.get(FEEDER_KEY)
        if cur is not None and cur.alive() and cur.nn_endpoint == nn:
            return cur
        if cur is not None:
            cur.stop(timeout=0.5)
        cur = Feeder(nn, name)
        cur.start()
        state.extras[FEEDER_KEY] = cur
        return cur


def register(svc: Service, state: SceneState) -> None:
    ops = ControlOps(state)
    svc.register("render_pool", ops.render_pool, idempotent=True, long=True)
    svc.register("feed", ops.feed, idempotent=True, long=False)
