"""The scene service: Unity's role in the thesis. It owns meshes and rendering, and serves the three flows' ops:
Generate (load_mesh, render, raycast, project, seed), Control (render_pool, feed: the renders that training
consumes) and Convert (solve_pnp, score).

`KEYLOC_FEED=tcp://HOST:PORT` makes the service feed that NN service from its start (the feed op with action
"start"): how docker compose's scaled `scene` services join a stream without being named by the client.
"""

from __future__ import annotations

import os

from protocol import keyloc_version
from protocol.service import Service
from scene_server import ops_control as control_ops
from scene_server import ops_convert as pnp_ops
from scene_server import ops_generate as generate_ops
from scene_server import ops_score as score_ops
from scene_server.state import SceneState

DEFAULT_BIND = "tcp://127.0.0.1:5555"
# Each flow registers its ops from its own module, in data-flow order.
OP_MODULES = (generate_ops, control_ops, pnp_ops, score_ops)


def build_service() -> Service:
    state = SceneState()
    svc = Service("scene_server", keyloc_version(), info_extra=lambda: {"meshes": sorted(state.meshes)})
    for module in OP_MODULES:
        module.register(svc, state)
    feed = os.environ.get("KEYLOC_FEED")
    if feed:
        control_ops.start_feeder(state, feed, os.environ.get("KEYLOC_FEED_NAME") or None)
    return svc
