"""What each evaluation point of a training run says, and the early-stopping rule.

A point is the mean policy of one update evaluated on held-out scenes (seeds the training never
starts from): its outcome per scene in the arena it trains in (``train``: the world model, with
its reward model) and, where a true simulator is given, per scene in it (``true``).

- lift: true value now minus the starting policy's, on the same scenes (a paired difference);
- exploitability: (train value - true value) now minus the same gap of the starting policy: how
  much of the apparent gain the training arena's errors gave;
- calibrated: the point's world-model outcomes corrected with its first ``k`` true outcomes
  (PPI++, `wpe.evaluation.calibrate.ppi`), what a user with a handful of real rollouts per
  checkpoint would know;
- flags: the share of its world-model rollouts that raise each trust flag (`wpe.improve.points`).

The early-stopping rule reads only the calibrated values (so a user without a simulator beyond
those handful can run it): it keeps the point of the best calibrated value and stops once
``patience`` points in a row have not beaten it. The true curve checks it: the regret is the
best true value reached minus the true value of the point it chose.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from wpe.evaluation.calibrate import PairedCell, ppi
from wpe.evaluation.stats import binomial_interval, bootstrap_interval
from wpe.io import atomic_path


@dataclass
class Point:
    update: int
    episodes: int  # training rollouts before this point
    policy: str  # the checkpoint evaluated (a `bc:` spec)
    train: dict[int, float]  # scene seed -> outcome in the training arena
    true: dict[int, float] = field(default_factory=dict)  # scene seed -> outcome in the true simulator
    flags: dict[str, float | None] = field(default_factory=dict)  # trust flag -> share of its rollouts raising it

    def to_dict(self) -> dict:
        return {**asdict(self), "train": {str(k): v for k, v in self.train.items()},
                "true": {str(k): v for k, v in self.true.items()}}  # fmt: skip

    @classmethod
    def from_dict(cls, d: dict) -> Point:
        return cls(d["update"], d["episodes"], d["policy"], {int(k): v for k, v in d["train"].items()},
                   {int(k): v for k, v in d["true"].items()}, d.get("flags", {}))  # fmt: skip


def _value(x: dict[int, float]) -> dict[str, float] | None:
    if not x:
        return None
    mean = float(np.mean(list(x.values())))
    low, high = binomial_interval(mean, len(x))
    return {"value": mean, "low": low, "high": high, "n": len(x)}


def _paired(a: dict[int, float], b: dict[int, float]) -> dict[str, float] | None:
    """Mean of a - b over the seeds both have, with a bootstrap interval over seeds."""
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return None
    d = np.array([a[s] - b[s] for s in seeds])
    low, high = bootstrap_interval(d)
    return {"value": float(d.mean()), "low": low, "high": high, "n": len(seeds)}


def calibrated(point: Point, k: int) -> dict[str, float] | None:
    """PPI++ of the point's training-arena outcomes with its first ``k`` true outcomes (by seed)."""
    if not point.true or k < 1:
        return None
    seeds = sorted(point.true)[:k]
    c = ppi([PairedCell(point.train, {s: point.true[s] for s in seeds})])
    return {"value": c.value, "low": c.low, "high": c.high, "n": c.n_true, "lam": c.lam}


def summarise(points: list[Point], k: int) -> list[dict]:
    """Per point: its values, lift, exploitability and calibrated value (None where undefined)."""
    start = points[0]
    out = []
    for p in points:
        gap_now = _paired(p.train, p.true)
        gap_start = _paired(start.train, start.true)
        exploit = None
        if gap_now and gap_start:
            now = {s: p.train[s] - p.true[s] for s in set(p.train) & set(p.true)}
            then = {s: start.train[s] - start.true[s] for s in set(start.train) & set(start.true)}
            exploit = _paired(now, then)
        out.append({
            "update": p.update, "episodes": p.episodes, "policy": p.policy,
            "train": _value(p.train), "true": _value(p.true), "lift": _paired(p.true, start.true),
            "gap": gap_now, "exploitability": exploit, "calibrated": calibrated(p, k), "flags": p.flags,
        })  # fmt: skip
    return out


def early_stop(summary: list[dict], patience: int) -> tuple[int, bool]:
    """(index of the point the rule chooses, whether it would stop now), from calibrated values
    alone (the training arena's own values where there are none)."""

    def score(row: dict) -> float:
        source = row["calibrated"] or row["train"]
        return source["value"] if source else float("-inf")

    best = 0
    for i, row in enumerate(summary):
        if score(row) > score(summary[best]):
            best = i
    return best, len(summary) - 1 - best >= patience


def regret(summary: list[dict], chosen: int) -> float | None:
    """The best true value reached minus the chosen point's (None without true values)."""
    trues = [row["true"]["value"] for row in summary if row["true"]]
    if len(trues) != len(summary):
        return None
    return float(max(trues) - trues[chosen])


def plot(curves: dict, path: Path) -> None:
    """The curves over training episodes: values (train arena, true, calibrated) above, lift and
    exploitability below, the early-stopping rule's choice marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = curves["points"]
    x = [r["episodes"] for r in rows]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for ax, names in ((top, ("train", "true", "calibrated")), (bottom, ("lift", "exploitability"))):
        for name in names:
            pts = [(xi, r[name]) for xi, r in zip(x, rows) if r[name]]
            if pts:
                xs, vs = zip(*pts)
                ax.plot(xs, [v["value"] for v in vs], marker="o", label=name)
                ax.fill_between(xs, [v["low"] for v in vs], [v["high"] for v in vs], alpha=0.15)
        ax.axvline(x[curves["chosen"]], color="grey", linestyle=":", label="early-stopping choice")
        ax.legend(fontsize=8)
    top.set_ylabel("success rate (held-out scenes)")
    bottom.axhline(0, color="black", linewidth=0.5)
    bottom.set_ylabel("difference")
    bottom.set_xlabel("training rollouts")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
