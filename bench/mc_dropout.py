"""MC dropout: shared trunk (prefix once + t suffixes) against naive t full passes and one deterministic pass.

All variants run in the same process, interleaved round by round (the 2 cores here are shared, so a variant
measured in a quiet moment would look better than it is); each figure is the median over rounds. One thread.

The FLOP bound: with P and S the FLOPs of forward_prefix and forward_suffix for one image
(torch.utils.flop_counter), t passes that share the trunk cost at least (P + t*S) / (P + S) deterministic passes.
The figure of merit is shared-trunk time / (that many times the deterministic pass, same format); goal <= 1.2.
Formats: fp32 NCHW, fp32 channels_last, bf16 autocast + channels_last.

    python bench/mc_dropout.py            # 256-feature hourglass, 256x256 input, t = 20 (about a minute or two)
    python bench/mc_dropout.py --quick    # 32 features, 64x64, t = 8 (a few seconds)
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from _common import emit
from torch.utils.flop_counter import FlopCounterMode

from nn_server.nets.hourglass import HourglassConfig, HourglassNet
from nn_server.uncertainty.mc_dropout import (
    _autocast,
    _repeat_batch,
    deterministic_forward,
    mc_forward,
    mc_forward_naive,
    mc_mode,
    pass_generator,
)


def flops(fn) -> int:
    with FlopCounterMode(display=False) as fc:
        fn()
    return int(fc.get_total_flops())


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a small model, a few seconds (for the test suite)")
    ap.add_argument("--features", type=int, default=256)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--keypoints", type=int, default=8)
    ap.add_argument("-t", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    if a.quick:
        a.features, a.size, a.t, a.rounds = 32, 64, 8, 2
    torch.set_num_threads(1)
    torch.manual_seed(0)
    t = a.t
    model = HourglassNet(HourglassConfig(num_keypoints=a.keypoints, features=a.features)).eval()
    x = torch.rand(1, 3, a.size, a.size)
    model_cl = HourglassNet(HourglassConfig(num_keypoints=a.keypoints, features=a.features)).eval()
    model_cl.load_state_dict(model.state_dict())
    model_cl = model_cl.to(memory_format=torch.channels_last)
    x_cl = x.contiguous(memory_format=torch.channels_last)

    with torch.inference_mode(), mc_mode(model):
        state = model.forward_prefix(x)
        p_flops = flops(lambda: model.forward_prefix(x))
        s_flops = flops(lambda: model.forward_suffix(_repeat_batch(state, 1)))
    bound = (p_flops + t * s_flops) / (p_flops + s_flops)
    print(f"hourglass features={a.features} input={a.size}x{a.size} K={a.keypoints} t={t}, 1 thread")
    print(
        f"FLOPs: prefix {p_flops / 1e9:.3f} G, suffix {s_flops / 1e9:.3f} G "
        f"(suffix share {s_flops / (p_flops + s_flops):.1%}); bound = {bound:.2f} single passes"
    )

    agree = (
        (mc_forward(model, x, t, seed=1).heatmaps - mc_forward_naive(model, x, t, seed=1).heatmaps)
        .abs()
        .max()
    )
    print(f"shared vs naive max abs diff (fp32): {agree.item():.2e}")

    fmts = {
        "fp32": (model, x, False),
        "channels_last": (model_cl, x_cl, False),
        "bf16+channels_last": (model_cl, x_cl, True),
    }
    variants = {}
    for fmt, (m, xx, bf) in fmts.items():
        variants[(fmt, "deterministic")] = lambda m=m, xx=xx, bf=bf: deterministic_forward(m, xx, bf16=bf)
        variants[(fmt, "prefix")] = lambda m=m, xx=xx, bf=bf: _prefix_only(m, xx, bf)
        variants[(fmt, "suffix")] = lambda m=m, xx=xx, bf=bf: _suffix_only(m, xx, bf)
        variants[(fmt, "naive")] = lambda m=m, xx=xx, bf=bf: mc_forward_naive(m, xx, t, bf16=bf)
        for chunk in CHUNKS(t):
            variants[(fmt, f"chunk{chunk}")] = lambda m=m, xx=xx, bf=bf, c=chunk: mc_forward(
                m, xx, t, chunk=c, bf16=bf
            )
    for fn in variants.values():  # warm-up (oneDNN primitive creation)
        fn()
    times: dict = {k: [] for k in variants}
    for _ in range(a.rounds):
        for k, fn in variants.items():
            times[k].append(timed(fn))
    # The minimum over rounds: the 2 cores are shared with other jobs, and contention only ever adds time.
    best = {k: min(v) for k, v in times.items()}

    print(f"\n| format | variant | time (s), min of {a.rounds} | median |")
    print("|---|---|---|---|")
    for (fmt, name), v in best.items():
        print(
            f"| {fmt} | {LABELS(t).get(name, name)} | {v:.3f} | {statistics.median(times[(fmt, name)]):.3f} |"
        )

    print(
        "\n| format | deterministic (s) | FLOP bound (s) | prefix + t x suffix, measured (s) | shared trunk, best "
        "schedule (s) | shared / FLOP bound | naive (s) | naive / shared |"
    )
    print("|---|---|---|---|---|---|---|---|")
    rows = {}
    for fmt in fmts:
        det = best[(fmt, "deterministic")]
        sched = min(CHUNKS(t), key=lambda c: best[(fmt, f"chunk{c}")])
        shared = best[(fmt, f"chunk{sched}")]
        naive = best[(fmt, "naive")]
        parts = best[(fmt, "prefix")] + t * best[(fmt, "suffix")]
        rows[fmt] = (det, bound * det, shared, naive, sched)
        print(
            f"| {fmt} | {det:.3f} | {bound * det:.3f} | {parts:.3f} | {shared:.3f} (chunk {sched}) | "
            f"{shared / (bound * det):.2f} | {naive:.3f} | {naive / shared:.2f} |"
        )
    for fmt in fmts:
        one = best[(fmt, "chunk1")]
        print(
            f"{fmt}: "
            + ", ".join(f"chunk {c}: {best[(fmt, f'chunk{c}')] / one:.2f}x" for c in CHUNKS(t))
            + " of chunk 1"
        )

    for fmt in ("fp32", "bf16+channels_last"):
        det, b_s, shared, naive, sched = rows[fmt]
        emit(
            f"MC dropout t={t}, shared trunk vs FLOP bound ({fmt})",
            shared,
            b_s,
            "s",
            "<= 1.2",
            ratio=shared / b_s,
            notes=f"hourglass f={a.features} {a.size}px; P={p_flops / 1e9:.2f} GF S={s_flops / 1e9:.2f} GF; "
            f"best chunk {sched}; naive {naive:.2f}s ({naive / shared:.1f}x slower)",
            baseline_name="(P + t S)/(P + S) x deterministic pass, same format",
        )


def CHUNKS(t: int) -> tuple[int, ...]:
    return tuple(sorted({1, 4, t}))


def LABELS(t: int) -> dict[str, str]:
    return {
        "deterministic": "deterministic, 1 pass",
        "prefix": "forward_prefix alone",
        "suffix": "forward_suffix alone (1 pass)",
        "naive": f"naive, {t} full passes",
        "chunk1": f"shared trunk, {t} single suffixes",
        "chunk4": "shared trunk, chunks of 4",
        f"chunk{t}": f"shared trunk, one batch of {t}",
    }


def _prefix_only(model, x, bf16: bool) -> None:
    with torch.inference_mode(), mc_mode(model), _autocast(x, bf16):
        model.forward_prefix(x)


_STATE: dict = {}


def _suffix_only(model, x, bf16: bool) -> None:
    with torch.inference_mode(), mc_mode(model) as mods, _autocast(x, bf16):
        key = (id(model), bf16)
        if key not in _STATE:
            _STATE[key] = model.forward_prefix(x)
        for m in mods:
            m.generator = pass_generator(0, 0)
        model.forward_suffix(_STATE[key])


if __name__ == "__main__":
    main()
