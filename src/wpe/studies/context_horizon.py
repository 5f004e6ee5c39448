"""The context-horizon study (the paper's Figure 7): open-loop error over a grid of context c and horizon h.

Each cell rolls the same held-out episodes open-loop under their true actions with c context
frames per block and h frames generated per block. A cell needs c + h <= the model's trained
window (``model.max_frames``); the others are reported as not run. So that every cell scores
the same frames, the context ends at world-model frame c_max (the largest context run) in all
of them: a cell with context c starts c_max - c frames into the episode, and the
repeat-last-frame baseline is the same for all cells. Scored: arm-masked MSE (the paper's
Eq. 3, where the episodes have masks), whole-frame MSE and moving-region MSE over the generated
frames.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from wpe.data.episode import Episode
from wpe.io import atomic_path
from wpe.model.run import WorldModel
from wpe.studies.common import jsonable
from wpe.studies.fidelity import FidelityConfig, FidelityError, fidelity

METRICS = ("arm_mse", "mse", "moving_mse")


@dataclass(frozen=True)
class ContextHorizonConfig:
    contexts: tuple[int, ...] = (1, 2, 4)
    horizons: tuple[int, ...] = (1, 2, 4)
    base: FidelityConfig = field(default_factory=lambda: FidelityConfig(frames=16))  # context/horizon/start per cell

    def __post_init__(self) -> None:
        if not self.contexts or not self.horizons or min(self.contexts) < 1 or min(self.horizons) < 1:
            raise FidelityError(
                f"contexts and horizons must be non-empty lists of ints >= 1, got contexts "
                f"{list(self.contexts)}, horizons {list(self.horizons)}"
            )

    def skipped(self, c: int, h: int, window: int) -> str | None:
        """Why cell (c, h) cannot run with a trained window of ``window`` frames, or None."""
        if c + h > window:
            return f"c + h = {c + h} exceeds the trained window of {window} frames (model.max_frames)"
        return None

    def max_context(self, window: int) -> int:
        """c_max: the largest context of a cell that runs (0 if none does)."""
        return max((c for c in self.contexts for h in self.horizons if self.skipped(c, h, window) is None), default=0)

    def cell_config(self, c: int, h: int, window: int) -> FidelityConfig:
        return replace(
            self.base, sampler=replace(self.base.sampler, context=c, horizon=h), start=self.max_context(window) - c
        )


def context_horizon(wm: WorldModel, episodes: list[Episode], cfg: ContextHorizonConfig) -> dict:
    """Every cell's mean metrics (model and baseline) and the headline metric per generated frame."""
    window = wm.model.config.max_frames
    c_max = cfg.max_context(window)
    cells, scored = [], []
    for c in cfg.contexts:
        for h in cfg.horizons:
            reason = cfg.skipped(c, h, window)
            if reason is not None:
                cells.append({"context": c, "horizon": h, "run": False, "reason": reason})
                continue
            report = fidelity(wm, episodes, cfg.cell_config(c, h, window), swap=False)
            s = report.summary()
            scored = report.episodes
            cells.append({
                "context": c, "horizon": h, "run": True,
                "model": {m: s[f"model/{m}"] for m in METRICS if f"model/{m}" in s},
                "baseline": {m: s[f"baseline/{m}"] for m in METRICS if f"baseline/{m}" in s},
                "per_frame": {m: report.per_frame("model", m).tolist() for m in METRICS if m in report.model},
            })  # fmt: skip
    run = [cell for cell in cells if cell["run"]]
    metric = "arm_mse" if run and "arm_mse" in run[0]["model"] else "mse"
    return jsonable({
        "window": window, "metric": metric, "contexts": list(cfg.contexts), "horizons": list(cfg.horizons),
        "scored_frames": f"world-model frames {c_max} to {c_max + cfg.base.frames - 1} of each episode",
        "config": asdict(cfg.base), "episodes": scored, "cells": cells,
    })  # fmt: skip


def _cell(result: dict, c: int, h: int) -> dict:
    return next(x for x in result["cells"] if x["context"] == c and x["horizon"] == h)


def format_table(result: dict) -> str:
    """Markdown: rows c, columns h, each cell the model's headline metric / whole-frame MSE."""
    m = result["metric"]
    hs = result["horizons"]
    lines = [
        f"{m} / mse of the model over the generated frames (rows: context c, columns: horizon h)",
        "",
        "| c \\ h | " + " | ".join(str(h) for h in hs) + " |",
        "|---" * (len(hs) + 1) + "|",
    ]
    for c in result["contexts"]:
        row = []
        for h in hs:
            x = _cell(result, c, h)
            row.append(f"{_num(x['model'].get(m))} / {_num(x['model']['mse'])}" if x["run"] else "not run")
        lines.append(f"| {c} | " + " | ".join(row) + " |")
    base = next((x["baseline"] for x in result["cells"] if x["run"]), None)
    if base:
        lines += [
            "",
            f"repeat-last-frame baseline (same frames in every cell): {m} {_num(base.get(m))}, mse {_num(base['mse'])}",
        ]
    lines += [f"c={x['context']} h={x['horizon']}: not run: {x['reason']}" for x in result["cells"] if not x["run"]]
    return "\n".join(lines) + "\n"


def _num(v: float | None) -> str:
    return "-" if v is None else f"{v:.4g}"


def heatmap(result: dict, path: str | Path) -> None:
    """PNG: the model's headline metric per (c, h); cells not run are blank and labelled."""
    from matplotlib.figure import Figure  # no pyplot: no global state, no display needed

    m, cs, hs = result["metric"], result["contexts"], result["horizons"]
    cells = [[_cell(result, c, h) for h in hs] for c in cs]
    grid = np.array([[x["model"].get(m) if x["run"] else None for x in row] for row in cells], dtype=float)
    fig = Figure(figsize=(1.2 * len(hs) + 2.5, 1.0 * len(cs) + 1.5), dpi=100)
    ax = fig.add_subplot()
    image = ax.imshow(np.ma.masked_invalid(grid), cmap="viridis")
    for i, row in enumerate(cells):
        for j, x in enumerate(row):
            light = not x["run"] or image.norm(grid[i, j]) > 0.5  # viridis is bright at the top
            text = _num(x["model"].get(m)) if x["run"] else "not run"
            ax.text(j, i, text, ha="center", va="center", fontsize=8, color="black" if light else "white")
    ax.set(
        xticks=range(len(hs)),
        xticklabels=hs,
        yticks=range(len(cs)),
        yticklabels=cs,
        xlabel="horizon h",
        ylabel="context c",
        title=f"{m} over the generated frames",
    )
    fig.colorbar(image, ax=ax)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
