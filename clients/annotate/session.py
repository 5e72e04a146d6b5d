"""One annotation session: the mesh on the scene server, the orbit view, the keypoint list and its undo history.

Every method is called from the HTTP handler threads under one lock (the protocol Client is not thread-safe and
one user edits one list). Methods return plain-JSON dicts for the page; problems are raised as `UserError`, whose
message the page shows as it is (a readable sentence, never a stack trace).

Scene server ops used (scene_server/ops_generate.py, PROTOCOL.md): load_mesh once at start (again if the scene
server restarted and forgot the mesh), render on each view change, raycast on click, project to re-draw placed
keypoints with their visibility in each new view, seed for the seeders.
"""

from __future__ import annotations

import base64
import copy
import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from keyloc.keypoints import (
    Keypoint,
    KeypointFileError,
    KeypointSet,
    MeshRef,
    Seeder,
    from_json,
    load_keypoints,
    save_keypoints,
    validate_against_mesh,
)
from keyloc.pixels import VIS_NAMES
from protocol.errors import RemoteError, ServiceTimeout
from protocol.typed import SceneClient

from .paths import PathRefused, confine, display
from .view import OrbitView

log = logging.getLogger("keyloc.annotate")

SEEDERS = ("random", "fps", "orb", "sift", "surf")
# the point sources a seeder run can give (detectors are topped up with fps; surf falls back to doh)
SEEDER_SOURCES = {
    "random": {"random"},
    "fps": {"fps"},
    "orb": {"orb", "fps"},
    "sift": {"sift", "fps"},
    "surf": {"surf", "doh", "fps"},
    "imported": {"imported"},
}
MAX_UNDO = 200
MAX_NAME_CHARS = 64
MAX_KEYPOINTS = 1000
# anti-aliased RGB on a neutral grey, a little brighter than the op's default ambient light
RENDER_OPTIONS = {"antialias": True, "bg_color": [70, 76, 82], "ambient": [0.45, 0.45, 0.45]}


class UserError(Exception):
    """A problem the page shows to the user; `status` is the HTTP status."""

    def __init__(self, message: str, status: int = 400) -> None:
        super().__init__(message)
        self.message = message
        self.status = status


@dataclass
class Point:
    """One keypoint as the page edits it. uv_sent: the click's image (u, v) that raycast received (None for
    seeded or loaded points)."""

    pid: int
    name: str
    xyz: list[float]
    normal: list[float] | None
    source: str
    uv_sent: list[float] | None = None
    link: str | None = None


@dataclass
class Snapshot:
    points: list[Point]
    seeder: dict | None


@dataclass
class Session:
    scene_endpoint: str
    mesh_path: str
    out_path: Path  # the command line's --out (absolute)
    out_arg: str  # --out as typed, the page's default file name
    root: Path  # the folder the command started in; page paths stay inside it
    units: str = "auto"
    force: bool = False  # accept a mesh of implausible size (keyloc.mesh.PLAUSIBLE_DIAMETER_M)
    op_timeout_s: float = 10.0  # render/raycast/project; load_mesh and seed use longer ones
    retries: int = 2
    seed_views: int = 24
    points: list[Point] = field(default_factory=list)
    seeder: dict | None = None
    history: list[Snapshot] = field(default_factory=list)
    mesh: dict | None = None  # load_mesh result
    mesh_error: str | None = None
    view: OrbitView | None = None
    lock: threading.RLock = field(default_factory=threading.RLock)
    _next_pid: int = 0
    _proj: dict = field(default_factory=dict)  # pid -> (uv, vis), valid for _proj_rev
    _proj_rev: int = -1
    _local_mesh: object = None
    _client: SceneClient | None = None

    # ------------------------------------------------------------------------------------------ scene calls

    def client(self) -> SceneClient:
        if self._client is None:
            self._client = SceneClient(self.scene_endpoint, retries=self.retries, name="keyloc-annotate")
        return self._client

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    def _call(self, fn: Callable, /, *, timeout_s: float | None = None, _reloaded: bool = False, **args):
        """One scene op, `fn` its SceneClient method (e.g. SceneClient.render) and args its wire args; a lost
        server or an op error becomes a UserError with a readable message."""
        op = fn.__name__
        try:
            return fn(self.client(), **args, timeout_s=timeout_s or self.op_timeout_s)
        except ServiceTimeout:
            raise UserError(
                f"The scene server at {self.scene_endpoint} does not answer ({op} timed out). Is it running? "
                "Restart it (or keyloc annotate) and press Retry.",
                503,
            ) from None
        except RemoteError as e:
            if (
                not _reloaded
                and e.code == "bad_request"
                and "unknown mesh" in e.message
                and op != "load_mesh"
                and self.mesh is not None
            ):
                # the scene server restarted and lost the mesh: load it again, then repeat the op once
                self._load_mesh()
                args["mesh_id"] = self.mesh["mesh_id"]
                return self._call(fn, timeout_s=timeout_s, _reloaded=True, **args)
            raise UserError(
                f"The scene server refused {op}: {e.message}", 502 if e.code == "internal" else 400
            ) from None

    def _load_mesh(self) -> None:
        try:
            self.mesh = self._call(
                SceneClient.load_mesh,
                path=self.mesh_path,
                units=self.units,
                timeout_s=max(30.0, self.op_timeout_s),
            )
        except UserError as e:
            self.mesh, self.view = None, None
            reason = e.message.removeprefix("The scene server refused load_mesh: ")
            if e.status == 400:  # the op's message names the file and the problem
                self.mesh_error = f"Cannot load the mesh: {reason}"
            else:
                self.mesh_error = f"Cannot load the mesh {self.mesh_path}: {reason}"
            raise UserError(self.mesh_error, e.status) from None
        from keyloc.mesh import size_refusal  # (trimesh loads only once a mesh is in hand)

        refusal = size_refusal(self.mesh_path, float(self.mesh["diameter"]), str(self.mesh["units"]))
        if refusal is not None and not self.force:
            # the same rule as keyloc seed and generate: keypoints clicked on a 1000x mis-scaled mesh are useless
            self.mesh, self.view = None, None
            self.mesh_error = f"Cannot use the mesh: {refusal}"
            raise UserError(self.mesh_error, 400)
        self.mesh_error = None
        if self.view is None:
            self.view = OrbitView.around(np.asarray(self.mesh["bounds"], np.float64))
        self._proj_rev = -1

    def start(self) -> None:
        """Load the mesh; failure is kept in mesh_error for the page (the app still serves it)."""
        with self.lock:
            try:
                self._load_mesh()
            except UserError:
                log.warning(self.mesh_error)

    def _need_mesh(self) -> None:
        if self.mesh is None:
            raise UserError(self.mesh_error or "No mesh is loaded.", 409)

    # ------------------------------------------------------------------------------------------ page state

    def _pose_args(self) -> dict:
        v = self.view
        return {"mesh_id": self.mesh["mesh_id"], "K": v.K.tolist(), "R": v.R.tolist(), "t": v.t.tolist()}

    def _render(self) -> dict:
        v = self.view
        _, bufs = self._call(
            SceneClient.render, **self._pose_args(), width=v.width, height=v.height, options=RENDER_OPTIONS
        )
        rgb = bufs["rgb"]
        ok, png = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
        if not ok:
            raise UserError("could not encode the rendered view as PNG", 500)
        return {
            "src": "data:image/png;base64," + base64.b64encode(png.tobytes()).decode("ascii"),
            "rev": v.rev,
        }

    def _project(self) -> None:
        """Fill the projection cache for points not yet projected in the current view (one project call)."""
        v = self.view
        if self._proj_rev != v.rev:
            self._proj, self._proj_rev = {}, v.rev
        todo = [p for p in self.points if p.pid not in self._proj]
        if not todo:
            return
        res, _ = self._call(
            SceneClient.project,
            **self._pose_args(),
            width=v.width,
            height=v.height,
            points=[p.xyz for p in todo],
        )
        for p, uv, vis in zip(todo, res["uv"], res["vis"]):
            self._proj[p.pid] = (uv, int(vis))

    def state(self, message: str | None = None, image: bool = False, **extra) -> dict:
        """What the page draws: mesh summary, view, keypoints with their projections in this view."""
        out: dict = {
            "mesh": None,
            "mesh_error": self.mesh_error,
            "scene": self.scene_endpoint,
            "out": self.out_arg,
            "root": str(self.root),
            "message": message,
            "can_undo": bool(self.history),
            "seeders": list(SEEDERS),
            **extra,
        }
        if self.mesh is None:
            out["keypoints"] = [self._point_json(p, None) for p in self.points]
            return out
        out["mesh"] = {
            k: self.mesh.get(k)
            for k in ("mesh_id", "path", "units", "n_vertices", "n_faces", "diameter", "warnings", "bounds")
        }
        out["view"] = {**self.view.pose_json(), "rev": self.view.rev}
        if image:
            out["image"] = self._render()
        self._project()
        out["keypoints"] = [self._point_json(p, self._proj.get(p.pid)) for p in self.points]
        return out

    @staticmethod
    def _point_json(p: Point, proj) -> dict:
        d = {
            "id": p.pid,
            "name": p.name,
            "xyz": [repr(float(c)) for c in p.xyz],  # strings: the page shows and exposes the exact float64
            "source": p.source,
            "uv_sent": None if p.uv_sent is None else [repr(float(c)) for c in p.uv_sent],
        }
        if proj is not None:
            uv, vis = proj
            d["uv"] = uv  # projected into the current view; None when behind the camera
            d["vis"] = vis
            d["vis_name"] = VIS_NAMES.get(vis, str(vis))
        return d

    # ------------------------------------------------------------------------------------------ edits

    def _snapshot(self) -> None:
        self.history.append(Snapshot(copy.deepcopy(self.points), copy.deepcopy(self.seeder)))
        del self.history[:-MAX_UNDO]

    def _new_point(self, **kw) -> Point:
        p = Point(pid=self._next_pid, **kw)
        self._next_pid += 1
        return p

    def _free_name(self, taken: set[str] | None = None) -> str:
        taken = {p.name for p in self.points} if taken is None else taken
        i = 0
        while f"kp{i:02d}" in taken:
            i += 1
        return f"kp{i:02d}"

    def _index(self, body: dict) -> int:
        pid = body.get("id")
        for i, p in enumerate(self.points):
            if p.pid == pid:
                return i
        raise UserError(f"no keypoint with id {pid!r}", 404)

    def get(self) -> dict:
        with self.lock:
            if self.mesh is None:
                return self.state()
            return self.state(image=True)

    def retry(self, body: dict | None = None) -> dict:
        """Load the mesh again (after a scene-server problem) and re-render."""
        with self.lock:
            self._load_mesh()
            self._proj_rev = -1
            return self.state("Mesh loaded.", image=True)

    def change_view(self, body: dict) -> dict:
        """body: {"orbit": [du, dv]} (pixels of drag), {"yaw": rad, "pitch": rad}, {"zoom": factor},
        {"pan": [du, dv]} (pixels) or {"reset": true}."""
        with self.lock:
            self._need_mesh()
            v = self.view
            try:
                if body.get("reset"):
                    self.view = OrbitView.around(np.asarray(self.mesh["bounds"], np.float64))
                    self.view.rev = v.rev + 1
                elif "orbit" in body:
                    du, dv = _pair(body["orbit"], "orbit")
                    v.orbit_pixels(du, dv)
                elif "yaw" in body or "pitch" in body:
                    v.orbit(_num(body.get("yaw", 0.0), "yaw"), _num(body.get("pitch", 0.0), "pitch"))
                elif "zoom" in body:
                    factor = _num(body["zoom"], "zoom")
                    if not 0.01 <= factor <= 100:
                        raise UserError("zoom: the factor must be between 0.01 and 100")
                    v.zoom(factor)
                elif "pan" in body:
                    du, dv = _pair(body["pan"], "pan")
                    v.pan_pixels(du, dv)
                else:
                    raise UserError("view: give one of orbit, yaw/pitch, zoom, pan or reset")
            except (TypeError, ValueError) as e:
                raise UserError(f"view: {e}") from None
            return self.state(image=True)

    def click(self, body: dict) -> dict:
        """Raycast at image pixel (u, v) of the current view; add the hit as a keypoint, or say it missed."""
        with self.lock:
            self._need_mesh()
            u, v = _num(body.get("u"), "u"), _num(body.get("v"), "v")
            if body.get("rev") is not None and body["rev"] != self.view.rev:
                raise UserError(
                    "The view changed before the click arrived; click again on the new view.", 409
                )
            if len(self.points) >= MAX_KEYPOINTS:
                raise UserError(f"at most {MAX_KEYPOINTS} keypoints")
            res, _ = self._call(SceneClient.raycast, **self._pose_args(), uv=[u, v])
            if not res["hit"]:
                return self.state(
                    f"No surface at (u, v) = ({u:.2f}, {v:.2f}): the click is off the object. Nothing was added.",
                    miss=True,
                    click={"u": repr(u), "v": repr(v)},
                )
            self._snapshot()
            p = self._new_point(
                name=self._free_name(),
                xyz=[float(c) for c in res["xyz"]],
                normal=res["normal"],
                source="manual",
                uv_sent=[u, v],
            )
            self.points.append(p)
            x, y, z = p.xyz
            return self.state(
                f"Added {p.name} at ({x:.4f}, {y:.4f}, {z:.4f}) m.",
                miss=False,
                added=p.pid,
                click={"u": repr(u), "v": repr(v)},
            )

    def rename(self, body: dict) -> dict:
        with self.lock:
            i = self._index(body)
            name = body.get("name")
            if not isinstance(name, str) or not name.strip():
                raise UserError("rename: the name must be a non-empty string")
            name = name.strip()
            if len(name) > MAX_NAME_CHARS or any(ord(c) < 32 for c in name):
                raise UserError(f"rename: at most {MAX_NAME_CHARS} printable characters")
            if any(p.name == name for j, p in enumerate(self.points) if j != i):
                raise UserError(f"rename: another keypoint is already called {name!r}")
            old = self.points[i].name
            if name != old:
                self._snapshot()
                self.points[i].name = name
            return self.state(f"Renamed {old} to {name}.")

    def delete(self, body: dict) -> dict:
        with self.lock:
            i = self._index(body)
            self._snapshot()
            p = self.points.pop(i)
            return self.state(f"Deleted {p.name}.")

    def undo(self, body: dict | None = None) -> dict:
        with self.lock:
            if not self.history:
                raise UserError("Nothing to undo.", 409)
            snap = self.history.pop()
            self.points, self.seeder = snap.points, snap.seeder
            return self.state("Undone.")

    def clear(self, body: dict | None = None) -> dict:
        with self.lock:
            if self.points:
                self._snapshot()
                self.points = []
            return self.state("Cleared all keypoints.")

    def seed(self, body: dict) -> dict:
        """Run a seeder on the scene server: {"method", "n", "seed"?, "views"?, "min_spacing_m"?, "mode"?}.
        mode "replace" (default) swaps the list for the result, "append" adds it (renaming clashing names)."""
        with self.lock:
            self._need_mesh()
            method = body.get("method")
            if method not in SEEDERS:
                raise UserError(f"seed: method must be one of {', '.join(SEEDERS)}")
            n = _int(body.get("n", 10), "n", 1, MAX_KEYPOINTS)
            args = {
                "mesh_id": self.mesh["mesh_id"],
                "method": method,
                "n": n,
                "seed": _int(body.get("seed", 0), "seed", 0, 2**31 - 1),
                "views": _int(body.get("views", self.seed_views), "views", 1, 500),
            }
            if body.get("min_spacing_m") not in (None, ""):
                args["min_spacing_m"] = _num(body["min_spacing_m"], "min_spacing_m")
                if args["min_spacing_m"] <= 0:
                    raise UserError("seed: min_spacing_m must be positive")
            mode = body.get("mode", "replace")
            if mode not in ("replace", "append"):
                raise UserError("seed: mode must be replace or append")
            res = self._call(SceneClient.seed, **args, timeout_s=300.0)
            kps = res["keypoints"]["keypoints"]
            self._snapshot()
            if mode == "replace":
                self.points = []
            taken = {p.name for p in self.points}
            for k in kps:
                name = k["name"] if k["name"] not in taken else self._free_name(taken)
                taken.add(name)
                self.points.append(
                    self._new_point(
                        name=name,
                        xyz=[float(c) for c in k["xyz"]],
                        normal=k.get("normal"),
                        source=k["source"],
                    )
                )
            self.seeder = res["keypoints"].get("seeder")
            warn = " ".join(res.get("warnings") or [])
            return self.state(f"{method}: {len(kps)} keypoints seeded ({mode}). {warn}".strip())

    # ------------------------------------------------------------------------------------------ files

    def _keypoint_set(self) -> KeypointSet:
        if not self.points:
            raise UserError("Nothing to save: place or seed at least one keypoint first.")
        sources = {p.source for p in self.points}
        seeder = None
        if self.seeder and sources & SEEDER_SOURCES.get(self.seeder.get("method"), set()):
            seeder = Seeder(
                **{k: self.seeder.get(k) for k in ("method", "seed", "n", "views", "min_spacing_m")}
            )
        elif sources == {"manual"}:
            seeder = Seeder(method="manual", n=len(self.points))
        ks = KeypointSet(
            mesh=MeshRef(
                path=self.mesh["path"], sha256=self.mesh["sha256"], scale_to_m=float(self.mesh["scale_to_m"])
            ),
            keypoints=[Keypoint(p.name, list(p.xyz), p.normal, p.source, p.link) for p in self.points],
            seeder=seeder,
        )
        try:
            return from_json(ks.to_json())  # the same checks a later loader applies
        except KeypointFileError as e:
            raise UserError(f"The keypoint set is not valid: {e}") from None

    def _page_path(self, body: dict) -> Path:
        raw = body.get("path") or self.out_arg
        try:
            return confine(self.root, raw, {self.out_arg: self.out_path})
        except PathRefused as e:
            raise UserError(f"Refused: {e}", 403) from None

    def save(self, body: dict) -> dict:
        """Write the keypoint set atomically (tmp file, then os.replace) to body["path"] or --out."""
        with self.lock:
            self._need_mesh()
            path = self._page_path(body)
            ks = self._keypoint_set()
            if not path.parent.is_dir():
                raise UserError(f"Cannot save: the folder {path.parent} does not exist.")
            try:
                save_keypoints(ks, path)
            except OSError as e:
                raise UserError(f"Cannot save {display(self.root, path)}: {e.strerror or e}") from None
            return self.state(
                f"Saved {len(ks.keypoints)} keypoints to {display(self.root, path)} (sha256 {ks.sha256[:12]}…).",
                saved=str(path),
                sha256=ks.sha256,
            )

    def _local_loaded_mesh(self):
        """The mesh loaded in this process, for the loader's on-surface check (None where the file is not here)."""
        if self._local_mesh is None:
            from keyloc.mesh import MeshLoadError, load_mesh

            try:
                self._local_mesh = load_mesh(self.mesh_path, units=self.mesh["units"])
            except MeshLoadError:
                self._local_mesh = False
        return self._local_mesh or None

    def load(self, body: dict) -> dict:
        """Load a keypoint-set file (validated against the mesh: hash, scale, on-surface) into the list."""
        with self.lock:
            self._need_mesh()
            path = self._page_path(body)
            if not path.is_file():
                raise UserError(f"Cannot load {display(self.root, path)}: no such file.", 404)
            if path.stat().st_size > 64 * 1024 * 1024:
                raise UserError("Cannot load: the file is larger than 64 MiB.", 413)
            try:
                ks = load_keypoints(path)
                local = self._local_loaded_mesh()
                if local is not None:
                    validate_against_mesh(ks, local)
                elif ks.mesh.sha256 != self.mesh["sha256"]:
                    raise KeypointFileError("the file was made for another mesh (sha256 differs)")
            except KeypointFileError as e:
                raise UserError(f"Cannot load {display(self.root, path)}: {e}") from None
            self._snapshot()
            self.points = [
                self._new_point(name=k.name, xyz=list(k.xyz), normal=k.normal, source=k.source, link=k.link)
                for k in ks.keypoints
            ]
            self.seeder = None if ks.seeder is None else dict(ks.seeder.__dict__)
            return self.state(f"Loaded {len(ks.keypoints)} keypoints from {display(self.root, path)}.")


def _num(x, name: str) -> float:
    if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
        raise UserError(f"{name}: must be a finite number")
    return float(x)


def _int(x, name: str, lo: int, hi: int) -> int:
    if isinstance(x, bool) or not isinstance(x, int) or not lo <= x <= hi:
        raise UserError(f"{name}: must be an integer in [{lo}, {hi}]")
    return x


def _pair(x, name: str) -> tuple[float, float]:
    if not isinstance(x, list) or len(x) != 2:
        raise UserError(f"{name}: must be [du, dv]")
    return _num(x[0], name), _num(x[1], name)
