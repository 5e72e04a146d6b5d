"""Shared fixtures: real services on loopback, shared data, thread settings for a 2-core machine."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch  # noqa: F401  (before any GL context: see keyloc/render/gl.py, preload_torch_compiler)

REPO = Path(__file__).resolve().parents[1]

# Co-located processes on 2 cores: one thread each (see protocol/threads.py for the measurements).
os.environ.setdefault("KEYLOC_THREADS", "1")
for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "LP_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("MPLBACKEND", "Agg")
# services started by tests stop when the test process dies (a killed run leaves no orphans)
os.environ["KEYLOC_EXIT_WITH_PARENT"] = "1"


def _find_shared_data() -> Path | None:
    env = os.environ.get("KEYLOC_SHARED_DATA")
    candidates = [Path(env)] if env else []
    candidates += [REPO.parent / "shared" / "data", REPO / "shared" / "data"]
    for c in candidates:
        if (c / "INDEX.md").exists():
            return c
    return None


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data (real third-party data); tests that need it skip cleanly where it is absent."""
    p = _find_shared_data()
    if p is None:
        pytest.skip("shared/data is absent (set KEYLOC_SHARED_DATA to point at it)")
    return p


@dataclass
class ServiceProcess:
    """A service started as `python -m <module>` on a free loopback port."""

    module: str
    proc: subprocess.Popen
    endpoint: str
    ready: dict

    def kill(self, sig: int = signal.SIGKILL) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            self.proc.wait(timeout=20)


def start_service(
    module: str, bind: str = "tcp://127.0.0.1:0", timeout_s: float = 90.0, env=None
) -> ServiceProcess:
    """Start `python -m module --bind bind` and wait for its KEYLOC_READY line."""
    proc = subprocess.Popen(
        [sys.executable, "-m", module, "--bind", bind, "--log-level", "WARNING"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=None,
        text=True,
        env=env or dict(os.environ),
    )
    deadline = time.monotonic() + timeout_s
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            if proc.poll() is not None:
                raise RuntimeError(f"{module} exited with {proc.returncode} before it was ready")
            continue
        if line.startswith("KEYLOC_READY "):
            ready = json.loads(line[len("KEYLOC_READY ") :])
            return ServiceProcess(module, proc, ready["endpoint"], ready)
    proc.kill()
    raise RuntimeError(f"{module} not ready within {timeout_s} s")


def _stop(sp: ServiceProcess) -> None:
    if sp.proc.poll() is None:
        sp.proc.send_signal(signal.SIGTERM)
        try:
            sp.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            sp.proc.kill()
            sp.proc.wait()
    if sp.proc.stdout:
        sp.proc.stdout.close()


@pytest.fixture(scope="session")
def scene_service() -> Iterator[str]:
    """Endpoint of a real scene_server process, shared by the session's tests."""
    sp = start_service("scene_server")
    yield sp.endpoint
    _stop(sp)


@pytest.fixture(scope="session")
def nn_service() -> Iterator[str]:
    """Endpoint of a real nn_server process, shared by the session's tests."""
    sp = start_service("nn_server")
    yield sp.endpoint
    _stop(sp)


@pytest.fixture
def service_factory() -> Iterator:
    """Start private service processes (for tests that kill or restart them); all are stopped afterwards."""
    started: list[ServiceProcess] = []

    def factory(module: str, bind: str = "tcp://127.0.0.1:0") -> ServiceProcess:
        sp = start_service(module, bind)
        started.append(sp)
        return sp

    yield factory
    for sp in started:
        _stop(sp)
