"""Device memory a rollout holds: the rolling cache's k/v is released when the rollout ends."""

import gc
import weakref

import numpy as np
import torch

from wpe.model.diffusion import Diffusion
from wpe.model.dit import DiT
from wpe.model.presets import DiTConfig
from wpe.rollout.config import SamplerConfig
from wpe.rollout.env import WorldModelEnv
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


def _frames(b: int) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (b, 32, 32, 3), dtype=np.uint8)


def _ended_env(wm, keep: bool) -> tuple[WorldModelEnv, list[list[bool]]]:
    """Three rolling-cache rollouts of 4 world-model frames that end apart: rollout 0 at its end in
    the first step, rollout 1 stopped after it, rollout 2 at its end later. Returns the env and,
    after each of those, which rollouts hold k/v. ``keep``: never release (as before)."""
    sampler = SamplerConfig(context=2, horizon=1, rolling_cache=True, ddim_steps=2, precision="fp32")
    env = WorldModelEnv(wm, 3, max_steps=8, sampler=sampler)
    if keep:
        env.rollouts.release = lambda indices: None
    env.reset(seed=[1, 2, 3], options={"frames": _frames(3)})
    seen = []
    *_, trunc, _ = env.step([np.zeros((8, 2)), np.full((2, 2), 0.5), np.full((2, 2), -0.5)])
    assert list(trunc) == [True, False, False]
    seen.append(_holding(env))
    env.stop([1])
    seen.append(_holding(env))
    while not env.done.all():
        env.step(np.full((3, 2, 2), 0.25, np.float32))
    seen.append(_holding(env))
    return env, seen


def _holding(env: WorldModelEnv) -> list[bool]:
    return [env.rollouts._kv[i] is not None for i in range(env.num_envs)]


def test_a_world_model_env_frees_a_rollouts_k_v_when_it_ends(random_wm):
    env, seen = _ended_env(random_wm, keep=False)
    # ended (truncated, stopped, truncated): no k/v from then on; the running ones keep theirs
    assert seen == [[False, True, True], [False, False, True], [False, False, False]]
    kept, before = _ended_env(random_wm, keep=True)
    assert before[-1] == [True, True, True]  # what the env held until the next reset
    for i in range(3):  # freeing changes no frame: an ended rollout is never advanced again
        np.testing.assert_array_equal(env.video(i), kept.video(i))
    # A rollout reset and running holds k/v again; closing the env frees it.
    env.reset(seed=[4, 5, 6], options={"frames": _frames(3)})
    env.step(np.zeros((3, 2, 2), np.float32))
    assert _holding(env) == [True, True, True]
    env.close()
    assert _holding(env) == [False, False, False]
