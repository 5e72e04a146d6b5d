"""The shader sums a frame's lights in the order of pyrender's node sets: that order must be the frame's own, not
the memory addresses of the nodes (with id-based hashes, 3-4 of 600 LM-O duck pool views rendered twice in one
process differed by a grey level on a pixel or two)."""

from __future__ import annotations

import numpy as np
import trimesh

from keyloc.pixels import intrinsics
from keyloc.render.renderer import Light, Renderer, SceneObject


def test_the_lights_are_iterated_in_the_frames_order_whatever_their_addresses():
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    lights = [
        Light(kind="directional", direction=[0.3, 0.2, 1.0], intensity=1.0),
        Light(kind="point", position=[0.2, -0.1, 0.0], intensity=2.0),
        Light(kind="spot", position=[-0.2, 0.1, 0.0], direction=[0.2, -0.1, 1.0], intensity=3.0),
        Light(kind="directional", direction=[-0.3, 0.1, 1.0], intensity=4.0),
        Light(kind="point", position=[0.0, 0.3, 0.1], intensity=5.0),
    ]
    r = Renderer(64, 48)
    try:
        obj = [SceneObject(box, np.eye(3), np.array([0.0, 0.0, 0.5]))]
        meshes = [r._pyrender_mesh(o.mesh) for o in obj]
        orders = set()
        for _ in range(20):
            junk = [
                object() for _ in range(np.random.default_rng(len(orders)).integers(1, 50))
            ]  # move addresses
            scene, _ = r._scene(
                obj, intrinsics(60.0, 60.0, 31.5, 23.5), meshes, [0, 0, 0, 0], [0.1] * 3, lights
            )
            orders.add(tuple(n.light.intensity for n in scene.light_nodes))
            del junk
        assert orders == {(1.0, 2.0, 3.0, 4.0, 5.0)}
    finally:
        r.close()
