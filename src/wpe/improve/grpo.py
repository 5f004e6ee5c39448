"""The policy-gradient arithmetic of group-relative policy optimisation (GRPO, arXiv 2402.03300):
advantages relative to the other rollouts of the same start, a PPO-clipped ratio, a KL to the
starting policy. No value network: the group's mean reward is the baseline."""

from __future__ import annotations

import numpy as np
import torch


def group_advantages(rewards: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """(S, G) rewards of G rollouts from each of S starts -> their advantages: reward minus the
    group's mean, over the group's standard deviation. A group whose rewards all agree gives zeros:
    it says nothing about which actions were better."""
    r = np.asarray(rewards, np.float64)
    if r.ndim != 2 or r.shape[1] < 2:
        raise ValueError(f"rewards must be (starts, group >= 2), got shape {r.shape}")
    centred = r - r.mean(axis=1, keepdims=True)
    std = r.std(axis=1, keepdims=True)
    return np.where(std > eps, centred / np.maximum(std, eps), 0.0)


def clipped_objective(logp: torch.Tensor, old_logp: torch.Tensor, advantages: torch.Tensor, clip: float):
    """(loss to minimise, fraction of decisions whose ratio was clipped): PPO's pessimistic bound
    on the improvement, per decision, averaged."""
    ratio = torch.exp(logp - old_logp)
    bound = torch.minimum(ratio * advantages, ratio.clamp(1 - clip, 1 + clip) * advantages)
    clipped = ((ratio - 1).abs() > clip).float().mean()
    return -bound.mean(), clipped
