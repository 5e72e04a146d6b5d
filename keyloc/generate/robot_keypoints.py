"""Keypoints attached to robot links: the distinct joint origins, as DREAM and PK-ROKED use them.

Each keypoint names its link and its position in that link's frame (for a joint origin, the link frame's
origin, [0, 0, 0]). Links whose frames coincide in every configuration (for the Panda: link1 = link2,
link5 = link6, link8 = hand) give one keypoint, kept on the most distal link of the group, which yields DREAM's
Panda set link0, link2, link3, link4, link6, link7, hand.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from keyloc.pixels import MM_PER_M
from keyloc.robot import Robot

MIN_SEPARATION_M = 1e-3


@dataclass(frozen=True)
class LinkKeypoint:
    name: str
    link: str
    xyz: np.ndarray  # in the link's frame, metres


def sample_configurations(robot: Robot, n: int, seed: int = 0) -> np.ndarray:
    """n joint vectors uniform within the limits (continuous joints in [-pi, pi])."""
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(robot.lower), robot.lower, -np.pi)
    hi = np.where(np.isfinite(robot.upper), robot.upper, np.pi)
    return rng.uniform(lo, hi, size=(n, len(robot.joint_names)))


def chain_links(robot: Robot, tip: str) -> list[str]:
    """Links from the base to `tip`, in order."""
    out = [tip]
    while robot.parent_of.get(out[-1]) is not None:
        out.append(robot.parent_of[out[-1]])
    return out[::-1]


def joint_origin_keypoints(
    robot: Robot, tip: str, n_configs: int = 64, seed: int = 0, min_separation_m: float = MIN_SEPARATION_M
) -> list[LinkKeypoint]:
    """The distinct link-frame origins from the base to `tip`.

    Coincidence is decided over `n_configs` sampled configurations: two origins closer than `min_separation_m`
    in every one of them are one point. Afterwards no two keypoints may come closer than `min_separation_m` in
    any sampled configuration (ValueError otherwise).
    """
    links = chain_links(robot, tip)
    qs = sample_configurations(robot, n_configs, seed)
    pos = np.stack([[robot.fk(q)[link][:3, 3] for link in links] for q in qs])  # [C, L, 3]
    keep: list[int] = []
    for i in range(len(links)):
        # a link whose origin always coincides with the next one's is merged into the more distal link
        if i + 1 < len(links):
            d = np.linalg.norm(pos[:, i] - pos[:, i + 1], axis=-1)
            if np.all(d < min_separation_m):
                continue
        keep.append(i)
    kps = [LinkKeypoint(links[i], links[i], np.zeros(3)) for i in keep]
    sub = pos[:, keep]
    for a in range(len(keep)):
        for b in range(a + 1, len(keep)):
            dmin = np.linalg.norm(sub[:, a] - sub[:, b], axis=-1).min()
            if dmin < min_separation_m:
                raise ValueError(
                    f"keypoints on {links[keep[a]]} and {links[keep[b]]} come within {dmin * MM_PER_M:.2f} mm"
                )
    return kps


def seed_link_keypoints(
    robot: Robot,
    method: str,
    n_per_link: int,
    links: list[str] | None = None,
    seed: int = 0,
    views: int = 24,
    kind: str = "collision",
) -> list[LinkKeypoint]:
    """Surface keypoints seeded per link: the rigid seeders (keyloc/generate/seed.py) run on each link's
    mesh (its geometries assembled in the link frame), so xyz comes out in that link's frame.

    Names are "<link>/<method><j>". `links` defaults to every link with geometry.
    """
    import trimesh

    from keyloc.generate.seed import seed_keypoints
    from keyloc.mesh import LoadedMesh, exact_diameter

    meshes = robot.link_meshes(kind)
    out: list[LinkKeypoint] = []
    for i, link in enumerate(links or list(meshes)):
        if link not in meshes:
            raise ValueError(f"link {link!r} has no {kind} geometry")
        parts = []
        for m, T in meshes[link]:
            m = m.copy()
            m.apply_transform(T)
            parts.append(m)
        mesh = trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]
        loaded = LoadedMesh(
            mesh=mesh,
            path=f"{robot.urdf_path}#{link}",
            sha256="",
            scale_to_m=1.0,
            units_chosen="m",
            n_vertices=len(mesh.vertices),
            n_faces=len(mesh.faces),
            bounds=np.asarray(mesh.bounds),
            diameter=exact_diameter(np.asarray(mesh.vertices)),
        )
        ks = seed_keypoints(loaded, method, n_per_link, seed=seed + i, views=views)
        for j, k in enumerate(ks.keypoints):
            out.append(LinkKeypoint(f"{link}/{method}{j:02d}", link, np.asarray(k.xyz, dtype=np.float64)))
    return out


def keypoint_set(robot: Robot, kps: list[LinkKeypoint], urdf_sha256: str):
    """The keyloc.keypoints v1 set for link keypoints: xyz in each keypoint's link frame, `link` set."""
    from keyloc.keypoints import Keypoint, KeypointSet, MeshRef, Seeder

    return KeypointSet(
        mesh=MeshRef(path=str(robot.urdf_path), sha256=urdf_sha256, scale_to_m=1.0),
        keypoints=[Keypoint(k.name, [float(v) for v in k.xyz], None, "imported", k.link) for k in kps],
        seeder=Seeder(method="joint_origins", n=len(kps), min_spacing_m=MIN_SEPARATION_M),
        frame="link",
    )


def urdf_sha256(path) -> str:
    """sha256 of the URDF file's bytes (the keypoint file's mesh.sha256 for a robot)."""
    import hashlib
    from pathlib import Path

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def load_link_keypoints(path):
    """Read a robot keypoint-set file (`"frame": "link"`, every keypoint with a `link`).

    The Generate flow's reader (keypoints_file.from_json) checks format, version, units and the canonical hash
    but accepts only `"frame": "mesh"`; this reader runs it on the same document with the frame set aside, then
    requires a link on every keypoint. Returns (KeypointSet, [LinkKeypoint]); mesh.path is the URDF.
    Raises KeypointFileError (a ValueError).
    """
    import json
    from pathlib import Path

    from keyloc.keypoints import KeypointFileError, from_json

    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise KeypointFileError(f"{path}: cannot read JSON: {e}") from None
    if not isinstance(d, dict) or d.get("frame") != "link":
        raise KeypointFileError(f'{path}: a robot keypoint set has "frame": "link", got {d.get("frame")!r}')
    ks = from_json({**d, "frame": "mesh"})
    ks.frame = "link"
    missing = [k.name for k in ks.keypoints if not k.link]
    if missing:
        raise KeypointFileError(f"{path}: keypoints {missing} name no link")
    return ks, [LinkKeypoint(k.name, k.link, np.asarray(k.xyz, np.float64)) for k in ks.keypoints]
