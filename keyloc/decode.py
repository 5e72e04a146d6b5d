"""Network outputs -> pixels: the decoding rules of the two-stage estimator, in numpy (no torch).

Stride rule (OpenCV pixel centres). A heatmap of stride s has one cell per s x s block of input pixels;
cell (x, y) covers input pixels [s x, s x + s - 1], so its centre is at input pixel s x + (s - 1)/2. The
localiser's stride is 4: cell (x, y) has its centre at input px (4 x + 1.5, 4 y + 1.5).

The torch training side (nn_server.heatmaps, nn_server.two_stage.model, nn_server.nets.centernet,
nn_server.uncertainty) and the torch-free ONNX runtime (clients/onnx_predict.py) share these functions and
constants; docs/formats.md "ONNX export" writes them out for other runtimes.
"""

from __future__ import annotations

import numpy as np

from keyloc.affine import box_from_centre_size

DECODERS = ("dark", "local", "softargmax")  # the keypoint network's per-pass decoders
LOCALIZER_STRIDE = 4  # input px per localiser heat-map cell
LOCALIZER_CELL_CENTRE = (LOCALIZER_STRIDE - 1) / 2.0  # cell x's centre is at input px 4 x + 1.5
DARK_LOG_FLOOR = 1e-10  # DARK takes log(max(P, floor))


def image_to_heatmap(uv: np.ndarray, stride: int) -> np.ndarray:
    """Input pixel (u, v) -> heatmap cell coordinates ((u - (s-1)/2)/s, (v - (s-1)/2)/s)."""
    uv = np.asarray(uv, dtype=np.float64)
    return (uv - (stride - 1) / 2.0) / stride


def heatmap_to_image(xy: np.ndarray, stride: int) -> np.ndarray:
    """Heatmap cell coordinates (x, y) -> input pixel (s*x + (s-1)/2, s*y + (s-1)/2)."""
    xy = np.asarray(xy, dtype=np.float64)
    return xy * stride + (stride - 1) / 2.0


def dark_offsets(flat: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """DARK's sub-cell offsets [n, 2] (cells) of maps flat [n, h, w] about their argmax cells (mx, my): a
    Newton step -H^-1 g on L = log(max(B, 1e-10)) with central differences (g = (dx, dy), H = [[dxx, dxy],
    [dxy, dyy]], dxy = (L[+1,+1] - L[+1,-1] - L[-1,+1] + L[-1,-1]) / 4); the 2-D step where both axes lie
    inside the map, dxx < 0 and det H > 1e-12, else a 1-D step -d/dd on each inside axis with dd < -1e-12
    (0 otherwise); clipped to [-1, 1] cells."""
    n, h, w = flat.shape
    # Pad with edge values so that indices are always valid; the masks below drop border axes.
    lg = np.log(np.maximum(np.pad(flat, ((0, 0), (1, 1), (1, 1)), mode="edge"), DARK_LOG_FLOOR))
    r = np.arange(n)
    cy, cx = my + 1, mx + 1

    def at(dy: int, dx: int) -> np.ndarray:
        return lg[r, cy + dy, cx + dx]

    c = at(0, 0)
    dx = 0.5 * (at(0, 1) - at(0, -1))
    dy = 0.5 * (at(1, 0) - at(-1, 0))
    dxx = at(0, 1) - 2 * c + at(0, -1)
    dyy = at(1, 0) - 2 * c + at(-1, 0)
    dxy = 0.25 * (at(1, 1) - at(1, -1) - at(-1, 1) + at(-1, -1))
    x_ok = (mx > 0) & (mx < w - 1)
    y_ok = (my > 0) & (my < h - 1)
    off = np.zeros((n, 2))
    det = dxx * dyy - dxy * dxy
    full = x_ok & y_ok & (dxx < 0) & (det > 1e-12)
    with np.errstate(divide="ignore", invalid="ignore"):
        ox = -(dyy * dx - dxy * dy) / det
        oy = -(dxx * dy - dxy * dx) / det
        off[full, 0] = ox[full]
        off[full, 1] = oy[full]
        # Per-axis 1-D fit where the 2-D Hessian is unusable.
        ax = ~full & x_ok & (dxx < -1e-12)
        ay = ~full & y_ok & (dyy < -1e-12)
        off[ax, 0] = -dx[ax] / dxx[ax]
        off[ay, 1] = -dy[ay] / dyy[ay]
    return np.clip(np.nan_to_num(off), -1.0, 1.0)


def decode_softmax(logits: np.ndarray, stride: int, decoder: str) -> tuple[np.ndarray, np.ndarray]:
    """(uv [..., 2] input px, score [...]) from softmax logits [..., h, w]; P = each map's spatial softmax.

    dark: (argmax + dark_offsets(P)) (a Newton step on log P = the logits up to a constant);
    local: the P-weighted mean over the 5x5 cells about the argmax (zero outside the map);
    softargmax: the P-weighted mean over the whole map; each -> input px by heatmap_to_image.
    score: the P mass in the 3x3 cells about the argmax (1 for a sharp peak, small for a diffuse map).
    """
    if decoder not in DECODERS:
        raise ValueError(f"decoder must be one of {DECODERS}, got {decoder!r}")
    z = np.asarray(logits, np.float64)
    lead, (h, w) = z.shape[:-2], z.shape[-2:]
    flat = z.reshape(-1, h, w)
    flat = flat - flat.max(axis=(1, 2), keepdims=True)
    p = np.exp(flat)
    p /= p.sum(axis=(1, 2), keepdims=True)
    n = flat.shape[0]
    idx = p.reshape(n, -1).argmax(axis=1)
    my, mx = np.divmod(idx, w)
    padded = np.pad(p, ((0, 0), (2, 2), (2, 2)))
    win5 = np.stack([padded[i, my[i] : my[i] + 5, mx[i] : mx[i] + 5] for i in range(n)])
    score = win5[:, 1:4, 1:4].sum(axis=(1, 2))
    if decoder == "dark":
        xy = np.stack([mx, my], axis=1).astype(np.float64) + dark_offsets(p, mx, my)
    elif decoder == "local":
        oy, ox = np.mgrid[-2:3, -2:3]
        m = win5.sum(axis=(1, 2))
        xy = np.stack([mx + (win5 * ox).sum(axis=(1, 2)) / m, my + (win5 * oy).sum(axis=(1, 2)) / m], axis=1)
    else:
        xs, ys = np.arange(w), np.arange(h)
        xy = np.stack([(p.sum(axis=1) * xs).sum(axis=1), (p.sum(axis=2) * ys).sum(axis=1)], axis=1)
    return heatmap_to_image(xy, stride).reshape(*lead, 2), score.reshape(lead)


def quantisation_floor(stride: int) -> np.ndarray:
    """(s**2/12) * I in px**2: the variance of a location known only to the nearest cell of a stride-s grid."""
    return np.eye(2) * (float(stride) ** 2 / 12.0)


def softmax_mixture(logits: np.ndarray, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean (cells) and covariance (input px**2) of the mixture of the t spatial softmaxes of a keypoint.

    logits [t, K, h, w] from a network trained with a spatial softmax (the "ce_l1" loss). Pass i's distribution
    p_i = softmax(logits_i) over the cell centres has mean mu_i and covariance S_i; the mixture of the t passes
    (MC dropout's predictive distribution) has mean mu = mean_i mu_i and covariance
        Sigma = mean_i S_i + mean_i (mu_i - mu)(mu_i - mu)^T          (law of total variance),
    returned as s**2 Sigma + (s**2 / 12) I in input px**2 (the floor: a location known to the nearest cell).
    Returns (mu [K, 2] cells, Sigma [K, 2, 2] px**2).
    """
    z = np.asarray(logits, np.float64)
    t, k, h, w = z.shape
    z = z.reshape(t, k, -1)
    z = z - z.max(axis=-1, keepdims=True)
    p = np.exp(z)
    p /= p.sum(axis=-1, keepdims=True)
    p = p.reshape(t, k, h, w)
    px = p.sum(axis=2)  # [t, K, w]
    py = p.sum(axis=3)  # [t, K, h]
    xs = np.arange(w, dtype=np.float64)
    ys = np.arange(h, dtype=np.float64)
    mx = px @ xs
    my = py @ ys
    exx = px @ (xs * xs) - mx * mx
    eyy = py @ (ys * ys) - my * my
    exy = np.einsum("tkhw,h,w->tk", p, ys, xs) - mx * my
    mu_i = np.stack([mx, my], axis=-1)  # [t, K, 2]
    mu = mu_i.mean(axis=0)
    within = np.stack([np.stack([exx, exy], -1), np.stack([exy, eyy], -1)], -2).mean(axis=0)
    d = mu_i - mu[None]
    between = np.einsum("tki,tkj->kij", d, d) / t
    cov = (within + between) * float(stride) ** 2 + quantisation_floor(stride)[None]
    return mu, cov


def binned_scale(score: np.ndarray, bins: dict) -> np.ndarray:
    """The per-keypoint covariance scale of per-score-bin scales {"edges", "scales"} (fit_binned_scales of
    nn_server.uncertainty.calibration): scales[j], j = the number of edges <= the keypoint's score
    (numpy.digitize)."""
    return np.asarray(bins["scales"], np.float64)[np.digitize(np.asarray(score, np.float64), bins["edges"])]


def decode_centres(heat: np.ndarray, offset: np.ndarray, size: np.ndarray, k: int = 5) -> list[tuple]:
    """The top-k peaks of one image's localiser outputs ([C, h, w], [2, h, w], [2, h, w], float32) as
    (score, u, v, w, h, class) in localiser input px: score = sigmoid(heat), 3x3 max-pool NMS (a cell is a
    peak when its score equals the pool's), ranked by score; centre = 4 x + 1.5 + offset (the stride-4 cell
    centre, heatmap_to_image); size = exp(size). The torch twin, batched: nn_server.nets.centernet."""
    with np.errstate(over="ignore"):  # exp(-x) overflows to inf for x < -88: sigmoid 0, as torch gives
        s = (1.0 / (1.0 + np.exp(-heat.astype(np.float32)))).astype(np.float32)
    c, h, w = s.shape
    padded = np.pad(s, ((0, 0), (1, 1), (1, 1)), constant_values=-np.inf)
    pooled = np.lib.stride_tricks.sliding_window_view(padded, (3, 3), axis=(1, 2)).max(axis=(-2, -1))
    peaks = np.where(pooled == s, s, np.float32(0.0)).reshape(-1)
    order = np.argsort(-peaks, kind="stable")[: min(k, peaks.size)]
    out = []
    for j in order:
        cls, rem = divmod(int(j), h * w)
        y, x = divmod(rem, w)
        bw, bh = np.exp(size[:, y, x].astype(np.float32))
        u = LOCALIZER_STRIDE * x + LOCALIZER_CELL_CENTRE + float(offset[0, y, x])
        v = LOCALIZER_STRIDE * y + LOCALIZER_CELL_CENTRE + float(offset[1, y, x])
        out.append((float(peaks[j]), u, v, float(bw), float(bh), cls))
    return out


def detection_to_image(A: np.ndarray, score: float, u: float, v: float, w: float, h: float) -> dict:
    """A localiser peak (input px of the resize A = resize_affine) as a detection in image px: {"score",
    "box", "centre", "size"} with u_img = (u - A[0][2]) / A[0][0], w_img = w / A[0][0] (and v, h with row 1),
    box = box_from_centre_size(u_img, v_img, w_img, h_img)."""
    cu = (u - A[0, 2]) / A[0, 0]
    cv_ = (v - A[1, 2]) / A[1, 1]
    fw, fh = w / A[0, 0], h / A[1, 1]
    return {
        "score": score,
        "box": box_from_centre_size(cu, cv_, fw, fh),
        "centre": [cu, cv_],
        "size": [fw, fh],
    }
