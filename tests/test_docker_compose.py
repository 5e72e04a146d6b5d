"""docker-compose.yml agrees with the code (no Docker engine runs here, so the file is checked, not run)."""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from tests.conftest import REPO, start_service

COMPOSE = yaml.safe_load((REPO / "docker-compose.yml").read_text())
SERVICES = {"scene": "scene_server", "nn": "nn_server"}


def _port(endpoint: str) -> int:
    return int(endpoint.rsplit(":", 1)[1])


@pytest.mark.parametrize("name,module", SERVICES.items())
def test_service_command_port_and_healthcheck_match_the_code(name, module):
    svc = COMPOSE["services"][name]
    assert svc["build"] == "." and (REPO / "Dockerfile").exists()
    cmd = svc["command"]
    assert cmd[:3] == ["python", "-m", module]
    bind = cmd[cmd.index("--bind") + 1]
    default = importlib.import_module(f"{module}.service").DEFAULT_BIND
    assert _port(bind) == _port(default)
    host, container = svc["ports"][0].split(":")
    assert int(container) == _port(default)
    lo, _, hi = host.partition("-")  # a scaled service takes its host port from a range
    assert int(lo) == _port(default) and int(hi or lo) >= int(lo)
    check = svc["healthcheck"]["test"]
    assert check[:4] == ["CMD", "python", "-m", "clients.healthcheck"]
    assert _port(check[4]) == _port(default)


@pytest.mark.parametrize("name,module", SERVICES.items())
def test_compose_command_starts_the_service_and_its_healthcheck_passes(name, module):
    cmd = COMPOSE["services"][name]["command"]
    args = cmd[3:]
    args[args.index("--bind") + 1] = "tcp://127.0.0.1:0"  # loopback here instead of the container's 0.0.0.0
    sp = start_service(module, bind=args[args.index("--bind") + 1])
    try:
        out = subprocess.run(
            [sys.executable, "-m", "clients.healthcheck", sp.endpoint],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert out.returncode == 0, out.stderr
    finally:
        sp.kill()


def test_environment_variables_are_ones_the_code_reads():
    code = "\n".join(
        p.read_text()
        for d in ("keyloc", "protocol", "scene_server", "nn_server", "clients")
        for p in (REPO / d).rglob("*.py")
    )
    for svc in COMPOSE["services"].values():
        for key in svc.get("environment", {}):
            assert f'"{key}"' in code or f"'{key}'" in code, f"{key} is read nowhere in the code"


def test_scaled_scene_services_feed_the_nn_service_by_its_compose_name():
    feed = COMPOSE["services"]["scene"]["environment"]["KEYLOC_FEED"]
    nn_bind = COMPOSE["services"]["nn"]["command"]
    assert feed == f"tcp://nn:{_port(nn_bind[nn_bind.index('--bind') + 1])}"
    host = COMPOSE["services"]["scene"]["ports"][0].split(":")[0]
    lo, _, hi = host.partition("-")
    assert int(hi) - int(lo) >= 3  # room for --scale scene=4


def test_a_scene_service_started_with_keyloc_feed_asks_the_nn_service_for_work():
    import os
    import time

    from protocol.client import Client

    nn = start_service("nn_server")
    env = dict(os.environ, KEYLOC_FEED=nn.endpoint, KEYLOC_FEED_NAME="compose-replica-1")
    scene = start_service("scene_server", env=env)
    try:
        with Client(scene.endpoint) as c:
            deadline = time.monotonic() + 20
            while True:
                st, _ = c.call("feed", {"action": "status"})
                if st["feeding"] and st["state"] == "idle":  # it reached nn, which has no stream open yet
                    break
                assert time.monotonic() < deadline, st
                time.sleep(0.1)
        assert st["nn"] == nn.endpoint and st["worker"] == "compose-replica-1"
    finally:
        scene.kill()
        nn.kill()


def test_annotate_service_uses_the_cli_and_the_web_form_port():
    svc = COMPOSE["services"]["annotate"]
    cmd = svc["command"]
    assert cmd[:2] == ["keyloc", "annotate"]
    assert svc["ports"] == ["8765:8765"] and cmd[cmd.index("--port") + 1] == "8765"
    from clients.cli import build_parser

    ns = build_parser().parse_args(cmd[1:])
    assert ns.port == 8765 and ns.scene == "tcp://scene:5555" and Path(ns.mesh).name == "model.ply"


def test_the_scene_service_sees_the_mesh_the_form_asks_it_to_load():
    mesh = COMPOSE["services"]["annotate"]["command"]
    mesh_path = mesh[mesh.index("--mesh") + 1]
    scene_mounts = [v.split(":")[1] for v in COMPOSE["services"]["scene"].get("volumes", [])]
    assert any(mesh_path.startswith(m.rstrip("/") + "/") for m in scene_mounts)
