"""Shared network interface: MC dropout, the prefix/suffix split, the output format and the model registry.

Every keyloc network is an nn.Module with

    forward_prefix(x) -> state        # deterministic: everything before the first MCDropout
    forward_suffix(state) -> outputs  # stochastic rest (MCDropout layers live only here)
    forward(x) = forward_suffix(forward_prefix(x))   (literally; so the two paths agree exactly)

x is float [B, C, H, W] with C = 3 (+ K prior channels for models with `uses_priors`). `state` is a dict of
tensors (or lists of tensors) whose dim 0 is the batch; `repeat_state(state, t)` tiles it for batched MC
sampling. `outputs` is a dict:

    "heatmaps": list of [B, K, H/s, W/s] tensors, one per supervised stage, the last being the final one
                (empty for the coordinate-regression baseline);
    "uv":       [B, K, 2] input-pixel coordinates, only for models that regress coordinates directly;
    "logvar":   [B, K, H/s, W/s] log-variance map (px^2), only when the config has logvar_head = True.

Attributes of every model: config (its dataclass), num_keypoints, in_channels, stride, uses_priors, loss_kind.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

# --- MC dropout ----------------------------------------------------------------------------------------------


class MCDropout(nn.Module):
    """Element-wise dropout of activations that can stay on in eval mode (for MC sampling).

    Active when `self.training or self.mc_active`. With mc_active set on an eval()-mode model, batch-norm uses its
    running statistics (frozen) while the masks are still drawn. Masks come from `self.generator` when set (an
    explicit torch.Generator on the activation's device), else from torch's global RNG. Scaling is the inverted
    kind (kept units divided by 1 - p), so the expected activation equals the deterministic one.
    """

    def __init__(self, p: float = 0.1) -> None:
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout p must be in [0, 1), got {p}")
        self.p = float(p)
        self.mc_active = False
        self.generator: torch.Generator | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training or self.mc_active) or self.p == 0.0:
            return x
        if self.generator is None and not self.mc_active:
            # training: the same inverted dropout from the global RNG, fused (measured here 33 ms against 78 ms
            # for the explicit mask below on a [16, 48, 64, 64] map, forward and backward)
            return F.dropout(x, self.p, True)
        keep = torch.full(x.shape, 1.0 - self.p, dtype=torch.float32, device=x.device)
        mask = torch.bernoulli(keep, generator=self.generator).to(x.dtype)
        return x * mask / (1.0 - self.p)

    def extra_repr(self) -> str:
        return f"p={self.p}"


def mc_dropout_layers(model: nn.Module) -> list[MCDropout]:
    return [m for m in model.modules() if isinstance(m, MCDropout)]


def set_mc_dropout(model: nn.Module, active: bool, generator: torch.Generator | None = None) -> None:
    """Switch every MCDropout's mc_active flag (and generator) at once."""
    for m in mc_dropout_layers(model):
        m.mc_active = active
        m.generator = generator


def repeat_state(state: Any, t: int) -> Any:
    """Tile every tensor of a prefix state t times along dim 0 (batch b -> b*t, sample-major per item)."""
    if isinstance(state, torch.Tensor):
        return state.repeat_interleave(t, dim=0)
    if isinstance(state, dict):
        return {k: repeat_state(v, t) for k, v in state.items()}
    if isinstance(state, list | tuple):
        return type(state)(repeat_state(v, t) for v in state)
    return state


# --- small building blocks ----------------------------------------------------------------------------------


def conv_bn_relu(cin: int, cout: int, k: int = 3, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    pad = dilation * (k // 2)
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride=stride, padding=pad, dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


def widen_first_conv(conv: nn.Conv2d, extra: int) -> nn.Conv2d:
    """A copy of `conv` with `extra` more input channels whose filters start at zero.

    With pretrained weights the response to the RGB channels is unchanged at initialisation.
    """
    geometry = {k: getattr(conv, k) for k in ("kernel_size", "stride", "padding", "dilation", "groups")}
    new = nn.Conv2d(conv.in_channels + extra, conv.out_channels, bias=conv.bias is not None, **geometry)
    with torch.no_grad():
        new.weight.zero_()
        new.weight[:, : conv.in_channels] = conv.weight
        if conv.bias is not None:
            new.bias.copy_(conv.bias)
    return new


# --- registry ------------------------------------------------------------------------------------------------

_REGISTRY: dict[str, tuple[type, Callable[[Any], nn.Module]]] = {}


def register_model(name: str, config_cls: type) -> Callable:
    """Decorator: register a model class under `name` with its config dataclass."""

    def deco(cls: type) -> type:
        _REGISTRY[name] = (config_cls, cls)
        return cls

    return deco


# name -> module (imported on first use only: torchvision's model zoo costs seconds to import)
_MODULE_OF = {
    "hourglass": "hourglass",
    "filtering": "filtering",
    "resnet_reg": "resnet_reg",
    "roked": "roked",
    "dream": "dream",
    "cropnet": "cropnet",
    "centernet": "centernet",
}


def model_names() -> list[str]:
    return sorted(_MODULE_OF)


def _import_model(name: str) -> None:
    # Importing the module runs its @register_model decorator.
    import importlib

    if name not in _REGISTRY and name in _MODULE_OF:
        importlib.import_module(f"{__package__}.{_MODULE_OF[name]}")


def config_from_dict(d: dict) -> Any:
    """The config dataclass for d["name"], with unknown fields rejected (ValueError names them)."""
    if not isinstance(d, dict) or "name" not in d:
        raise ValueError("model config must be a dict with a 'name'")
    name = d["name"]
    _import_model(name)
    if name not in _REGISTRY:
        raise ValueError(f"unknown model {name!r}; known: {sorted(_REGISTRY)}")
    cfg_cls = _REGISTRY[name][0]
    fields = {f.name for f in dataclasses.fields(cfg_cls)}
    unknown = set(d) - fields
    if unknown:
        raise ValueError(f"unknown fields for model {name!r}: {sorted(unknown)}")
    kw = dict(d)
    for f in dataclasses.fields(cfg_cls):
        if f.name in kw and isinstance(kw[f.name], list):
            kw[f.name] = tuple(kw[f.name])
    return cfg_cls(**kw)


def config_to_dict(cfg: Any) -> dict:
    """Plain-type dict of a config dataclass (tuples become lists), as stored in checkpoints."""
    d = dataclasses.asdict(cfg)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def build_model(config: dict | Any) -> nn.Module:
    """Build a network from a config dict ({"name": "hourglass", "num_keypoints": 8, ...}) or dataclass."""
    cfg = config_from_dict(config) if isinstance(config, dict) else config
    _import_model(cfg.name)
    return _REGISTRY[cfg.name][1](cfg)


def default_init(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.Conv2d | nn.ConvTranspose2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


class HeatmapHead(nn.Module):
    """1x1 conv to K heatmaps, plus an optional 1x1 log-variance head (part 2's heteroscedastic method)."""

    def __init__(self, cin: int, k: int, logvar: bool) -> None:
        super().__init__()
        self.heat = nn.Conv2d(cin, k, 1)
        self.logvar = nn.Conv2d(cin, k, 1) if logvar else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # Small output init: the first heatmaps are near zero instead of O(1) noise (which MSE then has to undo).
        nn.init.normal_(self.heat.weight, std=1e-3)
        nn.init.zeros_(self.heat.bias)
        if self.logvar is not None:
            nn.init.zeros_(self.logvar.weight)
            nn.init.zeros_(self.logvar.bias)

    def forward(self, f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        return self.heat(f), (self.logvar(f) if self.logvar is not None else None)


def heatmap_outputs(heatmaps: list[torch.Tensor], logvar: torch.Tensor | None) -> dict:
    """The outputs dict of a heatmap model: {"heatmaps": [...]}, plus "logvar" when the model has that head."""
    out: dict = {"heatmaps": heatmaps}
    if logvar is not None:
        out["logvar"] = logvar
    return out


def image_hw(x: torch.Tensor) -> tuple[int, int]:
    """(H, W) of an input batch, as the prefix states carry it."""
    return int(x.shape[-2]), int(x.shape[-1])


def resnet_trunk(
    arch: str, pretrained: bool, extra_channels: int, **kwargs: Any
) -> tuple[nn.Sequential, int]:
    """torchvision's ResNet `arch` from conv1 to layer4 as one Sequential, and the width of its pooled output.

    `extra_channels` > 0 widens conv1 by that many zero-init input channels (widen_first_conv); `kwargs` go to the
    torchvision constructor (e.g. replace_stride_with_dilation). Pretrained weights are ImageNet's ("DEFAULT").
    """
    import torchvision  # here, not at module level: the model zoo costs seconds to import

    net = getattr(torchvision.models, arch)(weights="DEFAULT" if pretrained else None, **kwargs)
    if extra_channels:
        net.conv1 = widen_first_conv(net.conv1, extra_channels)
    trunk = nn.Sequential(
        net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2, net.layer3, net.layer4
    )
    return trunk, net.fc.in_features


# --- the shared model skeleton ------------------------------------------------------------------------------


class KeylocNet(nn.Module):
    """Base of the keyloc networks: the attributes every model has and forward = forward_suffix(forward_prefix).

    Subclasses define forward_prefix and forward_suffix (see the module doc). The base registers no modules, so
    it adds nothing to a model's state_dict.
    """

    def __init__(self, cfg: Any, stride: int) -> None:
        super().__init__()
        self.config = cfg
        self.num_keypoints = cfg.num_keypoints
        self.uses_priors = bool(cfg.prior_channels)
        self.in_channels = 3 + (cfg.num_keypoints if self.uses_priors else 0)
        self.stride = stride

    def forward(self, x: torch.Tensor) -> dict:
        return self.forward_suffix(self.forward_prefix(x))


def upsampling_steps(output_stride: int, decoder_features: tuple, encoder_stride: int) -> int:
    """The number of x2 upsamplings from an encoder at 1/encoder_stride to output_stride (a config check: a
    power of two up to encoder_stride, and enough decoder widths)."""
    allowed = [2**i for i in range(int(math.log2(encoder_stride)) + 1)]
    if output_stride not in allowed:
        raise ValueError(f"output_stride must be one of {', '.join(map(str, allowed))}")
    n = int(math.log2(encoder_stride // output_stride))
    if len(decoder_features) < max(n, 1):
        raise ValueError(f"decoder_features needs at least {max(n, 1)} widths")
    return n


@dataclass(frozen=True)
class UpsamplingConfig:
    """The config fields of an UpsamplingHeatmapNet (the subclass sets name, decoder_features, encoder_stride)."""

    name: str = ""
    num_keypoints: int = 8
    output_stride: int = 4
    decoder_features: tuple = ()  # widths of the upsampling blocks (first ones used)
    pretrained: bool = False  # ImageNet weights for the encoder; never downloaded in tests
    dropout_p: float = 0.1
    prior_channels: bool = False
    logvar_head: bool = False

    encoder_stride: ClassVar[int] = 8

    def __post_init__(self) -> None:
        upsampling_steps(self.output_stride, self.decoder_features, self.encoder_stride)


class UpsamplingHeatmapNet(KeylocNet):
    """An encoder at 1/encoder_stride (of the UpsamplingConfig) of the input, then an upsampling decoder: blocks of conv3x3-BN-ReLU, the
    first n_up of them followed by x2 bilinear upsampling (to output_stride), and a HeatmapHead.

    The subclass builds `self.encoder` and its encoder-output MCDropout, then calls add_decoder; its
    forward_suffix applies that dropout and returns self.decode(x, state["hw"]).
    """

    def forward_prefix(self, x: torch.Tensor) -> dict:
        return {"f": self.encoder(x), "hw": image_hw(x)}

    def add_decoder(self, cin: int, mid_dropout: bool) -> None:
        """self.blocks (and with mid_dropout self.drops: an MCDropout after every block but the last), self.head."""
        cfg = self.config
        n_up = upsampling_steps(cfg.output_stride, cfg.decoder_features, cfg.encoder_stride)
        widths = list(cfg.decoder_features[: max(n_up, 1)])
        blocks, drops = [], []
        for i, c in enumerate(widths):
            blocks.append(conv_bn_relu(cin, c))
            drops.append(MCDropout(cfg.dropout_p) if i < len(widths) - 1 else nn.Identity())
            cin = c
        self.n_up = n_up
        self.mid_dropout = mid_dropout
        self.blocks = nn.ModuleList(blocks)
        if mid_dropout:
            self.drops = nn.ModuleList(drops)
        self.head = HeatmapHead(cin, self.num_keypoints, cfg.logvar_head)
        default_init(self.blocks)

    def decode(self, x: torch.Tensor, hw: tuple[int, int]) -> dict:
        h, w = hw
        s = self.config.encoder_stride
        for i, block in enumerate(self.blocks):
            x = block(x)
            if i < self.n_up:
                size = (h // s * 2 ** (i + 1), w // s * 2 ** (i + 1))
                x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
            if self.mid_dropout:
                x = self.drops[i](x)
        heat, logvar = self.head(x)
        return heatmap_outputs([heat], logvar)
