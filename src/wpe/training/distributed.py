"""One process or many (torchrun): the process group, and the collectives training needs to keep
every rank in step (stop together on a bad loss, gather RNG states for a checkpoint, check that
the ranks' weights agree)."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist

from wpe.training.config import TrainingError

# Rank 0 encodes the dataset's latents on a run's first start while the other ranks wait: hours
# for a large dataset, far past NCCL's 10-minute default timeout. That wait gets its own CPU
# (gloo) group with this timeout; training's collectives keep the default, which is what notices
# a rank that died.
ENCODE_TIMEOUT = timedelta(hours=24)


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    wait_group: dist.ProcessGroup | None = None  # for `wait`: gloo, ENCODE_TIMEOUT

    @property
    def main(self) -> bool:
        return self.rank == 0

    def wait(self) -> None:
        """A barrier that waits up to `ENCODE_TIMEOUT` (no-op in one process)."""
        if self.world > 1:
            dist.barrier(group=self.wait_group)


def init_distributed() -> Dist:
    """The process group of a torchrun job (one process: none). Where CUDA exists it has both
    backends, NCCL for CUDA tensors and gloo for CPU ones, so a collective works on whatever device
    its tensor is on (a CPU run on a GPU machine, the finite-loss flag, object gathers), and the
    two-process CPU test runs the same code as a GPU job."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return Dist()
    cuda = torch.cuda.is_available()
    if cuda:
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
    dist.init_process_group("cpu:gloo,cuda:nccl" if cuda else "gloo")
    return Dist(dist.get_rank(), dist.get_world_size(), dist.new_group(backend="gloo", timeout=ENCODE_TIMEOUT))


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
