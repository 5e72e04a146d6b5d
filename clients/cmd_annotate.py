"""`keyloc annotate`: the web annotation form. Click keypoints on rendered views of a mesh, save a keypoint set.

    keyloc annotate --mesh M --out kp.json [--port 8765] [--host 127.0.0.1] [--scene EP] [--units auto|m|cm|mm] [--force]
                    [--no-browser]

Without --scene, a scene server is started on loopback for the session and stopped at exit. Page paths (load,
save) are confined to the folder the command started in; --out itself may lie anywhere.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import sys
import threading
import webbrowser
from pathlib import Path

from clients import args as cli
from clients.annotate.server import make_server
from clients.annotate.session import Session
from clients.services import services


def add_parser(subparsers) -> None:
    summary = "web form: click keypoints on rendered views, raycast them to 3D, save a keypoint-set file"
    p = cli.add_command(subparsers, "annotate", summary, __doc__)
    p.add_argument("--mesh", required=True, help="CAD mesh (.obj/.ply/.glb/.gltf/.stl)")
    cli.add_out(p, "keypoint-set file that Save writes (keyloc.keypoints v1 JSON)")
    p.add_argument("--port", type=int, default=8765, help="HTTP port (default 8765; 0 picks a free one)")
    p.add_argument("--host", default="127.0.0.1", help="HTTP bind address (default 127.0.0.1, loopback only)")
    cli.add_endpoints(p, nn=False)
    cli.add_units(p, "mesh file units (default auto)")
    p.add_argument("--no-browser", action="store_true", help="do not open a web browser")
    cli.add_force(
        p, "accept a mesh whose size is implausible for its --units (1 mm - 20 m; almost always wrong units)"
    )
    p.set_defaults(func=run)


def run(args) -> int:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    root = Path.cwd().resolve()
    out_path = Path(args.out).expanduser().resolve()
    if not out_path.parent.is_dir():
        print(f"annotate: the folder of --out ({out_path.parent}) does not exist", file=sys.stderr)
        return 2
    # docker stop sends SIGTERM: leave through the same path as Ctrl-C, so that a started scene server stops too
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _interrupt)
    # A given --scene is not pinged first: if it does not answer, the page says so (and Retry tries again).
    scene_ctx = contextlib.nullcontext((args.scene, "")) if args.scene else services(need=("scene",))
    try:
        with scene_ctx as (scene_ep, _):
            session = Session(
                scene_endpoint=scene_ep,
                mesh_path=args.mesh,
                out_path=out_path,
                out_arg=args.out,
                root=root,
                units=args.units,
                force=args.force,
            )
            print(
                f"annotate: scene server {scene_ep}"
                + ("" if args.scene else " (started here; stops at exit)")
            )
            session.start()
            if session.mesh is not None:
                m = session.mesh
                print(
                    f"annotate: mesh {m['path']}: {m['n_vertices']} vertices, {m['n_faces']} faces, units {m['units']}"
                )
                for w in m.get("warnings") or []:
                    print(f"annotate: warning: {w}")
            else:
                print(
                    f"annotate: {session.mesh_error} (the page shows this; fix it and press Retry)",
                    file=sys.stderr,
                )
            try:
                server = make_server(session, args.host, args.port)
            except OSError as e:
                print(
                    f"annotate: cannot listen on {args.host}:{args.port}: {e.strerror or e}", file=sys.stderr
                )
                return 2
            url = server.url
            print(f"annotate: open {url}  (Save writes {out_path}; Ctrl-C stops)", flush=True)
            if not args.no_browser:
                threading.Timer(0.3, lambda: webbrowser.open(url)).start()
            try:
                server.serve_forever()
            except KeyboardInterrupt:
                pass
            finally:
                server.server_close()
                session.close()
            print(
                f"annotate: stopped; the keypoint file is {out_path}"
                + ("" if out_path.exists() else " (not saved)")
            )
    except (RuntimeError, OSError) as e:  # the loopback scene server did not start
        print(f"annotate: {e}", file=sys.stderr)
        return 1
    return 0


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt
