"""How well world-model values (WPE) agree with true simulator values over a set of policies.

The metrics (correlations, MMRV, regret@1, MAE, normalised MAE, bias; per task and pooled) are
those of `wpe.evaluation.metrics`, with WPE as the estimate and the true values as the reference.

Every metric carries a percentile bootstrap interval: each replicate resamples, with
replacement, the episodes of every (policy, task) cell of both sources independently, and
recomputes everything. Seeded, so reports are reproducible. Beside each metric stands the
truth's own noise ceiling (`wpe.evaluation.ceiling`): what a perfect world model could score.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from wpe.errors import WpeError
from wpe.evaluation.ceiling import UNCORRECTED, noise_ceiling
from wpe.evaluation.metrics import METRICS, Estimate, all_metrics, interval
from wpe.evaluation.stats import GROUP_SIZE, success_rate
from wpe.io import atomic_path, write_bytes

Outcomes = Mapping[tuple[str, str], Sequence[float | bool | None]]  # (policy, task) -> per-episode


class AgreementError(WpeError, ValueError):
    """The WPE and true results do not cover the same policies and tasks."""


@dataclass
class Agreement:
    policies: list[str]
    tasks: list[str]
    wpe: dict[tuple[str, str], float]  # (policy, task) -> mean success
    true: dict[tuple[str, str], float]
    wpe_se: dict[tuple[str, str], float]  # Appendix C.2 grouped SE, for error bars
    true_se: dict[tuple[str, str], float]
    per_task: dict[str, dict[str, Estimate]]
    pooled: dict[str, Estimate]
    bias_per_policy: dict[str, Estimate]
    # The truth's agreement with itself at full count (MMRV, regret@1 at half count): what a
    # perfect world model with as many rollouts as the truth would score on average.
    ceiling_per_task: dict[str, dict[str, Estimate]]
    ceiling: dict[str, Estimate]
    n_boot: int
    confidence: float
    seed: int

    def to_dict(self) -> dict:
        """JSON-ready: cells as a list of rows, estimates as {value, low, high} (NaN -> None)."""

        def num(x: float) -> float | None:
            return None if np.isnan(x) else float(x)

        def est(e: Estimate) -> dict[str, float | None]:
            return {"value": num(e.value), "low": num(e.low), "high": num(e.high)}

        cells = [{"policy": p, "task": t, "wpe": self.wpe[p, t], "wpe_se": num(self.wpe_se[p, t]),
                  "true": self.true[p, t], "true_se": num(self.true_se[p, t])}
                 for p in self.policies for t in self.tasks]  # fmt: skip
        return {
            "policies": self.policies, "tasks": self.tasks, "cells": cells,
            "per_task": {t: {m: est(e) for m, e in ms.items()} for t, ms in self.per_task.items()},
            "pooled": {m: est(e) for m, e in self.pooled.items()},
            "bias_per_policy": {p: est(e) for p, e in self.bias_per_policy.items()},
            "ceiling_per_task": {t: {m: est(e) for m, e in ms.items()} for t, ms in self.ceiling_per_task.items()},
            "ceiling": {m: est(e) for m, e in self.ceiling.items()}, "ceiling_half_count": list(UNCORRECTED),
            "n_boot": self.n_boot, "confidence": self.confidence, "seed": self.seed,
        }  # fmt: skip


# --- the report -------------------------------------------------------------------------


def _cells(outcomes: Outcomes, name: str, policies: list[str], tasks: list[str]) -> list[list[np.ndarray]]:
    cells = []
    for task in tasks:
        row = []
        for policy in policies:
            x = np.asarray([float(o) for o in outcomes.get((policy, task), []) if o is not None])
            if not len(x):
                raise AgreementError(f"{name}: no valid episodes for policy {policy!r} on task {task!r}")
            row.append(x)
        cells.append(row)
    return cells


def agreement(
    wpe: Outcomes,
    true: Outcomes,
    n_boot: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
    group_size: int = GROUP_SIZE,
) -> Agreement:
    """Agreement of WPE with true values. Both map (policy, task) to per-episode outcomes
    (None for errored episodes, which are left out) and must cover the same cells."""
    if set(wpe) != set(true):
        only_w, only_t = sorted(set(wpe) - set(true)), sorted(set(true) - set(wpe))
        raise AgreementError(f"WPE and true results differ in (policy, task): only WPE {only_w}, only true {only_t}")
    policies = sorted({p for p, _ in wpe})
    tasks = sorted({t for _, t in wpe})
    cw, ct = _cells(wpe, "WPE", policies, tasks), _cells(true, "true", policies, tasks)
    point = [np.array([[[c.mean() for c in row] for row in cells]]) for cells in (cw, ct)]

    rng = np.random.default_rng(seed)

    def resample(cells: list[list[np.ndarray]]) -> np.ndarray:
        return np.stack(
            [np.stack([c[rng.integers(0, len(c), size=(n_boot, len(c)))].mean(1) for c in row], -1) for row in cells], 1
        )

    boot = all_metrics(resample(cw), resample(ct))
    value = all_metrics(*point)

    def estimate(v: np.ndarray, b: np.ndarray) -> Estimate:
        return interval(float(v[0]), b, confidence)

    def se(cells: list[list[np.ndarray]]) -> dict[tuple[str, str], float]:
        return {
            (p, t): success_rate(cells[i][j], group_size, n_boot=1).se
            for i, t in enumerate(tasks)
            for j, p in enumerate(policies)
        }

    ceiling_per_task, ceiling = noise_ceiling(ct, n_boot=n_boot, confidence=confidence, seed=seed)
    return Agreement(
        policies=policies,
        tasks=tasks,
        wpe={(p, t): float(point[0][0, i, j]) for i, t in enumerate(tasks) for j, p in enumerate(policies)},
        true={(p, t): float(point[1][0, i, j]) for i, t in enumerate(tasks) for j, p in enumerate(policies)},
        wpe_se=se(cw),
        true_se=se(ct),
        per_task={t: {m: estimate(value[0][i][m], boot[0][i][m]) for m in METRICS} for i, t in enumerate(tasks)},
        pooled={m: estimate(value[1][m], boot[1][m]) for m in METRICS},
        bias_per_policy={p: estimate(value[2][:, j], boot[2][:, j]) for j, p in enumerate(policies)},
        ceiling_per_task=dict(zip(tasks, ceiling_per_task)),
        ceiling=ceiling,
        n_boot=n_boot,
        confidence=confidence,
        seed=seed,
    )


def _fmt(e: Estimate) -> str:
    return "n/a" if np.isnan(e.value) else f"{e.value:.3f} [{e.low:.3f}, {e.high:.3f}]"


def format_table(result: Agreement) -> str:
    """Markdown tables: metrics per task and pooled, each under the truth's noise ceiling, then
    every policy's values and bias."""
    pct = round(100 * result.confidence)
    lines = [
        f"Agreement of WPE with true values; [{pct}% bootstrap interval, "
        f"{result.n_boot} resamples, seed {result.seed}]",
        "",
        "| scope | " + " | ".join(METRICS) + " |",
        "|" + "---|" * (len(METRICS) + 1),
    ]
    ceilings = [*result.ceiling_per_task.values(), result.ceiling]
    for (task, metrics), ceiling in zip([*result.per_task.items(), ("pooled", result.pooled)], ceilings):
        lines.append(f"| {task} | " + " | ".join(_fmt(metrics[m]) for m in METRICS) + " |")
        lines.append("| ↳ truth ceiling | " + " | ".join(_fmt(ceiling[m]) for m in METRICS) + " |")
    lines += [
        "",
        "Truth ceiling: the true episodes' agreement with themselves (split halves, corrected to the full "
        f"count; {' and '.join(UNCORRECTED)} at half count), what a perfect world model would score on average.",
    ]
    lines += ["", "| policy | task | WPE ± SE | true ± SE |", "|---|---|---|---|"]
    for p in result.policies:
        for t in result.tasks:
            k = (p, t)
            lines.append(f"| {p} | {t} | {result.wpe[k]:.3f} ± {result.wpe_se[k]:.3f} | "
                         f"{result.true[k]:.3f} ± {result.true_se[k]:.3f} |")  # fmt: skip
    lines += ["", "| policy | bias (WPE - true) |", "|---|---|"]
    lines += [f"| {p} | {_fmt(e)} |" for p, e in result.bias_per_policy.items()]
    return "\n".join(lines) + "\n"


def write_table(result: Agreement, path: str | Path) -> None:
    write_bytes(path, format_table(result).encode())


def scatter_plot(result: Agreement, path: str | Path, title: str = "WPE vs true success") -> None:
    """PNG of WPE (y) against true (x) values, one colour per task, grouped-SE error bars,
    and the y = x line that perfect agreement would sit on."""
    from matplotlib.figure import Figure  # no pyplot: no global state, no display needed

    fig = Figure(figsize=(5, 5), dpi=120)
    ax = fig.add_subplot()
    for task in result.tasks:
        keys = [(p, task) for p in result.policies]
        ax.errorbar(
            [result.true[k] for k in keys],
            [result.wpe[k] for k in keys],
            xerr=np.nan_to_num([result.true_se[k] for k in keys]),
            yerr=np.nan_to_num([result.wpe_se[k] for k in keys]),
            fmt="o",
            capsize=3,
            label=task,
        )
        for p, k in zip(result.policies, keys, strict=True):
            ax.annotate(p, (result.true[k], result.wpe[k]), xytext=(3, 3), textcoords="offset points", fontsize=6)
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="y = x")
    ax.set(xlim=(-0.05, 1.05), ylim=(-0.05, 1.05), xlabel="true success rate", ylabel="WPE success rate", title=title)
    ax.set_aspect("equal")
    ax.legend(fontsize="small")
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
