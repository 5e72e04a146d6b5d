"""The localiser of the two-stage estimator: a tiny CenterNet (Zhou et al. 2019, "Objects as Points") on the
whole image downscaled to 160x120.

    input 160x120; stem 3x3 stride 2; stages of basic blocks to strides 4, 8, 16; bilinear + lateral decoder
    back to stride 4 (40x30 cells); three heads per cell:
      heat   [C]   logit of "an object centre of class c is in this cell" (sigmoid)
      offset [2]   the centre's sub-cell position (input px, relative to the cell centre)
      size   [2]   log of the object's amodal box width and height (input px)

Cell x's centre is at input px 4 x + 1.5 (keyloc.decode.LOCALIZER_STRIDE, LOCALIZER_CELL_CENTRE).

Loss (CenterNet's): the penalty-reduced focal loss (alpha 2, beta 4) of the heat map against Gaussian peaks at
the true centres, plus L1 of offset and log size at the true centre cells. Decoding: the top peaks of the heat map
(3x3 max-pooling as non-maximum suppression), score = sigmoid of the peak; centre = cell centre + offset; box =
centre -+ size / 2. A frame without the object (the trainer shows a few) teaches a low score, which is how
`predict` says "not found".

Measured here (one thread, fp32 channels_last, batch 16): 0.19 M parameters.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from keyloc.decode import LOCALIZER_CELL_CENTRE as CELL_CENTRE
from keyloc.decode import LOCALIZER_STRIDE as STRIDE
from nn_server.nets.common import default_init, register_model
from nn_server.nets.cropnet import BasicBlock


@dataclass(frozen=True)
class CentreNetConfig:
    name: str = "centernet"
    num_classes: int = 1
    stem: int = 16
    widths: tuple[int, ...] = (24, 48, 96)
    decoder: int = 32
    size_weight: float = 0.1
    offset_weight: float = 1.0
    sigma_cells: float = 1.0  # Gaussian peak of the heat target, in cells

    # the trainer reads these attributes of every model
    num_keypoints: int = 1

    def __post_init__(self) -> None:
        if len(self.widths) != 3:
            raise ValueError("widths must hold 3 stage widths (strides 4, 8, 16)")
        if self.num_classes < 1:
            raise ValueError("num_classes must be >= 1")


@register_model("centernet", CentreNetConfig)
class CentreNet(nn.Module):
    loss_kind = "centernet"
    uses_priors = False

    def __init__(self, cfg: CentreNetConfig) -> None:
        super().__init__()
        self.config = cfg
        self.num_keypoints = cfg.num_classes
        self.in_channels = 3
        self.stride = STRIDE
        self.stem = nn.Sequential(
            nn.Conv2d(3, cfg.stem, 3, 2, 1, bias=False), nn.BatchNorm2d(cfg.stem), nn.ReLU(True)
        )
        stages, cin = [], cfg.stem
        for c in cfg.widths:
            stages.append(nn.Sequential(BasicBlock(cin, c, 2), BasicBlock(c, c, 1)))
            cin = c
        self.stages = nn.ModuleList(stages)
        d = cfg.decoder
        self.lateral = nn.ModuleList([nn.Conv2d(c, d, 1) for c in cfg.widths])
        self.fuse = nn.ModuleList(
            [
                nn.Sequential(nn.Conv2d(d, d, 3, 1, 1, bias=False), nn.BatchNorm2d(d), nn.ReLU(True))
                for _ in range(2)
            ]
        )
        self.heat = nn.Conv2d(d, cfg.num_classes, 1)
        self.offset = nn.Conv2d(d, 2, 1)
        self.size = nn.Conv2d(d, 2, 1)
        default_init(self)
        nn.init.constant_(self.heat.bias, -2.19)  # CenterNet's prior: sigmoid(-2.19) = 0.1
        nn.init.normal_(self.heat.weight, std=1e-3)

    def forward(self, x: torch.Tensor) -> dict:
        f = self.stem(x)
        feats = []
        for st in self.stages:
            f = st(f)
            feats.append(f)
        y = self.lateral[2](feats[2])
        for i, j in enumerate((1, 0)):
            y = F.interpolate(
                y, size=feats[j].shape[-2:], mode="bilinear", align_corners=False
            ) + self.lateral[j](feats[j])
            y = self.fuse[i](y)
        return {"heat": self.heat(y), "offset": self.offset(y), "size": self.size(y)}


def focal_loss(
    logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0
) -> torch.Tensor:
    """CenterNet's penalty-reduced pixel-wise focal loss, normalised by the number of objects (target == 1)."""
    p = torch.sigmoid(logits.float()).clamp(1e-4, 1 - 1e-4)
    pos = target >= 1.0 - 1e-6
    pos_loss = -torch.log(p) * (1 - p) ** alpha * pos
    neg_loss = -torch.log(1 - p) * p**alpha * (1 - target) ** beta * (~pos)
    n = pos.sum().clamp_min(1)
    return (pos_loss.sum() + neg_loss.sum()) / n


def centernet_targets(
    centre_in: torch.Tensor,
    size_in: torch.Tensor,
    present: torch.Tensor,
    hw: tuple[int, int],
    sigma_cells: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Heat target [B, 1, h, w], the true centre's cell (long [B, 2]: x, y), offset [B, 2] (input px) and log size
    [B, 2] for centres given in input px (stride-4 cells: cell j's centre is at input px 4 j + 1.5)."""
    h, w = hw
    cell = (centre_in - CELL_CENTRE) / STRIDE
    ij = torch.round(cell).long()
    ij[:, 0] = ij[:, 0].clamp(0, w - 1)
    ij[:, 1] = ij[:, 1].clamp(0, h - 1)
    xs = torch.arange(w, dtype=torch.float32, device=centre_in.device)
    ys = torch.arange(h, dtype=torch.float32, device=centre_in.device)
    gx = torch.exp(-((xs[None, :] - ij[:, :1].float()) ** 2) / (2 * sigma_cells**2))
    gy = torch.exp(-((ys[None, :] - ij[:, 1:].float()) ** 2) / (2 * sigma_cells**2))
    heat = (gy[:, :, None] * gx[:, None, :]) * present.float()[:, None, None]
    offset = centre_in - (ij.float() * STRIDE + CELL_CENTRE)
    log_size = torch.log(size_in.clamp_min(1.0))
    return heat[:, None], ij, offset, log_size


def centernet_loss(out: dict, batch: dict, cfg: CentreNetConfig) -> torch.Tensor:
    """Focal loss + offset_weight * L1(offset) + size_weight * L1(log size), the last two at true centres."""
    heat = out["heat"].float()
    b, _, h, w = heat.shape
    target, ij, off_t, size_t = centernet_targets(
        batch["centre"], batch["size"], batch["present"], (h, w), cfg.sigma_cells
    )
    loss = focal_loss(heat, target)
    m = batch["present"]
    if m.any():
        r = torch.arange(b, device=heat.device)[m]
        off_p = out["offset"].float()[r, :, ij[m, 1], ij[m, 0]]
        size_p = out["size"].float()[r, :, ij[m, 1], ij[m, 0]]
        loss = (
            loss
            + cfg.offset_weight * (off_p - off_t[m]).abs().mean()
            + cfg.size_weight * (size_p - size_t[m]).abs().mean() * 4.0
        )
    return loss


def decode_centres(out: dict, k: int = 5) -> list[list[tuple[float, float, float, float, float, int]]]:
    """Per image, the top-k peaks as (score, u, v, w, h, class) in input px (3x3 max-pool NMS): the batched torch
    twin of keyloc.decode.decode_centres (which documents the rule; the ONNX runtime uses that one)."""
    heat = torch.sigmoid(out["heat"].float())
    peaks = heat * (F.max_pool2d(heat, 3, 1, 1) == heat)
    b, c, h, w = heat.shape
    flat = peaks.reshape(b, -1)
    scores, idx = flat.topk(min(k, flat.shape[1]), dim=1)
    res = []
    for i in range(b):
        items = []
        for s, j in zip(scores[i].tolist(), idx[i].tolist()):
            cls, rem = divmod(j, h * w)
            y, x = divmod(rem, w)
            off = out["offset"][i, :, y, x].float()
            size = torch.exp(out["size"][i, :, y, x].float())
            u = STRIDE * x + CELL_CENTRE + float(off[0])
            v = STRIDE * y + CELL_CENTRE + float(off[1])
            items.append((float(s), u, v, float(size[0]), float(size[1]), int(cls)))
        res.append(items)
    return res
