"""The core package keyloc/ imports no torch, no sockets and none of the service packages; the ONNX runtime
(clients/onnx_predict.py) imports no torch and no nn_server module (it takes the shared rules from keyloc)."""

from __future__ import annotations

import json
import subprocess
import sys

from tests.conftest import REPO

CORE_FORBIDDEN = ("torch", "zmq", "protocol", "nn_server", "clients", "scene_server")
ONNX_FORBIDDEN = ("torch", "nn_server")

# In a fresh interpreter: import every module of keyloc/ and list the forbidden top-level packages then loaded;
# then import clients.onnx_predict and list again.
_PROBE = """
import importlib, json, pkgutil, sys
import keyloc

def loaded(names):
    return sorted(m for m in sys.modules if m.split(".")[0] in names)

mods = sorted(m.name for m in pkgutil.walk_packages(keyloc.__path__, "keyloc."))
for m in mods:
    importlib.import_module(m)
core = loaded(CORE)
importlib.import_module("clients.onnx_predict")
print(json.dumps({"modules": mods, "core": core, "onnx": loaded(ONNX)}))
"""


def test_core_package_and_onnx_runtime_import_no_torch_sockets_or_services():
    code = f"CORE = {CORE_FORBIDDEN!r}\nONNX = {ONNX_FORBIDDEN!r}\n" + _PROBE
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert {"keyloc.affine", "keyloc.decode", "keyloc.formats.onnx"} <= set(got["modules"])
    assert got["core"] == [], f"keyloc/ imports {got['core']}"
    assert got["onnx"] == [], f"clients/onnx_predict.py imports {got['onnx']}"
