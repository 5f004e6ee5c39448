"""The naive block sampler that diffusion forcing improves on: the baseline of benchmarks/rollout.py.

Every block re-denoises the whole window: context and new frames are noised jointly to the same
level at every DDIM step (the context by re-noising its true latents, "replacement"
conditioning), nothing is held clean and nothing is cached, so each block costs ``ddim_steps``
passes over all c + n frames. Only the benchmark uses it.
"""

from __future__ import annotations

import torch
from torch import Tensor

from wpe.model.diffusion import ddim_step, ddim_timesteps
from wpe.rollout.sampler import WindowSampler


@torch.no_grad()
def reference_block(
    sampler: WindowSampler,
    context: Tensor,
    context_actions: Tensor,
    actions: Tensor,
    noise: Tensor | None = None,
    generator: torch.Generator | None = None,
) -> Tensor:
    """The n new latents of one block, with ``sampler``'s network, schedule and precision."""
    cfg, diffusion = sampler.config, sampler.diffusion
    b, n = actions.shape[:2]
    c = context.shape[1]
    shape = (b, n, *context.shape[2:])
    x_new = torch.randn(shape, device=context.device, generator=generator) if noise is None else noise
    ctx_noise = torch.randn(context.shape, device=context.device, generator=generator)
    all_actions = torch.cat([context_actions, actions], dim=1)
    levels = ddim_timesteps(cfg.ddim_steps, diffusion.num_timesteps).flip(0).to(context.device)  # 999 .. -1
    with sampler.autocast(context.device):
        for t, t_next in zip(levels[:-1], levels[1:]):
            tt = torch.full((b, c + n), int(t), device=context.device, dtype=torch.long)
            x = torch.cat([diffusion.q_sample(context, tt[:, :c], ctx_noise), x_new], dim=1)
            v = sampler.network(x, tt, all_actions)[0].to(x.dtype)
            t_n = torch.full((b, n), int(t_next), device=context.device, dtype=torch.long)
            x_new = ddim_step(diffusion, x[:, c:], tt[:, c:], t_n, v[:, c:])
    return x_new
