"""One process or many (torchrun): the process group, and the collectives training needs to keep
every rank in step (stop together on a bad loss, gather RNG states for a checkpoint, check that
the ranks' weights agree)."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from wpe.training.config import TrainingError


@dataclass
class Dist:
    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed() -> Dist:
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return Dist()
    if torch.cuda.is_available():
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
    dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return Dist(dist.get_rank(), dist.get_world_size())


def all_finite(x: torch.Tensor, dd: Dist) -> bool:
    """Whether ``x`` is finite on every rank. Reduced on ``x``'s own device: an NCCL group takes only
    CUDA tensors (gloo takes CPU ones)."""
    ok = torch.isfinite(x).all().float().reshape(1)
    if dd.world > 1:
        dist.all_reduce(ok, op=dist.ReduceOp.MIN)
    return bool(ok.item())


def gather(obj: dict, dd: Dist) -> list[dict]:
    if dd.world == 1:
        return [obj]
    out: list = [None] * dd.world
    dist.all_gather_object(out, obj)
    return out


def sync_check(model: torch.nn.Module, dd: Dist) -> float:
    """Sum of all parameters; with several ranks, checks they agree (DDP keeps them in sync)."""
    s = float(sum(p.detach().double().sum() for p in model.parameters()))
    sums = gather({"s": s}, dd)
    if any(not math.isclose(x["s"], s, rel_tol=0, abs_tol=1e-9) for x in sums):
        raise TrainingError(f"ranks diverged: parameter sums {[x['s'] for x in sums]}")
    return s
