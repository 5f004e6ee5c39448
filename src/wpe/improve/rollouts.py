"""A batch of rollouts of a `GaussianPolicy` in a rollout vector env, every decision recorded.

One decision = one policy call: the last ``history`` observations in, one chunk of actions out
(a whole number of the env's frames). What the update needs of it is kept: the inputs (uint8),
the task, the normalised actions drawn, their log-probability under the policy that drew them
and the starting policy's mean (for the KL). Without a generator the policy acts at its mean,
as it is evaluated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from wpe.improve.policy import GaussianPolicy
from wpe.rollout.base import RolloutError


@dataclass
class Decisions:
    frames: torch.Tensor  # uint8 (N, history, 3, H, W)
    task: torch.Tensor  # long (N,)
    actions: torch.Tensor  # float (N, chunk, A), normalised
    logp: torch.Tensor  # (N,) under the policy that acted
    ref_mean: torch.Tensor  # (N, chunk, A): the starting policy's mean
    rollout: np.ndarray  # (N,) index of the rollout each decision belongs to

    def __len__(self) -> int:
        return len(self.rollout)


@torch.no_grad()
def roll_out(
    env,
    obs: np.ndarray,
    instructions: list[str],
    policy: GaussianPolicy,
    reference: GaussianPolicy | None = None,
    generator: torch.Generator | None = None,
) -> Decisions:
    """Run every rollout of ``env`` (just reset to ``obs``) to its end; decisions of all rollouts are
    batched through the network together."""
    k = env.frame_skip
    if policy.chunk % k:
        raise RolloutError(
            env.name, None, f"the policy's chunk of {policy.chunk} raw actions is not a multiple of the frame skip {k}"
        )
    bc, device = policy.bc, policy.bc.device
    tasks = torch.tensor([bc.task_id(i) for i in instructions], device=device)
    history = [[o] for o in obs]
    parts: list[tuple] = []
    while not env.done.all():
        active = np.flatnonzero(~env.done)
        frames = torch.stack([bc.inputs(np.stack(history[i][-policy.history :])) for i in active])
        task = tasks[active]
        mean = policy.mean(frames, task)
        actions = policy.sample(mean, generator)
        ref = reference.mean(frames, task) if reference is not None else mean
        chunks = [np.zeros((policy.chunk, env.action_dim), np.float32)] * env.num_envs
        raw = policy.raw(actions.cpu().numpy())
        for j, i in enumerate(active):
            chunks[i] = raw[j]
        obs, _, _, _, info = env.step(chunks)
        for i in np.flatnonzero(info["active"]):
            history[i].append(obs[i])
        parts.append((frames.cpu(), task.cpu(), actions.cpu(), policy.log_prob(mean, actions).cpu(), ref.cpu(), active))
    frames, task, actions, logp, ref, rollout = zip(*parts)
    return Decisions(
        torch.cat(frames), torch.cat(task), torch.cat(actions), torch.cat(logp), torch.cat(ref), np.concatenate(rollout)
    )
