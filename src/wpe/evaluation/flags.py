"""Trust flags: per world-model rollout and per (policy, task) cell, signs that a world-model
verdict may be wrong, and how well each one predicts a wrong verdict.

Flags of a world-model episode (sample 0, the rollout whose verdict counts):

* ``margin``: how far the judge's stored score lies from its decision point: |p - threshold| for a
  classifier (its probability; the threshold from its checkpoint's metadata), |yes share - 0.5| for
  a VLM judge's vote split (protocols ``wpe`` and ``paper``). A low margin is an unsure judge.
* ``disagreement``: the share of the start's extra world-model samples (``wpe evaluate --samples
  K``: the same start and policy seed, other sampling noise) whose verdict differs from the
  episode's. The world model not agreeing with itself.
* ``distance``: how far the policy drove the world model from its training actions: the mean, over
  the rollout's generated frames, of the distance of the frame's action (its k raw actions,
  normalised with the run's ActionNormalizer and concatenated, as the world model sees them) to
  the nearest frame action of the training data (``nn``, when the training datasets are named),
  else its RMS z-score sqrt(mean over the k*A values of z^2), z = (a - mean) / std with the run's
  own statistics (``z``; the training data average 1 by construction). Read from the raw actions
  each world-model rollout stored (`wpe.evaluation.evaluate.rollout_file`); stores older than those
  records have none.

Per task, for a classifier reward: whether its own validation found the task's successes at all
(`blind_tasks`, from the per-task rates its checkpoint records). A pooled TPR can hide a task whose
successes it never finds; there a rollout is judged a success only by a false alarm, whatever it shows.

A flag's risk is the direction that should mean "less trust": -margin, disagreement, distance. Its
AUROC is the chance that a rollout whose verdict is wrong (it differs from the paired true outcome:
same policy, task and scene seed) has a higher risk than one whose verdict is right, ties counting
half: the Mann-Whitney U of the wrong ones over n_wrong * n_right. 0.5 predicts nothing. Each comes
with a percentile bootstrap interval over rollouts (seeded) and the two-sided Mann-Whitney p.

Per cell, each flag's mean over the cell's rollouts, its Spearman correlation over cells with the
cell's share of wrong verdicts, and the cell flagged by a flag when at least ``cell_share`` of its
rollouts raise it (past the FlagConfig threshold). Everything is read from the stores, read-only;
nothing is rolled out.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import scipy.stats
from scipy.spatial import cKDTree

from wpe.errors import WpeError
from wpe.evaluation.agreement import Estimate
from wpe.evaluation.evaluate import ACTIONS, SIM_REWARD, WORLD_MODEL, rollout_file
from wpe.evaluation.store import EpisodeKey, EpisodeResult, ResultStore
from wpe.secrets import scrub_spec

FLAGS = ("margin", "disagreement", "distance")
MIN_TASK_TPR = 0.5  # below this validation TPR on a task, a classifier is called blind to it (`blind_tasks`)
LABELS = {"margin": "judge margin", "disagreement": "sample disagreement", "distance": "action distance"}
Start = tuple[str, str, int]  # (policy, task, seed)


class FlagsError(WpeError, ValueError):
    """The stores do not hold what trust flags need."""


@dataclass(frozen=True)
class FlagConfig:
    margin: float = 0.1  # a rollout is raised by the margin flag below this margin
    disagreement: float = 0.0  # ... by disagreement above this share of dissenting samples
    z_distance: float = 1.5  # ... by a z distance above this (1: the training data's own mean)
    # ... by an nn distance above this quantile of the distances of held-out training episodes
    # (every 10th, against the others)
    distance_quantile: float = 0.95
    cell_share: float = 0.5  # a cell is flagged by a flag when at least this share of its rollouts raise it
    n_boot: int = 1000
    confidence: float = 0.95
    seed: int = 0


@dataclass
class RolloutFlags:
    policy: str
    task: str
    seed: int
    verdict: bool  # the world model's (sample 0's) verdict
    true: bool | None  # the paired true outcome; None: no true episode with a verdict
    score: float | None
    margin: float | None = None
    disagreement: float | None = None
    samples: int = 0  # extra samples with a verdict
    distance: float | None = None

    @property
    def wrong(self) -> bool | None:
        return None if self.true is None else self.verdict != self.true

    def risk(self, flag: str) -> float | None:
        value = getattr(self, flag)
        return None if value is None else -value if flag == "margin" else value


@dataclass
class FlagScore:
    """How well one flag predicts a wrong world-model verdict."""

    flag: str
    n: int  # paired rollouts with a value of this flag
    n_wrong: int
    auroc: Estimate
    p: float  # two-sided Mann-Whitney
    cell_spearman: float  # over cells: the mean risk against the share of wrong verdicts


@dataclass
class CellFlags:
    policy: str
    task: str
    rollouts: int
    paired: int
    wrong: int
    means: dict[str, float | None]
    raised: dict[str, float | None]  # share of the cell's rollouts that raise each flag
    flagged: list[str]


@dataclass
class Flags:
    env: str
    reward: str
    true_env: str
    true_reward: str
    thresholds: dict[str, float | None]  # judge: the decision point; the rollout-level raise thresholds
    distance_kind: str | None  # "nn", "z", or None without action records
    rollouts: list[RolloutFlags]
    cells: list[CellFlags]
    scores: dict[str, FlagScore]
    config: FlagConfig
    notes: dict[str, str] = field(default_factory=dict)  # flag -> why it is unavailable, or how it was made

    def to_dict(self) -> dict:
        def num(x: float | None) -> float | None:
            return None if x is None or math.isnan(x) else float(x)

        out = asdict(self)
        for s in out["scores"].values():
            s["auroc"] = {k: num(v) for k, v in s["auroc"].items()}
            s["p"], s["cell_spearman"] = num(s["p"]), num(s["cell_spearman"])
        return out

    def table(self) -> str:
        """Markdown: each flag's AUROC, then the flagged cells."""
        paired = [r for r in self.rollouts if r.wrong is not None]
        pct = round(100 * self.config.confidence)
        lines = [
            f"Trust flags of {self.env} judged by {scrub_spec(self.reward)}, against {self.true_env} / "
            f"{scrub_spec(self.true_reward)}: {len(paired)} paired rollouts, "
            f"{sum(bool(r.wrong) for r in paired)} wrong verdicts. AUROC: a wrong verdict's risk above a right "
            f"one's [{pct}% bootstrap interval, {self.config.n_boot} resamples]; 0.5 predicts nothing.",
            "",
            "| flag (risk) | rollouts | wrong | AUROC | Mann-Whitney p | cells: Spearman with wrong share |",
            "|---|---|---|---|---|---|",
        ]
        for flag in FLAGS:
            s = self.scores[flag]
            name = f"{LABELS[flag]}{f' ({self.distance_kind})' if flag == 'distance' and self.distance_kind else ''}"
            risk = "low" if flag == "margin" else "high"
            lines.append(
                f"| {name} ({risk}) | {s.n} | {s.n_wrong} | {_fmt(s.auroc)} | {_num(s.p)} | {_num(s.cell_spearman)} |"
            )
        lines += ["", *(f"- {LABELS[f]}: {n}" for f, n in self.notes.items())]
        flagged = [c for c in self.cells if c.flagged]
        lines += [
            "",
            f"Flagged cells ({len(flagged)} of {len(self.cells)}): at least {self.config.cell_share:g} of the "
            f"rollouts raise the flag (margin < {_num(self.thresholds['margin'])}, disagreement > "
            f"{_num(self.thresholds['disagreement'])}, distance > {_num(self.thresholds['distance'])})",
            "",
            "| policy | task | wrong / paired | mean margin | mean disagreement | mean distance | flags |",
            "|---|---|---|---|---|---|---|",
        ]
        for c in flagged:
            means = " | ".join(_num(c.means[f]) for f in FLAGS)
            lines.append(f"| {c.policy} | {c.task} | {c.wrong} / {c.paired} | {means} | {', '.join(c.flagged)} |")
        return "\n".join(lines) + "\n"


def _num(x: float | None) -> str:
    return "n/a" if x is None or math.isnan(x) else f"{x:.3f}"


def _fmt(e: Estimate) -> str:
    return "n/a" if math.isnan(e.value) else f"{e.value:.3f} [{_num(e.low)}, {_num(e.high)}]"


# --- AUROC ----------------------------------------------------------------------------------


def auroc(risk: np.ndarray, wrong: np.ndarray) -> np.ndarray:
    """AUROC of ``risk`` for ``wrong`` along the last axis (batches of rollouts): the Mann-Whitney U
    of the wrong ones (average ranks for ties) over n_wrong * n_right; NaN without both kinds."""
    risk, wrong = np.atleast_2d(np.asarray(risk, float)), np.atleast_2d(np.asarray(wrong, bool))
    n1, n0 = wrong.sum(-1), (~wrong).sum(-1)
    u = (scipy.stats.rankdata(risk, axis=-1) * wrong).sum(-1) - n1 * (n1 + 1) / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where((n1 > 0) & (n0 > 0), u / (n1 * n0), np.nan)


def score_flag(risk: np.ndarray, wrong: np.ndarray, cfg: FlagConfig) -> tuple[Estimate, float]:
    """AUROC with its bootstrap interval, and the two-sided Mann-Whitney p."""
    value = float(auroc(risk, wrong)[0])
    if math.isnan(value):
        return Estimate(value, math.nan, math.nan), math.nan
    idx = np.random.default_rng(cfg.seed).integers(0, len(risk), size=(cfg.n_boot, len(risk)))
    tail = 100 * (1 - cfg.confidence) / 2
    with warnings.catch_warnings():  # resamples with one kind only are NaN, left out
        warnings.simplefilter("ignore", RuntimeWarning)
        low, high = np.nanpercentile(auroc(risk[idx], wrong[idx]), [tail, 100 - tail])
    p = scipy.stats.mannwhitneyu(risk[wrong], risk[~wrong], alternative="two-sided").pvalue
    return Estimate(value, float(low), float(high)), float(p)


# --- the judge's margin ---------------------------------------------------------------------


@dataclass(frozen=True)
class DecisionPoint:
    """The score at which a judge decides: one for every task, or a task's own where it has one."""

    default: float
    per_task: dict[str, float] = field(default_factory=dict)

    def at(self, task: str) -> float:
        return self.per_task.get(task, self.default)


def judge_threshold(reward: str) -> tuple[DecisionPoint | None, str]:
    """The score at which the reward ``reward`` decides, and how it was found (or why there is none)."""
    kind, _, arg = reward.partition(":")
    if kind in ("vlm", "vlm[paper]"):
        return DecisionPoint(0.5), "VLM: the yes share of the votes, decided at 0.5"
    if kind.startswith("vlm["):
        return None, f"reward {scrub_spec(reward)!r} scores by a voted rubric, not a vote split: no margin"
    if kind == "classifier":
        from wpe.reward.base import RewardError
        from wpe.reward.classifier import ClassifierReward

        try:
            meta = ClassifierReward.load(arg, "cpu").meta  # only its metadata
        except RewardError as exc:
            return None, f"the classifier's threshold is unknown: {exc}"
        point = DecisionPoint(
            float(meta["threshold"]), {t: float(v) for t, v in meta.get("task_thresholds", {}).items()}
        )
        own = ", ".join(f"{t} {v:.3f}" for t, v in sorted(point.per_task.items()))
        return point, (
            f"classifier: |p - threshold|, its checkpoint's threshold ({own}; other tasks {point.default:.3f})"
            if own
            else f"classifier: |p - {point.default:.3f}|, its checkpoint's threshold"
        )
    return None, f"reward {scrub_spec(reward)!r} gives no score to measure a margin on"


# --- tasks the judge cannot see ----------------------------------------------------------


def blind_tasks(reward: str, tasks: Sequence[str], min_tpr: float = MIN_TASK_TPR) -> list[str]:
    """One note per task of ``tasks`` whose successes a classifier reward's own validation found less
    often than ``min_tpr`` (or never saw): there the world model's values are the judge's, not the
    world model's. Empty for rewards without a recorded validation (VLM judges, the simulator)."""
    kind, _, arg = reward.partition(":")
    if kind != "classifier":
        return []
    from wpe.reward.base import RewardError
    from wpe.reward.classifier import ClassifierReward

    try:
        per_task = ClassifierReward.load(arg, "cpu").meta["validation"].get("per_task")  # only its metadata
    except RewardError as exc:
        return [f"the classifier's validation per task is unknown: {exc}"]
    if per_task is None:
        return ["the classifier's checkpoint records no validation per task (trained before wpe recorded it): "
                "whether it sees each task's successes is unknown"]  # fmt: skip
    notes = []
    for task in tasks:
        v = per_task.get(task)
        if v is None or not v["positives"]:
            notes.append(f"{task}: the classifier's validation held no success of it; whether it sees one is untested")
        elif v["tpr"] < min_tpr:
            found = round(v["tpr"] * v["positives"])
            notes.append(
                f"{task}: the classifier found {found} of its {v['positives']} validation successes (TPR "
                f"{v['tpr']:.2f} < {min_tpr:g}); WPE values of this task say little about the world model"
            )
    return notes


# --- action distance ------------------------------------------------------------------------


class ActionReference:
    """What action distances are measured against: a run's normaliser and frame skip, and, where
    training datasets are named, their frame actions (and the raise threshold they give)."""

    def __init__(self, run: str | Path, train_data: Sequence[str | Path] = (), quantile: float = 0.95):
        from wpe.model.run import CheckpointError, read_config

        try:
            self.config = read_config(run)
        except CheckpointError as exc:
            raise FlagsError(f"action distance needs the world-model run: {exc}") from None
        data = self.config.data
        self.normalizer, self.frame_skip, self.action_dim = data.action_norm, data.frame_skip, data.action_dim
        self.kind = "nn" if train_data else "z"
        self.tree = None
        self.threshold: float | None = None
        if train_data:
            episodes = self._training_frames(train_data)
            self.tree = cKDTree(np.concatenate(episodes))
            held = np.arange(len(episodes)) % 10 == 0
            if held.any() and not held.all():
                rest = cKDTree(np.concatenate([e for e, h in zip(episodes, held, strict=True) if not h]))
                own = [float(rest.query(e)[0].mean()) for e, h in zip(episodes, held, strict=True) if h]
                self.threshold = float(np.quantile(own, quantile))

    def _training_frames(self, paths: Sequence[str | Path]) -> list[np.ndarray]:
        """Per training episode (the run's training split), its frame actions (T, k*A), normalised,
        as training shows them to the world model (zeros before the episode's start)."""
        from wpe.data.actions import frame_actions
        from wpe.data.formats import open_datasets

        ds = open_datasets(list(paths))
        self.config.data.check(ds.info, ", ".join(map(str, paths)))
        split = self.config.train.get("train_split", "train")
        ids = ds.episode_ids(split)
        if not ids:
            raise FlagsError(f"{', '.join(map(str, paths))}: no episodes in split {split!r}, the run's training split")
        return [frame_actions(self.normalizer(ds.load(eid).actions), self.frame_skip) for eid in ids]

    def frames(self, actions: np.ndarray, where: Path) -> np.ndarray:
        """Raw executed actions (n*k, A) -> normalised frame actions (n, k*A)."""
        k, a = self.frame_skip, self.action_dim
        if actions.ndim != 2 or actions.shape[1] != a or len(actions) % k:
            raise FlagsError(f"{where}: expected raw actions (n*{k}, {a}) for this run, got {actions.shape}")
        return self.normalizer(actions).reshape(-1, k * a)

    def distance(self, actions: np.ndarray, where: Path) -> float | None:
        """The rollout's mean per-frame distance (see the module doc); None for a rollout of no frames."""
        z = self.frames(actions, where)
        if not len(z):
            return None
        if self.tree is not None:
            return float(self.tree.query(z)[0].mean())
        return float(np.sqrt((z**2).mean(axis=1)).mean())


def load_actions(path: Path) -> np.ndarray | None:
    """A rollout's stored raw actions, or None where none were recorded."""
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            return z["actions"]
    except (OSError, ValueError, KeyError) as exc:
        raise FlagsError(f"{path}: not a rollout's action record ({type(exc).__name__}: {exc})") from None


# --- the flags ------------------------------------------------------------------------------


def _rows(
    stores: Sequence[Path], env: str, reward: str, run_id: str | None, label: str, samples: bool = False
) -> dict[tuple[EpisodeKey, int], tuple[Path, EpisodeResult]]:
    """(key, sample) -> (store, row): the first row of a key wins (a merged store beside its shards)."""
    where = {"env": env, "reward": scrub_spec(reward)} | ({"run_id": run_id} if run_id else {})
    out: dict[tuple[EpisodeKey, int], tuple[Path, EpisodeResult]] = {}
    for path in stores:
        if not path.is_file():
            raise FlagsError(f"{path}: no such results store")
        with ResultStore(path, readonly=True) as store:
            for r in store.samples(**where) if samples else store.results(**where):
                out.setdefault((r.key, r.sample), (path, r))
    by_start: dict[Start, set[str]] = {}
    for key, _ in out:
        by_start.setdefault((key.policy, key.task, key.seed), set()).add(key.run_id)
    if ambiguous := {s: runs for s, runs in by_start.items() if len(runs) > 1}:
        start, runs = next(iter(sorted(ambiguous.items())))
        raise FlagsError(
            f"{label} episodes of {len(ambiguous)} start(s) come from several runs, e.g. {start} from {sorted(runs)}: "
            "a start must pair one world-model episode with one true one; pass a run id"
        )
    return out


def _start(key: EpisodeKey) -> Start:
    return key.policy, key.task, key.seed


def compute_flags(
    stores: Sequence[str | Path],
    wpe_env: str,
    wpe_reward: str,
    true_env: str = "metaworld",
    true_reward: str = SIM_REWARD,
    run_id: str | None = None,
    train_data: Sequence[str | Path] = (),
    config: FlagConfig = FlagConfig(),
) -> Flags:
    """The trust flags of the world-model episodes of (wpe_env, wpe_reward) in ``stores``, paired
    with the true episodes of (true_env, true_reward) by (policy, task, seed)."""
    if not wpe_env.startswith(WORLD_MODEL):
        raise FlagsError(f"trust flags are of world-model rollouts: wpe env must be 'worldmodel:RUN', got {wpe_env!r}")
    paths = [Path(s) for s in stores]
    wm = _rows(paths, wpe_env, wpe_reward, run_id, "WPE")
    if not wm:
        raise FlagsError(
            f"{', '.join(map(str, paths))}: no episodes of env {wpe_env!r} with reward {scrub_spec(wpe_reward)!r}"
            + (f" in run {run_id!r}" if run_id else "")
        )
    true = {_start(k): r.success for (k, _), (_, r) in _rows(paths, true_env, true_reward, run_id, "true").items()}
    extra: dict[EpisodeKey, list[bool]] = {}
    for (key, _), (_, r) in _rows(paths, wpe_env, wpe_reward, run_id, "WPE", samples=True).items():
        if r.outcome is not None:
            extra.setdefault(key, []).append(bool(r.success))
    notes: dict[str, str] = {}
    threshold, notes["margin"] = judge_threshold(wpe_reward)
    reference, distance_threshold = _reference(wm, wpe_env, train_data, config, notes)
    rollouts = []
    for (key, _), (store, r) in sorted(wm.items()):
        if r.outcome is None:  # errors and no verdict: no verdict to trust or distrust
            continue
        f = RolloutFlags(key.policy, key.task, key.seed, bool(r.success), true.get(_start(key)), r.score)
        if threshold is not None and r.score is not None:
            f.margin = abs(r.score - threshold.at(key.task))
        if others := extra.get(key):
            f.samples, f.disagreement = len(others), float(np.mean([v != f.verdict for v in others]))
        if reference is not None:
            path = store.parent / rollout_file(key, 0, ACTIONS, store.parent)
            if (actions := load_actions(path)) is not None:
                f.distance = reference.distance(actions, path)
        rollouts.append(f)
    if not extra:
        notes["disagreement"] = "no extra world-model samples in the stores (wpe evaluate --samples K)"
    thresholds = {
        "judge": threshold.default if threshold else None,
        "margin": config.margin,
        "disagreement": config.disagreement,
        "distance": distance_threshold,
    }
    cells = _cells(rollouts, thresholds, config)
    return Flags(
        wpe_env,
        scrub_spec(wpe_reward),
        true_env,
        scrub_spec(true_reward),
        thresholds,
        None if reference is None else reference.kind,
        rollouts,
        cells,
        {flag: _score(flag, rollouts, config) for flag in FLAGS},
        config,
        notes,
    )


def _reference(
    wm: dict, env: str, train_data: Sequence[str | Path], cfg: FlagConfig, notes: dict[str, str]
) -> tuple[ActionReference | None, float | None]:
    """The action reference, where any of the world-model episodes recorded its actions."""
    recorded = any(
        (store.parent / rollout_file(key, 0, ACTIONS, store.parent)).is_file() for (key, _), (store, _) in wm.items()
    )
    if not recorded:
        notes["distance"] = "no action records (stores written before wpe recorded the executed actions)"
        return None, None
    reference = ActionReference(env[len(WORLD_MODEL) :], train_data, cfg.distance_quantile)
    if reference.kind == "nn":
        notes["distance"] = (
            f"nearest training frame action of {', '.join(map(str, train_data))} in normalised units; raised above "
            f"the {cfg.distance_quantile:g} quantile of held-out training episodes"
        )
        return reference, reference.threshold
    notes["distance"] = (
        "RMS z-score of the run's action statistics (no training data named, as `wpe flags --train-data` does)"
    )
    return reference, cfg.z_distance


def _raised(flag: str, value: float, thresholds: dict[str, float | None]) -> bool | None:
    t = thresholds[flag]
    if t is None:
        return None
    return value < t if flag == "margin" else value > t


def _cells(rollouts: list[RolloutFlags], thresholds: dict[str, float | None], cfg: FlagConfig) -> list[CellFlags]:
    by_cell: dict[tuple[str, str], list[RolloutFlags]] = {}
    for r in rollouts:
        by_cell.setdefault((r.policy, r.task), []).append(r)
    cells = []
    for (policy, task), rs in sorted(by_cell.items()):
        paired = [r for r in rs if r.wrong is not None]
        means: dict[str, float | None] = {}
        raised: dict[str, float | None] = {}
        for flag in FLAGS:
            values = [v for r in rs if (v := getattr(r, flag)) is not None]
            means[flag] = float(np.mean(values)) if values else None
            hits = [h for v in values if (h := _raised(flag, v, thresholds)) is not None]
            raised[flag] = float(np.mean(hits)) if hits else None
        flagged = [f for f in FLAGS if raised[f] is not None and raised[f] >= cfg.cell_share]
        cells.append(CellFlags(policy, task, len(rs), len(paired), sum(bool(r.wrong) for r in paired), means,
                               raised, flagged))  # fmt: skip
    return cells


def _score(flag: str, rollouts: list[RolloutFlags], cfg: FlagConfig) -> FlagScore:
    """The flag's AUROC over the paired rollouts with a value of it, and over their cells the
    Spearman correlation of the mean risk with the share of wrong verdicts."""
    have = [r for r in rollouts if r.wrong is not None and r.risk(flag) is not None]
    risk = np.array([r.risk(flag) for r in have], float)
    wrong = np.array([bool(r.wrong) for r in have], bool)
    estimate, p = score_flag(risk, wrong, cfg)
    cells: dict[tuple[str, str], list[tuple[float, bool]]] = {}
    for r, x, w in zip(have, risk, wrong, strict=True):
        cells.setdefault((r.policy, r.task), []).append((x, w))
    rho = math.nan
    if len(cells) > 2:
        means = np.array([np.mean(c, axis=0) for c in cells.values()])
        with warnings.catch_warnings():  # a constant side gives NaN, which is the honest answer
            warnings.simplefilter("ignore")
            rho = float(scipy.stats.spearmanr(means[:, 0], means[:, 1]).statistic)
    return FlagScore(flag, len(have), int(wrong.sum()), estimate, p, rho)
