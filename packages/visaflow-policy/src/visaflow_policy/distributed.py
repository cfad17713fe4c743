"""torch.distributed for the trainer: one process per rank under torchrun (gloo on CPU, nccl on GPU).

A plain `python` run is world 1, and every helper is then a no-op that never imports torch.distributed.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import torch


@dataclass
class Dist:
    """This process's place in the run: rank, world size and the device it trains on."""

    rank: int = 0
    world: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def main(self) -> bool:
        """Rank 0: the process that writes the run folder."""
        return self.rank == 0


def setup_distributed(device: str) -> Dist:
    """Join the process group torchrun describes (WORLD_SIZE, LOCAL_RANK), else a single process.

    device: "auto" (cuda when available), "cpu" or "cuda[:N]"; under torchrun each rank takes cuda:LOCAL_RANK.
    """
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    use_cuda = torch.cuda.is_available() if device == "auto" else device.startswith("cuda")
    if world > 1:
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if use_cuda else "gloo")
        if use_cuda:
            torch.cuda.set_device(local)
        return Dist(dist.get_rank(), world, torch.device(f"cuda:{local}" if use_cuda else "cpu"))
    return Dist(0, 1, torch.device("cuda" if use_cuda and device == "auto" else (device if device != "auto" else "cpu")))


def all_mean(values: dict[str, float], d: Dist) -> dict[str, float]:
    """{name: value} averaged over the ranks (float64 all-reduce)."""
    if d.world == 1:
        return values
    import torch.distributed as dist

    t = torch.tensor(list(values.values()), dtype=torch.float64, device=d.device)
    dist.all_reduce(t)
    return dict(zip(values, (t / d.world).tolist()))


def barrier(d: Dist) -> None:
    """Wait for every rank."""
    if d.world > 1:
        import torch.distributed as dist

        dist.barrier()


def gather(obj: Any, d: Dist) -> list[Any]:
    """Every rank's `obj` (picklable), in rank order, on every rank."""
    if d.world == 1:
        return [obj]
    import torch.distributed as dist

    out: list[Any] = [None] * d.world
    dist.all_gather_object(out, obj)
    return out
