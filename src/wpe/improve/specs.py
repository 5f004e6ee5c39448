"""`wpe improve`'s pieces from the spec strings every wpe command takes: the policy (``bc:PATH``),
the training environment (``worldmodel:RUN``, ``metaworld`` or ``gridworld``) with its reward
(``sim`` or any reward spec), and the evaluation of its points (held-out scenes in the training
environment and, where there is one, in the true simulator)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from wpe.evaluation.evaluate import SIM_REWARD, WORLD_MODEL, EvalConfig
from wpe.improve.arena import Arena, ArenaError
from wpe.improve.points import ArenaEvaluation, StoreEvaluation
from wpe.improve.policy import GaussianPolicy
from wpe.rollout.config import SamplerConfig

GRIDWORLD = "gridworld"
STORE = "results.db"


@dataclass
class Setting:
    policy: str  # bc:PATH
    env: str  # worldmodel:RUN | metaworld | gridworld
    task: str
    reward: str = SIM_REWARD
    truth: bool = True  # also evaluate each point in the true simulator (Meta-World, the gridworld)
    max_steps: int = 150
    # The simulator's render and frame skip (`EvalConfig`'s); a world model's own data settings override them.
    render: dict[str, Any] = field(default_factory=lambda: {"resolution": 64, "camera": "corner2", "fovy": 40.0,
                                                            "goal_marker": None, "frame_skip": 4})  # fmt: skip
    sampler: SamplerConfig = SamplerConfig()
    device: str = "auto"
    partial: bool = False
    batch_size: int = 16  # evaluation rollouts advanced together


def _bc_path(spec: str) -> str:
    if not spec.startswith("bc:") or len(spec) == 3 or "?" in spec:
        raise ArenaError(f"wpe improve fine-tunes BC checkpoints: expected bc:PATH, got {spec!r}")
    return spec[3:]


def build(s: Setting, init_std: float, learn_std: bool, out: Path):
    """(policy, training arena, point evaluation) of a setting."""
    from wpe.policies.bc import BCPolicy
    from wpe.reward.factory import make_reward
    from wpe.torch_utils import resolve_device

    device = str(resolve_device(s.device))
    policy = GaussianPolicy(BCPolicy(_bc_path(s.policy), device), init_std, learn_std)
    if s.env == GRIDWORLD:
        from wpe.sim.gridworld import GridWorldConfig
        from wpe.sim.vector import GridWorldVectorEnv

        config = GridWorldConfig(size=s.render["resolution"], max_steps=s.max_steps)
        reward = None if s.reward == SIM_REWARD else make_reward(s.reward, device)
        fs = s.render["frame_skip"]

        def make(n: int) -> GridWorldVectorEnv:
            return GridWorldVectorEnv(n, config, frame_skip=fs)

        arena = Arena(make, s.task, reward, partial=s.partial)
        true = Arena(make, s.task) if s.truth else None
        return policy, arena, ArenaEvaluation(arena, true, device, s.batch_size)
    train = EvalConfig(
        policies=("-",), tasks=(s.task,), env=s.env, reward=s.reward, max_steps=s.max_steps, sampler=s.sampler,
        device=s.device, batch_size=s.batch_size, **s.render,
    )  # fmt: skip
    wm, render = None, dict(s.render)
    if run := train.world_model_run:
        from wpe.model.run import load_world_model
        from wpe.sim.vector import world_model_render

        wm = load_world_model(run, device)
        render = world_model_render(wm.config.data)
    elif s.env != "metaworld":
        raise ArenaError(f"env must be {WORLD_MODEL}RUN, metaworld or {GRIDWORLD}, got {s.env!r}")
    from wpe.sim.vector import MetaWorldVectorEnv

    fs, sim = render.pop("frame_skip"), {**render}
    resolution = sim.pop("resolution")
    reward = None if s.reward == SIM_REWARD else make_reward(s.reward, device)
    arena = Arena(
        lambda n: MetaWorldVectorEnv(n, s.task, frame_skip=fs, max_steps=s.max_steps, resolution=resolution, **sim),
        s.task, reward, wm, s.sampler, s.max_steps, s.partial,
    )  # fmt: skip
    true = EvalConfig(
        policies=("-",), tasks=(s.task,), env="metaworld", reward=SIM_REWARD, max_steps=s.max_steps,
        device=s.device, batch_size=s.batch_size, frame_skip=fs, resolution=resolution, **sim,
    ) if s.truth else None  # fmt: skip
    return policy, arena, StoreEvaluation(out / STORE, train, true)
