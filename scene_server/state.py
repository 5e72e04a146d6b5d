"""What the scene service keeps between requests: loaded meshes and per-flow extras."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field


@dataclass
class SceneState:
    # mesh_id -> the Generate flow's loaded-mesh object (see keyloc/mesh.py)
    meshes: dict[str, object] = field(default_factory=dict)
    # anything else a flow needs to keep (a renderer, caches), keyed by the flow's own names
    extras: dict[str, object] = field(default_factory=dict)
    # handlers run on the socket thread or on the long-op worker thread; both take this lock
    lock: threading.RLock = field(default_factory=threading.RLock)
