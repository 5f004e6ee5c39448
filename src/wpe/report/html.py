"""The evaluation report: one self-contained folder (``report.html`` + ``assets/``) with
relative links only, so it can be zipped and opened anywhere, offline. Specs, stores and messages
show in their display form (``display_spec``): no credentials, no directories of the machine.

Every number comes from ``wpe.evaluation.agreement`` over the stores' outcomes (and the trust
flags from ``wpe.evaluation.flags``); this module only lays them out, plus per-policy values
pooled over tasks (their mean) and the ranks those give.
"""

from __future__ import annotations

import html
from collections.abc import Collection, Sequence
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import scipy.stats

from wpe import __version__
from wpe.evaluation.agreement import (
    METRICS,
    Agreement,
    Estimate,
    agreement,
    display_spec,
    metric_scopes,
    pooled_shares,
    scatter_plot,
)
from wpe.evaluation.calibrate import Calibrated, Calibration, CalibrationError, Cell, calibrate, paired_cells
from wpe.evaluation.evaluate import SIM_REWARD
from wpe.evaluation.flags import FLAGS, FlagConfig, Flags, FlagsError, blind_tasks, compute_flags
from wpe.evaluation.flags import LABELS as FLAG_LABELS
from wpe.evaluation.stats import GROUP_SIZE
from wpe.io import write_bytes
from wpe.report.media import transcode
from wpe.report.sources import ReportError, Row, Source, Start, load_rows, load_source
from wpe.secrets import scrub_spec

LABELS = {
    "pearson": "Pearson r",
    "spearman": "Spearman ρ",
    "kendall": "Kendall τ",
    "mmrv": "MMRV",
    "regret@1": "regret@1",
    "mae": "MAE",
    "nmae": "normalised MAE",
    "bias": "bias (WPE − true)",
}
_CSS = """
body { font: 14px/1.45 system-ui, sans-serif; margin: 2em auto; max-width: 72em; padding: 0 1em; color: #222; }
h1 { font-size: 1.6em; } h2 { margin-top: 2em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: .4em 0 .8em; } .note { color: #555; max-width: 60em; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: left; vertical-align: top; }
thead th { background: #f2f2f2; }
code { font-size: .92em; background: #f5f5f5; padding: 0 .2em; overflow-wrap: break-word; }
.ci { color: #666; font-size: .85em; display: block; } .bad { color: #b00; } .good { color: #070; }
.clips { display: flex; flex-wrap: wrap; gap: 1.5em; }
figure { margin: 0; border: 1px solid #ddd; padding: .6em; } figcaption { margin-bottom: .4em; }
tr.flagged td { background: #fff1f1; } tr.ceiling td { color: #666; font-size: .9em; }
.pair { display: flex; gap: .6em; } .pair > div { width: 16em; font-size: .9em; overflow-wrap: anywhere; }
#scatter { max-width: 100%; height: auto; }
video, .pair img { width: 16em; height: auto; image-rendering: pixelated; background: #000; }
"""
# Marks every image and video "ok" or "error" once it settled, and the body once all have,
# so a headless browser can tell whether it decodes the media (tests/test_report.py).
_SCRIPT = """
(() => {
  const media = [...document.querySelectorAll("img, video")];
  const done = () => media.every((m) => m.dataset.media);
  const settle = (el, ok) => {
    if (el.dataset.media) return;
    el.dataset.media = ok ? "ok" : "error";
    if (done()) document.body.dataset.media = media.every((m) => m.dataset.media === "ok") ? "ok" : "error";
  };
  for (const el of media) {
    const video = el.tagName === "VIDEO";
    const loaded = () => settle(el, video ? el.videoWidth > 0 : el.naturalWidth > 0);
    el.addEventListener(video ? "loadeddata" : "load", loaded);
    el.addEventListener("error", () => settle(el, false));
    if (video ? el.readyState >= 2 : el.complete) loaded();
    else if (video && el.error) settle(el, false);
  }
  if (!media.length) document.body.dataset.media = "ok";
})();
"""


def _e(x: object) -> str:
    return html.escape(str(x))


def _d(x: object) -> str:
    """Text from outside (a spec, policy, task, store, message) escaped in its display form: no
    credentials, no directories of the machine."""
    return _e(display_spec(str(x)))


def _num(x: float | None) -> str:
    return "n/a" if x is None or np.isnan(x) else f"{x:.3f}"


def _est(e: Estimate) -> str:
    interval = "" if np.isnan(e.low) else f'<span class="ci">[{e.low:.3f}, {e.high:.3f}]</span>'
    return f"{_num(e.value)}{interval}"


def _table(head: Sequence[str], rows: Sequence[Sequence[str]], note: str = "", attrs: Sequence[str] = ()) -> str:
    """A table of already-escaped cells after an optional note; ``attrs``: per-row attribute strings."""
    cap = f'<p class="note">{note}</p>' if note else ""
    th = "".join(f"<th>{h}</th>" for h in head)
    body = "".join(f"<tr{attrs[i] if attrs else ''}>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>"
                   for i, row in enumerate(rows))  # fmt: skip
    return f"{cap}<table><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


def _ranges(seeds: Sequence[int]) -> str:
    """1000, 1001, 1002, 1005 -> '1000–1002, 1005'."""
    parts: list[list[int]] = []
    for s in seeds:
        if parts and s == parts[-1][-1] + 1:
            parts[-1].append(s)
        else:
            parts.append([s])
    return ", ".join(str(p[0]) if len(p) == 1 else f"{p[0]}–{p[-1]}" for p in parts)


# --- sections ---------------------------------------------------------------------------


def _sources(result: Agreement, sources: Sequence[Source]) -> str:
    rows = []
    for s in sources:
        n = [s.counts((p, t)) for p in result.policies for t in result.tasks]
        valid = sorted({v for v, _ in n})
        per_cell = str(valid[0]) if len(valid) == 1 else f"{valid[0]}–{valid[-1]}"
        errors = sum(e for _, e in n)
        rows.append([_e(s.label), f"<code>{_d(s.env)}</code>", f"<code>{_d(s.reward)}</code>",
                     "<br>".join(f"<code>{_d(p)}</code>" for p in s.stores),
                     ", ".join(f"<code>{_d(r)}</code>" for r in s.runs), per_cell, str(errors),
                     f"{_e(_ranges(s.seeds))} ({len(s.seeds)})"])  # fmt: skip
    head = ["values", "env", "reward source", "store(s)", "run(s)", "episodes per cell", "no verdict", "seeds"]
    note = (
        "Episodes per (policy, task) cell that have a verdict; episodes that errored or got no verdict "
        "are left out of every number and counted under “no verdict”. Episode <i>i</i> of every env starts "
        "from the same scene seed, and policies draw the same noise from it."
    )
    return "<h2>Where the numbers come from</h2>" + _table(head, rows) + f'<p class="note">{note}</p>'


def _ranks(values: dict[str, float]) -> dict[str, int]:
    """1 for the highest value; ties share the best of their ranks."""
    ranks = scipy.stats.rankdata([-v for v in values.values()], method="min")
    return {p: int(r) for p, r in zip(values, ranks, strict=True)}


def _summary(result: Agreement) -> str:
    true, wpe = result.true_policy, result.wpe_policy
    rank_t, rank_w = _ranks({p: e.value for p, e in true.items()}), _ranks({p: e.value for p, e in wpe.items()})
    order = sorted(result.policies, key=lambda p: (rank_t[p], p))
    rows = [[f"<code>{_d(p)}</code>", _est(true[p]), _est(wpe[p]), str(rank_t[p]),
             f'<span class="{"good" if rank_t[p] == rank_w[p] else "bad"}">{rank_w[p]}</span>',
             _est(result.bias_per_policy[p])] for p in order]  # fmt: skip
    attrs = [f' data-policy="{_d(p)}"' for p in order]
    head = ["policy", "true", "WPE", "true rank", "WPE rank", "bias (WPE − true)"]
    note = (
        f"Per policy, the mean over the {len(result.tasks)} task(s) of its success rates "
        f"[{round(100 * result.confidence)}% Clopper-Pearson interval at the cells' effective number of episodes; "
        "bias: bootstrap]. Rank 1 is the best; tied values share a rank."
    )
    return "<h2>Policies</h2>" + _table(head, rows, note, attrs)


def _metrics(result: Agreement, reward_notes: Sequence[str]) -> str:
    scopes = metric_scopes(result)
    rows, attrs = [], []
    n = result.rollouts()
    for s, m, ceiling, rollout in [scopes[-1], *scopes[:-1]]:  # pooled first
        rows.append([f"<b>{_e(s)}</b>" if s == "pooled" else f"<code>{_d(s)}</code>", *(_est(m[k]) for k in METRICS)])
        rows.append(["↳ truth ceiling", *(_est(ceiling[k]) for k in METRICS)])
        rows.append([f"↳ perfect model, {_e(n)} rollouts", *(_est(rollout[k]) for k in METRICS)])
        attrs += ["", ' class="ceiling"', ' class="ceiling"']
    pct = round(100 * result.confidence)
    note = (
        f"Value [{pct}% percentile bootstrap interval: {result.n_boot} resamples of every cell's "
        f"episodes, seed {result.seed}]. Pooled: correlations, MAE and bias over all (policy, task) "
        "points, MMRV and regret@1 as the mean over tasks; normalised MAE divides by each task's "
        "range of true values (n/a when all policies tie). Under each scope, the truth ceiling: the true "
        "episodes' agreement with themselves (random split halves, corrected to the full count; MMRV and "
        "regret@1 at half count), what a perfect world model with as many rollouts would score on average; "
        f"and what a perfect world model with the WPE's {_e(n)} rollouts per cell would score: the mean over "
        f"draws of {_e(n)} true episodes per cell against the others, with the central {pct}% of the draws "
        "(n/a where a cell has fewer than twice as many true episodes); on the truth's own scenes the bar "
        "can be higher or lower."
    )
    head = ["scope", *(_e(LABELS.get(m, m)) for m in METRICS)]
    blind = "".join(f"<li>{_d(n)}</li>" for n in reward_notes)
    blind = f'<p class="bad">Tasks the reward cannot judge (its own validation):</p><ul>{blind}</ul>' if blind else ""
    return "<h2>Agreement</h2>" + _table(head, rows, note, attrs) + blind


def _shares(result: Agreement, blind: Sequence[str]) -> str:
    """Which tasks carry the pooled figure: its value within tasks, and per task what it has to
    rank, how well it is ranked, whether the reward can see it and what the pooled figure is without it."""
    if len(result.tasks) < 2:
        return ""
    sh = pooled_shares(result)
    rows, attrs = [], []
    for t in result.tasks:
        rho = result.per_task[t]["spearman"]
        reward = '<span class="bad">blind</span>' if t in blind else "judges it"
        without = sh.pooled_without.get(t, float("nan"))
        rows.append([f"<code>{_d(t)}</code>", f"{sh.true_range[t]:.2f}", _est(rho), reward, _num(without)])
        attrs.append(' class="ceiling"' if t in blind or sh.true_range[t] < 0.2 else "")
    lead = (
        f"<p>Pooled Spearman <b>{_num(sh.pooled)}</b> over every (policy, task) cell; <b>{_num(sh.within)}</b> "
        "within tasks (each task's WPE and true values centred on their own means, so that how tasks differ in "
        "level counts for nothing)."
        + (
            ' <span class="bad">Most of the pooled figure is telling tasks apart, not ranking policies within a '
            "task.</span>"
            if sh.pooled - sh.within > 0.1
            else ""
        )
        + "</p>"
    )
    note = (
        "True range: the spread of the policies' true values on the task (under 0.2 there is little to rank). "
        "Reward: blind where its own validation found under half of the task's successes (its WPE values are "
        "the judge's, not the world model's). Greyed rows rank little or cannot be judged."
    )
    head = ["task", "true range", "Spearman within the task", "reward", "pooled Spearman without it"]
    return "<h2>Which tasks carry the pooled figure</h2>" + lead + _table(head, rows, note, attrs)


def _calibration(cal: Calibration | str) -> str:
    """World-model values corrected by the paired true rollouts, per policy (PPI++)."""
    head = "<h2>Calibrated values</h2>"
    if isinstance(cal, str):
        return head + f'<p class="note">No calibration: {_d(cal)}</p>'
    rows = []
    for p, d in [*cal.per_policy.items(), *([("pooled", cal.pooled)] if cal.pooled else [])]:
        best = d["ppi++"]
        name = f"<b>{_e(p)}</b>" if p == "pooled" else f"<code>{_d(p)}</code>"
        rows.append(
            [name, str(d["true"].n_true), _ci(d["true"]), _ci(d["ppi"]), _ci(best), _num(best.rho), _num(best.gain)]
        )
    pct = round(100 * cal.confidence)
    note = (
        f"Per policy (mean over its tasks) [{pct}% Clopper-Pearson interval, for PPI and PPI++ at their "
        "effective number of true rollouts]. PPI and PPI++ correct the world model's "
        "rollouts with the true rollouts of the same seeds; PPI++ weighs the world model by a lambda tuned on "
        f"the paired outcomes (here {cal.pooled['ppi++'].lam:.2f}; 0: the true rollouts alone). ρ: per-episode "
        "correlation of paired world-model and true verdicts; gain: the true rollouts PPI++ is worth per one "
        "used (1: the world model adds nothing). <code>wpe calibrate</code> gives every cell."
        + (
            f" {cal.unpaired_true} true rollouts have no world-model rollout of their seed: PPI leaves them out."
            if cal.unpaired_true
            else ""
        )  # fmt: skip
        if cal.pooled
        else "No policy has paired true rollouts on every task."
    )
    table = _table(["policy", "true rollouts", "true only", "PPI", "PPI++", "ρ", "gain"], rows, note)
    if cp := cal.cross_policy:
        hw = "unbounded" if np.isinf(cp.half_width) else f"± {cp.half_width:.3f}"
        cross = [[f"<code>{_d(p)}</code>", f"<code>{_d(t)}</code>", _num(cal.wpe[p, t]), _num(v)]
                 for (p, t), v in sorted(cp.values.items())]  # fmt: skip
        why = (
            f"Policies without true rollouts, calibrated per task over those with some ({pct}% interval {hw}, "
            f"from {len(cp.residuals)} leave-one-policy-out residuals)."
        )
        table += _table(["policy", "task", "WPE", "calibrated"], cross, why)
    return head + table


def _ci(c: Calibrated) -> str:
    if not np.isfinite(c.low):
        return _num(c.value)
    return f'{c.value:.3f}<span class="ci">[{c.low:.3f}, {c.high:.3f}]</span>'


def _breakdown(result: Agreement, wpe: Source, true: Source) -> str:
    def cell(p: str, t: str) -> str:
        k = (p, t)
        (nw, ew), (nt, et) = wpe.counts(k), true.counts(k)
        missing = f' <span class="bad">({ew} / {et} no verdict)</span>' if ew or et else ""
        w, tr = result.wpe_interval[k], result.true_interval[k]
        return (
            f"WPE {w.value:.3f} ± {_num(result.wpe_se[k])} [{w.low:.3f}, {w.high:.3f}]<br>true {tr.value:.3f} ± "
            f'{_num(result.true_se[k])} [{tr.low:.3f}, {tr.high:.3f}]<span class="ci">n = {nw} / {nt}{missing}</span>'
        )

    rows = [[f"<code>{_d(p)}</code>", *(cell(p, t) for t in result.tasks)] for p in result.policies]
    note = (
        f"Success rate ± grouped SE (groups of {GROUP_SIZE} episodes in episode order; with fewer "
        f"than two groups, the episode-level SE) [{round(100 * result.confidence)}% Clopper-Pearson interval] "
        "per cell; n = WPE / true episodes with a verdict."
    )
    return "<h2>Per task</h2>" + _table(["policy", *(f"<code>{_d(t)}</code>" for t in result.tasks)], rows, note)


def _trust(flags: Flags | str) -> str:
    """The trust flags: how well each predicts a wrong verdict, and every cell's flags."""
    head = "<h2>Trust flags</h2>"
    if isinstance(flags, str):
        return head + f'<p class="note">No trust flags: {_d(flags)}</p>'
    pct = round(100 * flags.config.confidence)
    rows = []
    for flag in FLAGS:
        s = flags.scores[flag]
        kind = f" ({flags.distance_kind})" if flag == "distance" and flags.distance_kind else ""
        rows.append(
            [_e(FLAG_LABELS[flag] + kind), str(s.n), str(s.n_wrong), _est(s.auroc), _num(s.p), _num(s.cell_spearman)]
        )
    note = (
        "Per world-model rollout: the judge's margin (its score's distance from the decision point; low is unsure), "
        "the share of extra world-model samples of the same start that disagree with its verdict "
        "(<code>wpe evaluate --samples K</code>), and the distance of its actions from the world model's "
        "training actions. AUROC: the chance that a rollout whose verdict differs from the paired true outcome "
        f"(same policy, task and scene seed) is riskier by the flag than one whose verdict is right (0.5: no "
        f"information) [{pct}% bootstrap interval over rollouts]; p: two-sided Mann-Whitney; cells: Spearman "
        "correlation of a cell's mean flag with its share of wrong verdicts."
    )
    scores = _table(["flag", "rollouts", "wrong", "AUROC", "p", "cells ρ"], rows, note)
    notes = "".join(f"<li>{_e(FLAG_LABELS[f])}: {_d(n)}</li>" for f, n in flags.notes.items())
    t = flags.thresholds
    cell_rows, attrs = [], []
    for c in flags.cells:
        marks = ", ".join(FLAG_LABELS[f] for f in c.flagged)
        cell_rows.append([f"<code>{_d(c.policy)}</code>", f"<code>{_d(c.task)}</code>", f"{c.wrong} / {c.paired}",
                          *(_num(c.means[f]) for f in FLAGS),
                          f'<span class="bad">{_e(marks)}</span>' if marks else ""])  # fmt: skip
        attrs.append(f' class="flagged" data-flags="{_e(",".join(c.flagged))}"' if c.flagged else "")
    limits = (
        f"margin &lt; {_num(t['margin'])}, disagreement &gt; {_num(t['disagreement'])}, distance &gt; "
        f"{_num(t['distance'])}"
    )
    cell_note = (
        f"Means over each cell's rollouts with a verdict; a cell is flagged by a flag when at least "
        f"{flags.config.cell_share:g} of its rollouts raise it ({limits}). Wrong / paired: verdicts that differ "
        "from the paired true outcome, of those with one."
    )
    head_cells = ["policy", "task", "wrong / paired", *(FLAG_LABELS[f] for f in FLAGS), "flagged"]
    cells = _table(head_cells, cell_rows, cell_note, attrs)
    return head + scores + (f'<ul class="note">{notes}</ul>' if notes else "") + cells


def _verdict(row: Row | None, who: str) -> str:
    if row is None:
        return ""
    r = row.result
    if r.success is None:
        text = f'<span class="bad">no verdict ({_d((r.error or "none").split(":", 1)[0])})</span>'
    else:
        text = '<span class="good">success</span>' if r.success else '<span class="bad">failure</span>'
    score = "" if r.score is None or r.score == float(bool(r.success)) else f", score {r.score:.2f}"
    return f"{_e(who)} <code>{_d(r.key.reward)}</code>: {text}{score}<br>"


def _pick(wpe: dict[Start, Row], true: dict[Start, Row], tasks: Sequence[str], per_task: int) -> list[Start]:
    """Per task, up to ``per_task`` starts with both videos: every policy's first seed before any
    policy's second, so a few clips cover as many policies as they can."""
    common = sorted(wpe.keys() & true.keys())
    picked = []
    for task in tasks:
        seeds: dict[str, list[int]] = {}
        for p, t, s in common:
            if t == task:
                seeds.setdefault(p, []).append(s)
        order = sorted((i, p, s) for p, ss in seeds.items() for i, s in enumerate(ss))
        picked += [(p, task, s) for _, p, s in order[:per_task]]
    return picked


def _media(path: Path, out: Path, alt: str) -> str:
    rel = _e(path.relative_to(out).as_posix())
    if path.suffix == ".gif":
        return f'<img src="{rel}" alt="{_d(alt)}">'
    return f'<video src="{rel}" autoplay muted loop playsinline controls preload="auto" title="{_d(alt)}"></video>'


def _clips(out: Path, wpe: Source, true: Source, judged: Source | None, tasks: Sequence[str], per_task: int) -> str:
    head = "<h2>Rollouts</h2>"
    w, t = wpe.videos(), true.videos()
    starts = _pick(w, t, tasks, per_task)
    if not starts:
        return head + "<p>No start has a stored video in both envs (runs with <code>--no-videos</code> store none).</p>"
    on_true = {r.start: r for r in judged.rows} if judged else {}
    figures = []
    for i, start in enumerate(starts):
        p, task, seed = start
        panels = []
        for name, row, who in (("wpe", w[start], "reward model"), ("true", t[start], "true label")):
            clip = transcode(row.video, out / "assets" / "videos" / f"{i:03d}-{name}")
            extra = _verdict(on_true.get(start), "reward model") if name == "true" else ""
            env = row.result.key.env
            where = f'<span class="ci">{_d(row.store.name)}: {_d(row.result.video)}</span>'
            panels.append(f"<div>{_media(clip, out, f'{env}: {p} on {task}, seed {seed}')}<br><b>{_d(env)}</b><br>"
                          f"{_verdict(row, who)}{extra}{where}</div>")  # fmt: skip
        caption = f"<code>{_d(p)}</code> on <code>{_d(task)}</code>, seed {seed}"
        figures.append(f'<figure data-start="{_d(f"{p}|{task}|{seed}")}"><figcaption>{caption}</figcaption>'
                       f'<div class="pair">{"".join(panels)}</div></figure>')  # fmt: skip
    note = (
        "The world-model rollout (left) starts from the simulator's first frame of the same scene seed as "
        "the simulator rollout (right), with the same policy and policy seed. Under each: the verdict "
        "its values count, and where the store has one, the reward model's verdict on the true video."
    )
    return head + f'<p class="note">{note}</p><div class="clips">{"".join(figures)}</div>'


# --- the report -------------------------------------------------------------------------


def write_report(
    out_dir: str | Path,
    stores: Sequence[str | Path],
    wpe_env: str,
    wpe_reward: str,
    true_env: str = "metaworld",
    true_reward: str = SIM_REWARD,
    run_id: str | None = None,
    videos_per_task: int = 2,
    title: str = "World-model policy evaluation",
    n_boot: int = 1000,
    train_data: Sequence[str | Path] = (),
    cells: Collection[Cell] | None = None,
) -> Path:
    """Write ``out_dir/report.html`` and its ``assets/``; returns the html's path. ``train_data``: the
    world model's training datasets, for the trust flags' action distance (else from its statistics).
    ``cells``: show only these (policy, task) cells, where the stores hold others too (a demo's store
    keeps the cells of its earlier calls); else every cell, and WPE and true must cover the same."""
    out, paths = Path(out_dir), [Path(s) for s in stores]
    wpe_reward, true_reward = scrub_spec(wpe_reward), scrub_spec(true_reward)  # shown, and stored so
    if videos_per_task < 0:
        raise ReportError(f"videos_per_task must be >= 0, got {videos_per_task}")
    wpe = load_source("WPE", paths, wpe_env, wpe_reward, run_id, cells)
    true = load_source("true", paths, true_env, true_reward, run_id, cells)
    result = agreement(wpe.outcomes, true.outcomes, n_boot=n_boot)
    # The reward model's verdicts on the true videos, if they were re-scored (`wpe rescore`).
    judged = load_rows("judged", paths, true_env, wpe_reward, run_id, cells) if wpe_reward != true_reward else None
    try:
        flags: Flags | str = compute_flags(
            paths, wpe_env, wpe_reward, true_env, true_reward, run_id, train_data, FlagConfig(n_boot=n_boot)
        )
    except FlagsError as exc:  # e.g. a simulator-only comparison: the rest of the report stands
        flags = str(exc)
    try:
        paired = paired_cells(paths, (wpe_env, wpe_reward), (true_env, true_reward), run_id, cells)
        cal: Calibration | str = calibrate(paired)
    except CalibrationError as exc:
        cal = str(exc)
    notes = blind_tasks(wpe_reward, result.tasks)
    blind = [t for t in result.tasks if any(n.startswith(f"{t}:") for n in notes)]  # its notes name the task first
    scatter = out / "assets" / "scatter.png"
    scatter_plot(result, scatter, title=f"{wpe_env} vs {true_env}", blind=blind)
    body = "".join([
        f"<h1>{_e(title)}</h1>",
        f"<p>WPE: <code>{_d(wpe_env)}</code> judged by <code>{_d(wpe_reward)}</code>; true: <code>{_d(true_env)}"
        f"</code> judged by <code>{_d(true_reward)}</code>. {len(result.policies)} policies, "
        f"{len(result.tasks)} task(s). Written {datetime.now(UTC):%Y-%m-%d %H:%M} UTC by wpe {_e(__version__)}.</p>",
        _sources(result, [wpe, true]),
        _summary(result),
        _metrics(result, notes),
        _shares(result, blind),
        "<h2>WPE against true values</h2>",
        f'<img id="scatter" src="{_e(scatter.relative_to(out).as_posix())}" alt="WPE against true success rate, '
        'one panel per task, a marker per policy, binomial-interval error bars, y = x dashed">',
        _breakdown(result, wpe, true),
        _calibration(cal),
        _trust(flags),
        _clips(out, wpe, true, judged, result.tasks, videos_per_task),
    ])  # fmt: skip
    page = (
        f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{_e(title)}</title>'
        f"<style>{_CSS}</style></head><body>{body}<script>{_SCRIPT}</script></body></html>\n"
    )
    path = out / "report.html"
    write_bytes(path, page.encode())
    return path
