"""One rank of the DDP test (run as a subprocess with torchrun's environment variables), or the
single-process reference on the concatenated batches (--reference). Writes weights and batch indices."""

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


def make_trainer(optimizer: str) -> Trainer:
    return Trainer(
        {"name": "hourglass", "num_keypoints": 4, "features": 16, "norm": "group", "dropout_p": 0.0},
        InputConfig(64, 64),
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


def main() -> None:
    torch.set_num_threads(1)
    out = Path(sys.argv[1])
    opt = sys.argv[2]
    frames = synth_frames(N, seed=2)
    if "--reference" in sys.argv:
        t = make_trainer(opt)
        torch.save({k: v.clone() for k, v in t.model.state_dict().items()}, out / f"init_{opt}.pt")
        shards = [D.StepSharder(N, PER_RANK, D.DistInfo(r, WORLD), seed=0) for r in range(WORLD)]
        for s in range(STEPS):
            idx = [i for sh in shards for i in sh.indices(s)]
            t.train_on([frames[i] for i in idx])
        torch.save(t.model.state_dict(), out / f"reference_{opt}.pt")
        return
    info = D.init_distributed("gloo")
    t = make_trainer(opt)
    D.wrap_ddp(t, info)
    sharder = D.StepSharder(N, PER_RANK, info, seed=0)
    seen = []
    for s in range(STEPS):
        idx = sharder.indices(s)
        seen.append(idx)
        t.train_on([frames[i] for i in idx])
    torch.save(t.model.state_dict(), out / f"rank{info.rank}_{opt}.pt")
    (out / f"rank{info.rank}_{opt}.json").write_text(json.dumps(seen))
    D.cleanup(info)


if __name__ == "__main__":
    main()
