"""WorldModelEnv on a real tiny run: the gymnasium VectorEnv API, resets, chunks, bad input."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from wpe.data import open_dataset
from wpe.model.run import read_config
from wpe.rollout import WORLD_MODEL_ENV_ID
from wpe.rollout.base import RolloutError
from wpe.rollout.config import SamplerConfig
from wpe.rollout.env import WorldModelEnv


def _frames(b: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (b, 32, 32, 3), dtype=np.uint8)


def _env(wm, b: int = 3, max_steps: int = 8, **sampling) -> WorldModelEnv:
    return WorldModelEnv(
        wm, b, max_steps=max_steps, sampler=SamplerConfig(**{"ddim_steps": 3, "precision": "fp32", **sampling})
    )


def test_vector_env_api(grid_wm):
    env = _env(grid_wm)
    assert isinstance(env, VectorEnv) and env.num_envs == 3
    assert env.metadata["autoreset_mode"] is AutoresetMode.DISABLED
    assert env.single_observation_space == spaces.Box(0, 255, (32, 32, 3), np.uint8)
    assert env.observation_space.shape == (3, 32, 32, 3)
    assert env.single_action_space.shape == (2, 2)  # frame skip 2 x 2-dim gridworld actions
    assert env.action_space.shape == (3, 2, 2) and env.action_space.dtype == np.float32
    low = np.asarray(grid_wm.config.data.action_low, np.float32)
    np.testing.assert_array_equal(env.single_action_space.low[0], low)

    obs, info = env.reset(seed=5, options={"frames": _frames(3), "instruction": "go"})
    assert obs in env.observation_space
    np.testing.assert_array_equal(obs, _frames(3))  # the first observation is the given frame itself
    assert list(info["instruction"]) == ["go"] * 3 and list(info["seed"]) == [5, 6, 7]
    assert info["active"].all() and (info["step"] == 0).all()

    env.action_space.seed(0)
    steps = 0
    while True:
        obs, rew, term, trunc, info = env.step(env.action_space.sample())
        steps += 1
        assert obs in env.observation_space and obs.dtype == np.uint8
        assert rew.shape == term.shape == trunc.shape == (3,) and rew.dtype == np.float32
        assert not term.any() and list(info["instruction"]) == ["go"] * 3
        if trunc.all():
            break
    # max_steps=8 raw steps at frame skip 2: 4 world-model frames, one per env step
    assert steps == 4 and (info["step"] == 8).all() and (info["frame"] == 4).all()
    assert info["active"].all()
    # done rollouts stay truncated, ignore their actions (even NaN) and cost nothing
    calls = env.rollouts.model_calls
    obs2, _, _, trunc, info = env.step(np.full((3, 2, 2), np.nan, np.float32))
    assert trunc.all() and not info["active"].any() and env.rollouts.model_calls == calls
    np.testing.assert_array_equal(obs2, obs)
    video = env.video(1)
    assert video.shape == (5, 32, 32, 3) and video.dtype == np.uint8
    np.testing.assert_array_equal(video[-1], obs[1])
    env.close()


def test_chunks_and_the_end_of_an_episode(random_wm):
    env = _env(random_wm, b=2, max_steps=10, context=2)
    env.reset(seed=0, options={"frames": _frames(2)})
    # a chunk of 3 world-model frames (6 raw actions); chunk sizes may differ between rollouts
    obs, *_, trunc, info = env.step([np.zeros((6, 2)), np.zeros((2, 2))])
    assert list(info["frame"]) == [3, 1] and list(info["step"]) == [6, 2] and not trunc.any()
    # rollout 0 has 2 frames left: its 4-frame chunk is cut there and it is truncated
    *_, trunc, info = env.step(np.zeros((2, 8, 2)))
    assert list(info["frame"]) == [5, 5] and list(trunc) == [True, True]
    assert [len(env.video(i)) for i in range(2)] == [6, 6]
    assert env.latents(0).shape == (6, 3, 32, 32)


def test_a_chunk_is_one_block_unless_the_horizon_caps_it(random_wm):
    for horizon, blocks in ((None, 1), (1, 3)):
        env = _env(random_wm, b=2, context=2, horizon=horizon)
        env.reset(seed=0, options={"frames": _frames(2)})
        env.step(np.zeros((2, 6, 2)))  # 3 world-model frames per rollout
        assert env.rollouts.model_calls == blocks  # both rollouts share each batched block


def test_bf16_rollouts_run(random_wm):
    env = _env(random_wm, b=2, precision="bf16")
    env.reset(seed=0, options={"frames": _frames(2)})
    obs = env.step(np.zeros((2, 2, 2)))[0]
    assert obs.shape == (2, 32, 32, 3) and obs.dtype == np.uint8


def test_seeded_rollouts_are_reproducible_and_independent_of_the_batch(random_wm):
    def run(seeds, frames, acts):
        env = _env(random_wm, b=len(seeds))
        env.reset(seed=seeds, options={"frames": frames})
        return np.stack([env.step(a)[0] for a in acts])

    frames = _frames(3)
    acts = np.linspace(-1, 1, 4 * 3 * 4).reshape(4, 3, 2, 2).astype(np.float32)
    a = run([1, 2, 3], frames, acts)
    np.testing.assert_array_equal(a, run([1, 2, 3], frames, acts))
    assert np.abs(a[-1].astype(int) - frames.astype(int)).mean() > 1  # the world model did something
    other = run([9, 2, 9], frames, acts)
    np.testing.assert_array_equal(other[:, 1], a[:, 1])  # rollout 1 ignores its neighbours' seeds
    assert not np.array_equal(other[:, 0], a[:, 0])
    alone = run([2], frames[1:2], acts[:, 1:2])
    assert np.abs(alone[:, 0].astype(int) - a[:, 1].astype(int)).max() <= 1  # batch size only changes rounding


def test_reset_from_dataset_episodes(grid_run, grid_wm):
    data = open_dataset(read_config(grid_run).data.path)
    ids = data.episode_ids()[:2]
    env = _env(grid_wm, b=2, context=3)
    obs, info = env.reset(seed=0, options={"episodes": ids, "start": [0, 6]})
    ep0, ep1 = data.load(ids[0]), data.load(ids[1])
    np.testing.assert_array_equal(obs[0], ep0.frames[0])
    np.testing.assert_array_equal(obs[1], ep1.frames[6])
    assert list(info["episode_id"]) == ids and info["instruction"][0] == ep0.instruction
    # start 6 at frame skip 2 brings the world-model frames 2 and 4 before it as context
    assert env.rollouts.length(0) == 1 and env.rollouts.length(1) == 3
    np.testing.assert_array_equal(env.video(1), ep1.frames[[2, 4, 6]])
    env.step(np.zeros((2, 2, 2)))
    with pytest.raises(RolloutError, match=r"WorldModelEnv rollout 0: cannot load episode 'nope'"):
        env.reset(options={"episodes": ["nope", ids[0]]})
    with pytest.raises(RolloutError, match=r"rollout 1: start 99 is outside episode"):
        env.reset(options={"episodes": ids, "start": [0, 99]})


def test_partial_reset(random_wm):
    env = _env(random_wm, b=2)
    env.reset(seed=0, options={"frames": _frames(2)})
    for _ in range(4):
        env.step(np.zeros((2, 2, 2)))
    assert env.done.all()
    mask = np.array([False, True])
    obs, info = env.reset(seed=[0, 7], options={"reset_mask": mask, "frames": _frames(1, seed=3)})
    np.testing.assert_array_equal(obs[1], _frames(1, seed=3)[0])
    assert list(info["active"]) == [False, True] and list(info["seed"]) == [0, 7]
    assert list(env.done) == [True, False]
    *_, trunc, info = env.step(np.zeros((2, 2, 2)))
    assert list(info["active"]) == [False, True] and list(info["frame"]) == [4, 1]


def test_bad_input_names_the_rollout(grid_wm):
    env = _env(grid_wm)
    with pytest.raises(RolloutError, match=r"WorldModelEnv rollouts \[0, 1, 2\]: step\(\) before reset\(\)"):
        env.step(np.zeros((3, 2, 2)))
    with pytest.raises(RolloutError, match=r"WorldModelEnv rollouts \[0, 1, 2\]: reset needs initial frames"):
        env.reset(seed=0)
    bad = _frames(3).astype(np.float32)
    with pytest.raises(RolloutError, match=r"rollout 0: expected initial frames uint8"):
        env.reset(options={"frames": bad})
    with pytest.raises(RolloutError, match=r"rollout 2: expected initial frames uint8 \(32, 32, 3\)"):
        env.reset(options={"frames": [_frames(1)[0], _frames(1)[0], np.zeros((16, 16, 3), np.uint8)]})
    env.reset(seed=0, options={"frames": _frames(3)})
    good = np.zeros((3, 2, 2), np.float32)
    with pytest.raises(
        RolloutError,
        match=r"rollout 1: expected raw actions of shape \(m, 2\) with m a positive "
        r"multiple of the frame skip 2, got \(3, 2\)",
    ):
        env.step([good[0], np.zeros((3, 2)), good[2]])
    with pytest.raises(RolloutError, match=r"rollout 0: expected raw actions .* got \(2, 3\)"):
        env.step(np.zeros((3, 2, 3)))
    with pytest.raises(RolloutError, match=r"expected actions for 3 rollouts, got 2"):
        env.step(np.zeros((2, 2, 2)))
    with pytest.raises(RolloutError, match=r"expected actions \(B=3, m, 2\)"):
        env.step(np.zeros((3, 2)))  # a single action per rollout needs frame skip 1
    nan = good.copy()
    nan[2, 1, 0] = np.nan
    with pytest.raises(RolloutError, match=r"rollout 2: non-finite action nan at chunk step 1, dim 0"):
        env.step(nan)
    inf = good.copy()
    inf[1, 0, 1] = -np.inf
    with pytest.raises(RolloutError, match=r"rollout 1: non-finite action -inf"):
        env.step(inf)
    assert (env.step(good)[4]["frame"] == 1).all(), "a refused step changes nothing"


def test_out_of_range_actions_are_clipped_and_counted(random_wm):
    high = np.asarray(random_wm.config.data.action_high, np.float32)
    env = _env(random_wm, b=2)
    env.reset(seed=0, options={"frames": _frames(2)})
    acts = np.zeros((2, 2, 2), np.float32)
    acts[0] = high + 5  # all 4 values of rollout 0 out of range
    acts[1, 1, 0] = -1e6
    info = env.step(acts)[4]
    assert list(info["clipped"]) == [4, 1] and list(info["clipped_total"]) == [4, 1]
    info = env.step(np.zeros((2, 2, 2)))[4]
    assert list(info["clipped"]) == [0, 0] and list(info["clipped_total"]) == [4, 1]
    # clipped actions generate what in-range ones at the bounds do
    at_bounds = np.zeros((2, 2, 2), np.float32)
    at_bounds[0] = high
    at_bounds[1, 1, 0] = random_wm.config.data.action_low[0]
    other = _env(random_wm, b=2)
    other.reset(seed=0, options={"frames": _frames(2)})
    info = other.step(at_bounds)[4]
    assert list(info["clipped"]) == [0, 0]
    for i in range(2):
        np.testing.assert_array_equal(other.video(i)[1], env.video(i)[1])


def test_make_vec_registration(grid_run):
    env = gymnasium.make_vec(
        WORLD_MODEL_ENV_ID, num_envs=2, world_model=grid_run, max_episode_steps=4, sampler=SamplerConfig(ddim_steps=2)
    )
    assert isinstance(env.unwrapped, WorldModelEnv) and env.num_envs == 2 and env.max_steps == 4
    obs, info = env.reset(seed=0, options={"frames": _frames(2)})
    assert obs.shape == (2, 32, 32, 3)
    *_, trunc, _ = env.step(np.zeros((2, 2, 2)))
    *_, trunc, _ = env.step(np.zeros((2, 2, 2)))
    assert trunc.all()
    env.close()
