"""Where a policy's rollouts of one task run and how each is judged: the arena `wpe improve` trains
in, and the held-out evaluation of its points in process.

A simulator arena steps `SimVectorEnv` s (Meta-World, the gridworld) and takes the simulator's
success at any step (reward ``sim``) or a reward model's verdict on the video. A world-model arena
starts each rollout from the simulator's first frame of its scene, as `wpe evaluate` does, and
asks a reward model. A rollout's reward is its verdict (1/0), or with ``partial`` the judge's
score where it gives one (a classifier's probability, a rubric's partial credit).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from wpe.errors import WpeError
from wpe.reward.base import RewardModel
from wpe.rollout.config import SamplerConfig
from wpe.sim.vector import SimVectorEnv


class ArenaError(WpeError, ValueError):
    """An arena that cannot judge as configured."""


class Arena:
    def __init__(
        self,
        sim: Callable[[int], SimVectorEnv],
        task: str,
        reward: RewardModel | None = None,
        world_model=None,
        sampler: SamplerConfig = SamplerConfig(),
        max_steps: int = 150,
        partial: bool = False,
    ):
        if world_model is not None and reward is None:
            raise ArenaError("a world model has no success flag of its own: give the arena a reward model")
        self._make_sim, self.task, self.reward, self.wm = sim, task, reward, world_model
        self.sampler, self.max_steps, self.partial = sampler, max_steps, partial
        self._sims: dict[int, SimVectorEnv] = {}

    def _sim(self, n: int) -> SimVectorEnv:
        if n not in self._sims:
            self._sims[n] = self._make_sim(n)
        return self._sims[n]

    def start(self, scenes: Sequence[int], noise: Sequence[int]):
        """Reset an env of ``len(scenes)`` rollouts to these scene seeds (world-model sampling noise
        ``noise``); returns (env, first observations, instructions)."""
        if self.wm is None:
            env = self._sim(len(scenes))
            obs, info = env.reset(seed=list(scenes))
            return env, obs, [str(i) for i in info["instruction"]]
        from wpe.rollout.env import WorldModelEnv

        frames, instructions = self._sim(1).first_frames(scenes)
        env = WorldModelEnv(self.wm, len(scenes), max_steps=self.max_steps, sampler=self.sampler)
        obs, _ = env.reset(seed=list(noise), options={"frames": frames, "instruction": instructions})
        return env, obs, instructions

    def judge(self, env, instructions: Sequence[str]) -> np.ndarray:
        """(B,) float rewards of the finished rollouts of ``env``."""
        if self.reward is None:
            return env.succeeded.astype(np.float64)
        verdicts = self.reward.judge_many(env.videos(), list(instructions), [self.task] * env.num_envs)
        if bad := [i for i, v in enumerate(verdicts) if v.success is None]:
            raise ArenaError(f"the reward gave no verdict on rollouts {bad}: {verdicts[bad[0]].error or 'undecided'}")
        return np.array([v.score if self.partial and v.score is not None else float(v.success) for v in verdicts])

    def close(self) -> None:
        for sim in self._sims.values():
            sim.close()
        self._sims.clear()
