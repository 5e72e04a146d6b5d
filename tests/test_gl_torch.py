"""A process that uses torch can render and then train: without keyloc.render.gl.preload_torch_compiler the first
optimizer step after a GL context segfaults (two LLVMs: Mesa's llvmpipe and triton's)."""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import REPO

SCRIPT = """
import numpy as np, torch, trimesh
from keyloc.render.renderer import Renderer, SceneObject
K = np.array([[60.0, 0, 31.5], [0, 60.0, 31.5], [0, 0, 1]])
with Renderer(64, 64) as r:
    depth = r.render([SceneObject(trimesh.creation.box((0.1, 0.1, 0.1)), np.eye(3), np.array([0, 0, 0.5]))], K).depth
p = torch.nn.Parameter(torch.ones(3))
opt = torch.optim.Adam([p])
p.sum().backward()
opt.step()
print("ok", round(float(depth.max()), 3))
"""


def test_render_then_an_optimizer_step_in_one_process():
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, f"rc {out.returncode}: {out.stderr[-2000:]}"
    assert out.stdout.split() == ["ok", "0.45"]
