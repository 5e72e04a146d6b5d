"""DDP with 2 gloo processes (nn_server/distributed.py): different shards, identical weights, and equal to one
process on the concatenated batches (hourglass with GroupNorm, dropout 0, so the two are the same computation).

The single-process comparison uses SGD: DDP's claim is that the averaged gradient equals the gradient of the
concatenated batch, which differs only in float summation order (~1e-7 relative), and SGD carries that into the
weights linearly. Adam divides each coordinate by its own magnitude, so coordinates whose gradient is near the
rounding level get lr-sized steps of arbitrary sign in any two runs with different summation orders (measured
here: 1.3e-4 after 3 steps at lr 1e-3). With Adam the two ranks still agree exactly with each other."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from nn_server import distributed as D

WORKER = Path(__file__).with_name("nn_ddp_worker.py")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_step_sharder_gives_ranks_disjoint_shards_covering_each_epoch():
    a = D.StepSharder(10, 5, D.DistInfo(0, 2), seed=3)
    b = D.StepSharder(10, 5, D.DistInfo(1, 2), seed=3)
    ia, ib = a.indices(0), b.indices(0)
    assert not set(ia) & set(ib) and sorted(ia + ib) == list(range(10))
    assert a.indices(1) != ia  # a new epoch reshuffles
    assert a.indices(0) == D.StepSharder(10, 5, D.DistInfo(0, 2), seed=3).indices(0)  # a function of the step


def _launch(tmp_path, opt, extra=(), reference=True):
    base = {
        **os.environ,
        "MASTER_ADDR": "127.0.0.1",
        "MASTER_PORT": str(_free_port()),
        "WORLD_SIZE": "2",
        "OMP_NUM_THREADS": "1",
        "GLOO_SOCKET_IFNAME": "lo",
    }
    procs = [
        subprocess.Popen(
            [sys.executable, str(WORKER), str(tmp_path), opt, *extra],
            env={**base, "RANK": str(r), "LOCAL_RANK": str(r)},
        )
        for r in range(2)
    ]
    if opt == "sgd" and reference:
        procs.append(
            subprocess.Popen(
                [sys.executable, str(WORKER), str(tmp_path), opt, "--reference"],
                env={**os.environ, "OMP_NUM_THREADS": "1"},
            )
        )
    return procs


def _load(tmp_path, name):
    return torch.load(tmp_path / name, weights_only=True)


@pytest.mark.slow  # 5 processes; ~64 s on the shared 2-core machine (under load)
def test_two_gloo_ranks_match_each_other_and_a_single_process(tmp_path):
    procs = _launch(tmp_path, "sgd") + _launch(tmp_path, "adam")
    for p in procs:
        assert p.wait(timeout=300) == 0
    for opt in ("sgd", "adam"):
        seen = [json.loads((tmp_path / f"rank{r}_{opt}.json").read_text()) for r in range(2)]
        for s0, s1 in zip(*seen):
            assert not set(s0) & set(s1)  # different shards at every step
        w0, w1 = _load(tmp_path, f"rank0_{opt}.pt"), _load(tmp_path, f"rank1_{opt}.pt")
        for k in w0:
            assert torch.equal(w0[k], w1[k]), (opt, k)
    w0, wr, init = (_load(tmp_path, f"{n}_sgd.pt") for n in ("rank0", "reference", "init"))
    for k in w0:
        assert torch.allclose(w0[k], wr[k], atol=1e-6, rtol=0), k
    moved = max(float((wr[k].float() - init[k].float()).abs().max()) for k in wr)
    assert moved > 1e-3  # the steps really changed the weights


def test_two_gloo_ranks_of_a_tiny_net_average_gradients_like_one_process(tmp_path):
    # The default suite's variant: 2 real gloo ranks, a tiny net, 2 SGD steps; the reference is computed here.
    from nn_ddp_worker import reference

    procs = _launch(tmp_path, "sgd", ["--tiny"], reference=False)
    init, ref = reference("sgd", tiny=True)
    for p in procs:
        assert p.wait(timeout=120) == 0
    s0, s1 = (json.loads((tmp_path / f"rank{r}_sgd.json").read_text()) for r in range(2))
    assert len(s0) == 2 and all(not set(a) & set(b) for a, b in zip(s0, s1))  # different shards
    w0, w1 = _load(tmp_path, "rank0_sgd.pt"), _load(tmp_path, "rank1_sgd.pt")
    assert set(w0) == set(ref)
    for k in ref:
        assert torch.equal(w0[k], w1[k]), k
        assert torch.allclose(w0[k], ref[k], atol=1e-6, rtol=0), k
    assert max(float((ref[k].float() - init[k].float()).abs().max()) for k in ref) > 1e-3
