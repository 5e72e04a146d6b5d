"""Network shapes, the prefix/suffix split and MC dropout (nn_server/nets)."""

import pytest
import torch
import torchvision

from nn_server.nets.common import MCDropout, build_model, model_names, repeat_state, set_mc_dropout
from nn_server.uncertainty.mc_dropout import mc_forward

torch.set_num_threads(1)

CASES = [
    ("hourglass", {}),
    ("hourglass", {"prior_channels": True, "stacks": 2}),
    ("filtering", {}),
    ("resnet_reg", {}),
    ("roked", {}),
    ("roked", {"prior_channels": True, "output_stride": 8, "logvar_head": True}),
    ("dream", {}),
    ("dream", {"prior_channels": True}),
]


_BUILT: dict = {}


def _model(name, extra, k=5):
    """Built once per case for both input sizes (building ResNet-50/VGG-19 dominates this file's time)."""
    key = (name, tuple(sorted(extra.items())), k)
    if key not in _BUILT:
        _BUILT[key] = build_model({"name": name, "num_keypoints": k, **extra}).eval()
    return _BUILT[key]


def test_every_network_is_registered_and_imports():
    # the thesis's five single networks and the two-stage estimator's two (nets/cropnet.py, nets/centernet.py)
    assert model_names() == ["centernet", "cropnet", "dream", "filtering", "hourglass", "resnet_reg", "roked"]
    from nn_server.nets.common import config_from_dict

    for name in model_names():
        assert config_from_dict({"name": name}).name == name


@pytest.mark.parametrize("name,extra", CASES)
@pytest.mark.parametrize("hw", [(64, 64), (96, 128)])
def test_output_shapes(name, extra, hw):
    k = 5
    m = _model(name, extra, k)
    x = torch.rand(2, m.in_channels, *hw)
    assert m.in_channels == 3 + (k if m.uses_priors else 0)
    with torch.no_grad():
        out = m(x)
    if name == "resnet_reg":
        assert out["heatmaps"] == [] and out["uv"].shape == (2, k, 2)
    else:
        s = m.stride
        assert len(out["heatmaps"]) == extra.get("stacks", 1)
        for h in out["heatmaps"]:
            assert h.shape == (2, k, hw[0] // s, hw[1] // s)
    if extra.get("logvar_head"):
        assert out["logvar"].shape == out["heatmaps"][-1].shape


def test_torchvision_backbones_build_without_weights():
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        assert torchvision.models.resnet50(weights=None)(x).shape == (1, 1000)
        assert torchvision.models.vgg19_bn(weights=None)(x).shape == (1, 1000)


def test_roked_encoder_is_2048_channels_at_one_sixteenth():
    m = build_model({"name": "roked", "num_keypoints": 3}).eval()
    with torch.no_grad():
        f = m.forward_prefix(torch.rand(1, 3, 128, 160))["f"]
    assert f.shape == (1, 2048, 8, 10)


@pytest.mark.parametrize("name", ["roked", "dream", "resnet_reg"])
def test_pk_extra_input_filters_start_at_zero(name):
    # torchvision encoders: widened conv1, extra filters zero, so the prior channels cannot change the output yet
    m = build_model({"name": name, "num_keypoints": 4, "prior_channels": True}).eval()
    x = torch.rand(1, 3 + 4, 64, 64)
    x2 = x.clone()
    x2[:, 3:] = torch.rand(1, 4, 64, 64)
    conv = next(mod for mod in m.modules() if isinstance(mod, torch.nn.Conv2d))
    assert conv.in_channels == 7 and conv.weight[:, 3:].abs().max() == 0
    key = "uv" if name == "resnet_reg" else "heatmaps"
    with torch.no_grad():
        assert torch.equal(m(x)[key][-1], m(x2)[key][-1])


@pytest.mark.parametrize("name", ["hourglass", "roked", "resnet_reg"])
def test_forward_equals_suffix_of_prefix_under_seeded_mc_dropout(name):
    m = build_model({"name": name, "num_keypoints": 3}).eval()
    x = torch.rand(2, m.in_channels, 64, 64)
    key = "uv" if name == "resnet_reg" else "heatmaps"
    with torch.no_grad():
        set_mc_dropout(m, True, torch.Generator().manual_seed(7))
        a = m(x)[key][-1]
        set_mc_dropout(m, True, torch.Generator().manual_seed(7))
        b = m.forward_suffix(m.forward_prefix(x))[key][-1]
        set_mc_dropout(m, True, torch.Generator().manual_seed(8))
        c = m(x)[key][-1]
        set_mc_dropout(m, False)
        d = m(x)[key][-1]
        e = m(x)[key][-1]
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    assert torch.equal(d, e)


def test_repeat_state_tiles_the_batch_for_batched_sampling():
    m = build_model({"name": "hourglass", "num_keypoints": 3}).eval()
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        st = repeat_state(m.forward_prefix(x), 3)
        out = m.forward_suffix(st)["heatmaps"][-1]
        ref = m(x)["heatmaps"][-1]
    assert out.shape[0] == 6
    assert torch.allclose(out[0], ref[0], atol=1e-5) and torch.allclose(out[3], ref[1], atol=1e-5)


def test_mc_dropout_drops_activations_with_inverted_scaling():
    d = MCDropout(0.25).eval()
    x = torch.ones(100_000)
    assert torch.equal(d(x), x)
    d.mc_active = True
    d.generator = torch.Generator().manual_seed(0)
    y = d(x)
    kept = y != 0
    assert torch.allclose(y[kept], torch.full_like(y[kept], 1 / 0.75))
    assert abs(kept.float().mean().item() - 0.75) < 0.01


def test_mc_sampling_of_a_model_left_in_train_mode_keeps_batchnorm_frozen():
    # A trainer leaves its model in train() mode after a step; MC sampling must still use the running statistics
    # (not update them, not normalise by the batch of passes) and hand the model back in train() mode.
    torch.manual_seed(0)
    m = build_model({"name": "hourglass", "num_keypoints": 3, "features": 16})
    x = torch.rand(2, 3, 64, 64) * 5  # far from the initial running stats (mean 0, var 1)
    bn = next(mod for mod in m.modules() if isinstance(mod, torch.nn.BatchNorm2d))
    with torch.no_grad():
        m.train()
        m(x)  # one train-mode pass moves the running statistics: the input is one that would move them
    moved, count = bn.running_mean.clone(), int(bn.num_batches_tracked)
    state = {k: v.clone() for k, v in m.state_dict().items()}
    m.eval()
    with torch.no_grad():
        ref = m(x)["heatmaps"][-1]  # deterministic eval-mode output from the same running statistics
    m.train()
    out = mc_forward(m, x, t=4, seed=1)
    assert m.training  # restored
    assert int(bn.num_batches_tracked) == count and torch.equal(bn.running_mean, moved)
    for k, v in m.state_dict().items():
        assert torch.equal(v, state[k]), k
    # eval-mode normalisation: the mean over passes is near the deterministic output (batch statistics of
    # the 2-image batch would put it far away), and the passes differ (dropout is on)
    assert not torch.equal(out.heatmaps[0], out.heatmaps[1])
    assert (out.heatmaps.mean(0) - ref).abs().max() < 0.5 * ref.abs().max()


def test_unknown_config_fields_are_rejected():
    with pytest.raises(ValueError, match="bogus"):
        build_model({"name": "hourglass", "bogus": 1})
    with pytest.raises(ValueError, match="unknown model"):
        build_model({"name": "nope"})
