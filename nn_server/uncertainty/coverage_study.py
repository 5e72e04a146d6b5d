"""Coverage of the four covariance methods before and after calibration, on a small trained network.

    python -m nn_server.uncertainty.coverage_study [--steps 600] [--frames 500] [-t 20]

The network (a conv trunk to stride 2, an MCDropout, a heatmap head and a log-variance head) is trained on noisy
images of one Gaussian blob whose noise level varies per image (so the location error is heteroscedastic), with
the heatmap MSE plus 0.1 x the heteroscedastic NLL. Calibration is fitted on one held-out split and the
Mahalanobis coverage at s = 0.5 .. 3 is reported on a second one, uncalibrated and calibrated, beside the ideal
1 - exp(-s**2/2). Prints markdown tables. Numbers in docs/guide/uncertainty.md come from this script.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from torch import nn

from nn_server import heatmaps as hm
from nn_server.nets.common import MCDropout
from nn_server.uncertainty.calibration import (
    REPORT_S,
    coverage,
    fit_calibration,
    ideal_coverage,
    mahalanobis_sq,
)
from nn_server.uncertainty.hetero import hetero_loss
from nn_server.uncertainty.predict import raw_covariances, run_passes

SIZE, STRIDE, SIGMA_PX = 32, 2, 2.0


class BlobNet(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.trunk = nn.Sequential(
            nn.Conv2d(3, 24, 3, padding=1),
            nn.BatchNorm2d(24),
            nn.ReLU(),
            nn.AvgPool2d(2),
            nn.Conv2d(24, 24, 3, padding=1),
            nn.ReLU(),
        )
        self.dropout = MCDropout(0.1)
        self.body = nn.Sequential(nn.Conv2d(24, 24, 3, padding=1), nn.ReLU())
        self.heat = nn.Conv2d(24, 1, 3, padding=1)
        self.logvar = nn.Conv2d(24, 1, 3, padding=1)

    def forward_prefix(self, x):
        return {"f": self.trunk(x)}

    def forward_suffix(self, state):
        f = self.body(self.dropout(state["f"]))
        return {"heatmaps": [self.heat(f)], "logvar": self.logvar(f)}

    def forward(self, x):
        return self.forward_suffix(self.forward_prefix(x))


def blob_frames(n: int, rng: np.random.Generator) -> tuple[torch.Tensor, np.ndarray]:
    uv = rng.uniform(6, SIZE - 7, (n, 1, 2))
    yy, xx = np.mgrid[0:SIZE, 0:SIZE]
    img = np.exp(-((xx - uv[:, 0, 0, None, None]) ** 2 + (yy - uv[:, 0, 1, None, None]) ** 2) / (2 * 1.5**2))
    img = img + rng.uniform(0.05, 0.6, (n, 1, 1)) * rng.standard_normal(img.shape)
    return torch.from_numpy(np.repeat(img[:, None], 3, axis=1)).float(), uv


def train(steps: int, seed: int = 0) -> BlobNet:
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    model = BlobNet()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    size_hw = (SIZE // STRIDE, SIZE // STRIDE)
    for _ in range(steps):
        x, uv = blob_frames(32, rng)
        target = torch.from_numpy(
            np.stack([hm.render_gaussians(u, None, size_hw, STRIDE, SIGMA_PX) for u in uv])
        )
        out = model(x)
        heat = out["heatmaps"][-1]
        pred_uv, _ = hm.decode(heat, STRIDE)
        pred = torch.from_numpy(hm.image_to_heatmap(pred_uv, STRIDE))
        gt = torch.from_numpy(hm.image_to_heatmap(uv, STRIDE))
        loss = ((heat - target) ** 2).mean() + 0.1 * hetero_loss(out["logvar"], pred, gt, STRIDE)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--frames", type=int, default=500)
    ap.add_argument("-t", type=int, default=20)
    a = ap.parse_args()
    torch.set_num_threads(1)
    model = train(a.steps)
    spec = hm.HeatmapSpec(stride=STRIDE, sigma_px=SIGMA_PX)

    def split(seed: int):
        x, uv = blob_frames(a.frames, np.random.default_rng(seed))
        return [(x[i : i + 1], uv[i], np.ones(1, dtype=bool)) for i in range(a.frames)]

    cal = fit_calibration(model, split(1), spec, t=a.t, seed=0, chunk=a.t)
    held = split(2)
    arrays = [run_passes(model, x, spec, a.t, 100_000 + i, chunk=a.t) for i, (x, _, _) in enumerate(held)]
    err = np.concatenate([ar.uv - uv for ar, (_, uv, _) in zip(arrays, held)])
    print(f"BlobNet, {a.steps} steps; t = {a.t}; fit on {a.frames} keypoints, tested on {a.frames} others")
    print(
        f"decoding error on the test split: RMS per axis {np.sqrt(np.mean(err**2)):.3f} px; "
        f"tau_obs^-1 (fit split) = {cal.obs_var_px2:.4f} px^2\n"
    )
    print("| method | scale k | " + " | ".join(f"s={s:g}" for s in REPORT_S) + " |")
    print("|---|---|" + "---|" * len(REPORT_S))
    print("| ideal | | " + " | ".join(f"{v:.3f}" for v in ideal_coverage(np.array(REPORT_S))) + " |")
    for method, k in cal.scales.items():
        covs = np.concatenate([raw_covariances(ar, method, cal.obs_var_px2) for ar in arrays])
        d2 = mahalanobis_sq(err, covs)
        unc, calib = coverage(d2, REPORT_S), coverage(d2, REPORT_S, k)
        print(f"| {method}, uncalibrated | | " + " | ".join(f"{v:.3f}" for v in unc) + " |")
        print(f"| {method}, calibrated | {k:.4g} | " + " | ".join(f"{v:.3f}" for v in calib) + " |")


if __name__ == "__main__":
    main()
