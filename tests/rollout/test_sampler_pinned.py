"""Fixed-seed rollouts of a tiny random model, pinned to what the sampler produced before the
structure change (issue 15): a refactor of the sampler, the DDIM step or the KV cache must
leave every sampled latent where it was (fp32; each figure within 1e-4 relative)."""

import pytest
import torch

from wpe.model.diffusion import Diffusion
from wpe.model.dit import DiT
from wpe.model.presets import DiTConfig
from wpe.rollout.config import SamplerConfig
from wpe.rollout.sampler import WindowSampler

# (sampler settings, (mean, mean |x|, projection on a fixed random vector), frames through the network)
PINNED = [
    (dict(context=3, horizon=1), (0.19486, 2.60524, 166.22859), 156),
    (dict(context=3, horizon=3, lag=0), (0.18137, 2.59911, 35.45586), 132),
    (dict(context=2, horizon=2, rolling_cache=True), (0.19362, 2.61277, 71.39252), 138),
    (dict(context=3, horizon=2, use_cache=False), (0.18863, 2.60271, 59.61787), 330),
    (dict(context=3, horizon=1, action_guidance=2.0), (0.21237, 2.82215, 231.29257), 312),
]


@pytest.mark.parametrize(("settings", "figures", "frame_passes"), PINNED, ids=[str(p[0]) for p in PINNED])
def test_fixed_seed_rollout_is_unchanged(settings, figures, frame_passes):
    torch.manual_seed(0)
    model = DiT(
        DiTConfig(in_channels=4, latent_size=8, patch_size=2, dim=32, depth=2, num_heads=2, action_dim=3, max_frames=8)
    )
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.2)
    model.eval()
    g = torch.Generator().manual_seed(5)
    context = torch.randn(2, 3, 4, 8, 8, generator=g)
    actions = torch.randn(2, 3 + 6, 3, generator=g)
    projection = torch.randn(2 * 6 * 4 * 8 * 8, generator=torch.Generator().manual_seed(9))
    sampler = WindowSampler(model, Diffusion(), SamplerConfig(precision="fp32", **settings))
    out = sampler.generate(context, actions, generator=torch.Generator().manual_seed(1))
    got = (out.mean(), out.abs().mean(), out.flatten() @ projection)
    assert out.shape == (2, 6, 4, 8, 8)
    for value, want in zip(got, figures):
        assert float(value) == pytest.approx(want, rel=1e-4, abs=1e-4)
    assert sampler.frame_passes == frame_passes
