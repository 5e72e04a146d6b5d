"""One rank of the DDP test (run as a subprocess with torchrun's environment variables), or the
single-process reference on the concatenated batches (--reference). Writes weights and batch indices.

--tiny: the default suite's cheap variant (a 2-level, 8-feature hourglass at 32x32, 2 steps)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nn_synth import synth_frames  # noqa: E402

from nn_server import distributed as D  # noqa: E402
from nn_server.heatmaps import HeatmapSpec  # noqa: E402
from nn_server.trainer import InputConfig, TrainConfig, Trainer  # noqa: E402

STEPS, PER_RANK, WORLD, N = 3, 2, 2, 8
TINY_STEPS = 2


def make_trainer(optimizer: str, tiny: bool = False) -> Trainer:
    size = {"features": 8, "depth": 2} if tiny else {"features": 16}
    return Trainer(
        {"name": "hourglass", "num_keypoints": 4, **size, "norm": "group", "dropout_p": 0.0},
        InputConfig(32, 32) if tiny else InputConfig(64, 64),
        HeatmapSpec(4, 6.0),
        TrainConfig(
            augment=False,
            bf16="off",
            lr=0.05 if optimizer == "sgd" else 1e-3,
            optimizer=optimizer,
            batch_size=PER_RANK,
            seed=0,
        ),
    )


def reference(opt: str, tiny: bool = False) -> tuple[dict, dict]:
    """(initial, final) weights of one process trained on the ranks' batches concatenated, step by step."""
    frames = synth_frames(N, seed=2)
    t = make_trainer(opt, tiny)
    init = {k: v.clone() for k, v in t.model.state_dict().items()}
    shards = [D.StepSharder(N, PER_RANK, D.DistInfo(r, WORLD), seed=0) for r in range(WORLD)]
    for s in range(TINY_STEPS if tiny else STEPS):
        idx = [i for sh in shards for i in sh.indices(s)]
        t.train_on([frames[i] for i in idx])
    return init, t.model.state_dict()


def main() -> None:
    torch.set_num_threads(1)
    out = Path(sys.argv[1])
    opt = sys.argv[2]
    tiny = "--tiny" in sys.argv
    if "--reference" in sys.argv:
        init, final = reference(opt, tiny)
        torch.save(init, out / f"init_{opt}.pt")
        torch.save(final, out / f"reference_{opt}.pt")
        return
    frames = synth_frames(N, seed=2)
    info = D.init_distributed("gloo")
    t = make_trainer(opt, tiny)
    D.wrap_ddp(t, info)
    sharder = D.StepSharder(N, PER_RANK, info, seed=0)
    seen = []
    for s in range(TINY_STEPS if tiny else STEPS):
        idx = sharder.indices(s)
        seen.append(idx)
        t.train_on([frames[i] for i in idx])
    torch.save(t.model.state_dict(), out / f"rank{info.rank}_{opt}.pt")
    (out / f"rank{info.rank}_{opt}.json").write_text(json.dumps(seen))
    D.cleanup(info)


if __name__ == "__main__":
    main()
