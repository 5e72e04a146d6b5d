"""Thread counts for services that share a machine.

Measured on the 2-core machines here: torch with 2 threads slows down 4-50x whenever another process is busy (its
OpenMP threads spin-wait), and Mesa's llvmpipe loses about 40 %. With KEYLOC_THREADS=1 each process uses one
thread for torch, OpenMP/MKL and llvmpipe (LP_NUM_THREADS), and co-located services keep working. The demo and
the tests set it; a service alone on a big machine leaves it unset.
"""

from __future__ import annotations

import os

from keyloc.render.gl import THREAD_VARS, default_platform


def configure_threads(use_torch: bool = False) -> int | None:
    """Apply KEYLOC_THREADS (if set) to this process. Call before OpenGL or torch is imported."""
    n = os.environ.get("KEYLOC_THREADS")
    if not n:
        return None
    k = max(1, int(n))
    for var in THREAD_VARS:
        os.environ[var] = str(k)
    if use_torch:
        import torch

        torch.set_num_threads(k)
        try:
            torch.set_num_interop_threads(k)
        except RuntimeError:
            pass  # already set once in this process
    return k


def shared_machine_env(threads: int = 1) -> dict[str, str]:
    """Environment for a child service that shares the machine with others."""
    env = dict(os.environ)
    env["KEYLOC_THREADS"] = str(threads)
    for var in THREAD_VARS:
        env[var] = str(threads)
    default_platform(env)
    env["KEYLOC_EXIT_WITH_PARENT"] = "1"  # see protocol/service.py
    return env
