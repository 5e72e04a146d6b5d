"""Shared-trunk MC dropout (nn_server.uncertainty.mc_dropout) on part 1's hourglass."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from nn_server import heatmaps as hm
from nn_server.nets.hourglass import HourglassConfig, HourglassNet
from nn_server.uncertainty import covariance as C
from nn_server.uncertainty.mc_dropout import deterministic_forward, mc_forward, mc_forward_naive, mc_modules

torch.set_num_threads(1)


def small_hourglass(p: float = 0.1, seed: int = 0) -> tuple[nn.Module, torch.Tensor]:
    """A 32-feature hourglass whose heatmaps peak at 1 on its input (like a trained one), and that input."""
    torch.manual_seed(seed)
    model = HourglassNet(HourglassConfig(num_keypoints=4, features=32, dropout_p=p))
    x = torch.rand(1, 3, 64, 64)
    peak = deterministic_forward(model, x).heatmaps.abs().max()
    with torch.no_grad():
        model.heads[0].heat.weight /= peak
        model.heads[0].heat.bias /= peak
    return model, x


@pytest.fixture(scope="module")
def net():
    return small_hourglass()


@pytest.mark.parametrize("chunk", [1, 5])
def test_shared_trunk_equals_naive_fp32(net, chunk):
    model, x = net
    a = mc_forward(model, x, t=10, seed=3, chunk=chunk)
    b = mc_forward_naive(model, x, t=10, seed=3, chunk=chunk)
    assert a.heatmaps.shape == (10, 1, 4, 16, 16)
    assert (a.heatmaps - b.heatmaps).abs().max().item() <= 1e-5


def test_shared_trunk_equals_naive_bf16(net):
    model, x = net
    a = mc_forward(model, x, t=6, seed=3, chunk=3, bf16=True)
    b = mc_forward_naive(model, x, t=6, seed=3, chunk=3, bf16=True)
    assert (a.heatmaps - b.heatmaps).abs().max().item() <= 1e-2


def test_dropout_passes_differ(net):
    # The agreement above is not the trivial kind: with p = 0.1 the passes themselves differ.
    model, x = net
    h = mc_forward(model, x, t=4, seed=0).heatmaps
    assert (h[1:] - h[0]).abs().amax(dim=(1, 2, 3, 4)).min().item() > 1e-3


def test_p_zero_gives_identical_passes_and_zero_sample_covariance():
    model, x = small_hourglass(p=0.0)
    h = mc_forward(model, x, t=8, seed=0).heatmaps
    assert torch.equal(h, h[:1].expand_as(h))
    assert torch.equal(h[0], deterministic_forward(model, x).heatmaps[0])
    uv, _ = hm.decode(h[:, 0], stride=4)
    for k in range(uv.shape[1]):
        assert np.all(C.sample_covariance(uv[:, k]) == 0.0)


def test_p_override_zero_on_a_dropout_model(net):
    model, x = net
    h = mc_forward(model, x, t=3, seed=0, p=0.0).heatmaps
    assert torch.equal(h, h[:1].expand_as(h))
    assert all(m.p == 0.1 for m in mc_modules(model))  # restored


def test_same_seed_reproduces_and_pass_index_fixes_the_mask(net):
    model, x = net
    a = mc_forward(model, x, t=5, seed=11).heatmaps
    assert torch.equal(a, mc_forward(model, x, t=5, seed=11).heatmaps)
    # Pass i is drawn from its own generator: the first 3 of 5 passes equal a 3-pass run.
    assert torch.equal(a[:3], mc_forward(model, x, t=3, seed=11).heatmaps)
    assert not torch.equal(a, mc_forward(model, x, t=5, seed=12).heatmaps)


def test_batch_norm_frozen_and_state_restored(net):
    model, x = net
    model.train()
    bn = model.stem[1]
    before = bn.running_mean.clone()
    mc_forward(model, x, t=3, seed=0)
    assert torch.equal(bn.running_mean, before)
    assert model.training
    assert all(not m.mc_active and m.generator is None for m in mc_modules(model))
    model.eval()


def test_model_without_dropout_is_refused():
    class NoDrop(nn.Module):
        def forward_prefix(self, x):
            return x

        def forward_suffix(self, s):
            return {"heatmaps": [s]}

        def forward(self, x):
            return self.forward_suffix(self.forward_prefix(x))

    with pytest.raises(ValueError, match="MCDropout"):
        mc_forward(NoDrop(), torch.zeros(1, 1, 4, 4), t=2)


def test_shared_trunk_equals_naive_with_several_dropout_layers():
    # ROKED has MCDropout on the encoder output and in the decoder: one generator per pass feeds both, in order.
    from nn_server.nets.common import build_model

    torch.manual_seed(0)
    model = build_model({"name": "roked", "num_keypoints": 3}).eval()
    assert len(mc_modules(model)) >= 2
    x = torch.rand(1, model.in_channels, 64, 64)
    a = mc_forward(model, x, t=3, seed=5)
    b = mc_forward_naive(model, x, t=3, seed=5)
    assert (a.heatmaps - b.heatmaps).abs().max().item() <= 1e-5
    assert (a.heatmaps[1] - a.heatmaps[0]).abs().max().item() > 1e-3
