"""Control for robots: posed link meshes for the renderer, and keypoint visibility from the link-id buffer.

Joint origins lie inside the links, so a surface depth test says nothing about them. Instead (DREAM, PK-ROKED):
a keypoint in frame is
- 3 visible when the pixel shows its own link, a link adjacent to it (parent or child), or nothing;
- 2 self-occluded when another link of the robot covers it;
- 1 occluded when a non-robot object covers it;
- 0 outside the image.
The renderer's instance buffer is the link-id buffer: each link mesh is one SceneObject.
"""

from __future__ import annotations

import numpy as np

from keyloc.render.renderer import SceneObject
from keyloc.robot import Robot


def robot_objects(
    robot: Robot, q, meshes: dict[str, list], R_cb: np.ndarray, t_cb: np.ndarray, first_obj_id: int = 1
) -> tuple[list[SceneObject], list[str]]:
    """SceneObjects of every link mesh at joint vector q, camera pose T_cam_base = (R_cb, t_cb).

    Returns (objects, link_of_object): objects[i] belongs to link link_of_object[i].
    """
    T = robot.fk(q)
    T_cb = np.eye(4)
    T_cb[:3, :3] = R_cb
    T_cb[:3, 3] = np.asarray(t_cb, float).ravel()
    objects, owners = [], []
    for link, items in meshes.items():
        for mesh, T_link_mesh in items:
            T_cm = T_cb @ T[link] @ T_link_mesh
            objects.append(SceneObject(mesh, T_cm[:3, :3], T_cm[:3, 3], obj_id=first_obj_id + len(objects)))
            owners.append(link)
    return objects, owners


def keypoint_visibility(
    robot: Robot,
    kp_links: list[str],
    uv: np.ndarray,
    z: np.ndarray,
    instance: np.ndarray,
    link_of_object: list[str],
) -> np.ndarray:
    """Visibility codes (module doc) of link keypoints at pixels uv [N,2] with camera depth z [N].

    `instance` is the renderer's buffer (0 = nothing, i + 1 = objects[i]); objects beyond len(link_of_object)
    are non-robot (distractors, occluders).
    """
    h, w = instance.shape
    vis = np.zeros(len(kp_links), dtype=np.int64)
    for i, (link, (u, v)) in enumerate(zip(kp_links, np.asarray(uv, float))):
        # integer pixel coordinates are pixel centres: the pixel holding (u, v) is (round(u), round(v))
        c, r = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
        if z[i] <= 0 or not (0 <= c < w and 0 <= r < h):
            continue
        k = int(instance[r, c])
        if k == 0:
            vis[i] = 3
        elif k - 1 < len(link_of_object):
            other = link_of_object[k - 1]
            vis[i] = 3 if other == link or robot.adjacent(other, link) else 2
        else:
            vis[i] = 1
    return vis
