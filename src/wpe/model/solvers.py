"""Samplers' update rules: how frames at one noise level move to the next, given the network's v.

Kept apart from the network and from the loops that call them (`ddim_sample`, the rollout
sampler's cached blocks), as diffusers separates schedulers from models. Every frame has its
own level (diffusion forcing; a pyramid block's frames start at different steps), so each rule
works per frame, and a frame whose level does not change in a step is held as it is.

``ddim``   deterministic DDIM (eta 0), first order: what the paper samples with, 10 steps.
``dpm2m``  DPM-Solver++(2M) (Lu et al. 2022, arXiv 2211.01095, Algorithm 2) in data prediction:
           a second-order multistep rule that reuses each frame's previous x0 prediction, so it
           costs no extra network pass. A frame's first step, and its last one (to the clean level,
           where the log-SNR is infinite), are DDIM's; in between it extrapolates the x0
           prediction linearly in log-SNR. Meant for fewer steps than DDIM needs.
"""

from __future__ import annotations

from typing import Protocol

import torch
from torch import Tensor

from wpe.model.diffusion import CLEAN, Diffusion, ddim_step

SOLVERS = ("ddim", "dpm2m")


class Solver(Protocol):
    def step(self, x: Tensor, t: Tensor, t_next: Tensor, v: Tensor, frames: slice = slice(None)) -> Tensor:
        """Frames x (B, F, ...) at levels t (B, F) to levels t_next; ``frames``: where these F frames
        sit among the frames the solver was made for (a multistep rule keeps each one's history)."""
        ...


class DDIM:
    def __init__(self, diffusion: Diffusion) -> None:
        self.diffusion = diffusion

    def step(self, x: Tensor, t: Tensor, t_next: Tensor, v: Tensor, frames: slice = slice(None)) -> Tensor:
        return ddim_step(self.diffusion, x, t, t_next, v)


class DPMSolver2M:
    """DPM-Solver++(2M) over one sampling run of (B, T) frames: each frame keeps its last x0
    prediction and the log-SNR it was made at, for the next step's correction. Its state lives
    on the frames' device, so a step never waits for it."""

    def __init__(self, diffusion: Diffusion, batch: int, num_frames: int) -> None:
        self.diffusion, self.shape = diffusion, (batch, num_frames)
        self.prev_x0: Tensor | None = None  # (B, T, ...), x's type
        self.prev_lambda: Tensor | None = None  # (B, T) float64
        self.has_prev: Tensor | None = None  # (B, T) bool

    def _log_snr(self, t: Tensor) -> Tensor:
        """lambda = log(alpha / sigma) in float64; +inf at CLEAN."""
        abar = self.diffusion.alphas_cumprod.to(t.device)[t.clamp(min=0)]
        lam = 0.5 * (abar.log() - (-abar).log1p())
        return torch.where(t == CLEAN, torch.full_like(lam, float("inf")), lam)

    def step(self, x: Tensor, t: Tensor, t_next: Tensor, v: Tensor, frames: slice = slice(None)) -> Tensor:
        d = self.diffusion
        if self.prev_x0 is None:
            self.prev_x0 = torch.zeros((*self.shape, *x.shape[2:]), dtype=x.dtype, device=x.device)
            self.prev_lambda = torch.zeros(self.shape, dtype=torch.float64, device=x.device)
            self.has_prev = torch.zeros(self.shape, dtype=torch.bool, device=x.device)
        shape = (*t.shape, *([1] * (x.dim() - t.dim())))
        x0 = d.x0_from_v(x, t, v)
        lam, lam_next = self._log_snr(t), self._log_snr(t_next)
        moving = t != t_next
        h = torch.where(moving, lam_next - lam, torch.ones_like(lam))  # (1 where held: no 0/0, no inf - inf)
        # Second order where the frame has a previous prediction and does not end at the clean level;
        # D = (1 + w) x0 - w x0_prev with w = h_prev / (2 h) ... = 1 / (2 r), r = h_prev / h.
        second = self.has_prev[:, frames] & moving & torch.isfinite(lam_next)
        h_prev = torch.where(second, lam - self.prev_lambda[:, frames], torch.ones_like(lam))
        w = torch.where(second, h / (2 * h_prev), torch.zeros_like(h)).to(x.dtype).view(shape)
        data = (1 + w) * x0 - w * self.prev_x0[:, frames]
        # x_next = (sigma_next / sigma) x - alpha_next (exp(-h) - 1) D: DDIM's step where D = x0.
        alpha_next, sigma_next = d.coefficients(t_next, x)
        _, sigma = d.coefficients(torch.where(moving, t, torch.zeros_like(t)), x)  # held CLEAN frames: no 0/0
        decay = torch.expm1(-h).to(x.dtype).view(shape)
        hold = moving.logical_not().view(shape)
        out = torch.where(hold, x, (sigma_next / sigma) * x - alpha_next * decay * data)
        self.prev_x0[:, frames] = torch.where(hold, self.prev_x0[:, frames], x0)
        self.prev_lambda[:, frames] = torch.where(moving, lam, self.prev_lambda[:, frames])
        self.has_prev[:, frames] |= moving
        return out


def make_solver(name: str, diffusion: Diffusion, batch: int, num_frames: int) -> Solver:
    """A fresh solver for one sampling run of ``batch`` x ``num_frames`` frames."""
    if name == "ddim":
        return DDIM(diffusion)
    if name == "dpm2m":
        return DPMSolver2M(diffusion, batch, num_frames)
    raise ValueError(f"solver must be one of {SOLVERS}, got {name!r}")
