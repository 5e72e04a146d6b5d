"""keyloc's wheel, installed, renders: built from the working tree, installed `--no-deps` into a fresh venv laid
over the project's environment (so torch is not installed again), then `keyloc --version`, `keyloc seed`, one
render of the bundled object and a scene_server ping run from a temp folder, with the checkout off sys.path.

The venv: where the project's packages live in the base interpreter (Docker), it is a `--system-site-packages`
venv. Where they live in a venv (`.venv`, as `make setup` makes them), `--system-site-packages` would expose the
base interpreter instead (here numpy 2.4.6 and pip 23, not the project's pins). So a .pth file puts the
project's site-packages under the new venv's, which is the same layering. The .pth adds the folders only:
the .pth files inside them (the editable install's path hook into the checkout) are not run.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import site
import subprocess
import sys
import sysconfig
import tarfile
from pathlib import Path

import pytest

from tests.conftest import REPO

PY_DIR = f"python{sys.version_info.major}.{sys.version_info.minor}"

RENDER_SCRIPT = r"""
import json, sys
import numpy as np
import clients, nn_server, protocol, pyrender, scene_server
from keyloc.assets import default_camera_path, default_object_path
from keyloc.camera import load_camera, project
from keyloc.mesh import load_mesh
from keyloc.render.renderer import Renderer, SceneObject

lm = load_mesh(default_object_path())
cam = load_camera(default_camera_path())
R = np.array([[1.0, 0, 0], [0, np.cos(0.5), -np.sin(0.5)], [0, np.sin(0.5), np.cos(0.5)]])
t = np.array([0.0, 0.0, 3.0 * lm.diameter])
renderer = Renderer(cam.width, cam.height)
res = renderer.render([SceneObject(lm.mesh, R, t)], cam.K)
renderer.close()
uv, _ = project(np.asarray(lm.mesh.vertices), cam.K, R, t)
rows, cols = np.nonzero(res.instance == 1)
print(json.dumps({
    "modules": {m.__name__: m.__file__ for m in (clients, nn_server, protocol, pyrender, scene_server)},
    "sys_path": sys.path,
    "pyrender_version": pyrender.__version__,
    "mask_px": int(rows.size),
    "mask_box": [int(cols.min()), int(rows.min()), int(cols.max()), int(rows.max())],
    "vertex_box": [float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()), float(uv[:, 1].max())],
    "depth_range": [float(res.depth[res.depth > 0].min()), float(res.depth.max())],
    "t_z": float(t[2]), "radius": float(lm.diameter / 2),
    "rgb_std": float(res.rgb[rows, cols].std()),
}))
"""

REQUIREMENTS_SCRIPT = r"""
import json
from importlib.metadata import PackageNotFoundError, distribution, version
from packaging.requirements import Requirement
dist = distribution("keyloc")
unmet = []
for text in dist.requires or []:
    req = Requirement(text)
    if req.marker is not None and not req.marker.evaluate({"extra": ""}):
        continue
    try:
        have = version(req.name)
    except PackageNotFoundError:
        unmet.append(f"{req} (not installed)")
        continue
    if not req.specifier.contains(have, prereleases=True):
        unmet.append(f"{req} (have {have})")
print(json.dumps({"location": str(dist.locate_file("")), "requires": dist.requires, "unmet": unmet}))
"""


def run(cmd: list[str], cwd: Path, env: dict, timeout: float = 120) -> subprocess.CompletedProcess:
    out = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, f"{cmd}: {out.stdout[-1500:]}\n{out.stderr[-3000:]}"
    return out


def working_tree_files() -> list[str]:
    """What git tracks plus untracked files it does not ignore: the tree a fresh clone of this work would have."""
    out = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO, capture_output=True, timeout=60
    )
    if out.returncode != 0:
        pytest.skip("not a git checkout")
    return [f for f in out.stdout.decode().split("\0") if f and (REPO / f).is_file()]


def test_vendored_pyrender_is_the_pypi_release_byte_for_byte():
    """third_party/pyrender holds pyrender 0.1.45's wheel files unchanged (its RECORD's sha256), fonts aside."""
    record = (REPO / "third_party" / "pyrender-0.1.45.RECORD").read_text().splitlines()
    checked = 0
    for line in record:
        path, digest, _size = line.rsplit(",", 2)
        if not path.startswith("pyrender/") or path.startswith("pyrender/fonts/"):
            continue
        data = (REPO / "third_party" / path).read_bytes()
        algo, want = digest.split("=", 1)
        got = base64.urlsafe_b64encode(hashlib.new(algo, data).digest()).rstrip(b"=").decode()
        assert got == want, path
        checked += 1
    vendored = {
        str(p.relative_to(REPO / "third_party")) for p in (REPO / "third_party" / "pyrender").rglob("*")
    }
    vendored = {p for p in vendored if p.endswith((".py", ".vert", ".frag", ".geom"))}
    assert checked == len(vendored) == 40  # 24 modules and 16 shaders, nothing added
    assert "MIT License" in (REPO / "third_party" / "pyrender" / "LICENSE").read_text()


def test_the_wheel_installs_and_renders_outside_the_checkout(tmp_path):
    # 1. the wheel, built by setuptools' PEP 517 backend from a copy of the working tree (a build in the
    #    checkout would leave build/ and *.egg-info behind)
    src = tmp_path / "src"
    src.mkdir()
    tar = tmp_path / "tree.tar"
    with tarfile.open(tar, "w") as tf:
        for f in working_tree_files():
            tf.add(REPO / f, arcname=f)
    with tarfile.open(tar) as tf:
        tf.extractall(src, filter="data")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env.update(KEYLOC_THREADS="1", PYOPENGL_PLATFORM=env.get("PYOPENGL_PLATFORM", "egl"), PIP_NO_INPUT="1")
    dist = tmp_path / "dist"
    build = "from setuptools import build_meta as b; import sys; print(b.build_wheel(sys.argv[1]))"
    wheel = dist / run([sys.executable, "-c", build, str(dist)], src, env).stdout.strip().splitlines()[-1]
    assert wheel.name == "keyloc-0.1.0-py3-none-any.whl"

    # 2. a venv over the project's environment (module docstring), the wheel installed without dependencies
    venv = tmp_path / "venv"
    base_is_project = sys.prefix == sys.base_prefix
    run(
        [sys.executable, "-m", "venv", "--without-pip", *(["--system-site-packages"] if base_is_project else []),
         str(venv)],
        tmp_path,
        env,
    )  # fmt: skip
    py = venv / "bin" / "python"
    if not base_is_project:
        venv_site = Path(sysconfig.get_path("purelib", vars={"base": str(venv), "platbase": str(venv)}))
        assert venv_site.is_dir() and str(venv_site).endswith(f"{PY_DIR}/site-packages")
        (venv_site / "_keyloc_project_env.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    pip = [str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", "--force-reinstall", str(wheel)]
    run(pip, tmp_path, env)

    # every requirement the wheel declares is met by the project's pinned set: `pip install` of the wheel alone
    # can resolve to a set like it (PyPI's pyrender pins PyOpenGL==3.1.0 beside keyloc's PyOpenGL>=3.1.10)
    req = json.loads(run([str(py), "-c", REQUIREMENTS_SCRIPT], tmp_path, env).stdout)
    assert Path(req["location"]).resolve().is_relative_to(venv.resolve()), req["location"]
    assert req["unmet"] == [], req["unmet"]
    assert "PyOpenGL>=3.1.10" in req["requires"] and not any(
        r.startswith("pyrender") for r in req["requires"]
    )

    # 3. the commands, from a folder outside the checkout
    work = tmp_path / "elsewhere"
    work.mkdir()
    keyloc = str(venv / "bin" / "keyloc")
    assert run([keyloc, "--version"], work, env).stdout.strip() == "keyloc 0.1.0"

    rendered = json.loads(run([str(py), "-c", RENDER_SCRIPT], work, env).stdout)
    for name, path in rendered["modules"].items():
        assert Path(path).resolve().is_relative_to(venv.resolve()), (name, path)
    assert rendered["pyrender_version"] == "0.1.45"
    outside = [p for p in rendered["sys_path"] if p and Path(p).resolve().is_relative_to(REPO.resolve())]
    assert all(Path(p).resolve().is_relative_to((REPO / ".venv").resolve()) for p in outside), outside
    assert str(REPO) not in rendered["sys_path"]
    # the render agrees with keyloc's own pinhole projection of the vertices (1 px: pixel centres vs extremes),
    # and the depth lies within the object's bounding sphere around t
    mask, verts = rendered["mask_box"], rendered["vertex_box"]
    assert rendered["mask_px"] > 2000
    assert all(abs(m - v) <= 1.0 for m, v in zip(mask, verts)), (mask, verts)
    lo, hi = rendered["depth_range"]
    assert rendered["t_z"] - rendered["radius"] <= lo < hi <= rendered["t_z"] + rendered["radius"]
    assert rendered["rgb_std"] > 5.0  # textured and lit, not one flat colour

    asset = json.loads(run([str(py), "-c", "import json, keyloc.assets as a; print(json.dumps(str(a.default_object_path())))"], work, env).stdout)  # fmt: skip
    assert Path(asset).resolve().is_relative_to(venv.resolve())
    run(
        [keyloc, "seed", "--mesh", asset, "--method", "fps", "-n", "6", "--views", "4", "--out", "kp.json"],
        work,
        env,
    )
    kp = json.loads((work / "kp.json").read_text())
    assert kp["format"] == "keyloc.keypoints" and len(kp["keypoints"]) == 6
    assert kp["mesh"]["sha256"] == hashlib.sha256(Path(asset).read_bytes()).hexdigest()

    # 4. the installed scene_server answers a ping
    svc = subprocess.Popen(
        [str(py), "-m", "scene_server", "--bind", "tcp://127.0.0.1:0", "--log-level", "WARNING"],
        cwd=work,
        env=dict(env, KEYLOC_EXIT_WITH_PARENT="1"),
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        ready = None
        assert svc.stdout is not None
        for line in svc.stdout:
            if line.startswith("KEYLOC_READY "):
                ready = json.loads(line[len("KEYLOC_READY ") :])
                break
        assert ready is not None, f"scene_server exited with {svc.poll()}"
        pong = run([str(py), "-m", "clients.healthcheck", ready["endpoint"]], work, env, timeout=60)
        assert pong.stdout.strip() == "healthy: scene_server"
    finally:
        svc.terminate()
        svc.wait(timeout=20)
        if svc.stdout:
            svc.stdout.close()
