"""MetaWorldVectorEnv on the real simulator, and the same evaluation loop in both environments."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from wpe.data.actions import ActionNormalizer
from wpe.model.codecs import IdentityCodec
from wpe.model.diffusion import Diffusion
from wpe.model.dit import DiT
from wpe.model.presets import DiTConfig
from wpe.model.run import RunConfig, RunData, WorldModel
from wpe.rollout import METAWORLD_ENV_ID
from wpe.rollout.base import RolloutError
from wpe.rollout.config import SamplerConfig
from wpe.rollout.env import WorldModelEnv
from wpe.sim.metaworld import INSTRUCTIONS
from wpe.sim.vector import MetaWorldVectorEnv

RES, K = 32, 2


def _meta_world_model() -> WorldModel:
    """An untrained pixel-space world model shaped for 32 px Meta-World at frame skip 2."""
    model = DiT(
        DiTConfig(
            in_channels=3, latent_size=RES, patch_size=8, dim=32, depth=1, num_heads=2, action_dim=4 * K, max_frames=4
        )
    ).eval()
    data = RunData(
        height=RES,
        width=RES,
        action_dim=4,
        frame_skip=K,
        action_norm=ActionNormalizer((0.0,) * 4, (0.5,) * 4),
        fps=80.0,
        action_names=("dx", "dy", "dz", "gripper"),
        action_low=(-1.0,) * 4,
        action_high=(1.0,) * 4,
        camera="corner2",
    )
    return WorldModel(
        model=model,
        codec=IdentityCodec(),
        diffusion=Diffusion(),
        config=RunConfig(model=model.config, data=data),
        step=0,
    )


@pytest.fixture(scope="module")
def sim():
    env = MetaWorldVectorEnv(2, ["reach-v3", "push-v3"], frame_skip=K, max_steps=6, resolution=RES, masks=True)
    yield env
    env.close()


def test_metaworld_vector_env(sim):
    assert sim.single_action_space.shape == (K, 4) and sim.single_observation_space.shape == (RES, RES, 3)
    obs, info = sim.reset(seed=[3, 4])
    assert obs.shape == (2, RES, RES, 3) and obs.dtype == np.uint8 and obs in sim.observation_space
    assert list(info["instruction"]) == [INSTRUCTIONS["reach-v3"], INSTRUCTIONS["push-v3"]]
    assert info["state"].shape == (2, 39) and not info["success"].any()
    again, _ = sim.reset(seed=[3, 4])
    np.testing.assert_array_equal(again, obs)
    acts = np.zeros((2, 2 * K, 4), np.float32)
    acts[0, :, 0] = 3.0  # out of range: clipped to 1 and counted
    obs2, rew, term, trunc, info = sim.step(acts)
    assert list(info["step"]) == [4, 4] and list(info["frame"]) == [2, 2] and list(info["clipped"]) == [4, 0]
    assert not trunc.any() and not term.any() and info["success"].dtype == bool
    *_, trunc, info = sim.step(np.zeros((2, 4 * K, 4), np.float32))  # cut at max_steps=6
    assert trunc.all() and list(info["step"]) == [6, 6]
    assert sim.video(0).shape == (4, RES, RES, 3) and sim.video(0, raw=True).shape == (7, RES, RES, 3)
    np.testing.assert_array_equal(sim.video(1)[-1], sim.video(1, raw=True)[-1])
    assert sim.masks(0).shape == (4, RES, RES)
    sim.reset(seed=[3, 4])
    bad = np.zeros((2, K, 4), np.float32)
    bad[1, 0, 2] = np.nan
    with pytest.raises(RolloutError, match=r"MetaWorldVectorEnv rollout 1: non-finite action nan"):
        sim.step(bad)


def test_both_environments_look_the_same_to_an_evaluation_loop(sim):
    wm = WorldModelEnv(_meta_world_model(), 2, max_steps=6, sampler=SamplerConfig(ddim_steps=2))
    assert wm.single_observation_space == sim.single_observation_space
    assert wm.single_action_space.shape == sim.single_action_space.shape
    assert wm.frame_skip == sim.frame_skip and wm.max_frames == sim.max_frames
    seeds = [11, 12]
    first, sim_info = sim.reset(seed=seeds)
    wm_first, wm_info = wm.reset(seed=seeds, options={"frames": first, "instruction": sim_info["instruction"]})
    np.testing.assert_array_equal(wm_first, first)  # the world model starts from the simulator's frames
    assert list(wm_info["instruction"]) == list(sim_info["instruction"])

    def loop(env) -> tuple[list, dict]:
        shapes, done = [], np.zeros(2, bool)
        while not done.all():
            obs, rew, term, trunc, info = env.step(np.full((2, K, 4), 0.5, np.float32))
            shapes.append((obs.shape, obs.dtype, rew.shape, term.dtype, trunc.dtype))
            done = term | trunc
        return shapes, info

    (sim_shapes, sim_end), (wm_shapes, wm_end) = loop(sim), loop(wm)
    assert sim_shapes == wm_shapes and len(sim_shapes) == 3
    common = {"instruction", "seed", "step", "frame", "clipped", "clipped_total", "active"}
    assert common <= set(sim_end) and common <= set(wm_end)
    for key in ("step", "frame", "seed", "clipped_total"):
        np.testing.assert_array_equal(sim_end[key], wm_end[key])
    assert sim.video(0).shape == wm.video(0).shape
    np.testing.assert_array_equal(sim.video(0)[0], wm.video(0)[0])
    wm.close()


def test_make_vec_builds_the_simulator():
    env = gymnasium.make_vec(METAWORLD_ENV_ID, num_envs=1, task="reach-v3", resolution=RES, max_episode_steps=3)
    assert isinstance(env.unwrapped, MetaWorldVectorEnv) and env.max_steps == 3
    obs, _ = env.reset(seed=0)
    assert obs.shape == (1, RES, RES, 3)
    env.close()


def test_from_world_model_takes_resolution_camera_and_frame_skip():
    env = MetaWorldVectorEnv.from_world_model(_meta_world_model(), 1, "reach-v3", max_steps=4)
    assert (env.height, env.frame_skip, env.max_steps) == (RES, K, 4)
    env.close()
