"""A rollout's frames must not depend on the rollouts it is batched with (issue 19, item 4).

Noise is drawn from each rollout's own generator, so grouping changes only float rounding: the
CPU matmul kernels (fp32 sgemm and bf16 oneDNN alike) round differently for different row counts,
so batches of 1, 2 and 4 are not bitwise equal. Measured on the shipped metaworld-5 model:
fp32 latents within ~1e-5 (decoded frames within 1 of 255); bf16 grows to ~0.1 in latents over
a dozen frames. A noise-drawing bug (noise depending on the batch) would differ by O(1) at once.
"""

from __future__ import annotations

import pytest
import torch

from wpe.rollout.config import SamplerConfig
from wpe.rollout.sampler import Rollouts, WindowSampler

B, STEPS = 4, 4


def _rollouts(wm, precision: str, batch: int) -> torch.Tensor:
    cfg = wm.model.config
    g = torch.Generator().manual_seed(0)
    z0 = torch.randn(B, 1, cfg.in_channels, cfg.latent_size, cfg.latent_size, generator=g)
    acts = torch.randn(B, 1 + STEPS, cfg.action_dim, generator=g)
    sampler = WindowSampler.for_world_model(wm, SamplerConfig(precision=precision, ddim_steps=3))
    out = []
    for start in range(0, B, batch):
        rows = range(start, start + batch)
        r = Rollouts(sampler, batch)
        for j, i in enumerate(rows):
            r.reset(j, z0[i], acts[i, :1], seed=100 + i)
        for step in range(STEPS):
            r.advance({j: acts[i, 1 + step : 2 + step] for j, i in enumerate(rows)}, max_block=1)
        out += [r.latents(j) for j in range(batch)]
    return torch.stack(out)


@pytest.mark.parametrize(("precision", "atol"), [("fp32", 1e-4), ("bf16", 0.5)])
def test_batch_grouping_changes_only_rounding(random_wm, precision, atol):
    ref = _rollouts(random_wm, precision, 4)
    for batch in (1, 2):
        torch.testing.assert_close(_rollouts(random_wm, precision, batch), ref, rtol=0, atol=atol)


def test_same_grouping_is_bitwise_and_seeds_matter(random_wm):
    """The same grouping repeats bitwise; different seeds give different frames (the noise is used)."""
    ref = _rollouts(random_wm, "fp32", 4)
    other = _rollouts(random_wm, "fp32", 4)
    torch.testing.assert_close(other, ref, rtol=0, atol=0)  # same grouping: bitwise
    assert (ref[0, 1:] - ref[1, 1:]).abs().max() > 1e-2  # different seeds give different frames
