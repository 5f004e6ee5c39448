"""How well world-model values (WPE) agree with true simulator values over a set of policies.

Per task, over the policies' values (mean success of their rollouts):

* ``pearson``, ``spearman``, ``kendall`` (tau-b): scipy.stats correlations.
* ``mmrv``: Mean Maximum Rank Violation (SIMPLER, Li et al. 2024), as in simpler-env's
  ``mean_maximum_rank_violation``: for each policy i, the largest |true_i - true_j| over
  policies j with (wpe_i > wpe_j) != (true_i > true_j), averaged over i. Violations are
  weighted by true values; a tie in WPE against a true gap counts as a violation.
* ``regret@1``: best true value minus the true value of the policy WPE ranks first (the
  mean over policies tied for first, i.e. the expected regret of a random tie-break).
* ``mae``: mean |wpe - true|; ``nmae``: the same divided by the task's range of true values
  (max - min over policies; Fu et al. 2021), undefined (NaN) when that range is 0.
* ``bias``: mean (wpe - true).

Pooled: correlations, MAE, normalised MAE and bias over all (policy, task) points (each
point normalised by its own task's range); MMRV and regret@1, which compare policies on
one task, as the mean over tasks. Bias is also reported per policy (mean over tasks).

Every metric carries a percentile bootstrap interval: each replicate resamples, with
replacement, the episodes of every (policy, task) cell of both sources independently, and
recomputes everything. Seeded, so reports are reproducible.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.stats

from wpe.errors import WpeError
from wpe.evaluation.stats import GROUP_SIZE, success_rate
from wpe.io import atomic_path, write_bytes

METRICS = ("pearson", "spearman", "kendall", "mmrv", "regret@1", "mae", "nmae", "bias")
Outcomes = Mapping[tuple[str, str], Sequence[float | bool | None]]  # (policy, task) -> per-episode


class AgreementError(WpeError, ValueError):
    """The WPE and true results do not cover the same policies and tasks."""


@dataclass
class Estimate:
    value: float
    low: float
    high: float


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
            "n_boot": self.n_boot, "confidence": self.confidence, "seed": self.seed,
        }  # fmt: skip


# --- metrics on batches: w, t of shape (B, P) -------------------------------------------


def _correlations(w: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
    if w.shape[-1] < 2:
        nan = np.full(w.shape[0], np.nan)
        return {"pearson": nan, "spearman": nan, "kendall": nan}
    with warnings.catch_warnings():  # constant inputs give NaN, which is the honest answer
        warnings.simplefilter("ignore")
        rank = scipy.stats.rankdata
        return {
            "pearson": scipy.stats.pearsonr(w, t, axis=-1).statistic,
            # Spearman's rho is Pearson's r of the (average-tie) ranks, batched here.
            "spearman": scipy.stats.pearsonr(rank(w, axis=-1), rank(t, axis=-1), axis=-1).statistic,
            "kendall": np.atleast_1d(scipy.stats.kendalltau(w, t, axis=-1).statistic),
        }


def mmrv(w: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Mean Maximum Rank Violation over the last axis (see the module docstring)."""
    flipped = (w[..., :, None] > w[..., None, :]) != (t[..., :, None] > t[..., None, :])
    return (np.abs(t[..., :, None] - t[..., None, :]) * flipped).max(axis=-1).mean(axis=-1)


def regret_at_1(w: np.ndarray, t: np.ndarray) -> np.ndarray:
    top = w == w.max(axis=-1, keepdims=True)
    return t.max(axis=-1) - (t * top).sum(axis=-1) / top.sum(axis=-1)


def _task_metrics(w: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
    span = t.max(axis=-1) - t.min(axis=-1)
    mae = np.abs(w - t).mean(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        nmae = np.where(span > 0, mae / span, np.nan)
    return _correlations(w, t) | {
        "mmrv": mmrv(w, t),
        "regret@1": regret_at_1(w, t),
        "mae": mae,
        "nmae": nmae,
        "bias": (w - t).mean(axis=-1),
    }


def _all_metrics(w: np.ndarray, t: np.ndarray) -> tuple[list[dict], dict, np.ndarray]:
    """w, t: (B, T, P) -> per-task metric dicts, pooled dict, bias per policy (B, P)."""
    per_task = [_task_metrics(w[:, i], t[:, i]) for i in range(w.shape[1])]
    B = w.shape[0]
    pooled = _correlations(w.reshape(B, -1), t.reshape(B, -1))
    span = t.max(axis=-1, keepdims=True) - t.min(axis=-1, keepdims=True)
    with warnings.catch_warnings(), np.errstate(divide="ignore", invalid="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices stay NaN
        pooled |= {
            "mmrv": np.nanmean([m["mmrv"] for m in per_task], axis=0),
            "regret@1": np.nanmean([m["regret@1"] for m in per_task], axis=0),
            "mae": np.abs(w - t).mean(axis=(1, 2)),
            "nmae": np.nanmean(np.where(span > 0, np.abs(w - t) / span, np.nan).reshape(B, -1), axis=1),
            "bias": (w - t).mean(axis=(1, 2)),
        }
    return per_task, pooled, (w - t).mean(axis=1)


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

    boot = _all_metrics(resample(cw), resample(ct))
    value = _all_metrics(*point)
    tail = 100 * (1 - confidence) / 2

    def estimate(v: np.ndarray, b: np.ndarray) -> Estimate:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            low, high = np.nanpercentile(b, [tail, 100 - tail])
        return Estimate(float(v[0]), float(low), float(high))

    def se(cells: list[list[np.ndarray]]) -> dict[tuple[str, str], float]:
        return {
            (p, t): success_rate(cells[i][j], group_size, n_boot=1).se
            for i, t in enumerate(tasks)
            for j, p in enumerate(policies)
        }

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
        n_boot=n_boot,
        confidence=confidence,
        seed=seed,
    )


def _fmt(e: Estimate) -> str:
    return "n/a" if np.isnan(e.value) else f"{e.value:.3f} [{e.low:.3f}, {e.high:.3f}]"


def format_table(result: Agreement) -> str:
    """Markdown tables: metrics per task and pooled, then every policy's values and bias."""
    pct = round(100 * result.confidence)
    lines = [
        f"Agreement of WPE with true values; [{pct}% bootstrap interval, "
        f"{result.n_boot} resamples, seed {result.seed}]",
        "",
        "| scope | " + " | ".join(METRICS) + " |",
        "|" + "---|" * (len(METRICS) + 1),
    ]
    for task, metrics in [*result.per_task.items(), ("pooled", result.pooled)]:
        lines.append(f"| {task} | " + " | ".join(_fmt(metrics[m]) for m in METRICS) + " |")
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
