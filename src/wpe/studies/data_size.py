"""The training-data-size study (the paper's Table 2): one recipe on fractions of a dataset.

For each fraction f, a world model is trained with the same recipe (preset, steps, batch, seed,
codec) on f of each task's training episodes (`wpe.training.config.subset_episodes`: nested
subsets, the action normalisation of the whole dataset), then scored by `wpe fidelity` on the
same held-out test episodes: open-loop rollouts under the true actions, whole-frame, moving-region
and arm MSE, PSNR, SSIM, each beside the repeat-last-frame baseline, and the action sensitivity
(moving-region MSE under another episode's actions over that under the true ones).

Re-running resumes: a run that has its steps is scored again without training, a shorter one
continues from its checkpoint (only with the same recipe).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from wpe.data.formats import open_datasets
from wpe.io import atomic_path
from wpe.model.run import load_world_model
from wpe.studies.common import jsonable
from wpe.studies.fidelity import FidelityConfig, FidelityError, fidelity, frames_needed
from wpe.studies.heldout import heldout_episodes
from wpe.studies.validation import FidelityValidation
from wpe.training.config import TrainConfig, subset_episodes
from wpe.training.world_model import ensure_trained

# Summary figures in the table and plot: (key in the fidelity summary, heading).
COLUMNS = (
    ("model/mse", "MSE"),
    ("baseline/mse", "MSE repeat-last"),
    ("model/psnr", "PSNR dB"),
    ("model/ssim", "SSIM"),
    ("model/moving_mse", "moving MSE"),
    ("baseline/moving_mse", "moving repeat-last"),
    ("model/arm_mse", "arm MSE"),
    ("action_sensitivity", "action sensitivity"),
)


@dataclass(frozen=True)
class DataSizeConfig:
    fractions: tuple[float, ...] = (0.1, 1.0)
    train: TrainConfig = field(default_factory=TrainConfig)  # the recipe; train_fraction is set per run
    fidelity: FidelityConfig = field(default_factory=FidelityConfig)
    episodes_per_task: int = 4  # held-out test episodes per task

    def __post_init__(self) -> None:
        if not self.fractions or not all(0 < f <= 1 for f in self.fractions):
            raise FidelityError(f"fractions must be a non-empty list of numbers in (0, 1], got {list(self.fractions)}")


def data_size_study(
    data: str | Path,
    codec: str | Path,
    out: str | Path,
    cfg: DataSizeConfig,
    device: str | torch.device = "cpu",
    progress: bool = True,
) -> dict:
    """Train (or resume) one run per fraction under ``out``/runs and score each on the same episodes."""
    out = Path(out)
    dataset = open_datasets([Path(data)])
    all_train = dataset.episode_ids(cfg.train.train_split)
    rows, episodes = [], None
    for fraction in sorted(cfg.fractions):
        run = out / "runs" / f"fraction-{fraction:g}"
        tcfg = replace(cfg.train, train_fraction=fraction)
        trained = ensure_trained(data, codec, run, tcfg, progress=progress, validate=FidelityValidation(data))
        wm = load_world_model(run, device=device)
        if episodes is None:
            need = frames_needed(cfg.fidelity, wm.frame_skip)
            episodes = heldout_episodes(wm, data, "test", cfg.episodes_per_task, need)
        start = time.perf_counter()
        report = fidelity(wm, episodes, cfg.fidelity)
        ids = set(subset_episodes(dataset, all_train, fraction, tcfg.seed))
        rows.append(
            {
                "fraction": fraction,
                "run": str(run),
                "train_episodes": len(ids),
                "train_frames": sum(r.length for r in dataset.records() if r.episode_id in ids),
                "train_steps": trained["steps"],
                "train_seconds": trained["seconds"],
                "eval_seconds": time.perf_counter() - start,
                "summary": report.summary(),
                "per_frame": {
                    f"{which}/{m}": report.per_frame(which, m).tolist()
                    for which, m in (("model", "mse"), ("baseline", "mse"), ("model", "moving_mse"))
                },
            }
        )
    return jsonable(
        {
            "study": "data-size",
            "data": str(data),
            "codec": str(codec),
            "config": asdict(cfg),
            "test_episodes": [e.episode_id for e in episodes],
            "rows": rows,
        }
    )


def format_table(result: dict) -> str:
    lines = [
        f"Open-loop fidelity on {len(result['test_episodes'])} held-out episodes of {result['data']} "
        f"({result['config']['fidelity']['sampler']['context']} context frames, "
        f"{result['config']['fidelity']['frames']} "
        f"generated), one recipe ({result['config']['train']['steps']} steps) per training fraction.",
        "",
        "| fraction | train episodes | train frames | " + " | ".join(h for _, h in COLUMNS) + " |",
        "|---" * (3 + len(COLUMNS)) + "|",
    ]
    for r in result["rows"]:
        cells = [r["summary"].get(k) for k, _ in COLUMNS]
        lines.append(
            f"| {r['fraction']:g} | {r['train_episodes']} | {r['train_frames']} | "
            + " | ".join("-" if v is None else f"{v:.4g}" for v in cells)
            + " |"
        )
    return "\n".join(lines) + "\n"


def plot(result: dict, path: str | Path) -> None:
    """PNG: whole-frame and moving-region MSE against the generated frame, one line per fraction."""
    from matplotlib.figure import Figure  # no pyplot: no global state, no display needed

    fig = Figure(figsize=(9.5, 3.6), dpi=100)
    for i, (metric, title) in enumerate((("mse", "whole-frame MSE"), ("moving_mse", "moving-region MSE"))):
        ax = fig.add_subplot(1, 2, i + 1)
        for r in result["rows"]:
            ys = [np.nan if y is None else y for y in r["per_frame"][f"model/{metric}"]]
            ax.plot(np.arange(1, len(ys) + 1), ys, label=f"{r['fraction']:g} of the data ({r['train_episodes']} eps)")
        if metric == "mse":
            ys = [np.nan if y is None else y for y in result["rows"][0]["per_frame"]["baseline/mse"]]
            ax.plot(np.arange(1, len(ys) + 1), ys, "--", color="grey", label="repeat last frame")
        ax.set(title=title, xlabel="generated frame")
        ax.legend(fontsize="small")
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
