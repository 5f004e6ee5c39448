"""How well a reward model agrees with true labels (after WorldGym's Table 1).

Each dataset is a column: real videos with their recorded outcomes, or world-model
rollouts labelled with the true outcome of the same actions.

Unknown rule: a verdict of None (undecided or errored) is never counted as a success or
a failure. Accuracy, TPR, TNR, FPR and FNR are over decided verdicts only; the unknowns
are counted separately (by true label), and ``accuracy_unknown_as_wrong`` gives the
strict figure in which every unknown counts as an error.

Several reward models (e.g. one VLM under each judge protocol) are compared on the same episodes
by `format_comparison`: their rates side by side, and on how many episodes each one's verdict
differs from the first one's.

Standard errors: the labelled episodes, in the dataset's stable order, are cut into
consecutive groups of ``group_size`` (the last may be smaller); a rate is computed per
group and its SE is std(ddof=1) / sqrt(groups), over the groups where the rate is defined
(e.g. TPR needs a decided positive). Fewer than two such groups: SE is None.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from wpe.data import open_dataset
from wpe.errors import DatasetError
from wpe.io import write_json
from wpe.reward.base import RewardModel

ALL_SPLITS = "*"
UNKNOWN_RULE = (
    "unknown verdicts are excluded from accuracy/TPR/TNR/FPR/FNR and counted separately; "
    "accuracy_unknown_as_wrong counts them as errors"
)
RATES = ("accuracy", "tpr", "tnr", "fpr", "fnr", "accuracy_unknown_as_wrong")


def _rates(labels: np.ndarray, preds: list[bool | None]) -> dict[str, float | None]:
    decided = np.array([p is not None for p in preds], dtype=bool)
    pred = np.array([bool(p) for p in preds], dtype=bool)
    y, d = labels, decided
    tp, fn = int((y & d & pred).sum()), int((y & d & ~pred).sum())
    tn, fp = int((~y & d & ~pred).sum()), int((~y & d & pred).sum())

    def ratio(a: int, b: int) -> float | None:
        return a / b if b else None

    return {
        "accuracy": ratio(tp + tn, tp + tn + fp + fn),
        "tpr": ratio(tp, tp + fn),
        "tnr": ratio(tn, tn + fp),
        "fpr": ratio(fp, tn + fp),
        "fnr": ratio(fn, tp + fn),
        "accuracy_unknown_as_wrong": ratio(tp + tn, len(labels)),
    }


def agreement(labels: Sequence[bool], preds: Sequence[bool | None], group_size: int = 8) -> dict[str, Any]:
    """Confusion matrix, unknown counts and rates with group standard errors (see the module doc)."""
    if len(labels) != len(preds):
        raise ValueError(f"{len(labels)} labels but {len(preds)} verdicts")
    if group_size < 1:
        raise ValueError(f"group_size must be >= 1, got {group_size}")
    y = np.asarray(labels, dtype=bool)
    preds = list(preds)
    unknown = np.array([p is None for p in preds], dtype=bool)
    pred = np.array([bool(p) for p in preds], dtype=bool)
    overall = _rates(y, preds)
    groups = [_rates(y[i : i + group_size], preds[i : i + group_size]) for i in range(0, len(y), group_size)]
    out: dict[str, Any] = {
        "episodes": len(y),
        "decided": int((~unknown).sum()),
        "unknown": int(unknown.sum()),
        "unknown_positive": int((unknown & y).sum()),
        "unknown_negative": int((unknown & ~y).sum()),
        "confusion": {
            "tp": int((y & ~unknown & pred).sum()),
            "fn": int((y & ~unknown & ~pred).sum()),
            "tn": int((~y & ~unknown & ~pred).sum()),
            "fp": int((~y & ~unknown & pred).sum()),
        },
        "groups": len(groups),
    }
    for name in RATES:
        vals = [g[name] for g in groups if g[name] is not None]
        se = float(np.std(vals, ddof=1) / np.sqrt(len(vals))) if len(vals) >= 2 else None
        out[name] = {"value": overall[name], "se": se}
    return out


def validate_dataset(
    reward: RewardModel,
    path: str | Path,
    split: str = "test",
    group_size: int = 8,
    batch: int = 16,
    progress: bool = False,
) -> dict[str, Any]:
    ds = open_dataset(path)
    recs = [r for r in ds.records() if split == ALL_SPLITS or r.split == split]
    if not recs:
        raise DatasetError(ds.path, f"no episodes in split '{split}' (splits: {sorted(ds.splits())}; '*' takes all)")
    labelled = [r for r in recs if r.success is not None]
    if not labelled:
        raise DatasetError(ds.path, f"no episode of split '{split}' has a success label", "success")
    rows: list[dict[str, Any]] = []
    bar = tqdm(total=len(labelled), desc=f"judge {ds.path.name}", unit="ep", disable=not progress)
    for i in range(0, len(labelled), batch):
        episodes = [ds.load(r.episode_id) for r in labelled[i : i + batch]]
        for ep, v in zip(episodes, reward.judge_episodes(episodes), strict=True):
            rows.append(
                {
                    "episode_id": ep.episode_id,
                    "task": ep.task or ep.instruction,
                    "label": bool(ep.success),
                    "success": v.success,
                    "score": v.score,
                    **({"error": v.detail["error"]} if "error" in v.detail else {}),
                }
            )
        bar.update(len(episodes))
    bar.close()
    per_task: dict[str, dict[str, Any]] = {}
    for task in dict.fromkeys(row["task"] for row in rows):
        mine = [row for row in rows if row["task"] == task]
        labels = [row["label"] for row in mine]
        preds = [row["success"] for row in mine]
        a = agreement(labels, preds)
        per_task[task] = {
            "episodes": len(mine),
            "correct": a["confusion"]["tp"] + a["confusion"]["tn"],
            "unknown": a["unknown"],
            **a["confusion"],
            "tpr": a["tpr"]["value"],
            "fpr": a["fpr"]["value"],
        }
    return {
        "data": str(ds.path),
        "split": split,
        "episodes_in_split": len(recs),
        "unlabelled": len(recs) - len(labelled),
        **agreement([r["label"] for r in rows], [r["success"] for r in rows], group_size),
        "per_task": per_task,
        "verdicts": rows,
    }


def validate_reward(
    reward: RewardModel,
    datasets: Sequence[str | Path],
    split: str = "test",
    group_size: int = 8,
    out: str | Path | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """One column per dataset; the result is written atomically to ``out`` as JSON if given."""
    columns = [validate_dataset(reward, p, split, group_size, progress=progress) for p in datasets]
    result = {
        "reward": reward.spec,
        "group_size": group_size,
        "unknown_rule": UNKNOWN_RULE,
        "columns": columns,
        "reward_stats": reward.stats(),
    }
    if out is not None:
        write_json(out, result)
    return result


def _rate(r: dict[str, Any]) -> str:
    if r["value"] is None:
        return "-"
    return f"{r['value']:.3f}" + ("" if r["se"] is None else f" ± {r['se']:.3f}")


def _task_rates(t: dict[str, Any]) -> str:
    """Decided successes found and decided failures called successes, as counts: TP/(TP+FN) / FP/(FP+TN)."""
    return f"{t['tp']}/{t['tp'] + t['fn']} / {t['fp']}/{t['fp'] + t['tn']}"


def format_table(result: dict[str, Any]) -> str:
    cols = result["columns"]
    names = [Path(c["data"]).name or c["data"] for c in cols]
    if len(set(names)) < len(names):
        names = [c["data"] for c in cols]
    width = max(18, *(len(n) + 2 for n in names))

    def line(label: str, cells: list[str]) -> str:
        return f"{label:<22}" + "".join(f"{c:>{width}}" for c in cells)

    lines = [f"reward {result['reward']}  (SE over groups of {result['group_size']} episodes)", line("", names)]
    lines.append(line("labelled episodes", [str(c["episodes"]) for c in cols]))
    for name in RATES:
        lines.append(line(name.upper() if len(name) == 3 else name, [_rate(c[name]) for c in cols]))
    lines.append(line("TP / FN", [f"{c['confusion']['tp']} / {c['confusion']['fn']}" for c in cols]))
    lines.append(line("TN / FP", [f"{c['confusion']['tn']} / {c['confusion']['fp']}" for c in cols]))
    lines.append(
        line(
            "unknown (pos / neg)", [f"{c['unknown']} ({c['unknown_positive']} / {c['unknown_negative']})" for c in cols]
        )
    )
    lines.append(line("unlabelled, skipped", [str(c["unlabelled"]) for c in cols]))
    # Per task: a pooled TPR can hide a task whose successes are never found.
    for task in dict.fromkeys(t for c in cols for t in c["per_task"]):
        cells = [c["per_task"].get(task) for c in cols]
        lines.append(line(f"{task[:12]} TPR / FPR", ["-" if t is None else _task_rates(t) for t in cells]))
    lines.append(f"unknowns: {result['unknown_rule']}")
    return "\n".join(lines)


def format_comparison(results: Sequence[dict[str, Any]]) -> str:
    """Rewards validated on the same datasets, one line each per dataset; ``differs``: episodes
    whose verdict (success, failure or unknown) is not the first reward's."""
    width = max(len(r["reward"]) for r in results) + 2
    head = f"{'':<{width}}{'accuracy':>18}{'TPR':>18}{'TNR':>18}{'unknown':>10}{'differs':>10}"
    lines = ["rewards on the same episodes (differs: verdicts unlike the first reward's)"]
    for k, col in enumerate(results[0]["columns"]):
        lines += [f"{col['data']}  ({col['episodes']} labelled episodes)", head]
        first = {v["episode_id"]: v["success"] for v in col["verdicts"]}
        for r in results:
            c = r["columns"][k]
            differs = sum(v["success"] != first[v["episode_id"]] for v in c["verdicts"])
            rates = "".join(f"{_rate(c[name]):>18}" for name in ("accuracy", "tpr", "tnr"))
            lines.append(f"{r['reward']:<{width}}{rates}{c['unknown']:>10}{differs:>10}")
    return "\n".join(lines)
