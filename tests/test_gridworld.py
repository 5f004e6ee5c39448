"""The numpy gridworld, its pixel read-out and its expert."""

from __future__ import annotations

import numpy as np
import pytest

from wpe.data.episode import MASK_BACKGROUND, MASK_OBJECT, MASK_ROBOT
from wpe.policies import GridExpertPolicy, RandomPolicy
from wpe.sim.gridworld import GridWorld, GridWorldConfig, square_positions


def rollout(config: GridWorldConfig, seed: int, steps: int = 20):
    env, policy = GridWorld(config), RandomPolicy(2 * config.n_squares, seed=seed)
    obs = [env.reset(seed)]
    for _ in range(steps):
        obs.append(env.step(policy.act(obs[-1]))[0])
    return obs


def test_same_seed_same_episode_and_seeds_differ():
    config = GridWorldConfig(n_squares=3)
    a, b, c = rollout(config, 4), rollout(config, 4), rollout(config, 5)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.frame, y.frame)
        np.testing.assert_array_equal(x.state, y.state)
        np.testing.assert_array_equal(x.mask, y.mask)
    assert not np.array_equal(a[0].state, c[0].state)
    assert a[0].frame.shape == (64, 64, 3) and a[0].frame.dtype == np.uint8
    assert a[0].state.shape == (8,) and a[0].state.dtype == np.float32


def test_actions_move_squares_their_way_and_clip_at_borders():
    config = GridWorldConfig(n_squares=2, max_speed=4.0, max_steps=100)
    env = GridWorld(config)
    env.reset(0)
    env._pos[:] = [[20, 20], [40, 40]]  # away from the borders
    env.step(np.array([1.0, 0.0, 0.0, -1.0]))
    np.testing.assert_array_equal(env.positions, [[24, 20], [40, 36]])
    env.step(np.array([-0.5, 0.5, 5.0, 0.0]))  # out-of-range actions are clipped to [-1, 1]
    np.testing.assert_array_equal(env.positions, [[22, 22], [44, 36]])
    for _ in range(30):
        env.step(np.array([1.0, 1.0, -1.0, -1.0]))
    np.testing.assert_array_equal(env.positions, [[56, 56], [0, 0]])


def test_square_positions_reads_true_positions_from_pixels():
    config = GridWorldConfig(n_squares=4)
    rng = np.random.default_rng(0)
    checked = 0
    for seed in range(10):
        for obs in rollout(config, seed):
            pos = obs.state[:8].reshape(4, 2)
            # Exact only where no square covers another one.
            if np.all([np.abs(p - q).max() >= config.square for i, p in enumerate(pos) for q in pos[i + 1 :]]):
                np.testing.assert_array_equal(square_positions(obs.frame, config), pos)
                noisy = np.clip(obs.frame + rng.integers(-20, 21, obs.frame.shape), 0, 255).astype(np.uint8)
                np.testing.assert_array_equal(square_positions(noisy, config), pos)
                checked += 1
    assert checked > 50
    assert np.isnan(square_positions(np.zeros((64, 64, 3), np.uint8), config)).all()


def test_mask_marks_squares_and_target():
    env = GridWorld(GridWorldConfig(n_squares=1))
    obs = env.reset(1)
    (x, y), (tx, ty) = env.positions[0], env.target
    assert (obs.mask[y : y + 8, x : x + 8] == MASK_ROBOT).all()
    target = obs.mask[ty : ty + 8, tx : tx + 8]
    assert ((target == MASK_OBJECT) | (target == MASK_ROBOT)).all() and (target == MASK_OBJECT).any()
    assert (obs.mask == MASK_ROBOT).sum() == 64 and (obs.mask == MASK_BACKGROUND).any()


@pytest.mark.parametrize("noise", [0.0, 0.3])
def test_expert_reaches_target(noise: float):
    config = GridWorldConfig(n_squares=2)
    for seed in range(10):
        env, policy = GridWorld(config), GridExpertPolicy(config, noise=noise, seed=seed)
        obs, success = env.reset(seed), False
        for _ in range(config.max_steps):
            obs, success = env.step(policy.act(obs))
            if success:
                break
        assert success, f"seed {seed}"


def test_bad_use_raises():
    env = GridWorld(GridWorldConfig(max_steps=2))
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2))
    env.reset(0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    env.step(np.zeros(2))
    env.step(np.zeros(2))
    with pytest.raises(RuntimeError, match="max_steps"):
        env.step(np.zeros(2))
    with pytest.raises(ValueError, match="n_squares"):
        GridWorldConfig(n_squares=9)
