"""Several GPUs or machines: torch.distributed DDP, launched by torchrun (gloo on CPU, NCCL on CUDA).

    torchrun --nproc_per_node 2 -m clients.cmd_train --dataset DIR --out model.ckpt --steps 1000

Every rank builds the same Trainer (same seed), DDP broadcasts rank 0's weights and averages gradients, each
rank reads its own shard of every epoch (torch.utils.data.DistributedSampler), and only rank 0 writes
checkpoints and logs. With batch-norm the ranks normalise over their own shard (as DDP always does); with
`norm: "group"` (hourglass) a DDP run equals one process on the concatenated batch.

Batches are a pure function of the step (epoch = position // shard length, DistributedSampler.set_epoch), so a
resumed run reads exactly the batches the interrupted one would have.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch.utils.data import DistributedSampler


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(backend: str | None = None) -> DistInfo:
    """Join the process group torchrun describes in the environment (RANK, WORLD_SIZE, MASTER_ADDR, ...).
    A plain single process returns DistInfo() without touching torch.distributed."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    rank = int(os.environ["RANK"])
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if not dist.is_initialized():
        backend = backend or ("nccl" if torch.cuda.is_available() else "gloo")
        if backend == "nccl":
            torch.cuda.set_device(local)
        dist.init_process_group(backend=backend, rank=rank, world_size=world)
    return DistInfo(rank, world, local)


def wrap_ddp(trainer, info: DistInfo) -> None:
    """Make trainer.step run through DistributedDataParallel (weights broadcast from rank 0 now)."""
    if info.world_size <= 1:
        return
    from torch.nn.parallel import DistributedDataParallel as DDP

    dev = trainer.device
    # a log-variance head whose loss is switched off gets no gradient; DDP must be told
    unused = bool(getattr(trainer.model_cfg, "logvar_head", False)) and trainer.train_cfg.hetero_weight <= 0
    trainer.train_module = DDP(
        trainer.model, device_ids=[dev.index] if dev.type == "cuda" else None, find_unused_parameters=unused
    )


class StepSharder:
    """Indices of the samples of this rank's batch at a given step, from per-epoch DistributedSampler shards."""

    def __init__(self, n: int, batch_size: int, info: DistInfo, seed: int = 0) -> None:
        self.n = n
        self.batch_size = batch_size
        self.info = info
        self.sampler = DistributedSampler(
            range(n), num_replicas=info.world_size, rank=info.rank, shuffle=True, seed=seed, drop_last=True
        )
        self.shard_len = len(self.sampler)
        if self.shard_len < 1:
            raise ValueError(f"{n} samples cannot be sharded over {info.world_size} ranks")
        self._epoch: int | None = None
        self._order: list[int] = []

    def _epoch_order(self, epoch: int) -> list[int]:
        if epoch != self._epoch:
            self.sampler.set_epoch(epoch)
            self._order = list(self.sampler)
            self._epoch = epoch
        return self._order

    def indices(self, step: int) -> list[int]:
        out = []
        pos = step * self.batch_size
        for p in range(pos, pos + self.batch_size):
            epoch, off = divmod(p, self.shard_len)
            out.append(self._epoch_order(epoch)[off])
        return out


def all_reduce_mean(x: float, info: DistInfo) -> float:
    if info.world_size <= 1:
        return x
    t = torch.tensor([x], dtype=torch.float64)
    dist.all_reduce(t)
    return float(t.item()) / info.world_size


def barrier(info: DistInfo) -> None:
    if info.world_size > 1:
        dist.barrier()


def cleanup(info: DistInfo) -> None:
    if info.world_size > 1 and dist.is_initialized():
        dist.destroy_process_group()
