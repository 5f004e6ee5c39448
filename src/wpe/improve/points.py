"""How an evaluation point's outcomes are measured, per held-out scene seed, and the trust flags
of its world-model rollouts.

`StoreEvaluation`: through `wpe evaluate` into a results store (run ``improve``), the point's
checkpoint a ``bc:`` policy beside every other: once in the training environment with its reward
and once in the true simulator, so `wpe compare`, `wpe calibrate`, `wpe flags` and the report read
the curves like any evaluation, and a killed run's finished episodes are kept. Its world-model
rollouts' trust flags (`wpe.evaluation.flags`: the share that raise the judge-margin and the
action-distance flags) need no true rollout, so a user without a simulator has them too.
`ArenaEvaluation`: in process, the mean policy in `Arena` s (the gridworld, which `wpe evaluate`
does not run).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from wpe.evaluation.evaluate import EvalConfig, evaluate, sample_seed
from wpe.evaluation.store import ResultStore
from wpe.identity import canonical
from wpe.improve.arena import Arena
from wpe.improve.policy import GaussianPolicy
from wpe.improve.rollouts import roll_out
from wpe.policies.bc import BCPolicy

RUN_ID = "improve"
FLAGGED = ("margin", "distance")  # the flags a point reports: the ones a single rollout per start has


@dataclass
class Outcomes:
    train: dict[int, float]  # scene seed -> outcome in the training environment
    true: dict[int, float] = field(default_factory=dict)  # ... in the true simulator
    flags: dict[str, float | None] = field(default_factory=dict)  # flag -> share of world-model rollouts raising it


@dataclass
class StoreEvaluation:
    store: Path
    train: EvalConfig  # the training environment and reward; policies and episodes are the point's
    true: EvalConfig | None = None  # the true simulator (reward "sim"), if there is one
    run_id: str = RUN_ID
    progress: bool = False

    def _outcomes(self, base: EvalConfig, spec: str, seeds: list[int]) -> dict[int, float]:
        cfg = replace(base, policies=(spec,), episodes=len(seeds), seed=seeds[0], run_id=self.run_id)
        evaluate(cfg, self.store, progress=self.progress)
        with ResultStore(self.store, readonly=True) as store:
            rows = store.results(run_id=self.run_id, env=cfg.env, reward=cfg.reward, policy=canonical(spec))
        return {r.key.seed: float(r.outcome) for r in rows if r.outcome is not None and r.key.seed in set(seeds)}

    def _flags(self, spec: str) -> dict[str, float | None]:
        from wpe.evaluation.flags import compute_flags

        if not self.train.world_model_run:
            return {}
        flags = compute_flags([self.store], self.train.env, self.train.reward, run_id=self.run_id)
        (cell,) = [c for c in flags.cells if c.policy == canonical(spec)]
        return {f: cell.raised[f] for f in FLAGGED}

    def __call__(self, checkpoint: Path, update: int, seeds: list[int]) -> Outcomes:
        spec = f"bc:{checkpoint}"
        train = self._outcomes(self.train, spec, seeds)
        true = self._outcomes(self.true, spec, seeds) if self.true else {}
        return Outcomes(train, true, self._flags(spec))


@dataclass
class ArenaEvaluation:
    train: Arena
    true: Arena | None = None
    device: str = "cpu"
    batch: int = 16

    @staticmethod
    def outcomes(arena: Arena, policy: GaussianPolicy, seeds: list[int], batch: int) -> dict[int, float]:
        out: dict[int, float] = {}
        for i in range(0, len(seeds), batch):
            part = seeds[i : i + batch]
            env, obs, instructions = arena.start(part, [sample_seed(s, 0) for s in part])
            roll_out(env, obs, instructions, policy)
            out.update(zip(part, arena.judge(env, instructions).tolist()))
        return out

    def __call__(self, checkpoint: Path, update: int, seeds: list[int]) -> Outcomes:
        policy = GaussianPolicy(BCPolicy(checkpoint, self.device), 1.0, learn_std=False)
        train = self.outcomes(self.train, policy, seeds, self.batch)
        return Outcomes(train, self.outcomes(self.true, policy, seeds, self.batch) if self.true else {})
