"""Device memory a rollout holds: the rolling cache's k/v is released when the rollout ends."""

import gc
import weakref

import torch

from wpe.model.diffusion import Diffusion
from wpe.model.dit import DiT
from wpe.model.presets import DiTConfig
from wpe.rollout.config import SamplerConfig
from wpe.rollout.sampler import Rollouts, WindowSampler


def test_release_frees_a_finished_rollouts_rolling_cache():
    torch.manual_seed(0)
    config = DiTConfig(in_channels=4, latent_size=8, patch_size=2, dim=32, depth=2, num_heads=2, action_dim=3)
    model = DiT(config).eval()
    sampler = WindowSampler(model, Diffusion(), SamplerConfig(context=2, horizon=1, rolling_cache=True))
    rollouts = Rollouts(sampler, 2)
    for i in range(2):
        rollouts.reset(i, torch.randn(2, 4, 8, 8), torch.randn(2, 3), seed=i)
    rollouts.advance({i: torch.randn(2, 3) for i in range(2)}, max_block=1)
    held = [weakref.ref(t) for i in range(2) for kv in rollouts._kv[i] for t in kv]
    assert held and all(r() is not None for r in held)
    before = rollouts.latents(0)

    rollouts.release([0, 1])
    gc.collect()
    assert all(r() is None for r in held), "the k/v tensors are freed, not just unreferenced by the rollout"
    assert torch.equal(rollouts.latents(0), before)  # the video's latents stay
    # A released rollout advanced again recomputes its context rather than failing.
    assert rollouts.advance({0: torch.randn(1, 3)})[0].shape == (1, 4, 8, 8)
