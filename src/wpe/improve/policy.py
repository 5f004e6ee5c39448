"""A BC checkpoint as a stochastic policy: its network gives the mean of a Gaussian over the
normalised action chunk, with one learned log standard deviation per action dimension.

The checkpoint loads unchanged; what RL trains is a copy of its network and the log std. The
policy it hands back to evaluation is the mean (`save`, a BC checkpoint that `bc:` loads), the
way every BC policy acts. Log-probabilities are those of the normalised sample before it is
de-normalised and clipped: the clipping is the environment's, outside the policy.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from wpe.policies.bc import BCPolicy, save_checkpoint

LOG_STD = "log_std"  # the Gaussian's parameter beside the network's in a training state


class GaussianPolicy(nn.Module):
    """``bc``'s network (a trainable copy) as the mean, ``init_std`` (normalised units) the scale."""

    def __init__(self, bc: BCPolicy, init_std: float, learn_std: bool = True):
        super().__init__()
        if not init_std > 0:
            raise ValueError(f"init_std must be positive, got {init_std}")
        self.bc = bc
        self.net = copy.deepcopy(bc.net).float().requires_grad_(True)
        self.log_std = nn.Parameter(torch.full((bc.action_dim,), math.log(init_std)), requires_grad=learn_std)
        self.chunk, self.history = bc.chunk, bc.history

    def mean(self, frames: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """(B, chunk, A) normalised mean actions for uint8 inputs (B, history, 3, H, W)."""
        return self.net(frames, task).float()

    def log_prob(self, mean: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """(B,) log-density of normalised action chunks (B, chunk, A) under N(mean, std)."""
        z = (actions - mean) * torch.exp(-self.log_std)
        return (-0.5 * z.pow(2) - self.log_std - 0.5 * math.log(2 * math.pi)).sum(dim=(1, 2))

    def sample(self, mean: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        """Normalised action chunks: the mean itself without a generator, else a draw around it."""
        if generator is None:
            return mean
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device="cpu").to(mean.device)
        return mean + torch.exp(self.log_std).detach() * noise

    def kl_to(self, mean: torch.Tensor, ref_mean: torch.Tensor, ref_log_std: torch.Tensor) -> torch.Tensor:
        """(B,) KL(this policy || the reference Gaussian) over the chunk, in closed form."""
        var, ref_var = torch.exp(2 * self.log_std), torch.exp(2 * ref_log_std)
        kl = ref_log_std - self.log_std + (var + (mean - ref_mean).pow(2)) / (2 * ref_var) - 0.5
        return kl.sum(dim=(1, 2))

    def raw(self, normalised: np.ndarray) -> np.ndarray:
        return self.bc.to_actions(normalised)

    def save(self, out: Path, name: str, extra: dict[str, Any]) -> Path:
        """The mean policy as a BC checkpoint OUT/NAME.safetensors (its meta plus ``extra`` under
        "improve"), which ``bc:`` evaluates like any other."""
        meta = {**self.bc.meta, "name": name, "improve": extra}
        save_checkpoint(out, name, self.net, meta)
        return out / f"{name}.safetensors"
