"""World-model values corrected with a few true rollouts: prediction-powered inference (PPI),
power-tuned PPI++, and a cross-policy calibration for policies without true rollouts.

Per (policy, task) cell there are N world-model outcomes f_i (one per scene seed) and n true
outcomes y_j, paired with world-model outcomes of the same seeds (same scene, same policy
noise: the evaluation loop guarantees it). The paired seeds are among the N, as when the world
model runs seeds s..s+N-1 and the simulator s..s+n-1. The estimator (Angelopoulos et al. 2023,
arXiv 2311.01453, with the unlabelled set including the labelled one)

    theta = lambda * mean_N(f) + mean_n(y - lambda * f)

is unbiased for the true success rate for every lambda, and its variance is

    Var(y)/n - 2 lambda c Cov(y, f) + lambda^2 c Var(f),   c = 1/n - 1/N,

(each paired seed enters with weight 1/n on y and lambda (1/N - 1/n) on f, each other seed with
lambda/N on f), smallest at lambda* = Cov(y, f) / Var(f), clipped to [0, 1] as PPI++ does.
lambda = 1 is classical PPI, lambda = 0 the true rollouts alone. With N = n it is the true mean
whatever lambda; with N >> n and a world model whose verdicts track the truth it approaches
Var(y)(1 - rho^2)/n. What it is worth is the effective sample size, the number of true
rollouts alone that would give the same interval width, Var(y) / Var(theta), driven by rho,
the per-episode correlation of paired outcomes.

Intervals are binomial ones (`wpe.evaluation.stats.binomial_interval`, Clopper-Pearson), not the
normal intervals of the PPI papers: with a handful of success/failure outcomes (two failures in a
row show no variance at all) those undercovered (0.75 per cell, 0.86 per policy at n = 2,
benchmarks/calibration_study.py). The true rollouts alone get the interval of their successes.
An estimate at lambda > 0 gets it at its effective number of true rollouts, n / deff with the
design effect deff = Var(theta) / (Var(y)/n) pooled over the reference cells (those lambda is
tuned on), since a cell's own few outcomes often show no variance to take a ratio of (at most
the N world-model rollouts, and none, the interval [0, 1], where no true outcome varies); and
the interval holds at least the normal one of the world-model correction's own variance,
lambda^2 c Var(f) - 2 lambda c Cov, all the noise there is at a rate of 0 or 1.
benchmarks/small_sample_coverage.py measures their coverage.

Pooling cells (a policy over its tasks, or everything) averages the cells' estimates, and the
variances add; PPI++ tunes one lambda for a group, sum_c c_c Cov_c / sum_c c_c Var_c(f), and
`calibrate` tunes it and the design effect over all paired cells for every cell and group.
Variances come from the paired seeds (y, and its covariance with f) and from all N seeds (f).
True rollouts of seeds the world model did not run are not used by PPI (run the world model on
them); they are counted, and the true-only estimate uses them.

Cross-policy calibration, for policies with no true rollouts at all: per task, a line
true = a + b * wpe fitted over the policies that have true rollouts (a shift, b = 1, with fewer
than three of them or no spread in their world-model values), applied to the others and
clipped to [0, 1]. Its interval comes from leave-one-policy-out residuals pooled over tasks
(a jackknife: the ceil((1 - alpha)(R + 1))-th smallest of R absolute residuals, infinite when R
is too small for the confidence asked).
"""

from __future__ import annotations

import math
from collections.abc import Collection, Iterable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from statistics import NormalDist

import numpy as np

from wpe.errors import WpeError
from wpe.evaluation.stats import binomial_interval, effective_count, mean_interval
from wpe.evaluation.store import EpisodeResult, ResultStore, StoreError
from wpe.secrets import scrub_spec

Cell = tuple[str, str]  # (policy, task)


class CalibrationError(WpeError, ValueError):
    """Outcomes that cannot be calibrated as asked."""


@dataclass(frozen=True)
class PairedCell:
    """One cell's valid outcomes by scene seed."""

    wpe: Mapping[int, float]
    true: Mapping[int, float]

    @property
    def paired(self) -> list[int]:
        return sorted(set(self.wpe) & set(self.true))


@dataclass
class Calibrated:
    value: float
    se: float
    low: float
    high: float
    lam: float  # weight of the world-model outcomes (0: true only, 1: PPI)
    n_true: int  # true rollouts used
    n_wpe: int  # world-model rollouts used
    rho: float  # per-episode correlation of paired world-model and true outcomes
    ess: float  # true rollouts alone that would give the same interval width (per cell, when pooled)
    cells: int = 1  # cells averaged

    @property
    def gain(self) -> float:
        """True rollouts the estimate is worth per true rollout used (1: the world model adds nothing)."""
        return self.ess / (self.n_true / self.cells) if math.isfinite(self.ess) and self.n_true else float("nan")

    def to_dict(self) -> dict[str, float | None]:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class _Moments:
    """What the estimator needs of one cell."""

    n: int
    N: int
    y_mean: float
    f_mean_paired: float
    f_mean_all: float
    var_y: float
    cov: float
    var_f: float  # over all N seeds
    var_f_paired: float

    @property
    def c(self) -> float:
        return 1 / self.n - 1 / self.N

    def value(self, lam: float) -> float:
        return lam * self.f_mean_all + self.y_mean - lam * self.f_mean_paired

    def variance(self, lam: float) -> float:
        if lam == 0:  # the true rollouts alone: no covariance needed (n = 1 has none)
            return self.var_y / self.n
        return self.var_y / self.n - 2 * lam * self.c * self.cov + lam**2 * self.c * self.var_f


def _var(x: np.ndarray) -> float:
    return float(np.var(x, ddof=1)) if len(x) >= 2 else float("nan")


def _moments(cell: PairedCell) -> _Moments:
    seeds = cell.paired
    if not seeds:
        raise CalibrationError("no seed has both a world-model and a true outcome")
    y = np.array([cell.true[s] for s in seeds], dtype=np.float64)
    fp = np.array([cell.wpe[s] for s in seeds], dtype=np.float64)
    f = np.array(list(cell.wpe.values()), dtype=np.float64)
    cov = float(np.cov(y, fp)[0, 1]) if len(y) >= 2 else float("nan")
    return _Moments(len(y), len(f), float(y.mean()), float(fp.mean()), float(f.mean()), _var(y), cov, _var(f), _var(fp))


def _rho(ms: list[_Moments]) -> float:
    """Paired correlation, pooled over cells from their within-cell (co)variances."""
    ms = [m for m in ms if m.n >= 2]
    cov = sum((m.n - 1) * m.cov for m in ms)
    var_y = sum((m.n - 1) * m.var_y for m in ms)
    var_f = sum((m.n - 1) * m.var_f_paired for m in ms)
    return cov / math.sqrt(var_y * var_f) if var_y > 0 and var_f > 0 else float("nan")


def _se(variance: float) -> float:
    return math.sqrt(max(variance, 0.0)) if math.isfinite(variance) else float("nan")


def _tuned(ref: list[_Moments]) -> float:
    """PPI++'s lambda from the cells whose covariance can be estimated (n >= 2), clipped to [0, 1]."""
    known = [m for m in ref if math.isfinite(m.cov) and math.isfinite(m.var_f)]
    den = sum(m.c * m.var_f for m in known)
    return float(np.clip(sum(m.c * m.cov for m in known) / den, 0, 1)) if den > 0 else 0.0


def _effective_true(ms: list[_Moments], lam: float, ref: list[_Moments]) -> float:
    """True rollouts alone of the estimate's variance: the cells' own at lambda 0, else divided by
    the design effect pooled over ``ref``, at most the world model's rollouts."""
    n, most = effective_count([m.n for m in ms]), effective_count([m.N for m in ms])
    if lam == 0:
        return n
    known = [m for m in ref if math.isfinite(m.variance(lam))]
    var_true, var = sum(m.var_y / m.n for m in known), sum(m.variance(lam) for m in known)
    if var_true <= 0:
        return 0.0  # no true outcome varies: no measure of the world model's noise against theirs
    return min(n * var_true / var, most) if var > 0 else most


def _interval(
    ms: list[_Moments], lam: float, value: float, variance: float, confidence: float, ref: list[_Moments]
) -> tuple[float, float]:
    """The binomial interval at the effective number of true rollouts, widened to the normal interval
    of the world-model correction alone: where the true outcomes cannot vary (rates 0 and 1) that
    is all of the estimate's noise, and it moves the estimate off the rate by more than the binomial
    interval of a few effective rollouts allows for. At lambda 0 it is the binomial interval."""
    low, high = binomial_interval(value, _effective_true(ms, lam, ref), confidence)
    correction = _se(variance - sum(m.var_y / m.n for m in ms) / len(ms) ** 2)
    if math.isfinite(correction):
        z = NormalDist().inv_cdf(0.5 + confidence / 2)
        low, high = max(0.0, min(low, value - z * correction)), min(1.0, max(high, value + z * correction))
    return low, high


def _estimate(ms: list[_Moments], lam: float | None, confidence: float, ref: list[_Moments]) -> Calibrated:
    """The mean over cells of their estimates at one lambda (None: tuned on ``ref``, PPI++)."""
    k = len(ms)
    lam = _tuned(ref) if lam is None else lam
    value = sum(m.value(lam) for m in ms) / k
    variance = sum(m.variance(lam) for m in ms) / k**2
    low, high = _interval(ms, lam, value, variance, confidence, ref)
    var_true_only = sum(m.var_y for m in ms) / k**2
    ess = var_true_only / variance if variance > 0 else float("nan")
    return Calibrated(
        value, _se(variance), low, high, lam, sum(m.n for m in ms), sum(m.N for m in ms), _rho(ms), ess, k
    )


def _check(confidence: float) -> None:
    if not 0 < confidence < 1:
        raise CalibrationError(f"confidence must be in (0, 1), got {confidence}")


def ppi(cells: Iterable[PairedCell], lam: float | None = None, confidence: float = 0.95) -> Calibrated:
    """PPI (``lam=1``), PPI++ (``lam=None``: tuned from the paired covariance) or any fixed lambda,
    of one cell or pooled over several (their mean); lambda and the design effect from these cells."""
    if lam is not None and not 0 <= lam <= 1:
        raise CalibrationError(f"lambda must be in [0, 1], got {lam}")
    _check(confidence)
    ms = [_moments(c) for c in cells]
    if not ms:
        raise CalibrationError("no cells to calibrate")
    return _estimate(ms, lam, confidence, ms)


def true_only(cells: Iterable[PairedCell], confidence: float = 0.95) -> Calibrated:
    """The true rollouts alone (all of them, paired or not), pooled as the mean over cells."""
    ys = [np.array(list(c.true.values()), dtype=np.float64) for c in cells]
    if not ys or any(len(y) == 0 for y in ys):
        raise CalibrationError("a cell has no true outcomes")
    k = len(ys)
    value, low, high = mean_interval(ys, confidence)
    se = _se(sum(_var(y) / len(y) for y in ys) / k**2)
    return Calibrated(value, se, low, high, 0.0, sum(map(len, ys)), 0, float("nan"), float("nan"), k)


# --- across policies ----------------------------------------------------------------------


@dataclass
class CrossPolicy:
    """Calibrated values of the policies without true rollouts, per (policy, task)."""

    values: dict[Cell, float]
    half_width: float  # of every interval (inf when too few residuals)
    residuals: list[float]  # leave-one-policy-out, pooled over tasks
    fits: dict[str, tuple[float, float]]  # task -> (a, b) of true = a + b * wpe
    confidence: float


def _fit(w: np.ndarray, t: np.ndarray) -> tuple[float, float]:
    if len(w) >= 3 and np.ptp(w) > 0:
        b, a = np.polyfit(w, t, 1)
        return float(a), float(b)
    return float(np.mean(t - w)), 1.0


def cross_policy(wpe: Mapping[Cell, float], true: Mapping[Cell, float], confidence: float = 0.95) -> CrossPolicy:
    """Per task, map the world-model values of policies with no true value (cells in ``wpe`` but
    not ``true``) through a fit over the policies that have one."""
    tasks = sorted({t for _, t in wpe})
    values: dict[Cell, float] = {}
    residuals: list[float] = []
    fits: dict[str, tuple[float, float]] = {}
    for task in tasks:
        known = sorted(p for p, t in true if t == task and (p, t) in wpe)
        w = np.array([wpe[p, task] for p in known])
        t = np.array([true[p, task] for p in known])
        if len(known) >= 2:
            for i in range(len(known)):
                keep = np.arange(len(known)) != i
                a, b = _fit(w[keep], t[keep])
                residuals.append(float(t[i] - np.clip(a + b * w[i], 0, 1)))
        if not known:
            continue
        fits[task] = a, b = _fit(w, t)
        for p, tk in wpe:
            if tk == task and (p, tk) not in true:
                values[p, tk] = float(np.clip(a + b * wpe[p, tk], 0, 1))
    r = np.sort(np.abs(residuals))
    rank = math.ceil(confidence * (len(r) + 1))
    half_width = float(r[rank - 1]) if rank <= len(r) else float("inf")
    return CrossPolicy(values, half_width, residuals, fits, confidence)


# --- from results stores ------------------------------------------------------------------


def _by_seed(rows: Iterable[EpisodeResult], source: str) -> dict[Cell, dict[int, float]]:
    """Valid outcomes by cell and seed, one row per episode key (a merged store beside its
    shards counts once); two runs with the same seed of a cell are ambiguous."""
    out: dict[Cell, dict[int, float]] = {}
    runs: dict[tuple[str, str, int], str] = {}
    for r in {r.key: r for r in reversed(list(rows))}.values():  # the first row of a key wins
        k = r.key
        if (k.policy, k.task, k.seed) in runs and runs[k.policy, k.task, k.seed] != k.run_id:
            raise CalibrationError(
                f"{source}: seed {k.seed} of ({k.policy}, {k.task}) is in runs {runs[k.policy, k.task, k.seed]!r} "
                f"and {k.run_id!r}; pick one with --run-id"
            )
        runs[k.policy, k.task, k.seed] = k.run_id
        if r.outcome is not None:
            out.setdefault((k.policy, k.task), {})[k.seed] = r.outcome
    return out


def paired_cells(
    stores: Iterable[str | Path],
    wpe: tuple[str, str],
    true: tuple[str, str],
    run_id: str | None = None,
    cells: Collection[Cell] | None = None,
) -> dict[Cell, PairedCell]:
    """Every cell with world-model outcomes (of ``cells`` where given), by seed, beside its true ones
    (possibly none); ``wpe`` and ``true`` are (env, reward) sources. Stores are opened read-only."""
    rows: dict[tuple[str, str], list[EpisodeResult]] = {wpe: [], true: []}
    for path in stores:
        if not Path(path).is_file():
            raise StoreError(f"{path}: no such results store")
        with ResultStore(path, readonly=True) as store:
            for env, reward in rows:
                where = {"env": env, "reward": reward} | ({"run_id": run_id} if run_id else {})
                rows[env, reward] += [
                    r for r in store.results(**where) if cells is None or (r.key.policy, r.key.task) in cells
                ]
    w, t = (_by_seed(rows[s], f"{s[0]} / {scrub_spec(s[1])}") for s in (wpe, true))
    if not w:
        raise CalibrationError(f"no world-model outcomes of env {wpe[0]!r} with reward {scrub_spec(wpe[1])!r}")
    if extra := sorted(set(t) - set(w)):
        raise CalibrationError(f"true outcomes of cells with no world-model outcomes: {extra}")
    return {c: PairedCell(w[c], t.get(c, {})) for c in sorted(w)}


# --- every estimate of a store, per cell, per policy and pooled ---------------------------

METHODS = ("true", "ppi", "ppi++")


@dataclass
class Calibration:
    wpe: dict[Cell, float]  # raw world-model values
    per_cell: dict[Cell, dict[str, Calibrated]]  # cells with paired seeds
    per_policy: dict[str, dict[str, Calibrated]]  # policies with paired seeds in every task
    pooled: dict[str, Calibrated]  # over the cells of per_policy's policies
    cross_policy: CrossPolicy | None  # for cells without true outcomes; None if every cell has some
    unpaired_true: int  # true rollouts of seeds the world model did not run (unused by PPI)
    confidence: float

    def to_dict(self) -> dict:
        def methods(d: dict[str, Calibrated]) -> dict:
            return {m: c.to_dict() for m, c in d.items()}

        cp = self.cross_policy
        return {
            "confidence": self.confidence,
            "unpaired_true": self.unpaired_true,
            "cells": [{"policy": p, "task": t, "wpe": self.wpe[p, t], **methods(self.per_cell.get((p, t), {}))}
                      for p, t in sorted(self.wpe)],
            "per_policy": {p: methods(d) for p, d in self.per_policy.items()},
            "pooled": methods(self.pooled),
            "cross_policy": None if cp is None else {
                "cells": [{"policy": p, "task": t, "value": v} for (p, t), v in sorted(cp.values.items())],
                "half_width": None if math.isinf(cp.half_width) else cp.half_width,
                "residuals": cp.residuals, "fits": {t: list(ab) for t, ab in cp.fits.items()},
            },
        }  # fmt: skip


def _all_methods(cells: list[PairedCell], ref: list[_Moments], confidence: float) -> dict[str, Calibrated]:
    ms = [_moments(c) for c in cells]
    return {
        "true": true_only(cells, confidence),
        "ppi": _estimate(ms, 1.0, confidence, ref),
        "ppi++": _estimate(ms, None, confidence, ref),
    }


def calibrate(cells: Mapping[Cell, PairedCell], confidence: float = 0.95) -> Calibration:
    """Every estimate of every cell, of every policy over its tasks, and pooled. PPI++ uses one
    lambda, and every interval one design effect, from all paired cells: a cell's few true rollouts
    (two failures, say) often show no covariance or variance at all, while the world model's
    relation to the truth is one property."""
    _check(confidence)
    wpe = {c: float(np.mean(list(x.wpe.values()))) for c, x in cells.items() if x.wpe}
    paired = {c: x for c, x in cells.items() if x.paired}
    ref = [_moments(x) for x in paired.values()]
    per_cell = {c: _all_methods([x], ref, confidence) for c, x in paired.items()}
    tasks = sorted({t for _, t in cells})
    policies = sorted(p for p in {p for p, _ in cells} if all((p, t) in paired for t in tasks))
    per_policy = {p: _all_methods([paired[p, t] for t in tasks], ref, confidence) for p in policies}
    pooled = _all_methods([paired[p, t] for p in policies for t in tasks], ref, confidence) if policies else {}
    true_values = {c: float(np.mean(list(x.true.values()))) for c, x in cells.items() if x.true}
    cross = cross_policy(wpe, true_values, confidence) if len(true_values) < len(wpe) else None
    unpaired = sum(len(set(x.true) - set(x.wpe)) for x in cells.values())
    return Calibration(wpe, per_cell, per_policy, pooled, cross, unpaired, confidence)


def _fmt(c: Calibrated | None) -> str:
    if c is None or not math.isfinite(c.value):
        return "n/a"
    return f"{c.value:.3f} [{c.low:.3f}, {c.high:.3f}]"


def format_calibration(cal: Calibration) -> str:
    """Markdown: per policy (mean over tasks) and pooled, then the cross-policy values."""
    pct = round(100 * cal.confidence)
    lines = [
        f"Calibrated values [{pct}% Clopper-Pearson interval, at the effective number of true rollouts for PPI "
        "and PPI++; SEs in the JSON]: the world model alone, the true rollouts alone, PPI and PPI++ (both: the "
        "world model's rollouts corrected by the paired true ones)",
        "",
        "| policy | true rollouts | WPE | true only | PPI | PPI++ | lambda | rho | true rollouts worth (x) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    tasks = sorted({t for _, t in cal.wpe})
    rows = [(p, d) for p, d in cal.per_policy.items()] + ([("pooled", cal.pooled)] if cal.pooled else [])
    for name, d in rows:
        keys = (
            [k for k in cal.wpe if k[0] == name]
            if name != "pooled"
            else [(p, t) for p in cal.per_policy for t in tasks]
        )
        wpe = np.mean([cal.wpe[k] for k in keys])
        best = d["ppi++"]
        lines.append(
            f"| {name} | {d['true'].n_true} | {wpe:.3f} | {_fmt(d['true'])} | {_fmt(d['ppi'])} | {_fmt(best)} | "
            f"{best.lam:.2f} | {best.rho:.2f} | {best.gain:.2f} |"
        )
    lines += [
        "",
        "'worth': PPI++'s effective number of true rollouts over those used (1: the world model adds nothing).",
    ]
    if cal.unpaired_true:
        lines.append(
            f"{cal.unpaired_true} true rollouts have no world-model rollout of their seed: PPI leaves them out."
        )
    if cp := cal.cross_policy:
        hw = "unbounded (too few policies with true values)" if math.isinf(cp.half_width) else f"± {cp.half_width:.3f}"
        lines += ["", f"Cross-policy calibration ({pct}% interval {hw}, from {len(cp.residuals)} leave-one-policy-out "
                  "residuals):", "", "| policy | task | WPE | calibrated |", "|---|---|---|---|"]  # fmt: skip
        lines += [f"| {p} | {t} | {cal.wpe[p, t]:.3f} | {v:.3f} |" for (p, t), v in sorted(cp.values.items())]
    return "\n".join(lines) + "\n"
