"""Fast MC dropout: run the deterministic trunk once, the stochastic rest t times.

Contract with the networks (nn_server.nets, part 1): dropout layers are ``MCDropout`` modules with attributes
``p``, ``mc_active`` (dropout on even in eval mode, so batch-norm stays frozen on its running statistics) and
``generator`` (the torch.Generator the mask is drawn with). Each network has ``forward_prefix(x) -> state`` (all
layers before the first MCDropout) and ``forward_suffix(state) -> outputs`` with
forward(x) == forward_suffix(forward_prefix(x)). Outputs are a list of heatmap tensors [B, K, h, w] (the last is the
final one), optionally paired with an extras dict holding "logvar" [B, K, h, w].

Randomness: each suffix call gets its own torch.Generator, seeded from (seed, call index), and every MCDropout in
the model draws from it in forward order. The naive variant (the whole network per pass) uses the same
generators, so both give the same masks and the same outputs up to float rounding.

Scheduling: ``chunk`` passes share one suffix call (the state repeated along the batch). chunk = 1 (one call per
pass) is the default because bench/mc_dropout.py measured it faster than one batch of 20 on this CPU (see
bench/RESULTS.md). Masks depend on the chunking, so compare variants at the same chunk.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


@dataclass
class MCOutput:
    """Stacked outputs of t stochastic passes: heatmaps [t, B, K, h, w] float32, logvar likewise or None."""

    heatmaps: torch.Tensor
    logvar: torch.Tensor | None


def mc_modules(model: nn.Module) -> list[nn.Module]:
    """The model's MC-dropout layers, in registration order (anything with ``mc_active`` and ``generator``)."""
    return [m for m in model.modules() if hasattr(m, "mc_active") and hasattr(m, "generator")]


@contextlib.contextmanager
def mc_mode(model: nn.Module, p: float | None = None) -> Iterator[list[nn.Module]]:
    """Eval mode (frozen batch-norm) with dropout active; optionally override p. Restores everything on exit."""
    mods = mc_modules(model)
    if not mods:
        raise ValueError("model has no MCDropout layer; MC dropout needs one (see nn_server.nets.common)")
    was_training = model.training
    saved = [(m.mc_active, m.generator, m.p) for m in mods]
    model.eval()
    try:
        for m in mods:
            m.mc_active = True
            if p is not None:
                m.p = float(p)
        yield mods
    finally:
        for m, (active, gen, mp) in zip(mods, saved):
            m.mc_active, m.generator, m.p = active, gen, mp
        model.train(was_training)


def pass_generator(seed: int, index: int, device: torch.device | str = "cpu") -> torch.Generator:
    """The generator of suffix call ``index`` for a request seeded ``seed`` (independent streams per index)."""
    state = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(index)]).generate_state(2, np.uint32)
    g = torch.Generator(device=device)
    g.manual_seed(int(state[0]) << 32 | int(state[1]))
    return g


def split_outputs(out: object) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(final heatmaps [B, K, h, w], logvar or None) from a network's output.

    Accepts a tensor, a list of heatmap tensors (the last is used), a (list, extras) pair, or a dict with
    "heatmaps" (and optionally "logvar").
    """
    extras: dict = {}
    if isinstance(out, dict):
        extras = out
        heat = out["heatmaps"]
    elif isinstance(out, tuple) and len(out) == 2 and isinstance(out[1], dict):
        heat, extras = out
    else:
        heat = out
    if isinstance(heat, list | tuple):
        heat = heat[-1]
    if not isinstance(heat, torch.Tensor) or heat.dim() != 4:
        raise TypeError("network output must hold heatmaps [B, K, h, w]")
    lv = extras.get("logvar")
    if isinstance(lv, list | tuple):
        lv = lv[-1]
    return heat, lv


def _map_tensors(obj: object, fn: Callable[[torch.Tensor], torch.Tensor]) -> object:
    if isinstance(obj, torch.Tensor):
        return fn(obj)
    if isinstance(obj, list | tuple):
        return type(obj)(_map_tensors(o, fn) for o in obj)
    if isinstance(obj, dict):
        return {k: _map_tensors(v, fn) for k, v in obj.items()}
    return obj


def _repeat_batch(state: object, n: int) -> object:
    """Repeat every tensor of a prefix state n times along the batch (pass-major: [pass0 batch, pass1 batch, ..])."""
    if n == 1:
        return state
    return _map_tensors(state, lambda x: _repeat(x, n))


def _repeat(x: torch.Tensor, n: int) -> torch.Tensor:
    """x repeated n times along dim 0, keeping a channels_last layout (Tensor.repeat returns NCHW-contiguous)."""
    y = x.repeat(n, *([1] * (x.dim() - 1)))
    if x.dim() == 4 and not x.is_contiguous() and x.is_contiguous(memory_format=torch.channels_last):
        y = y.contiguous(memory_format=torch.channels_last)
    return y


def _autocast(x: torch.Tensor, bf16: bool) -> contextlib.AbstractContextManager:
    if not bf16:
        return contextlib.nullcontext()
    return torch.autocast(device_type=x.device.type, dtype=torch.bfloat16)


def _run_passes(
    model: nn.Module,
    x: torch.Tensor,
    t: int,
    seed: int,
    chunk: int,
    p: float | None,
    bf16: bool,
    body: Callable[[int], object],
) -> MCOutput:
    if t < 1:
        raise ValueError(f"t must be >= 1, got {t}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    b = x.shape[0]
    heats: list[torch.Tensor] = []
    lvs: list[torch.Tensor] = []
    with torch.inference_mode(), mc_mode(model, p) as mods, _autocast(x, bf16):
        done, call = 0, 0
        while done < t:
            n = min(chunk, t - done)
            g = pass_generator(seed, call, x.device)
            for m in mods:
                m.generator = g
            heat, lv = split_outputs(body(n))
            heats.append(heat.float().reshape(n, b, *heat.shape[1:]))
            if lv is not None:
                lvs.append(lv.float().reshape(n, b, *lv.shape[1:]))
            done += n
            call += 1
    return MCOutput(torch.cat(heats), torch.cat(lvs) if lvs else None)


def mc_forward(
    model: nn.Module,
    x: torch.Tensor,
    t: int = 20,
    seed: int = 0,
    chunk: int = 1,
    p: float | None = None,
    bf16: bool = False,
    naive: bool = False,
) -> MCOutput:
    """Shared-trunk MC dropout: state = forward_prefix(x) once, then forward_suffix(state) for t passes.

    x: [B, C, H, W]; chunk: passes per suffix call; p: override the model's dropout rate (None keeps it);
    bf16: autocast to bfloat16 (outputs are returned as float32); naive: the reference instead
    (mc_forward_naive), the whole network for every pass, with the same generators.
    """
    holder: dict[str, object] = {}

    def body(n: int) -> object:
        if naive:
            return model(_repeat(x, n) if n > 1 else x)
        if "state" not in holder:
            # The prefix holds no dropout, so computing it inside the pass loop (under the same autocast and
            # inference mode) is the same as computing it before; doing it lazily keeps one code path.
            holder["state"] = model.forward_prefix(x)
        return model.forward_suffix(_repeat_batch(holder["state"], n))

    return _run_passes(model, x, t, seed, chunk, p, bf16, body)


def mc_forward_naive(model: nn.Module, x: torch.Tensor, *args, **kwargs) -> MCOutput:
    """Reference MC dropout: mc_forward(model, x, t=20, seed=0, chunk=1, p=None, bf16=False) with the whole
    network for every pass, with the same generators as mc_forward."""
    return mc_forward(model, x, *args, naive=True, **kwargs)


def deterministic_forward(model: nn.Module, x: torch.Tensor, bf16: bool = False) -> MCOutput:
    """One pass with dropout off (eval mode, mc_active cleared): t = 1, the part-1 prediction."""
    mods = mc_modules(model)
    saved = [m.mc_active for m in mods]
    was = model.training
    model.eval()
    try:
        for m in mods:
            m.mc_active = False
        with torch.inference_mode(), _autocast(x, bf16):
            heat, lv = split_outputs(model(x))
    finally:
        for m, a in zip(mods, saved):
            m.mc_active = a
        model.train(was)
    return MCOutput(heat.float()[None], None if lv is None else lv.float()[None])
