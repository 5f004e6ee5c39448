"""How well world-model values (WPE) agree with true simulator values over a set of policies.

The metrics (correlations, MMRV, regret@1, MAE, normalised MAE, bias; per task and pooled) are
those of `wpe.evaluation.metrics`, with WPE as the estimate and the true values as the reference.

Every metric carries a percentile bootstrap interval: each replicate resamples, with
replacement, the episodes of every (policy, task) cell of both sources independently, and
recomputes everything. Seeded, so reports are reproducible. Beside each metric stand two
ceilings (`wpe.evaluation.ceiling`): what a perfect world model would score with as many
rollouts per cell as the truth, and with as many as the world model ran.

The values themselves, per cell and per policy (the mean over tasks), carry binomial intervals
(`wpe.evaluation.stats.mean_interval`, Clopper-Pearson), which hold at the few episodes a cell
may have, where a bootstrap or normal interval of two agreeing outcomes is a single point.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING

import numpy as np

from wpe.errors import WpeError
from wpe.evaluation.ceiling import UNCORRECTED, noise_ceiling, rollout_ceiling
from wpe.evaluation.metrics import METRICS, Estimate, all_metrics, correlations, interval
from wpe.evaluation.stats import GROUP_SIZE, mean_interval, success_rate
from wpe.io import atomic_path, write_bytes
from wpe.secrets import scrub_spec

if TYPE_CHECKING:
    from matplotlib.figure import Figure

Outcomes = Mapping[tuple[str, str], Sequence[float | bool | None]]  # (policy, task) -> per-episode


class AgreementError(WpeError, ValueError):
    """The WPE and true results do not cover the same policies and tasks."""


@dataclass
class Agreement:
    policies: list[str]
    tasks: list[str]
    wpe: dict[tuple[str, str], float]  # (policy, task) -> mean success
    true: dict[tuple[str, str], float]
    wpe_se: dict[tuple[str, str], float]  # Appendix C.2 grouped SE
    wpe_n: dict[tuple[str, str], int]  # valid WPE episodes per cell
    true_se: dict[tuple[str, str], float]
    wpe_interval: dict[tuple[str, str], Estimate]  # each cell's success rate, binomial interval
    true_interval: dict[tuple[str, str], Estimate]
    wpe_policy: dict[str, Estimate]  # each policy's mean over tasks, binomial interval
    true_policy: dict[str, Estimate]
    per_task: dict[str, dict[str, Estimate]]
    pooled: dict[str, Estimate]
    bias_per_policy: dict[str, Estimate]
    # The truth's agreement with itself at full count (MMRV, regret@1 at half count): what a
    # perfect world model with as many rollouts as the truth would score on average.
    ceiling_per_task: dict[str, dict[str, Estimate]]
    ceiling: dict[str, Estimate]
    # What a perfect world model with the WPE's own rollouts per cell would score (mean over draws,
    # with the range of the draws); NaN where a cell has fewer than twice as many true episodes.
    rollout_ceiling_per_task: dict[str, dict[str, Estimate]]
    rollout_ceiling: dict[str, Estimate]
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
                  "wpe_low": self.wpe_interval[p, t].low, "wpe_high": self.wpe_interval[p, t].high,
                  "true": self.true[p, t], "true_se": num(self.true_se[p, t]),
                  "true_low": self.true_interval[p, t].low, "true_high": self.true_interval[p, t].high}
                 for p in self.policies for t in self.tasks]  # fmt: skip
        return {
            "policies": self.policies, "tasks": self.tasks, "cells": cells,
            "per_policy": {p: {"wpe": est(self.wpe_policy[p]), "true": est(self.true_policy[p])}
                           for p in self.policies},
            "per_task": {t: {m: est(e) for m, e in ms.items()} for t, ms in self.per_task.items()},
            "pooled": {m: est(e) for m, e in self.pooled.items()},
            "bias_per_policy": {p: est(e) for p, e in self.bias_per_policy.items()},
            "ceiling_per_task": {t: {m: est(e) for m, e in ms.items()} for t, ms in self.ceiling_per_task.items()},
            "ceiling": {m: est(e) for m, e in self.ceiling.items()}, "ceiling_half_count": list(UNCORRECTED),
            "rollout_ceiling_per_task": {t: {m: est(e) for m, e in ms.items()}
                                         for t, ms in self.rollout_ceiling_per_task.items()},
            "rollout_ceiling": {m: est(e) for m, e in self.rollout_ceiling.items()},
            "rollouts": self.rollouts(),
            "n_boot": self.n_boot, "confidence": self.confidence, "seed": self.seed,
        }  # fmt: skip

    def rollouts(self) -> str:
        """The WPE's rollouts per cell, as the rollout ceiling's label says it: "4" or "2-4"."""
        lo, hi = min(self.wpe_n.values()), max(self.wpe_n.values())
        return str(lo) if lo == hi else f"{lo}-{hi}"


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

    def cell_intervals(cells: list[list[np.ndarray]]) -> dict[tuple[str, str], Estimate]:
        return {(p, t): Estimate(*mean_interval([cells[i][j]], confidence)) for i, t in enumerate(tasks)
                for j, p in enumerate(policies)}  # fmt: skip

    def policy_intervals(cells: list[list[np.ndarray]]) -> dict[str, Estimate]:
        return {p: Estimate(*mean_interval([row[j] for row in cells], confidence)) for j, p in enumerate(policies)}

    ceiling_per_task, ceiling = noise_ceiling(ct, n_boot=n_boot, confidence=confidence, seed=seed)
    counts = [[len(c) for c in row] for row in cw]
    rollout_per_task, rollout = rollout_ceiling(ct, counts, confidence=confidence, seed=seed)
    return Agreement(
        policies=policies,
        tasks=tasks,
        wpe={(p, t): float(point[0][0, i, j]) for i, t in enumerate(tasks) for j, p in enumerate(policies)},
        true={(p, t): float(point[1][0, i, j]) for i, t in enumerate(tasks) for j, p in enumerate(policies)},
        wpe_se=se(cw),
        wpe_n={(p, t): counts[i][j] for i, t in enumerate(tasks) for j, p in enumerate(policies)},
        true_se=se(ct),
        wpe_interval=cell_intervals(cw),
        true_interval=cell_intervals(ct),
        wpe_policy=policy_intervals(cw),
        true_policy=policy_intervals(ct),
        per_task={t: {m: estimate(value[0][i][m], boot[0][i][m]) for m in METRICS} for i, t in enumerate(tasks)},
        pooled={m: estimate(value[1][m], boot[1][m]) for m in METRICS},
        bias_per_policy={p: estimate(value[2][:, j], boot[2][:, j]) for j, p in enumerate(policies)},
        ceiling_per_task=dict(zip(tasks, ceiling_per_task)),
        ceiling=ceiling,
        rollout_ceiling_per_task=dict(zip(tasks, rollout_per_task)),
        rollout_ceiling=rollout,
        n_boot=n_boot,
        confidence=confidence,
        seed=seed,
    )


@dataclass(frozen=True)
class PooledShares:
    """What the pooled Spearman rests on. ``within``: the Spearman of every cell's values centred on
    its task's means (WPE on the WPE mean, true on the true mean), so that tasks' different levels
    count for nothing; far below the pooled figure, the pooled figure is mostly telling tasks apart.
    Per task: the range of its true values (max - min over the policies: a task whose policies all
    score alike has nothing to rank) and the pooled Spearman of the other tasks' cells."""

    pooled: float
    within: float
    true_range: dict[str, float]
    pooled_without: dict[str, float]


def pooled_shares(result: Agreement) -> PooledShares:
    def spearman(tasks: Sequence[str], centred: bool = False) -> float:
        w = np.array([[result.wpe[p, t] for p in result.policies] for t in tasks])
        tr = np.array([[result.true[p, t] for p in result.policies] for t in tasks])
        if centred:
            w, tr = w - w.mean(1, keepdims=True), tr - tr.mean(1, keepdims=True)
        return float(correlations(w.reshape(1, -1), tr.reshape(1, -1))["spearman"][0])

    ranges = {t: max(result.true[p, t] for p in result.policies) - min(result.true[p, t] for p in result.policies)
              for t in result.tasks}  # fmt: skip
    without = {t: spearman([u for u in result.tasks if u != t]) for t in result.tasks} if len(result.tasks) > 1 else {}
    return PooledShares(spearman(result.tasks), spearman(result.tasks, centred=True), ranges, without)


def _ci(e: Estimate) -> str:
    return f"[{e.low:.3f}, {e.high:.3f}]"


def _fmt(e: Estimate) -> str:
    return "n/a" if np.isnan(e.value) else f"{e.value:.3f} {_ci(e)}"


def metric_scopes(result: Agreement) -> list[tuple[str, dict[str, Estimate], dict[str, Estimate], dict[str, Estimate]]]:
    """(scope, metrics, truth ceiling, rollout ceiling): per task, then pooled."""
    rows = [(t, m, result.ceiling_per_task[t], result.rollout_ceiling_per_task[t]) for t, m in result.per_task.items()]
    return [*rows, ("pooled", result.pooled, result.ceiling, result.rollout_ceiling)]


def format_table(result: Agreement, reward_notes: Sequence[str] = ()) -> str:
    """Markdown tables: metrics per task and pooled, each above its two ceilings, then every
    policy's values and bias, then ``reward_notes`` (`wpe.evaluation.flags.blind_tasks`)."""
    pct = round(100 * result.confidence)
    lines = [
        f"Agreement of WPE with true values; [{pct}% bootstrap interval, "
        f"{result.n_boot} resamples, seed {result.seed}]",
        "",
        "| scope | " + " | ".join(METRICS) + " |",
        "|" + "---|" * (len(METRICS) + 1),
    ]
    k = result.rollouts()
    for task, metrics, ceiling, rollout in metric_scopes(result):
        lines.append(f"| {task} | " + " | ".join(_fmt(metrics[m]) for m in METRICS) + " |")
        lines.append("| ↳ truth ceiling | " + " | ".join(_fmt(ceiling[m]) for m in METRICS) + " |")
        lines.append(f"| ↳ perfect model, {k} rollouts | " + " | ".join(_fmt(rollout[m]) for m in METRICS) + " |")
    lines += [
        "",
        "Truth ceiling: the true episodes' agreement with themselves (split halves, corrected to the full "
        f"count; {' and '.join(UNCORRECTED)} at half count), what a perfect world model with as many rollouts "
        "as true episodes would score on average.",
        f"Perfect model, {k} rollouts: what a perfect world model with the WPE's rollouts per cell would score "
        f"on scenes drawn at random (the mean over draws of {k} true episodes per cell against the rest, and the "
        f"central {pct}% of the draws; n/a where a cell has fewer than twice as many true episodes). On the "
        "truth's own scenes the bar can be higher or lower: which scenes a world model starts from matters.",
    ]
    shares = pooled_shares(result)
    lines += [
        "",
        f"Pooled Spearman {shares.pooled:.3f}; within tasks (each task's values centred on its own means) "
        f"{shares.within:.3f}. Per task, the range of its true values and the pooled Spearman without it: "
        + "; ".join(f"{t} {shares.true_range[t]:.2f}" + _without(shares, t) for t in result.tasks)
        + ".",
    ]
    lines += [
        "",
        f"Success rates ± grouped SE [{pct}% Clopper-Pearson interval]; per policy the mean over tasks, its "
        "interval at the cells' effective number of episodes; bias [bootstrap interval].",
        "",
        "| policy | task | WPE ± SE | true ± SE |",
        "|---|---|---|---|",
    ]
    for p in result.policies:
        for t in result.tasks:
            w, tr = result.wpe_interval[p, t], result.true_interval[p, t]
            lines.append(f"| {p} | {t} | {w.value:.3f} ± {result.wpe_se[p, t]:.3f} {_ci(w)} | "
                         f"{tr.value:.3f} ± {result.true_se[p, t]:.3f} {_ci(tr)} |")  # fmt: skip
    lines += ["", "| policy | WPE | true | bias (WPE - true) |", "|---|---|---|---|"]
    lines += [f"| {p} | {_fmt(result.wpe_policy[p])} | {_fmt(result.true_policy[p])} | {_fmt(e)} |"
              for p, e in result.bias_per_policy.items()]  # fmt: skip
    if reward_notes:
        lines += ["", "Tasks the reward cannot judge (its own validation):", "", *(f"- {n}" for n in reward_notes)]
    return "\n".join(lines) + "\n"


def _without(shares: PooledShares, task: str) -> str:
    return f", {shares.pooled_without[task]:.3f}" if task in shares.pooled_without else ""


def write_table(result: Agreement, path: str | Path, reward_notes: Sequence[str] = ()) -> None:
    write_bytes(path, format_table(result, reward_notes).encode())


# An absolute or home path in a spec or message: a ``/`` (or ``~/``) after none of a word character,
# ``.``, ``-`` or ``/`` and not a URL's ``//`` (so the ``/v1`` of ``http://host:8000/v1`` is none), up
# to the next separator of the spec grammar.
_MACHINE_PATH = re.compile(r"(?<![\w.~/-])~?/(?!/)[^\s:?&,;()'\"<>|\[\]]+")
# 7 markers against 10 colours: each policy differs from its neighbours in both, and 70 policies
# come before a (colour, marker) pair repeats.
_MARKERS = "osD^vPX"


def display_spec(text: str) -> str:
    """A spec (or a message naming some) as a report shows it: scrubbed of credentials, and every
    absolute path cut to its last name (``bc:/runs/x/bc.safetensors`` -> ``bc:bc.safetensors``), so no
    report shows the machine's directories. URLs and relative names (``vlm:Qwen/Qwen2-VL``) stay."""
    return _MACHINE_PATH.sub(lambda m: PurePosixPath(m.group()).name or m.group(), scrub_spec(text))


def scatter_plot(
    result: Agreement, path: str | Path, title: str = "WPE vs true success", blind: Sequence[str] = ()
) -> Figure:
    """PNG of WPE (y) against true (x) values, one panel per task titled with its Spearman (and, in
    red, "reward blind" for the tasks in ``blind``): a marker and colour per policy (named once, in
    the figure's legend), the cells' binomial intervals as error bars, and the y = x line that
    perfect agreement would sit on. Returns the figure, for callers that inspect it."""
    from matplotlib.figure import Figure  # no pyplot: no global state, no display needed

    n, size, top = len(result.tasks), 2.4, 0.4  # panel side and title strip, inches
    cols = n if n <= 3 else math.ceil(math.sqrt(n))  # a row up to 3 tasks, then near square
    rows = math.ceil(n / cols)
    # Room for each panel's title and ticks beside its square, and for the axis labels.
    fig = Figure(figsize=(size * cols + 0.6, (size + 0.4) * rows + top + 0.4), dpi=120, layout="constrained")
    grid = fig.subplots(rows, cols, sharex=True, sharey=True, squeeze=False).ravel()
    for ax in grid[n:]:
        ax.remove()  # the last row's empty places
    for i, (ax, task) in enumerate(zip(grid, result.tasks)):
        ax.plot([0, 1], [0, 1], "k--", lw=0.8)
        for j, p in enumerate(result.policies):
            t, w = result.true_interval[p, task], result.wpe_interval[p, task]
            ax.errorbar(t.value, w.value, xerr=[[t.value - t.low], [t.high - t.value]],
                        yerr=[[w.value - w.low], [w.high - w.value]], fmt=_MARKERS[j % len(_MARKERS)],
                        color=f"C{j % 10}", ms=5, capsize=2, elinewidth=0.8, label=display_spec(p))  # fmt: skip
        ax.set(xlim=(-0.05, 1.05), ylim=(-0.05, 1.05), aspect="equal")
        rho = result.per_task[task]["spearman"].value
        label = f"{display_spec(task)}\nSpearman {'n/a' if math.isnan(rho) else f'{rho:.2f}'}"
        ax.set_title(label + (", reward blind" if task in blind else ""), fontsize="medium",
                     color="#b00020" if task in blind else "black")  # fmt: skip
        # Tick labels on the left column, and under panels with none below them.
        ax.tick_params(labelleft=i % cols == 0, labelbottom=i + cols >= n, labelsize="small")
    fig.supxlabel("true success rate", fontsize="medium")
    fig.supylabel("WPE success rate", fontsize="medium")
    fig.suptitle(f"{display_spec(title)} (dashed: y = x)", fontsize="medium")
    # Right of the panels and under the title (which may be wider than one panel), outside the layout:
    # the saved image grows to hold it and the panels keep their size.
    anchor = (1, 1 - top / fig.get_figheight())
    fig.legend(
        *grid[0].get_legend_handles_labels(), loc="upper left", bbox_to_anchor=anchor, fontsize="small", title="policy"
    )
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    return fig
