"""A C client written from PROTOCOL.md talks to both services (Debian's libzmq3-dev)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

SRC = Path(__file__).parent / "c_client" / "echo_client.c"


@pytest.fixture(scope="module")
def c_client(tmp_path_factory) -> Path:
    if shutil.which("gcc") is None or not Path("/usr/include/zmq.h").exists():
        pytest.fail("the C client test needs gcc and libzmq3-dev (apt-get install gcc libzmq3-dev)")
    exe = tmp_path_factory.mktemp("c") / "echo_client"
    subprocess.run(["gcc", "-O1", "-Wall", "-Werror", "-o", str(exe), str(SRC), "-lzmq"], check=True)
    return exe


@pytest.mark.parametrize("service", ["scene_service", "nn_service"])
def test_c_client_echoes_a_17x13_float64_array_with_its_sha256(service, c_client, request):
    endpoint = request.getfixturevalue(service)
    out = subprocess.run([str(c_client), endpoint], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("echo ok: 1768 bytes")
