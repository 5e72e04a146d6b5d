"""The measurement behind tau = 0.05: moment-covariance error against the threshold, the blob size and map noise.

    python -m nn_server.uncertainty.tau_study [--n 200] [--seed 0]

For each sigma (minor-axis std in heatmap cells) it draws n Gaussian maps with a random orientation, an axis ratio
in [1, 1.5] and a sub-cell centre offset (the protocol of tests/test_uncertainty_covariance.py), optionally adds
white noise of a given fraction of the peak (then clips at 0, as the belief map is), and reports the median and
95th percentile of ||Sigma_hat - Sigma||_F / ||Sigma||_F for ``moments`` at several tau and for the corrected
``moments_paper`` (tau = 0.6). Prints a markdown table.
"""

from __future__ import annotations

import argparse

import numpy as np

from nn_server.uncertainty import covariance as C

TAUS = (0.01, 0.05, 0.1, 0.2)
SIGMAS = (1.0, 1.5, 2.0, 3.0, 4.0)
NOISE = (0.0, 0.02)


def _map(sig: np.ndarray, centre: np.ndarray, size: int) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size]
    d = np.stack([xx - centre[0], yy - centre[1]], axis=-1)
    return np.exp(-0.5 * np.einsum("...i,ij,...j->...", d, np.linalg.inv(sig), d))


def errors(sigma: float, noise: float, n: int, seed: int) -> dict[str, np.ndarray]:
    """Relative Frobenius errors per estimator ("moments@tau", "moments_paper") over n random maps."""
    rng = np.random.default_rng(seed)
    size = int(np.ceil(sigma * 1.5 * 8)) + 16
    out: dict[str, list[float]] = {f"moments@{t}": [] for t in TAUS}
    out["moments_paper"] = []
    for _ in range(n):
        th, ratio = rng.uniform(0, np.pi), rng.uniform(1.0, 1.5)
        r = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        sig = r @ np.diag([(sigma * ratio) ** 2, sigma**2]) @ r.T
        c = np.full(2, size / 2.0) + rng.uniform(-0.5, 0.5, 2)
        b = _map(sig, c, size)
        if noise > 0:
            b = np.clip(b + noise * rng.standard_normal(b.shape), 0.0, None)
        for t in TAUS:
            est = C.moments_cells(b, c, tau=t)
            out[f"moments@{t}"].append(np.linalg.norm(est - sig) / np.linalg.norm(sig))
        est = C.moments_paper(b, c, stride=1) - C.quantisation_floor(1)
        out["moments_paper"].append(np.linalg.norm(est - sig) / np.linalg.norm(sig))
    return {k: np.asarray(v) for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    cols = [f"moments@{t}" for t in TAUS] + ["moments_paper"]
    print("relative error ||S_hat - S||_F / ||S||_F, median / p95, " + f"{a.n} maps per row\n")
    print(
        "| noise (x peak) | sigma (cells) | " + " | ".join(c.replace("moments@", "tau=") for c in cols) + " |"
    )
    print("|---|---|" + "---|" * len(cols))
    for noise in NOISE:
        for s in SIGMAS:
            e = errors(s, noise, a.n, a.seed)
            cells = [f"{100 * np.median(e[c]):.1f}% / {100 * np.percentile(e[c], 95):.1f}%" for c in cols]
            print(f"| {noise} | {s} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
