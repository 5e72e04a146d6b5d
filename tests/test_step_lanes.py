"""Trainer.step_lanes: several batches per step, each on its own thread and copy of the network, gradients
averaged as DDP averages them; and the two-stage StageLoop feeding it one batch per lane."""

from __future__ import annotations

import copy
import queue

import numpy as np
import torch

from nn_server.trainer import InputConfig, TrainConfig, Trainer
from nn_server.two_stage.model import StageLoop

# no dropout: its masks are random, and the rule under test is the averaging
NET = {
    "name": "cropnet",
    "num_keypoints": 4,
    "stem": 8,
    "widths": [8, 16, 16],
    "decoder": 16,
    "dropout_p": 0.0,
}


def _trainer(grad_clip: float = 0.0) -> Trainer:
    torch.manual_seed(0)
    return Trainer(
        NET,
        InputConfig(48, 48, "crop"),
        train_cfg=TrainConfig(augment=False, bf16="off", lr=1e-3, grad_clip=grad_clip, batch_size=4),
    )


def _batch(seed: int, t: Trainer) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "x": torch.rand(4, 3, 48, 48, generator=g),
        "uv": 4 + 40 * torch.rand(4, 4, 2, generator=g, dtype=torch.float64).float(),
        "valid": torch.ones(4, 4, dtype=torch.bool),
    }


def test_two_lanes_on_the_same_batch_make_the_same_step_as_one():
    a, b = _trainer(), _trainer()  # the same seed: the same initial weights
    batch = _batch(1, a)
    ra = a.step(batch)
    rb = b.step_lanes([batch, batch])
    assert rb["step"] == ra["step"] == 1 and rb["loss"] == ra["loss"]
    for p, q in zip(a.model.state_dict().values(), b.model.state_dict().values()):
        torch.testing.assert_close(p, q, rtol=0, atol=1e-6)


def test_the_gradient_is_the_mean_of_the_lanes_gradients():
    t = _trainer()
    b1, b2 = _batch(1, t), _batch(2, t)
    # expected: each batch's gradient on its own copy at the same weights, averaged
    grads = []
    for b in (b1, b2):
        m = copy.deepcopy(t.model)
        m.train()
        t.loss(m(b["x"]), b).backward()
        grads.append([p.grad.clone() for p in m.parameters()])
    want = [(g1 + g2) / 2 for g1, g2 in zip(*grads)]
    t.step_lanes([b1, b2])
    for p, w in zip(t.model.parameters(), want):
        torch.testing.assert_close(p.grad, w, rtol=1e-5, atol=1e-7)


def test_a_lane_that_fails_raises_on_the_caller_and_no_step_is_taken():
    t = _trainer()
    before = [p.detach().clone() for p in t.model.parameters()]
    bad = _batch(2, t)
    bad["x"] = bad["x"][:, :2]  # two channels for a three-channel network
    try:
        t.step_lanes([_batch(1, t), bad])
    except RuntimeError:
        pass
    else:
        raise AssertionError("a failing lane did not raise")
    assert t.step_count == 0
    for p, q in zip(t.model.parameters(), before):
        assert torch.equal(p, q)


def test_a_stage_loop_with_two_lanes_takes_two_batches_per_step():
    t = _trainer()
    made = []

    def make(rng: np.random.Generator) -> dict:
        made.append(1)
        return _batch(len(made), t)

    loop = StageLoop("keypoints", t, make, budget_s=600.0, max_steps=3, queue_size=8)
    loop.lanes = 2
    loop.start()
    loop.join(120)
    loop.stop()
    assert loop.error is None and loop.steps == 3 and t.step_count == 3
    # 6 batches consumed by 3 steps (the producer may have queued a few more)
    assert len(made) >= 6 and loop.status()["lanes"] == 2
    assert isinstance(loop.queue, queue.Queue)
