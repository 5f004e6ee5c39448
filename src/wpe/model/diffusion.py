"""Gaussian diffusion with per-frame noise levels: schedule, v-prediction loss, DDIM sampling.

Kept apart from the network (as diffusers separates schedulers from models): everything here
works on any callable ``model(x_t, t) -> v`` with x_t (B, T, C, H, W) and t (B, T).

Timestep convention: integers 0..num_timesteps-1 index `alphas_cumprod`; -1 means a clean frame
(alpha 1, sigma 0), used for context frames and as the end point of sampling.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

ModelFn = Callable[[Tensor, Tensor], Tensor]  # (x_t, t) -> v; bind actions / KV caches in a closure
CLEAN = -1


@dataclass(frozen=True)
class ScheduleConfig:
    """Sigmoid schedule of Jabri et al. 2022 (RIN, arXiv 2212.11972, its `sigmoid_schedule`).

    start=-3, end=3, tau=1 are RIN's defaults and what WorldGym's diffusion.py uses.
    ``precision`` "float64" computes it in float64 throughout; "float32" rounds as WorldGym
    builds it (the sigmoid end points and the betas in float32, their product taken in float32),
    which imported WorldGym models were trained with.
    """

    num_timesteps: int = 1000
    start: float = -3.0
    end: float = 3.0
    tau: float = 1.0
    precision: str = "float64"

    def __post_init__(self) -> None:
        if self.precision not in ("float64", "float32"):
            raise ValueError(f"schedule precision must be 'float64' or 'float32', got {self.precision!r}")


def sigmoid_alphas_cumprod(config: ScheduleConfig = ScheduleConfig()) -> Tensor:
    """alphas_cumprod (num_timesteps,) float64, strictly decreasing inside (0, 1).

    The continuous schedule gamma(s) = (sigmoid(end/tau) - sigmoid((s(end-start)+start)/tau)) /
    (sigmoid(end/tau) - sigmoid(start/tau)) is discretised at s = k/N into betas, which are
    clipped at 0.999 (DDPM's convention) so the last level keeps a sliver of signal.
    """
    c = config
    exact = c.precision == "float64"
    # (WorldGym also takes the points as k/N rather than linspace's and divides by gamma(0), which
    # its rounded end points leave 1 only nearly: both change nothing at float32's resolution.)
    s = torch.linspace(0, 1, c.num_timesteps + 1, dtype=torch.float64)
    ends = torch.float64 if exact else torch.float32
    v_start = torch.sigmoid(torch.tensor(c.start / c.tau, dtype=ends)).double()
    v_end = torch.sigmoid(torch.tensor(c.end / c.tau, dtype=ends)).double()
    gamma = (v_end - torch.sigmoid((s * (c.end - c.start) + c.start) / c.tau)) / (v_end - v_start)
    betas = (1 - gamma[1:] / gamma[:-1]).clip(0, 0.999)
    if not exact:
        return torch.cumprod(1 - betas.float(), dim=0).double()
    return torch.cumprod(1 - betas, dim=0)


class Diffusion:
    """Forward process, v-parameterisation and training loss for per-frame timesteps."""

    def __init__(self, config: ScheduleConfig = ScheduleConfig()) -> None:
        self.config = config
        self.num_timesteps = config.num_timesteps
        self.alphas_cumprod = sigmoid_alphas_cumprod(config)
        self._on_device: dict[torch.device, Tensor] = {}  # copies, so sampling steps copy nothing to the GPU

    def coefficients(self, t: Tensor, like: Tensor) -> tuple[Tensor, Tensor]:
        """(alpha, sigma) = (sqrt(abar_t), sqrt(1 - abar_t)) shaped (B, T, 1, 1, 1) like ``like``."""
        table = self._on_device.get(t.device)
        if table is None:
            table = self._on_device[t.device] = self.alphas_cumprod.to(t.device)
        abar = table[t.clamp(min=0)]
        abar = torch.where(t == CLEAN, torch.ones_like(abar), abar)
        shape = (*t.shape, *([1] * (like.dim() - t.dim())))
        return abar.sqrt().to(like.dtype).view(shape), (1 - abar).sqrt().to(like.dtype).view(shape)

    def q_sample(self, x0: Tensor, t: Tensor, noise: Tensor) -> Tensor:
        alpha, sigma = self.coefficients(t, x0)
        return alpha * x0 + sigma * noise

    def v_target(self, x0: Tensor, t: Tensor, noise: Tensor) -> Tensor:
        alpha, sigma = self.coefficients(t, x0)
        return alpha * noise - sigma * x0

    def x0_from_v(self, x_t: Tensor, t: Tensor, v: Tensor) -> Tensor:
        alpha, sigma = self.coefficients(t, x_t)
        return alpha * x_t - sigma * v

    def eps_from_v(self, x_t: Tensor, t: Tensor, v: Tensor) -> Tensor:
        alpha, sigma = self.coefficients(t, x_t)
        return sigma * x_t + alpha * v

    def sample_timesteps(
        self, batch: int, frames: int, device: torch.device | str = "cpu", generator: torch.Generator | None = None
    ) -> Tensor:
        """Independent uniform timesteps per frame (diffusion forcing)."""
        return torch.randint(0, self.num_timesteps, (batch, frames), device=device, generator=generator)

    def training_loss(
        self,
        model: ModelFn,
        x0: Tensor,
        t: Tensor | None = None,
        noise: Tensor | None = None,
        frame_weight: Tensor | None = None,
        mask: Tensor | None = None,
    ) -> Tensor:
        """Mean squared error of the v-prediction, averaged per frame then over frames.

        ``frame_weight`` (T,) or (B, T) weights frames (e.g. to favour later ones); ``mask``
        (B, T) marks the frames that count (e.g. not padding). Computed in float32.
        """
        b, frames = x0.shape[:2]
        t = self.sample_timesteps(b, frames, x0.device) if t is None else t
        noise = torch.randn_like(x0) if noise is None else noise
        v_pred = model(self.q_sample(x0, t, noise), t)
        per_frame = (v_pred.float() - self.v_target(x0, t, noise).float()).pow(2).flatten(2).mean(-1)
        weight = torch.ones_like(per_frame)
        if frame_weight is not None:
            weight = weight * frame_weight.to(weight)
        if mask is not None:
            weight = weight * mask.to(weight)
        return (per_frame * weight).sum() / weight.sum().clamp(min=torch.finfo(weight.dtype).tiny)


# --- sampling --------------------------------------------------------------------------------


SAMPLING_STEPS = 10  # denoising steps per frame of a trained model, as WorldGym samples


def ddim_timesteps(num_steps: int = SAMPLING_STEPS, num_timesteps: int = 1000) -> Tensor:
    """num_steps + 1 evenly spaced levels from CLEAN (-1) to num_timesteps - 1, ascending.

    With the defaults: -1, 99, 199, ..., 999, as WorldGym samples.
    """
    return torch.linspace(CLEAN, num_timesteps - 1, num_steps + 1).round().long()


def rollout_schedule(
    n_context: int, n_new: int, num_steps: int = 10, lag: int = 0, num_timesteps: int = 1000
) -> Tensor:
    """Per-frame timesteps (rows, n_context + n_new) for `ddim_sample`, noisiest row first.

    Context frames stay CLEAN. New frames go from pure noise to CLEAN in ``num_steps`` DDIM
    steps; with ``lag`` > 0 frame j starts ``lag * j`` steps after the first new frame (the
    pyramid schedule of diffusion forcing, lag 1 in WorldGym), so later frames are always noisier.
    """
    levels = ddim_timesteps(num_steps, num_timesteps)
    rows = num_steps + lag * max(n_new - 1, 0) + 1
    m = torch.arange(rows)[:, None]
    j = torch.arange(n_new)[None, :]
    new = levels[(num_steps + lag * j - m).clamp(0, num_steps)]
    return torch.cat([torch.full((rows, n_context), CLEAN, dtype=torch.long), new], dim=1)


def stabilize(diffusion: Diffusion, x: Tensor, t: Tensor, level: int) -> tuple[Tensor, Tensor]:
    """The network's input (x_in, t_in) for frames x (B, T, ...) at levels t (B, T): CLEAN frames
    are shown as if at the low noise level ``level`` (scaled by its alpha, no noise added, so
    sampling stays deterministic), the others as they are. Diffusion forcing's "stabilisation":
    it keeps the model from trusting its own generated context as if it were ground truth.
    WorldGym uses level 14."""
    clean = t == CLEAN
    t_in = torch.where(clean, torch.full_like(t, level), t)
    x_in = torch.where(
        clean.view(*t.shape, *([1] * (x.dim() - t.dim()))), diffusion.q_sample(x, t_in, torch.zeros_like(x)), x
    )
    return x_in, t_in


def ddim_step(diffusion: Diffusion, x: Tensor, t: Tensor, t_next: Tensor, v: Tensor) -> Tensor:
    """One deterministic DDIM step (eta 0): frames x (B, T, ...) at levels t (B, T) to levels
    t_next, given the network's v-prediction for them. A frame whose level does not change is
    held as it is (a CLEAN context frame, or a pyramid frame that has not started)."""
    x0 = diffusion.x0_from_v(x, t, v)
    eps = diffusion.eps_from_v(x, t, v)
    hold = (t == t_next).view(*t.shape, *([1] * (x.dim() - t.dim())))
    return torch.where(hold, x, diffusion.q_sample(x0, t_next, eps))


StepFn = Callable[[Tensor, Tensor, Tensor, Tensor], Tensor]  # (x, t, t_next, v) -> x at t_next


@torch.no_grad()
def ddim_sample(
    model: ModelFn,
    diffusion: Diffusion,
    x: Tensor,
    schedule: Tensor,
    stabilization_t: int = 14,
    step: StepFn | None = None,
) -> Tensor:
    """Deterministic DDIM (eta 0) with a timestep per frame and per step; ``step`` another update
    rule for the same loop (a `wpe.model.solvers` solver's, made for these frames).

    ``x`` (B, T, C, H, W): context frames clean, frames to generate at the noise level of the
    schedule's first row (pure noise for 999). ``schedule`` (S+1, T) or (S+1, B, T): row i holds
    each frame's timestep before step i. A frame whose timestep does not change from row i to i+1
    is held as it is. CLEAN frames are shown to the model stabilised (`stabilize`). Returns x
    after the last row.
    """
    b, frames = x.shape[:2]
    schedule = schedule.to(x.device)
    if schedule.dim() == 2:
        schedule = schedule.unsqueeze(1).expand(-1, b, -1)
    if schedule.shape[1:] != (b, frames):
        raise ValueError(f"schedule rows must be ({b}, {frames}), got {tuple(schedule.shape[1:])}")
    for t, t_next in zip(schedule[:-1], schedule[1:]):
        x_in, t_in = stabilize(diffusion, x, t, stabilization_t)
        v = model(x_in, t_in).to(x.dtype)
        x = ddim_step(diffusion, x, t, t_next, v) if step is None else step(x, t, t_next, v)
    return x
