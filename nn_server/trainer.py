"""The trainer: samples -> network input -> loss -> Adam step, plus prediction, validation PCK and checkpoints.

It knows nothing of sockets (the service's ops.py and the `keyloc train` CLI are thin adapters over it).

Input handling (InputConfig, stored in the checkpoint):
- mode "full": the whole image resized to height x width (pixel-centre rule, augment.resize_affine);
- mode "crop": a box padded by crop_pad on every side, grown to the input aspect, resized onto the input. In
  training the box is the sample's box (or the box of its in-image keypoints), jittered like an imperfect source;
  at inference it is the caller's box, else the box of the valid prior keypoints, else the full image; never GT.
- normalize: ImageNet mean/std normalisation (off by default; the thesis found raw images better on real data).

Device: CUDA when available, else CPU. On CPU the default ("auto") uses channels_last and bf16 autocast when the
CPU has native bf16 (AVX512-BF16/AMX), checked once by running a convolution; otherwise it falls back to fp32 in
NCHW (channels_last alone is slower in fp32 on this CPU).
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from keyloc.pixels import Vis, on_image, strict_dataclass
from nn_server import augment as G
from nn_server import checkpoint as C
from nn_server import heatmaps as hm
from nn_server.nets.common import build_model, config_from_dict, config_to_dict

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def _to_dict(obj: object) -> dict:
    d = dataclasses.asdict(obj)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


@dataclass(frozen=True)
class InputConfig:
    height: int = 256
    width: int = 256
    mode: str = "full"  # "full" | "crop"
    crop_pad: float = 0.15
    normalize: bool = False

    def __post_init__(self) -> None:
        if self.mode not in ("full", "crop"):
            raise ValueError("input mode must be 'full' or 'crop'")
        if self.height < 8 or self.width < 8:
            raise ValueError("input height and width must be >= 8")

    to_dict = _to_dict

    @classmethod
    def from_dict(cls, d: dict | None) -> InputConfig:
        return strict_dataclass(cls, d)  # type: ignore[return-value]


@dataclass(frozen=True)
class TrainConfig:
    lr: float = 2.5e-4
    optimizer: str = "adam"  # "adam" (the thesis) | "adamw" (decoupled weight decay) | "sgd" (momentum 0.9)
    weight_decay: float = 0.0
    # "constant" | "cosine" (over total_steps) | "step" | "cosine_time": warm-up over the first warmup_frac of the
    # wall-clock budget, then a cosine to min_lr_ratio, following Trainer.progress (the fraction of the budget
    # used, set by the training loop), so that a run always ends at the end of its schedule within --minutes
    schedule: str = "constant"
    warmup_steps: int = 0
    warmup_frac: float = 0.0
    total_steps: int = 10000  # cosine horizon
    step_every: int = 5000  # "step": multiply lr by gamma every step_every steps
    gamma: float = 0.1
    min_lr_ratio: float = 0.05
    grad_clip: float = 10.0  # max global grad norm (0: off)
    batch_size: int = 8
    device: str = "auto"  # "auto" | "cpu" | "cuda"
    bf16: str = "auto"  # "auto" | "on" | "off"
    channels_last: str = "auto"
    deterministic: bool = False
    seed: int = 0
    augment: bool = True
    geometric: dict = field(default_factory=dict)  # augment.GeometricAug overrides
    photometric: dict = field(default_factory=dict)  # augment.PhotometricAug overrides
    prior_dropout: float = 0.1  # fraction of PK training frames with zeroed prior channels
    prior_noise_px: float = 3.0  # synthetic prior = GT + N(0, this) when a frame has no prior
    target_vis: tuple = (1, 2, 3, 4)  # vis codes that get a Gaussian target (0 = outside: all-zero map)
    hetero_weight: float = 1.0  # weight of part 2's heteroscedastic NLL when the model has a logvar head

    def __post_init__(self) -> None:
        if self.optimizer not in ("adam", "adamw", "sgd"):
            raise ValueError("optimizer must be adam, adamw or sgd")
        if self.schedule not in ("constant", "cosine", "step", "cosine_time"):
            raise ValueError("schedule must be constant, cosine, step or cosine_time")
        if not 0.0 <= self.warmup_frac < 1.0:
            raise ValueError("warmup_frac must lie in [0, 1)")
        for name in ("bf16", "channels_last"):
            if getattr(self, name) not in ("auto", "on", "off"):
                raise ValueError(f"{name} must be auto, on or off")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError("device must be auto, cpu or cuda")
        if self.batch_size < 1 or self.lr <= 0:
            raise ValueError("batch_size must be >= 1 and lr > 0")

    to_dict = _to_dict

    @classmethod
    def from_dict(cls, d: dict | None) -> TrainConfig:
        return strict_dataclass(cls, d)  # type: ignore[return-value]


@dataclass
class Sample:
    """One training frame in its own image's pixels."""

    image: np.ndarray  # uint8 HxWx3 RGB
    uv: np.ndarray  # float64 [K, 2]
    vis: np.ndarray  # int [K], the visibility codes of docs/formats.md
    prior_uv: np.ndarray | None = None  # float64 [K, 2]
    prior_valid: np.ndarray | None = None  # bool [K]
    box: np.ndarray | None = None  # (x0, y0, x1, y1) object box, image px (crop mode)
    frame_id: str = ""


@dataclass
class Prepared:
    image: np.ndarray  # uint8 [H, W, 3], network input frame
    uv: np.ndarray  # [K, 2] input px
    valid: np.ndarray  # [K] bool: has a Gaussian target
    visible: np.ndarray  # [K] bool: vis == 3 and inside the input
    prior_uv: np.ndarray | None
    prior_valid: np.ndarray | None
    A: np.ndarray  # 2x3 image px -> input px


def bf16_supported(device: torch.device, cpu_flags: str | None = None) -> bool:
    """Native bf16 convolution works here (CUDA with bf16, or a CPU with AVX512-BF16/AMX: its flags, then a
    real autocast convolution). Any failure means no (the trainer then runs fp32)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    try:
        if cpu_flags is None:
            with open("/proc/cpuinfo") as f:
                cpu_flags = f.read()
        if "avx512_bf16" not in cpu_flags and "amx_bf16" not in cpu_flags:
            return False
        x = torch.randn(1, 4, 8, 8)
        conv = torch.nn.Conv2d(4, 4, 3, padding=1)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = conv(x)
        return y.dtype == torch.bfloat16 and torch.backends.cpu.get_cpu_capability() != "DEFAULT"
    except Exception:
        return False


def lr_factor(cfg: TrainConfig, step: int, progress: float = 0.0) -> float:
    """Multiplier of the base lr at `step` (0-based): linear warmup, then constant / cosine / step decay.
    "cosine_time" follows `progress` (fraction of the wall-clock budget used) instead of the step:
    warm-up to 1 over [0, warmup_frac), then min + (1 - min) (1 + cos(pi p')) / 2 with p' the rest's fraction."""
    if cfg.schedule == "cosine_time":
        p = min(1.0, max(0.0, progress))
        if cfg.warmup_frac > 0 and p < cfg.warmup_frac:
            return max(p / cfg.warmup_frac, 1e-3)
        q = (p - cfg.warmup_frac) / max(1e-9, 1.0 - cfg.warmup_frac)
        return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * q))
    if cfg.warmup_steps and step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    if cfg.schedule == "cosine":
        p = min(1.0, (step - cfg.warmup_steps) / max(1, cfg.total_steps - cfg.warmup_steps))
        return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * p))
    if cfg.schedule == "step":
        return cfg.gamma ** (step // max(1, cfg.step_every))
    return 1.0


def scale_offset(A: np.ndarray) -> tuple[tuple[float, float], tuple[float, float]]:
    """(scale (sx, sy), offset (x0, y0)) of an axis-aligned input transform in the convention of
    nn_server.uncertainty.covariance.to_image_frame: x_in = (x - x0 + 0.5) * s - 0.5."""
    sx, sy = float(A[0, 0]), float(A[1, 1])
    if abs(A[0, 1]) > 1e-12 or abs(A[1, 0]) > 1e-12:
        raise ValueError("inference transforms are axis-aligned")
    x0 = 0.5 - (A[0, 2] + 0.5) / sx
    y0 = 0.5 - (A[1, 2] + 0.5) / sy
    return (sx, sy), (float(x0), float(y0))


class Trainer:
    """Owns the model, its optimizer and schedule, the input/heatmap rules and the RNGs. Thread-safe via .lock."""

    def __init__(
        self,
        model_config: dict,
        input_cfg: InputConfig | None = None,
        heatmap: hm.HeatmapSpec | None = None,
        train_cfg: TrainConfig | None = None,
        keypoints_sha256: str = "",
        keypoint_names: list[str] | None = None,
    ) -> None:
        self.train_cfg = tc = train_cfg or TrainConfig()
        self.input_cfg = input_cfg or InputConfig()
        if tc.deterministic:
            torch.use_deterministic_algorithms(True)
        torch.manual_seed(tc.seed)
        self.np_rng = np.random.default_rng(tc.seed)
        self.model_cfg = config_from_dict(dict(model_config))
        self.model = build_model(self.model_cfg)
        stride = self.model.stride
        self.heatmap = heatmap or hm.HeatmapSpec(stride=stride, sigma_px=2.0 * stride if stride > 1 else 2.0)
        if self.heatmap.stride != stride:
            raise ValueError(f"heatmap stride {self.heatmap.stride} != the network's output stride {stride}")
        if self.model.loss_kind != "coord_mse":
            self.heatmap.heatmap_size(self.input_cfg.height, self.input_cfg.width)
        self.keypoints_sha256 = keypoints_sha256
        k = self.model.num_keypoints
        self.keypoint_names = list(keypoint_names) if keypoint_names else [f"kp{i:02d}" for i in range(k)]
        if len(self.keypoint_names) != k:
            raise ValueError(f"{len(self.keypoint_names)} keypoint names for {k} keypoints")
        if tc.device == "auto":
            self.device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        else:
            self.device = torch.device(tc.device)
        self.model.to(self.device)
        self.bf16 = tc.bf16 == "on" or (tc.bf16 == "auto" and bf16_supported(self.device))
        # auto: channels_last with bf16 (or on CUDA). Measured here (bench/train.py, 1 thread, 256-feature
        # hourglass, 256x256, batch 8): fp32 NCHW 10.3 s/step, fp32 channels_last 15.3 s, bf16 channels_last 3.4 s.
        self.channels_last = tc.channels_last == "on" or (
            tc.channels_last == "auto" and (self.bf16 or self.device.type == "cuda")
        )
        if self.channels_last:
            self.model.to(memory_format=torch.channels_last)
        self.train_module: torch.nn.Module = self.model  # DistributedDataParallel(model) under torchrun
        self._lanes: list[torch.nn.Module] = []  # the model's copies for step_lanes
        if tc.optimizer == "adam":
            self.optimizer = torch.optim.Adam(self.model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
        elif tc.optimizer == "adamw":
            self.optimizer = torch.optim.AdamW(
                self.model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay
            )
        else:
            self.optimizer = torch.optim.SGD(
                self.model.parameters(), lr=tc.lr, momentum=0.9, weight_decay=tc.weight_decay
            )
        self.step_count = 0
        self.progress = (
            0.0  # fraction of the wall-clock budget used ("cosine_time"), set by the training loop
        )
        self.calibration: dict = {}
        self.metrics: dict = {}
        self.lock = threading.RLock()
        self.geo = G.GeometricAug(**{**G.GeometricAug().to_dict(), **tc.geometric})
        self.photometric = G.Photometric(G.PhotometricAug(**tc.photometric)) if tc.augment else None
        self.last_loss = float("nan")

    # ----- input -------------------------------------------------------------------------------------------

    @property
    def input_hw(self) -> tuple[int, int]:
        return self.input_cfg.height, self.input_cfg.width

    def _base_affine(self, image_hw: tuple[int, int], box: np.ndarray | None) -> np.ndarray:
        if self.input_cfg.mode == "full" or box is None:
            if self.input_cfg.mode == "crop":
                box = np.array([-0.5, -0.5, image_hw[1] - 0.5, image_hw[0] - 0.5])
                c, size = G.square_box(box, 0.0, self.input_cfg.width / self.input_cfg.height)
                return G.crop_affine(c, size, self.input_hw)
            return G.resize_affine(image_hw, self.input_hw)
        c, size = G.square_box(box, self.input_cfg.crop_pad, self.input_cfg.width / self.input_cfg.height)
        return G.crop_affine(c, size, self.input_hw)

    def inference_affine(
        self,
        image_hw: tuple[int, int],
        box: np.ndarray | None = None,
        prior_uv: np.ndarray | None = None,
        prior_valid: np.ndarray | None = None,
    ) -> np.ndarray:
        """Image px -> input px at inference: the caller's box, else the valid prior's box, else the full image."""
        if box is None and self.input_cfg.mode == "crop" and prior_uv is not None:
            ok = np.ones(len(prior_uv), bool) if prior_valid is None else np.asarray(prior_valid, bool)
            if ok.any():
                p = prior_uv[ok]
                box = np.array([p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()])
        return self._base_affine(image_hw, box)

    def prepare(self, s: Sample, train: bool, rng: np.random.Generator | None = None) -> Prepared:
        """Map a sample into the network input frame (with augmentation when train)."""
        rng = rng if rng is not None else self.np_rng
        tc = self.train_cfg
        hw = s.image.shape[:2]
        vis = np.asarray(s.vis).astype(np.int64)
        in_img = vis != Vis.OUTSIDE
        if train:
            box = s.box
            if self.input_cfg.mode == "crop":
                if box is None and in_img.any():
                    p = s.uv[in_img]
                    box = np.array([p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()])
                if box is not None:
                    box = G.jitter_box(box, self.geo.crop_jitter if tc.augment else 0.0, rng)
            A = self._base_affine(hw, box)
            if tc.augment:
                A_aug, _ = G.augment_affine(self.input_hw, rng, self.geo)
                A = G.compose(A_aug, A)
        else:
            A = self.inference_affine(hw, s.box, s.prior_uv, s.prior_valid)
        img = G.warp(s.image, A, self.input_hw)
        uv = G.apply_affine(A, s.uv)
        h, w = self.input_hw
        inside = on_image(uv, w, h)
        valid = np.isin(vis, tc.target_vis) & inside
        visible = (vis == Vis.VISIBLE) & inside
        prior_uv = prior_valid = None
        if self.model.uses_priors:
            if s.prior_uv is not None:
                prior_uv = G.apply_affine(A, s.prior_uv)
                prior_valid = (
                    np.ones(len(uv), bool) if s.prior_valid is None else np.asarray(s.prior_valid, bool)
                )
            elif train:
                prior_uv = uv + rng.normal(0.0, tc.prior_noise_px, size=uv.shape)
                prior_valid = in_img.copy()
            if train and rng.random() < tc.prior_dropout:
                prior_uv = prior_valid = None
        if train and self.photometric is not None:
            img = self.photometric(img, rng)
        return Prepared(img, uv, valid, visible, prior_uv, prior_valid, A)

    def input_tensor(self, preps: list[Prepared]) -> torch.Tensor:
        """[B, C, H, W] float32: RGB in [0, 1] (or ImageNet-normalised) + prior channels for PK models."""
        imgs = np.stack([p.image for p in preps]).astype(np.float32) / 255.0
        if self.input_cfg.normalize:
            imgs = (imgs - IMAGENET_MEAN) / IMAGENET_STD
        x = torch.from_numpy(imgs).permute(0, 3, 1, 2)
        if self.model.uses_priors:
            k = self.model.num_keypoints
            pri = np.stack(
                [
                    hm.prior_heatmaps(p.prior_uv, p.prior_valid, self.input_hw, k, self.heatmap.sigma_px)
                    for p in preps
                ]
            )
            x = torch.cat([x, torch.from_numpy(pri)], dim=1)
        x = x.to(self.device)
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last else x.contiguous()

    def make_batch(self, samples: list[Sample], train: bool = True) -> dict:
        preps = [self.prepare(s, train) for s in samples]
        return {
            "x": self.input_tensor(preps),
            "uv": torch.from_numpy(np.stack([p.uv for p in preps])).to(self.device),
            "valid": torch.from_numpy(np.stack([p.valid for p in preps])).to(self.device),
        }

    # ----- training ----------------------------------------------------------------------------------------

    def _autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16)

    def loss(self, out: dict, batch: dict) -> torch.Tensor:
        kind = self.model.loss_kind
        if kind == "centernet":
            from nn_server.nets.centernet import centernet_loss

            return centernet_loss(out, batch, self.model.config)
        uv, valid = batch["uv"], batch["valid"]
        h, w = self.input_hw
        if kind == "coord_mse":
            scale = torch.tensor([w, h], dtype=torch.float64, device=uv.device)
            target = ((uv + 0.5) / scale).float()
            err = ((out["coords01"].float() - target) ** 2).sum(-1)
            m = valid.float()
            return (err * m).sum() / m.sum().clamp_min(1.0)
        s = self.heatmap.stride
        size = (h // s, w // s)
        target = hm.render_gaussians_torch(uv, valid, size, s, self.heatmap.sigma_px)
        total = torch.zeros((), device=uv.device)
        for heat in out["heatmaps"]:
            heat = heat.float()
            if kind == "mse":
                total = total + ((heat - target) ** 2).mean()
            else:  # "ce_l1"
                m = valid.float()
                q = target.flatten(2)
                q = q / q.sum(-1, keepdim=True).clamp_min(1e-12)
                ce = -(q * F.log_softmax(heat.flatten(2), dim=-1)).sum(-1)
                l1 = (hm.soft_argmax(heat, s) - uv.float()).abs().sum(-1)
                lw = getattr(self.model.config, "l1_weight", 0.1)
                total = total + ((ce + lw * l1) * m).sum() / m.sum().clamp_min(1.0)
        if "logvar" in out and self.train_cfg.hetero_weight > 0:
            from nn_server.uncertainty.hetero import hetero_loss  # part 2 owns the loss

            pred_uv, _ = hm.decode(out["heatmaps"][-1], s, self.heatmap.decoder)
            pred_cells = torch.from_numpy(hm.image_to_heatmap(pred_uv, s)).to(uv.device)
            gt_cells = (uv - (s - 1) / 2.0) / s
            total = total + self.train_cfg.hetero_weight * hetero_loss(
                out["logvar"].float(), pred_cells, gt_cells, s, visible=valid
            )
        return total

    def step(self, batch: dict) -> dict:
        """One optimisation step on a batch from make_batch; returns {"loss", "lr", "grad_norm", "step"}."""
        with self.lock:
            self.model.train()
            lr = self._set_lr()
            self.optimizer.zero_grad(set_to_none=True)
            return self._apply_step(self._backward(self.train_module, batch), lr)

    def _set_lr(self) -> float:
        """The schedule's learning rate for this step, set on every parameter group."""
        lr = self.train_cfg.lr * lr_factor(self.train_cfg, self.step_count, self.progress)
        for g in self.optimizer.param_groups:
            g["lr"] = lr
        return lr

    def _backward(self, module: torch.nn.Module, batch: dict) -> float:
        """Forward (under autocast, which is per thread), loss and backward of one batch through `module`,
        accumulating into its gradients; the loss. FloatingPointError on a non-finite loss."""
        with self._autocast():
            out = module(batch["x"])
        loss = self.loss(out, batch)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite loss at step {self.step_count}")
        loss.backward()
        return float(loss.detach())

    def _apply_step(self, loss: float, lr: float) -> dict:
        """Clipping, the optimizer step and the step's bookkeeping once the model holds this step's gradients."""
        gn = self.post_backward()
        self.optimizer.step()
        self.step_count += 1
        self.last_loss = float(loss)
        return {"loss": self.last_loss, "lr": lr, "grad_norm": gn, "step": self.step_count}

    def step_lanes(self, batches: list[dict]) -> dict:
        """One optimisation step on several batches at once, each forward/backward on its own thread and its
        own copy of the model ("lanes": data parallel inside one process, for a core that would idle), their
        gradients averaged into the model's before clipping and the optimizer step, as DDP averages them.

        With torch at one intra-op thread each lane runs on one core; a lane's backward runs on the thread that
        started it (CPU autograd), so the lanes overlap. Before the lanes run every copy takes the model's
        parameters and buffers (so a copy's own batch-norm statistics update is dropped). With one batch this
        is `step`. Returns step's dict, the loss the mean of the lanes'."""
        if len(batches) == 1:
            return self.step(batches[0])
        with self.lock:
            self.model.train()
            lr = self._set_lr()
            while len(self._lanes) < len(batches) - 1:
                self._lanes.append(copy.deepcopy(self.model))
            replicas = [self.model, *self._lanes[: len(batches) - 1]]
            # every copy starts from the model's weights (single steps may come between two lane steps)
            with torch.no_grad():
                main = self.model.state_dict()
                for m in replicas[1:]:
                    for k, v in m.state_dict().items():
                        v.copy_(main[k])
            losses: list = [None] * len(batches)
            errors: list = []

            def run(i: int) -> None:
                try:
                    m = replicas[i]
                    m.train()
                    m.zero_grad(set_to_none=True)
                    losses[i] = self._backward(self.train_module if i == 0 else m, batches[i])
                except Exception as e:  # re-raised on the calling thread
                    errors.append(e)

            threads = [threading.Thread(target=run, args=(i,), daemon=True) for i in range(1, len(batches))]
            for th in threads:
                th.start()
            run(0)
            for th in threads:
                th.join()
            if errors:
                raise errors[0]
            with torch.no_grad():
                for params in zip(*(m.parameters() for m in replicas)):
                    if params[0].grad is None:
                        continue
                    for q in params[1:]:
                        params[0].grad.add_(q.grad)
                    params[0].grad.div_(len(replicas))
            return self._apply_step(float(np.mean(losses)), lr)

    def post_backward(self) -> float:
        """Gradient clipping (DDP overrides nothing here: gradients are already averaged by then)."""
        clip = self.train_cfg.grad_clip
        params = [p for p in self.model.parameters() if p.grad is not None]
        if clip > 0:
            return float(torch.nn.utils.clip_grad_norm_(params, clip))
        return float(torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in params])))

    def train_on(self, samples: list[Sample]) -> dict:
        return self.step(self.make_batch(samples, train=True))

    # ----- inference ---------------------------------------------------------------------------------------

    def forward_eval(self, x: torch.Tensor, bf16: bool | None = None) -> dict:
        with self.lock, torch.no_grad():
            self.model.eval()
            with torch.autocast(
                self.device.type, dtype=torch.bfloat16, enabled=self.bf16 if bf16 is None else bf16
            ):
                return self.model(x)

    def decode_output(self, out: dict) -> tuple[np.ndarray, np.ndarray]:
        """(uv [B, K, 2] input px, score [B, K]) from a network output."""
        if "uv" in out:
            uv = out["uv"].detach().float().cpu().numpy().astype(np.float64)
            return uv, np.ones(uv.shape[:2])
        return hm.decode(out["heatmaps"][-1], self.heatmap.stride, self.heatmap.decoder)

    def predict_arrays(
        self,
        image: np.ndarray,
        prior_uv: np.ndarray | None = None,
        prior_valid: np.ndarray | None = None,
        box: np.ndarray | None = None,
        bf16: bool | None = None,
    ) -> dict:
        """One deterministic pass: {"uv" [K, 2] image px, "score" [K], "cov" [K, 2, 2] image px^2, "A",
        "heatmaps" [K, h, w] or None}. The covariance here is only the quantisation floor (s^2/12) I mapped to
        the image; part 2 (nn_server.uncertainty) computes real ones."""
        s = Sample(
            image,
            np.zeros((self.model.num_keypoints, 2)),
            np.zeros(self.model.num_keypoints, int),
            prior_uv,
            prior_valid,
            box,
        )
        p = self.prepare(s, train=False)
        x = self.input_tensor([p])
        out = self.forward_eval(x, bf16)
        uv_in, score = self.decode_output(out)
        Ainv = G.invert(p.A)
        uv = G.apply_affine(Ainv, uv_in[0])
        stride = self.heatmap.stride
        D = Ainv[:, :2]
        cov_in = np.eye(2) * (stride * stride / 12.0)
        cov = np.broadcast_to(D @ cov_in @ D.T, (len(uv), 2, 2)).copy()
        heat = out["heatmaps"][-1][0].float().cpu().numpy() if out.get("heatmaps") else None
        return {"uv": uv, "score": score[0], "cov": cov, "A": p.A, "heatmaps": heat, "x": x}

    def evaluate(self, samples: list[Sample], thresholds: tuple = (2.0, 5.0)) -> dict:
        """PCK@t px (image px) over the visible (vis = 3) keypoints, plus mean/median error and count.

        Inference input rule throughout; in crop mode a sample's `box` acts as the caller's box (for dataset
        validation: the annotated box, i.e. an oracle detector, so that PCK measures the keypoint network).
        """
        errs = []
        for s in samples:
            r = self.predict_arrays(s.image, s.prior_uv, s.prior_valid, s.box)
            vis = np.asarray(s.vis) == Vis.VISIBLE
            errs.append(np.linalg.norm(r["uv"] - s.uv, axis=1)[vis])
        e = np.concatenate(errs) if errs else np.zeros(0)
        res = {f"pck@{t:g}px": float((e <= t).mean()) if e.size else float("nan") for t in thresholds}
        res.update(
            {
                "mean_err_px": float(e.mean()) if e.size else float("nan"),
                "median_err_px": float(np.median(e)) if e.size else float("nan"),
                "n": int(e.size),
            }
        )
        return res

    # ----- checkpoints -------------------------------------------------------------------------------------

    def checkpoint(self) -> dict:
        with self.lock:
            sd = {k: v.detach().cpu().contiguous() for k, v in self.model.state_dict().items()}
            return {
                "format": C.FORMAT,
                "version": C.VERSION,
                "model_config": config_to_dict(self.model_cfg),
                "state_dict": sd,
                "optimizer": _to_cpu(self.optimizer.state_dict()),
                "scheduler": {
                    "kind": self.train_cfg.schedule,
                    "step": self.step_count,
                    "base_lr": self.train_cfg.lr,
                },
                "step": self.step_count,
                "keypoints_sha256": self.keypoints_sha256,
                "keypoint_names": list(self.keypoint_names),
                "input": self.input_cfg.to_dict(),
                "heatmap": self.heatmap.to_dict(),
                "train": self.train_cfg.to_dict(),
                "calibration": dict(self.calibration),
                "metrics": dict(self.metrics),
                "rng_state": C.capture_rng(self.np_rng),
                "torch_version": str(torch.__version__),
            }

    def save(self, path: str | Path) -> Path:
        return C.save_checkpoint(path, self.checkpoint())

    @classmethod
    def from_checkpoint(
        cls, ckpt: dict | str | Path, train_overrides: dict | None = None, restore_rng: bool = True
    ) -> Trainer:
        """Rebuild a trainer (weights, optimizer, step, RNG) from a checkpoint dict or path."""
        if not isinstance(ckpt, dict):
            ckpt = C.load_checkpoint(ckpt)
        tcd = {**ckpt.get("train", {}), **(train_overrides or {})}
        t = cls(
            ckpt["model_config"],
            InputConfig.from_dict(ckpt["input"]),
            hm.HeatmapSpec.from_dict(ckpt["heatmap"]),
            TrainConfig.from_dict(tcd),
            ckpt.get("keypoints_sha256", ""),
            ckpt.get("keypoint_names"),
        )
        t.model.load_state_dict(ckpt["state_dict"])
        if ckpt.get("optimizer"):
            t.optimizer.load_state_dict(ckpt["optimizer"])
        t.step_count = int(ckpt["step"])
        t.calibration = dict(ckpt.get("calibration") or {})
        t.metrics = dict(ckpt.get("metrics") or {})
        if restore_rng and ckpt.get("rng_state"):
            C.restore_rng(ckpt["rng_state"], t.np_rng)
        return t


def _to_cpu(obj: object) -> object:
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(_to_cpu(v) for v in obj)
    return obj


class TrainLog:
    """CSV log (step, loss, lr, elapsed_s, then validation columns when present) and a loss/PCK curve PNG."""

    FIELDS = ("step", "loss", "lr", "elapsed_s", "val_pck2", "val_pck5", "val_mean_err_px")

    def __init__(self, path: str | Path, resume_step: int | None = None) -> None:
        self.path = Path(path)
        rows = []
        if resume_step is not None and self.path.exists():
            # keep the rows up to the checkpoint the run resumes from; later ones are recomputed
            with open(self.path) as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "w", newline="") as f:
            wr = csv.DictWriter(f, fieldnames=self.FIELDS)
            wr.writeheader()
            wr.writerows(rows)
        self.t0 = time.perf_counter()

    def write(self, row: dict) -> None:
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.FIELDS).writerow({k: row.get(k, "") for k in self.FIELDS})

    def plot(self, png: str | Path) -> Path:
        return plot_curve(self.path, png)


def write_history(csv_path: str | Path, rows: list[tuple[int, float, float]]) -> Path:
    """A TrainLog-format CSV from (step, loss, lr) rows (the online trainer's history)."""
    csv_path = Path(csv_path)
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    with open(csv_path, "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=TrainLog.FIELDS)
        wr.writeheader()
        for step, loss, lr in rows:
            wr.writerow({"step": step, "loss": loss, "lr": lr})
    return csv_path


def plot_curve(csv_path: str | Path, png: str | Path) -> Path:
    """Loss (log scale) and validation PCK@2px against step, from a TrainLog CSV, as a PNG (matplotlib Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    steps = [int(r["step"]) for r in rows]
    loss = [float(r["loss"]) for r in rows]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(steps, loss, lw=0.8, label="train loss")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    if loss and min(loss) > 0:
        ax.set_yscale("log")
    val = [(int(r["step"]), float(r["val_pck2"])) for r in rows if r.get("val_pck2")]
    if val:
        ax2 = ax.twinx()
        ax2.plot(*zip(*val), "o-", color="C1", label="val PCK@2px")
        ax2.set_ylabel("PCK@2px")
        ax2.set_ylim(0, 1)
        ax2.legend(loc="lower left")
    ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)
    return Path(png)
