"""keyloc pool --mesh M --keypoints kp.json -n N --out POOL [--seed S] [--workers W | --scene EP [EP ...]]

Renders a view pool (keyloc/formats/pool.py): N object-only views with exact ground truth, which
training composites onto new backgrounds again and again (render once, composite many). The scene services do
the rendering (`render_pool`, one shard of 64 views per call); with --scene, the running services at those
endpoints share the shards (they must all see --out, e.g. on a shared folder), otherwise --workers services are
started on loopback (one per core is right: each renders with one thread). A killed run resumes when the same
command is run again, and gives the same bytes as an unbroken one; a larger -n extends the pool.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from clients import args as cli

SHARDS_PER_CALL = 2


def add_parser(subparsers) -> None:
    summary = "render a view pool (object-only views with ground truth) through the scene services"
    p = cli.add_command(subparsers, "pool", summary, __doc__)
    p.add_argument("--mesh", required=True, help="CAD model (.obj .ply .glb .gltf .stl)")
    p.add_argument("--keypoints", required=True, help="keypoint-set file (keyloc.keypoints JSON)")
    p.add_argument("-n", type=int, required=True, help="number of views")
    p.add_argument("--out", required=True, help="pool folder (created; resumed if it holds this pool)")
    p.add_argument("--seed", type=int, default=0)
    cli.add_units(p, "mesh units")
    p.add_argument("--config", default=None, help="JSON file with RandomizationConfig fields")
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--workers", type=int, default=2, help="scene services to start (default 2)")
    p.add_argument("--scene", nargs="+", default=None, help="endpoints of running scene services")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


class PoolRenderError(RuntimeError):
    """The pool cannot be rendered as asked."""


def render_pool(
    mesh: str,
    keypoints: str,
    n: int,
    out: str,
    *,
    seed: int = 0,
    config=None,
    units: str = "auto",
    workers: int = 2,
    scene: list[str] | None = None,
    progress: bool = True,
) -> dict:
    """Render (or resume, or extend) the pool through scene services; returns a summary dict."""
    from clients.services import start
    from keyloc.control.generate import load_keypoints_file
    from keyloc.control.pool import pending_shards
    from keyloc.control.randomize import RandomizationConfig, for_mesh
    from keyloc.mesh import load_mesh

    if n < 1:
        raise PoolRenderError("-n must be >= 1")
    lm = load_mesh(mesh, units)
    kp_json, _ = load_keypoints_file(keypoints, lm)
    cfg = for_mesh(config or RandomizationConfig(), lm.mesh)
    out_p = Path(out).resolve()
    n = _pool_size(out_p, out, n, lm, kp_json, cfg, seed)
    pending = pending_shards(out_p, n)
    args_base = {
        "keypoints": kp_json,
        "config": cfg.to_json(),
        "seed": int(seed),
        "out": str(out_p),
        "n_views": int(n),
    }
    started = []
    t0 = time.monotonic()
    try:
        eps = list(scene or [])
        if not eps:
            for _ in range(max(1, workers)):
                s = start("scene_server")
                started.append(s)
                eps.append(s.endpoint)
        shared = _render_shards(eps, pending, mesh, lm.units_chosen, args_base, progress)
    finally:
        for s in started:
            s.stop()
    left = pending_shards(out_p, n)
    if left:
        raise PoolRenderError(
            f"{len(left)} shard(s) not rendered: "
            f"{'; '.join(dict.fromkeys(shared.errors)) or 'no scene service finished them'}; "
            "rerun the command to resume"
        )
    elapsed = time.monotonic() - t0
    done_views = shared.done_views
    return {
        "out": str(out_p),
        "n_views": n,
        "rendered": done_views,
        "resumed_from": n - done_views,
        "seconds": elapsed,
        "views_per_s": done_views / elapsed if elapsed > 0 and done_views else 0.0,
        "services": len(started) or len(scene or []),
    }


def _pool_size(out_p: Path, out: str, n: int, lm, kp_json: dict, cfg, seed: int) -> int:
    """The number of views to render into out_p: n, or the pool already there if it is larger. A pool there
    must be this one (same mesh, keypoints, randomization and seed); raises PoolRenderError for another pool,
    a file, or a non-empty folder without a pool (other than one being created: keyloc.formats.pool)."""
    from keyloc.control.pool import PoolSpec
    from keyloc.formats.pool import PoolError, is_creation_file, read_manifest

    if out_p.exists() and not out_p.is_dir():
        raise PoolRenderError(f"--out {out}: exists and is not a folder")
    if (out_p / "manifest.json").exists():
        try:
            old = read_manifest(out_p)
        except PoolError as e:
            raise PoolRenderError(str(e)) from None
        ident = PoolSpec(lm.sha256, lm.units_chosen, kp_json["sha256"], cfg.to_json(), int(seed)).identity()
        diff = sorted(k for k in ident if (old.get("identity") or {}).get(k) != ident[k])
        if diff:
            raise PoolRenderError(
                f"{out} holds another pool (differs in: {', '.join(diff)}); choose another --out or delete it"
            )
        return max(n, int(old.get("n_views", 0)))
    # a pool being created there (by another run now, or a killed one) the scene services check themselves
    if out_p.is_dir() and any(not is_creation_file(p.name) for p in out_p.iterdir()):
        raise PoolRenderError(
            f"--out {out}: the folder is not empty and holds no pool; choose an empty or new one"
        )
    return n


@dataclass
class _Shards:
    """The shard queue the serving threads share, and what they report back (under lock)."""

    work: queue.Queue  # lists of at most SHARDS_PER_CALL shard indices
    bar: object | None  # tqdm progress bar (shards), or None
    lock: threading.Lock = field(default_factory=threading.Lock)
    # set once the first service created the pool (or failed to): the others take shards only then
    created: threading.Event = field(default_factory=threading.Event)
    done_views: int = 0
    errors: list[str] = field(default_factory=list)


def _render_shards(
    eps: list[str], pending: list, mesh: str, units: str, args_base: dict, progress: bool
) -> _Shards:
    """Render the pending shards on the scene services at eps, one thread each, SHARDS_PER_CALL shards a
    call; a service that stops answering hands its shards back to the others. The first service creates the
    pool (its manifest) before any shard is handed out."""
    work: queue.Queue = queue.Queue()
    for i in range(0, len(pending), SHARDS_PER_CALL):
        work.put(pending[i : i + SHARDS_PER_CALL])
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(pending), unit="shard", desc="pool", file=sys.stderr, dynamic_ncols=True)
    shared = _Shards(work, bar)
    threads = [
        threading.Thread(target=_serve, args=(ep, shared, mesh, units, args_base, i == 0), daemon=True)
        for i, ep in enumerate(eps)
    ]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    if bar is not None:
        bar.close()
    return shared


def _serve(ep: str, shared: _Shards, mesh: str, units: str, args_base: dict, create: bool) -> None:
    """One thread: load the mesh on the scene service at ep, then render shards from the queue until it is
    empty or the service stops answering. With `create`, first create the pool (`shards: []`), which the
    other threads wait for; a pool that cannot be created there is then each service's own error to report."""
    from protocol.errors import RemoteError, ServiceTimeout
    from protocol.typed import SceneClient

    c = SceneClient(ep, name="keyloc-pool")
    try:
        res = c.load_mesh(path=str(Path(mesh).resolve()), units=units, timeout_s=120)
        if create:
            try:
                c.render_pool(**args_base, mesh_id=res["mesh_id"], shards=[], timeout_s=600, wait_busy_s=600)
            finally:
                shared.created.set()
        else:
            shared.created.wait()
        while True:
            try:
                shards = shared.work.get_nowait()
            except queue.Empty:
                return
            try:
                r, _ = c.render_pool(
                    **args_base, mesh_id=res["mesh_id"], shards=shards, timeout_s=600, wait_busy_s=600
                )
            except ServiceTimeout as e:
                shared.work.put(shards)  # another service takes them
                with shared.lock:
                    shared.errors.append(f"the scene service at {ep} stopped answering ({e})")
                return
            with shared.lock:
                shared.done_views += r["views"]
                if shared.bar is not None:
                    shared.bar.update(len(shards))
    except (RemoteError, ServiceTimeout) as e:
        with shared.lock:
            shared.errors.append(f"{ep}: {e}")
    finally:
        if create:
            shared.created.set()  # (a failed load_mesh)
        c.close()


def run(args) -> int:
    from keyloc.control.generate import GenerateError, config_from_file

    try:
        cfg = config_from_file(args.config, width=args.width, height=args.height)
        summary = render_pool(
            args.mesh,
            args.keypoints,
            args.n,
            args.out,
            seed=args.seed,
            config=cfg,
            units=args.units,
            workers=args.workers,
            scene=args.scene,
            progress=not args.no_progress,
        )
    except (PoolRenderError, GenerateError, ValueError, FileNotFoundError, RuntimeError) as e:
        print(f"keyloc pool: error: {e}", file=sys.stderr)
        return 2
    print(
        f"wrote a pool of {summary['n_views']} views to {summary['out']} "
        f"({summary['rendered']} rendered now at {summary['views_per_s']:.1f} views/s)"
    )
    return 0


def main(argv=None) -> int:
    """`python -m clients.cmd_pool ...` = `keyloc pool ...`."""
    from clients.cli import main as keyloc_main

    return keyloc_main(["pool", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
