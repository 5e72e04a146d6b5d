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
from collections.abc import Callable
from typing import Any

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
    new = nn.Conv2d(
        conv.in_channels + extra,
        conv.out_channels,
        conv.kernel_size,
        stride=conv.stride,
        padding=conv.padding,
        dilation=conv.dilation,
        groups=conv.groups,
        bias=conv.bias is not None,
    )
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
