"""The scene service: Unity's role in the thesis. It owns meshes and rendering, and serves the three flows' ops:
Generate (load_mesh, render, raycast, project, seed), Control (renders for datasets and streams) and Convert
(solve_pnp, score)."""

from __future__ import annotations

import importlib
import importlib.util

from protocol import keyloc_version
from protocol.service import Service

from .state import SceneState

DEFAULT_BIND = "tcp://127.0.0.1:5555"
# Each flow registers its ops from its own module, in data-flow order.
OP_MODULES = (
    "scene_server.generate.ops",
    "scene_server.control.ops",
    "scene_server.convert.pnp_ops",
    "scene_server.convert.score_ops",
)


def build_service() -> Service:
    state = SceneState()
    svc = Service("scene_server", keyloc_version(), info_extra=lambda: {"meshes": sorted(state.meshes)})
    for name in OP_MODULES:
        if importlib.util.find_spec(name) is None:
            continue  # a flow without ops of its own
        importlib.import_module(name).register(svc, state)
    return svc
