"""Exponential moving average of a model's weights (sampled from instead of the raw weights)."""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA:
    """Keeps ``module``, a frozen copy of the model whose parameters track an EMA of the model's.

    Buffers are copied as they are. ``decay`` 0.999 is WorldGym's; DiT uses 0.9999 for long runs.
    The decay warms up as (1 + n) / (10 + n) over the first updates: without it, after 1,000
    steps at 0.999 the average still holds 37% of the zero-initialised start, and on a short
    CPU run the EMA weights sampled far worse than the raw ones (measured: 1.37x vs 0.52x the
    repeat-last-frame error at step 1,500).
    """

    def __init__(self, model: nn.Module, decay: float = 0.999) -> None:
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"EMA decay must be in [0, 1), got {decay}")
        self.decay = decay
        self.updates = 0  # set from the checkpoint's step on resume
        self.module = copy.deepcopy(model).eval().requires_grad_(False)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        decay = min(self.decay, (1 + self.updates) / (10 + self.updates))
        self.updates += 1
        # One multi-tensor kernel per list rather than one kernel per tensor (~300 at the paper
        # preset); on the CPU it runs the same per-tensor lerp, so the same numbers.
        ema_params = list(self.module.parameters())
        params = [p.detach().to(e.dtype) for e, p in zip(ema_params, model.parameters(), strict=True)]
        torch._foreach_lerp_(ema_params, params, 1.0 - decay)
        pairs = list(zip(self.module.buffers(), model.buffers(), strict=True))
        if pairs:
            torch._foreach_copy_([e for e, _ in pairs], [b for _, b in pairs])

    def state_dict(self) -> dict[str, torch.Tensor]:
        return self.module.state_dict()

    def load_state_dict(self, state_dict: dict[str, torch.Tensor]) -> None:
        self.module.load_state_dict(state_dict)
