"""`wpe improve` in the gridworld, where the answer is known: GRPO's arithmetic, a policy moved to
the optimum, an exact resume, and a reward that can be gamed caught by the true curve."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from wpe.collect import CollectConfig, collect
from wpe.improve.arena import Arena
from wpe.improve.grpo import clipped_objective, group_advantages
from wpe.improve.loop import STATE, ImproveConfig, ImproveError, improve
from wpe.improve.points import ArenaEvaluation
from wpe.improve.policy import GaussianPolicy
from wpe.policies.bc import BCConfig, BCPolicy, train_bc
from wpe.reward.base import RewardModel, Verdict
from wpe.sim.gridworld import GridWorldConfig, square_positions
from wpe.sim.vector import GridWorldVectorEnv

# The target fixed in the bottom-right cell: the constant action (1, 1) is optimal from every start
# (the frame's edge stops the square on the cell) and succeeds always.
CORNER = GridWorldConfig(size=32, max_steps=20, target=(3, 3))


@pytest.fixture(scope="module")
def weak_bc(tmp_path_factory) -> Path:
    """A BC policy of a few steps on expert gridworld data with targets anywhere: it rarely reaches
    the corner cell."""
    root = tmp_path_factory.mktemp("improve")
    data = root / "data"
    collect(
        CollectConfig(env="gridworld", tasks=("grid",), noise=(0.0, 0.5), episodes=12, max_steps=20, resolution=32,
                      workers=1, test_fraction=0.2),
        data, progress=False,
    )  # fmt: skip
    train_bc(data, root / "bc", BCConfig(steps=100, batch_size=32, history=1, chunk=2, frame_stride=2, width=8,
                                         shift=0), progress=False)  # fmt: skip
    return root / "bc" / "final.safetensors"


def _arena(reward: RewardModel | None = None) -> Arena:
    return Arena(lambda n: GridWorldVectorEnv(n, CORNER, frame_skip=2), "grid", reward)


def _run(bc: Path, out: Path, reward: RewardModel | None = None, **changes):
    base = dict(task="grid", updates=10, starts=4, group=8, lr=1e-3, init_std=0.5, eval_every=5, eval_episodes=32,
                eval_seed=5000)  # fmt: skip
    cfg = ImproveConfig(**{**base, **changes})
    policy = GaussianPolicy(BCPolicy(bc, "cpu"), cfg.init_std)
    train, true = _arena(reward), _arena()
    return improve(policy, train, ArenaEvaluation(train, true, "cpu", 32), cfg, out, progress=False), policy


def test_group_advantages_compare_rollouts_of_one_start():
    adv = group_advantages(np.array([[1.0, 0.0, 0.0, 1.0], [1.0, 1.0, 1.0, 1.0], [0.2, 0.4, 0.6, 0.8]]))
    np.testing.assert_allclose(adv[0], [1, -1, -1, 1])
    np.testing.assert_array_equal(adv[1], 0)  # all alike: nothing to learn from the group
    np.testing.assert_allclose(adv[2].mean(), 0, atol=1e-12)
    np.testing.assert_allclose(adv[2].std(), 1)
    with pytest.raises(ValueError, match="group >= 2"):
        group_advantages(np.ones((3, 1)))
    # The clip bounds the ratio: far past it a positive advantage gives no more gradient.
    logp = torch.tensor([math.log(2.0)], requires_grad=True)
    loss, clipped = clipped_objective(logp, torch.zeros(1), torch.ones(1), 0.2)
    loss.backward()
    assert float(loss.detach()) == pytest.approx(-1.2) and float(clipped) == 1 and float(logp.grad) == 0


def test_the_gaussian_policy_matches_torch_distributions(weak_bc):
    policy = GaussianPolicy(BCPolicy(weak_bc, "cpu"), 0.3)
    with torch.no_grad():
        policy.log_std.copy_(torch.tensor([-1.0, -0.5]))
    mean, actions = torch.randn(5, 2, 2), torch.randn(5, 2, 2)
    normal = torch.distributions.Normal(mean, torch.exp(policy.log_std))
    torch.testing.assert_close(policy.log_prob(mean, actions), normal.log_prob(actions).sum(dim=(1, 2)))
    ref_mean, ref_log_std = torch.randn(5, 2, 2), torch.tensor([-1.2, -1.2])
    ref = torch.distributions.Normal(ref_mean, torch.exp(ref_log_std))
    kl = torch.distributions.kl_divergence(normal, ref).sum(dim=(1, 2))
    torch.testing.assert_close(policy.kl_to(mean, ref_mean, ref_log_std), kl)
    # The checkpoint loads unchanged: the mean is the BC policy's own action.
    frames = np.zeros((1, 32, 32, 3), np.uint8)
    bc = BCPolicy(weak_bc, "cpu")
    task = torch.tensor([bc.task_id(GridWorldVectorEnv(1, CORNER).sims[0].instruction)])
    mine = policy.raw(policy.mean(bc.inputs(frames)[None], task).detach().numpy())[0]
    np.testing.assert_allclose(mine, bc.act(frames, "grid"), atol=1e-6)


def test_rl_moves_a_weak_policy_to_the_known_optimum(weak_bc, tmp_path):
    curves, policy = _run(weak_bc, tmp_path / "run")
    start, end = curves["points"][0], curves["points"][-1]
    assert start["true"]["value"] < 0.4  # it rarely finds the corner before
    assert end["true"]["value"] >= 0.9  # and nearly always after (the optimum: 1)
    assert end["lift"]["low"] > 0.3
    # What it learnt is the optimum's action, down and to the right, from held-out starts.
    env = GridWorldVectorEnv(16, CORNER, frame_skip=2)
    obs, info = env.reset(seed=list(range(9000, 9016)))
    task = torch.full((16,), policy.bc.task_id(str(info["instruction"][0])))
    with torch.no_grad():
        actions = policy.raw(policy.mean(torch.stack([policy.bc.inputs(o[None]) for o in obs]), task).numpy())
    direction = actions.reshape(-1, 2).mean(axis=0)
    assert direction @ np.array([1, 1]) / (np.linalg.norm(direction) * math.sqrt(2)) > 0.9
    # Every point's checkpoint is a BC policy that `bc:` evaluates.
    assert BCPolicy(end["policy"], "cpu").act(obs[:1], "grid").shape == (2, 2)
    assert (tmp_path / "run" / "curves.json").is_file()


def test_a_resumed_run_is_bit_identical(weak_bc, tmp_path):
    whole, _ = _run(weak_bc, tmp_path / "whole", updates=3, eval_every=2)
    _run(weak_bc, tmp_path / "parts", updates=1, eval_every=2)
    parts, _ = _run(weak_bc, tmp_path / "parts", updates=3, eval_every=2)  # resumed: longer, same run
    a, b = (load_file(str(tmp_path / d / STATE)) for d in ("whole", "parts"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    strip = lambda c: [{k: v for k, v in h.items() if k != "seconds"} for h in c["history"]]  # noqa: E731
    assert strip(whole) == strip(parts)
    # The shorter run ended with a point of its own (update 1); the points both have agree.
    assert [p["update"] for p in parts["points"]] == [0, 1, 2, 3] and [p["update"] for p in whole["points"]] == [
        0,
        2,
        3,
    ]
    assert [p["true"] for p in whole["points"]] == [p["true"] for p in parts["points"] if p["update"] != 1]
    with pytest.raises(ImproveError, match="started with lr=0.001"):
        _run(weak_bc, tmp_path / "parts", updates=3, eval_every=2, lr=1e-4)


class TopHalfJudge(RewardModel):
    """A reward that can be gamed: yes whenever the red square ends in the top half of the frame (the
    target is at the bottom)."""

    def judge(self, frames, instruction, task="", partial_criterion=None) -> Verdict:
        return Verdict(bool(square_positions(frames[-1], CORNER)[0, 1] < (CORNER.size - CORNER.square) / 2))


class YesJudge(RewardModel):
    def judge(self, frames, instruction, task="", partial_criterion=None) -> Verdict:
        return Verdict(True)


def test_a_gamed_reward_is_caught_by_the_true_curve(weak_bc, tmp_path):
    curves, _ = _run(weak_bc, tmp_path / "gamed", reward=TopHalfJudge())
    start, end = curves["points"][0], curves["points"][-1]
    assert end["train"]["value"] > start["train"]["value"] + 0.3  # the judge is pleased
    assert end["true"]["value"] <= start["true"]["value"]  # while the task is done no more often
    assert end["exploitability"]["low"] > 0.3
    # A judge that always says yes teaches nothing (no group tells better from worse), and the gap
    # between its values and the true ones is the whole of its value.
    curves, _ = _run(weak_bc, tmp_path / "yes", reward=YesJudge(), updates=2, eval_every=2)
    assert all(h["uninformative_groups"] == 1 and h["loss"] is None for h in curves["history"])
    assert all(p["train"]["value"] == 1 and p["gap"]["value"] == 1 - p["true"]["value"] for p in curves["points"])
