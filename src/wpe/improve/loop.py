"""The training loop of `wpe improve`: GRPO updates of a `GaussianPolicy` from rollouts in an
`Arena`, evaluation points on held-out scenes, and an exact resume.

Update u rolls out ``group`` rollouts from each of ``starts`` training scenes (seeds
``train_seed + u * starts + j``; the held-out evaluation seeds must not be among them). Within a
group the policy's draws differ and, in a world model, so does the sampling noise. Every random
number of update u comes from seeds of (seed, u), so a run resumed from its state after update u
does what the uninterrupted run did: ``OUT/state.safetensors`` (the policy, the optimiser's
moments, the history and the points, written atomically after each update and each point) is all
a resume needs.

OUT/policies/update-NNNN.safetensors: the mean policy at each evaluation point, a BC checkpoint
(``bc:`` evaluates it); OUT/curves.json: every point's values, lift, exploitability and calibrated
value, and the early-stopping rule's choice; OUT/tensorboard: the same as curves.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import safe_open, save_file
from tqdm import tqdm

from wpe.errors import WpeError
from wpe.improve.arena import Arena
from wpe.improve.curves import Point, early_stop, regret, summarise
from wpe.improve.grpo import clipped_objective, group_advantages
from wpe.improve.points import Outcomes
from wpe.improve.policy import LOG_STD, GaussianPolicy
from wpe.improve.rollouts import roll_out
from wpe.io import atomic_path, write_json

STATE = "state.safetensors"
META = "wpe_improve"
POLICIES = "policies"
CURVES = "curves.json"
# Settings a resume may change: how long to train and whether to stop early, not what it trains.
RESUMABLE = frozenset({"updates", "early_stop"})


class ImproveError(WpeError, ValueError):
    """A training run that cannot start or resume as configured."""


@dataclass
class ImproveConfig:
    task: str
    updates: int = 40
    starts: int = 4  # training scenes per update
    group: int = 8  # rollouts per scene: GRPO's group
    epochs: int = 2  # passes over an update's decisions
    minibatch: int = 512  # decisions per optimiser step
    lr: float = 1e-4
    init_std: float = 0.3  # the Gaussian's starting scale, in normalised action units
    learn_std: bool = True
    clip: float = 0.2  # PPO's ratio clip
    kl: float = 0.02  # weight of the KL to the starting policy
    max_grad_norm: float = 1.0
    partial: bool = False  # reward the judge's score where it gives one, not its verdict
    eval_every: int = 5  # updates between evaluation points (and one at the start and the end)
    eval_episodes: int = 48  # held-out scenes per point
    eval_seed: int = 7000
    train_seed: int = 100_000
    calibration_rollouts: int = 8  # true rollouts per point the early-stopping rule may read
    patience: int = 3  # points without a better calibrated value before the rule stops
    early_stop: bool = False  # stop training when the rule says so (it is always reported)
    seed: int = 0

    def __post_init__(self) -> None:
        positive = ("updates", "starts", "epochs", "minibatch", "eval_every", "eval_episodes", "patience")
        bad = [f"{n}={getattr(self, n)}" for n in positive if getattr(self, n) < 1]
        if self.group < 2:
            bad.append(f"group={self.group} (a group needs 2 rollouts to compare)")
        if not (self.lr > 0 and self.init_std > 0 and self.clip > 0 and self.kl >= 0):
            bad.append(f"lr={self.lr}, init_std={self.init_std}, clip={self.clip}, kl={self.kl} (need > 0, kl >= 0)")
        if bad:
            raise ImproveError(f"improve config: invalid {', '.join(bad)}")
        train = (self.train_seed, self.train_seed + self.updates * self.starts)
        held = (self.eval_seed, self.eval_seed + self.eval_episodes)
        if train[0] < held[1] and held[0] < train[1]:
            raise ImproveError(
                f"training scenes {train[0]}..{train[1] - 1} overlap the held-out scenes {held[0]}..{held[1] - 1}: "
                "move --train-seed or --eval-seed"
            )

    @property
    def eval_seeds(self) -> list[int]:
        return [self.eval_seed + i for i in range(self.eval_episodes)]

    def due(self, update: int) -> bool:
        """Whether the point after ``update`` updates is an evaluation point."""
        return update == 0 or update % self.eval_every == 0 or update == self.updates


# (checkpoint written for the point, update, held-out seeds) -> its outcomes (`wpe.improve.points`)
Evaluate = Callable[[Path, int, list[int]], Outcomes]


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


class Trainer:
    def __init__(self, policy: GaussianPolicy, cfg: ImproveConfig, out: Path):
        self.policy, self.cfg, self.out = policy, cfg, out
        self.reference = GaussianPolicy(policy.bc, cfg.init_std, learn_std=False).requires_grad_(False)
        self.opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=cfg.lr, weight_decay=0.0)
        self.update, self.history, self.points = 0, [], []
        if (out / STATE).is_file():
            self._load()

    # --- state ---------------------------------------------------------------------------

    def _save(self) -> None:
        tensors = {f"net.{k}": v.detach().cpu().contiguous() for k, v in self.policy.net.state_dict().items()}
        tensors[LOG_STD] = self.policy.log_std.detach().cpu().clone()
        for i, state in self.opt.state_dict()["state"].items():
            for name, value in state.items():
                tensors[f"opt.{i}.{name}"] = torch.as_tensor(value).detach().cpu().clone()
        meta = {"config": asdict(self.cfg), "update": self.update, "history": self.history,
                "points": [p.to_dict() for p in self.points]}  # fmt: skip
        with atomic_path(self.out / STATE) as tmp:
            save_file(tensors, str(tmp), metadata={META: json.dumps(meta)})

    def _load(self) -> None:
        path = self.out / STATE
        with safe_open(str(path), framework="pt") as f:
            meta = json.loads(f.metadata()[META])
            tensors = {k: f.get_tensor(k) for k in f.keys()}
        old = meta["config"]
        changed = [
            f.name for f in fields(self.cfg) if f.name not in RESUMABLE and old.get(f.name) != getattr(self.cfg, f.name)
        ]
        if changed:
            was = ", ".join(f"{n}={old.get(n)!r}" for n in changed)
            raise ImproveError(f"{path}: this run was started with {was}; resume it with those, or start another --out")
        self.policy.net.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("net.")})
        with torch.no_grad():
            self.policy.log_std.copy_(tensors[LOG_STD])
        opt = self.opt.state_dict()
        for i in range(len(opt["param_groups"][0]["params"])):
            if f"opt.{i}.step" in tensors:
                opt["state"][i] = {n: tensors[f"opt.{i}.{n}"] for n in ("step", "exp_avg", "exp_avg_sq")}
        self.opt.load_state_dict(opt)
        self.update, self.history = meta["update"], meta["history"]
        self.points = [Point.from_dict(p) for p in meta["points"]]

    # --- one update ------------------------------------------------------------------------

    def step(self, arena: Arena) -> dict[str, Any]:
        """Roll out update ``self.update``'s groups and take its optimiser steps."""
        cfg, u, t0 = self.cfg, self.update, time.perf_counter()
        scenes = [cfg.train_seed + u * cfg.starts + j for j in range(cfg.starts)]
        seeds = [s for s in scenes for _ in range(cfg.group)]
        noise = [_seed(cfg.seed, u, s, g) for s in scenes for g in range(cfg.group)]
        gen = torch.Generator().manual_seed(_seed(cfg.seed, u))
        env, obs, instructions = arena.start(seeds, noise)
        self.policy.eval()
        d = roll_out(env, obs, instructions, self.policy, self.reference, gen)
        rewards = arena.judge(env, instructions).reshape(cfg.starts, cfg.group)
        adv = torch.from_numpy(group_advantages(rewards).reshape(-1)[d.rollout]).float()
        ref_log_std = self.reference.log_std.detach()
        stats: dict[str, list[float]] = {"loss": [], "kl": [], "clipped": []}
        if adv.abs().sum() > 0:  # some group told better from worse
            for _ in range(cfg.epochs):
                order = torch.randperm(len(d), generator=gen)
                for mb in order.split(cfg.minibatch):
                    mean = self.policy.mean(d.frames[mb], d.task[mb])
                    logp = self.policy.log_prob(mean, d.actions[mb])
                    pg, clipped = clipped_objective(logp, d.logp[mb], adv[mb], cfg.clip)
                    kl = self.policy.kl_to(mean, d.ref_mean[mb], ref_log_std).mean()
                    loss = pg + cfg.kl * kl
                    self.opt.zero_grad(set_to_none=True)
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.max_grad_norm)
                    self.opt.step()
                    for k, v in (("loss", loss), ("kl", kl), ("clipped", clipped)):
                        stats[k].append(float(v.detach()))
        self.update += 1
        row = {
            "update": self.update,
            "episodes": self.update * cfg.starts * cfg.group,
            "reward": float(rewards.mean()),
            "uninformative_groups": float(np.mean(rewards.std(axis=1) == 0)),
            "std": float(torch.exp(self.policy.log_std.detach()).mean()),
            "decisions": len(d),
            "seconds": round(time.perf_counter() - t0, 2),
            **{k: float(np.mean(v)) if v else None for k, v in stats.items()},
        }
        self.history.append(row)
        return row

    # --- evaluation points -------------------------------------------------------------------

    def point(self, evaluate: Evaluate) -> Point:
        cfg = self.cfg
        extra = {"update": self.update, "episodes": self.update * cfg.starts * cfg.group, "config": asdict(cfg)}
        path = self.policy.save(self.out / POLICIES, f"update-{self.update:04d}", extra)
        o = evaluate(path, self.update, cfg.eval_seeds)
        p = Point(self.update, extra["episodes"], str(path), o.train, o.true, o.flags)
        self.points.append(p)
        return p

    def curves(self) -> dict[str, Any]:
        rows = summarise(self.points, self.cfg.calibration_rollouts)
        chosen, stop = early_stop(rows, self.cfg.patience)
        return {"points": rows, "chosen": chosen, "chosen_update": rows[chosen]["update"], "would_stop": stop,
                "regret": regret(rows, chosen), "history": self.history}  # fmt: skip


def improve(
    policy: GaussianPolicy,
    arena: Arena,
    evaluate: Evaluate,
    cfg: ImproveConfig,
    out: str | Path,
    progress: bool = True,
    log: Callable[[str, float, int], None] | None = None,
) -> dict[str, Any]:
    """Train (or resume) into ``out``; returns the curves (also written to OUT/curves.json).
    ``log(tag, value, step)``: where scalars go besides (TensorBoard)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    trainer = Trainer(policy, cfg, out)

    def evaluated() -> dict[str, Any]:
        if not trainer.points or trainer.points[-1].update != trainer.update:
            trainer.point(evaluate)
            trainer._save()
        curves = trainer.curves()
        write_json(out / CURVES, curves)
        if log:
            row = curves["points"][-1]
            for name in ("train", "true", "lift", "exploitability", "calibrated"):
                if row[name]:
                    log(f"eval/{name}", row[name]["value"], row["episodes"])
        return curves

    curves = evaluated() if cfg.due(trainer.update) else trainer.curves()
    bar = tqdm(total=cfg.updates, initial=trainer.update, desc="improve", disable=not progress)
    try:
        while trainer.update < cfg.updates and not (cfg.early_stop and curves["would_stop"]):
            row = trainer.step(arena)
            trainer._save()
            bar.update(1)
            bar.set_postfix(reward=f"{row['reward']:.2f}", std=f"{row['std']:.3f}")
            if log:
                for k in ("reward", "uninformative_groups", "std", "loss", "kl", "clipped"):
                    if row[k] is not None:
                        log(f"train/{k}", row[k], row["episodes"])
            if cfg.due(trainer.update):
                curves = evaluated()
    finally:
        bar.close()
    return evaluated() if cfg.due(trainer.update) else curves
