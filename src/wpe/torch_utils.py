"""Torch helpers that several packages share, kept in one place so none imports another's private
names: the pixel-CNN stage, thread limits, bf16 autocast and device choice."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import nn


def conv_stage(cin: int, cout: int, patch: bool = False) -> nn.Module:
    """One stage of the small pixel CNNs (success classifier, BC policy): a conv that halves the
    resolution (or, with ``patch``, a 4x4 patchify stem), GroupNorm and SiLU. GroupNorm rather
    than BatchNorm, so batches of one task or of one frame behave as in training."""
    conv = nn.Conv2d(cin, cout, 4, stride=4) if patch else nn.Conv2d(cin, cout, 3, stride=2, padding=1)
    return nn.Sequential(conv, nn.GroupNorm(8, cout), nn.SiLU())


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch threads (0/None: leave torch's choice), then restore the count.
    Small CPU nets train faster on one thread than on several competing for busy cores."""
    old = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def bf16_autocast(device: torch.device | str, enabled: bool = True) -> torch.autocast:
    """bf16 autocast for the device the tensors live on: autocast only affects ops of its own
    device type, so one hard-coded to "cpu" would silently run a CUDA model in fp32."""
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=enabled)


def resolve_device(name: str | None = None) -> torch.device:
    """``name`` if given, else the current CUDA device if there is one, else the CPU. The current
    device rather than plain "cuda", so each process of a torchrun job uses the GPU it selected."""
    if name:
        return torch.device(name)
    if torch.cuda.is_available():
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")
