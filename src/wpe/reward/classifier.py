"""An offline learned success classifier: a small task-conditioned video CNN.

Architecture: K frames spread over the video, each resized to ``resolution`` and paired
with its difference from the first frame (what the robot changed matters, the static
scene does not), go through a shared 3-stage strided CNN whose flattened map keeps
*where* things are. A learned position per frame is added; a query made from the task
embedding attends over the K frame features, and an MLP on [pooled, task] gives a logit.
Training shifts each video by a few random pixels (all frames together): a regulariser, since
without it the network overfits its few hundred training videos within ~100 steps.

Calibration: one temperature T fitted on validation logits (NLL with Platt's smoothed
targets, grid over log T).
Decision rule: the threshold on the calibrated probability that maximises validation
balanced accuracy (the mean of TPR and 1 - FPR) subject to validation FPR <= ``max_fpr`` (ties:
the higher threshold), so the judge errs towards "failure" rather than reporting successes that
did not happen. One per task where the task's validation holds enough successes and failures
(``MIN_TASK_CLASS`` each), the pooled one elsewhere: one threshold for all tasks traded one task's
false alarms against another's misses (0.39 FPR on button-press beside 0.11 TPR on reach). Chosen
on the validation set, its rates there flatter it, so the checkpoint also records them cross-fitted
(each half of the validation episodes judged at the thresholds chosen on the other half).

Checkpoint: one safetensors file; the JSON config (task vocabulary, K, resolution,
temperature, threshold, validation numbers, pooled and per task) is its metadata, so weights and
config are written together atomically and loading never unpickles. The per-task rates say where
the classifier cannot judge at all (`wpe.evaluation.flags.blind_tasks`).
"""

from __future__ import annotations

import copy
import json
import math
import re
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import SafetensorError
from safetensors.torch import safe_open, save_file
from torch import nn
from torch.optim.lr_scheduler import OneCycleLR
from tqdm import tqdm

from wpe.data.dataset import Dataset, EpisodeRecord
from wpe.data.formats import open_datasets
from wpe.errors import DatasetError
from wpe.io import atomic_path
from wpe.reward.base import RewardError, RewardModel, Verdict, check_text, check_video
from wpe.torch_utils import bf16_autocast, conv_stage, random_shift, resolve_device, torch_threads
from wpe.train_loop import TrainLoop

FORMAT = "wpe-reward-classifier"
META_KEY = "wpe_config"
_PART_PREFIX = re.compile(r"^\d+:")  # `ConcatDataset` episode ids: "PART:ID"
THRESHOLD_RULE = (
    "max validation balanced accuracy s.t. validation FPR <= max_fpr; ties -> higher threshold; "
    "per task with >= MIN_TASK_CLASS validation successes and failures where, cross-fitted over source "
    "episodes, its balanced accuracy beats the pooled threshold's, else pooled"
)
MIN_TASK_CLASS = 5  # fewer validation successes (or failures) of a task than this: its threshold is the pooled one


@dataclass
class ClassifierConfig:
    frames: int = 8  # K frames, evenly spaced, first and last included
    resolution: int = 64  # frames are resized to this square size (dataset frames may be 64, 128, ...)
    width: int = 32  # channels of the first conv stage
    steps: int = 1500
    batch_size: int = 32
    lr: float = 2e-3
    weight_decay: float = 1e-4
    shift: int = 4  # random-shift augmentation in training, up to this many pixels (`random_shift`); 0: off
    eval_every: int = 50  # validate this often; the best validation-loss weights are kept
    val_fraction: float = 0.2  # held out of `train` when the dataset has no `val` split
    max_fpr: float = 0.1
    bf16: bool = False  # bf16 autocast; only faster on CPUs with bf16 units (AMX/AVX512-BF16)
    # torch threads while training (0/None: torch's choice). The net is small: on a busy 2-core CPU
    # two OpenMP threads ran 7x slower than one, and on 2 idle cores they can at best halve the time.
    threads: int | None = 1
    seed: int = 0
    device: str = "auto"  # auto|cpu|cuda|cuda:N (`wpe.torch_utils.resolve_device`)

    def __post_init__(self) -> None:
        if self.frames < 2 or self.resolution < 16 or self.resolution % 16 or self.width < 8 or self.width % 8:
            raise RewardError(f"classifier: need frames >= 2, resolution and width multiples of 16 and 8, got {self}")
        if self.shift < 0:
            raise RewardError(f"classifier: need shift >= 0, got {self.shift}")
        if not 0 < self.val_fraction < 1 or not 0 <= self.max_fpr <= 1 or self.steps < 1:
            raise RewardError(f"classifier: need 0 < val_fraction < 1, 0 <= max_fpr <= 1, steps >= 1, got {self}")


class VideoClassifier(nn.Module):
    def __init__(self, n_tasks: int, frames: int, resolution: int, width: int):
        super().__init__()
        w, d = width, 4 * width
        # A 4x4 patchify stem then two strided convs: R -> R/16, cheap enough for CPU training.
        stages = [conv_stage(6, w, patch=True), conv_stage(w, 2 * w), conv_stage(2 * w, 2 * w)]
        self.encoder = nn.Sequential(*stages, nn.Flatten(), nn.Linear(2 * w * (resolution // 16) ** 2, d), nn.SiLU())
        self.pos = nn.Parameter(torch.zeros(frames, d))
        self.task = nn.Embedding(n_tasks, d)
        self.query = nn.Linear(d, d)
        self.head = nn.Sequential(nn.Linear(2 * d, d), nn.SiLU(), nn.Linear(d, 1))

    def forward(self, video: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """video uint8 (B, K, 3, R, R), task int64 (B,) -> logits (B,)."""
        x = video.float() / 127.5 - 1
        x = torch.cat([x, x - x[:, :1]], dim=2)
        b, k = x.shape[:2]
        h = self.encoder(x.flatten(0, 1)).view(b, k, -1) + self.pos
        e = self.task(task)
        att = torch.softmax(torch.einsum("bkd,bd->bk", h, self.query(e)) / math.sqrt(h.shape[-1]), dim=1)
        pooled = torch.einsum("bk,bkd->bd", att, h)
        return self.head(torch.cat([pooled, e], dim=-1)).squeeze(-1)


def prepare(frames: np.ndarray, k: int, resolution: int) -> torch.Tensor:
    """Subsample K frames evenly (repeating frames of short videos) and resize: uint8 (K, 3, R, R)."""
    idx = np.linspace(0, frames.shape[0] - 1, k).round().astype(int)
    x = torch.from_numpy(np.ascontiguousarray(frames[idx])).permute(0, 3, 1, 2).float()
    if x.shape[-2:] != (resolution, resolution):
        x = F.interpolate(x, size=(resolution, resolution), mode="bilinear", antialias=True, align_corners=False)
    return x.round().clamp(0, 255).to(torch.uint8)


def fit_temperature(logits: np.ndarray, labels: np.ndarray) -> float:
    """The T in [0.05, 20] minimising the NLL of sigmoid(logit / T), by grid (one scalar; cannot diverge).

    Targets are Platt's (n+ + 1) / (n+ + 2) and 1 / (n- + 2) rather than 1 and 0, so a small,
    perfectly separated validation set does not drive T to 0 (probabilities of exactly 0 or 1).
    """
    pos, neg = int(labels.sum()), int((~labels.astype(bool)).sum())
    y = np.where(labels.astype(bool), (pos + 1) / (pos + 2), 1 / (neg + 2))[None, :]
    temps = np.exp(np.linspace(math.log(0.05), math.log(20.0), 801))
    z = logits[None, :] / temps[:, None]
    nll = (np.logaddexp(0, z) - y * z).mean(axis=1)  # stable BCE with logits
    return float(temps[int(np.argmin(nll))])


def rates(pred: np.ndarray, labels: np.ndarray) -> dict[str, float | None]:
    pos, neg = labels.sum(), (~labels).sum()
    tp, fp = (pred & labels).sum(), (pred & ~labels).sum()
    return {
        "accuracy": float((pred == labels).mean()),
        "tpr": float(tp / pos) if pos else None,
        "fpr": float(fp / neg) if neg else 0.0,
    }


def task_rates(pred: np.ndarray, labels: np.ndarray, task_ids: np.ndarray, tasks: Sequence[str]) -> dict[str, dict]:
    """Per task: its validation successes and failures, the share of its successes found (TPR) and
    of its failures called successes (FPR). A pooled TPR can hide a task whose successes it never finds."""
    out = {}
    for i, task in enumerate(tasks):
        m = task_ids == i
        if m.any():
            r = rates(pred[m], labels[m])
            out[task] = {"positives": int(labels[m].sum()), "negatives": int((~labels[m]).sum()),
                         "tpr": r["tpr"], "fpr": r["fpr"]}  # fmt: skip
    return out


def choose_threshold(probs: np.ndarray, labels: np.ndarray, max_fpr: float) -> float:
    """See THRESHOLD_RULE. Candidates sit midway between distinct probabilities; predict p >= t."""
    u = np.unique(probs)
    above = (1.0 + u[-1]) / 2 if u[-1] < 1.0 else 1.0 + 1e-6  # "never a success" is always feasible
    candidates = np.concatenate([[u[0]], (u[:-1] + u[1:]) / 2, [above]])
    best_t, best = float(candidates[-1]), -1.0
    for t in candidates[::-1]:  # high to low, so a tie keeps the higher threshold
        r = rates(probs >= t, labels)
        balanced = ((r["tpr"] or 0.0) + 1 - r["fpr"]) / 2
        if r["fpr"] <= max_fpr + 1e-12 and balanced > best:
            best_t, best = float(t), balanced
    return best_t


def _balanced(pred: np.ndarray, labels: np.ndarray) -> float:
    r = rates(pred, labels)
    return ((r["tpr"] or 0.0) + 1 - r["fpr"]) / 2


def choose_thresholds(
    probs: np.ndarray,
    labels: np.ndarray,
    task_ids: np.ndarray,
    tasks: Sequence[str],
    max_fpr: float,
    groups: Sequence[str] | None = None,
    seed: int = 0,
) -> tuple[float, dict[str, float]]:
    """The pooled threshold and, for each task with at least ``MIN_TASK_CLASS`` validation successes
    and failures, its own (THRESHOLD_RULE). With ``groups`` (each video's source episode), a task
    keeps its own only where, cross-fitted (`crossfit_predictions`), it decides that task's videos
    at a higher balanced accuracy than the pooled threshold does: a cut chosen on a few dozen videos
    of one task can fit their luck, which the pooled one, chosen on all, is less prone to."""
    pooled = choose_threshold(probs, labels, max_fpr)
    own = {}
    for i, task in enumerate(tasks):
        m = task_ids == i
        if min(labels[m].sum(), (~labels[m]).sum()) >= MIN_TASK_CLASS:
            own[task] = choose_threshold(probs[m], labels[m], max_fpr)
    if (
        groups is not None
        and own
        and (fitted := crossfit_predictions(probs, labels, task_ids, groups, tasks, max_fpr, seed))
    ):
        by_own, by_pooled = fitted
        masks = {task: task_ids == i for i, task in enumerate(tasks)}
        own = {
            t: v
            for t, v in own.items()
            if _balanced(by_own[masks[t]], labels[masks[t]]) > _balanced(by_pooled[masks[t]], labels[masks[t]])
        }
    return pooled, own


def _decide(probs: np.ndarray, task_ids: np.ndarray, tasks: Sequence[str], pooled: float, own: dict[str, float]):
    cut = np.array([own.get(tasks[i], pooled) for i in task_ids]) if len(task_ids) else np.zeros(0)
    return probs >= cut


def crossfit_predictions(
    probs: np.ndarray, labels: np.ndarray, task_ids: np.ndarray, groups: Sequence[str], tasks: Sequence[str],
    max_fpr: float, seed: int,
) -> tuple[np.ndarray, np.ndarray] | None:  # fmt: skip
    """Validation videos judged at thresholds chosen without them: the source episodes (``groups``:
    a true video and its replays together) are split in two halves, stratified by task and label,
    and each half is judged at `choose_thresholds` of the other, under each task's own threshold and
    under the pooled one. None when there are not two halves to split."""
    rng = np.random.default_rng(seed)
    half: dict[str, int] = {}
    for key in sorted({(int(t), bool(y)) for t, y in zip(task_ids, labels, strict=True)}):
        ids = sorted({g for g, t, y in zip(groups, task_ids, labels, strict=True) if (int(t), bool(y)) == key})
        half |= {g: i % 2 for i, g in enumerate(rng.permutation(ids).tolist())}
    fold = np.array([half[g] for g in groups], dtype=int)
    if not (fold == 0).any() or not (fold == 1).any():  # a single source episode: nothing to fit on
        return None
    by_own, by_pooled = np.zeros_like(labels), np.zeros_like(labels)
    for f in (0, 1):
        fit, judged = fold != f, fold == f
        pooled, own = choose_thresholds(probs[fit], labels[fit], task_ids[fit], tasks, max_fpr)
        by_own[judged] = _decide(probs[judged], task_ids[judged], tasks, pooled, own)
        by_pooled[judged] = probs[judged] >= pooled
    return by_own, by_pooled


def crossfit_task_rates(
    probs: np.ndarray, labels: np.ndarray, task_ids: np.ndarray, groups: Sequence[str], tasks: Sequence[str],
    max_fpr: float, seed: int,
) -> dict[str, dict]:  # fmt: skip
    """`task_rates` of the cross-fitted decisions (`crossfit_predictions`) at the thresholds this
    rule keeps: each task's own where it has one, else the pooled; empty when nothing can be split."""
    fitted = crossfit_predictions(probs, labels, task_ids, groups, tasks, max_fpr, seed)
    if fitted is None:
        return {}
    _, own = choose_thresholds(probs, labels, task_ids, tasks, max_fpr, groups, seed)
    keep = np.array([tasks[i] in own for i in task_ids], dtype=bool)
    return task_rates(np.where(keep, fitted[0], fitted[1]), labels, task_ids, tasks)


def task_key(task: str, instruction: str) -> str:
    return task or instruction


def _labelled(ds: Dataset, split: str) -> list[EpisodeRecord]:
    return [r for r in ds.records() if r.split == split and r.success is not None]


def _training(ds: Dataset) -> list[EpisodeRecord]:
    if train := _labelled(ds, "train"):
        return train
    raise DatasetError(ds.path, f"no labelled episodes in split 'train' (splits: {sorted(ds.splits())})")


def source_episode(episode_id: str) -> str:
    """The episode a record shows, whichever part of a concatenation it comes from: a world-model
    replay (`wpe replay`) keeps its source episode's id, and a concatenation prefixes the part's
    index ("2:train/x"), so a true video and its replays share this key. (Ids that merely look
    alike in unrelated parts are held out together too, which only coarsens the split.)"""
    return _PART_PREFIX.sub("", episode_id)


def split_train_val(ds: Dataset, cfg: ClassifierConfig) -> tuple[list[EpisodeRecord], list[EpisodeRecord]]:
    """Train on `train`; validate on `val` if present, else on a seeded hold-out of `train`.

    The hold-out is stratified by (task, label) and leaves singletons in training, so every
    validation task has been seen in training. It holds out whole source episodes: a true video
    and its world-model replays go to the same side, or validation would score videos of an
    episode the network trained on (and pick its early-stopping step on them).
    """
    train = _training(ds)
    val = _labelled(ds, "val")
    if val:
        return train, val
    rng = np.random.default_rng(cfg.seed)
    groups: dict[tuple[str, bool], list[str]] = {}
    for r in train:
        ids = groups.setdefault((task_key(r.task, r.instruction), bool(r.success)), [])
        if source_episode(r.episode_id) not in ids:
            ids.append(source_episode(r.episode_id))
    held: set[str] = set()
    for ids in groups.values():
        if len(ids) > 1:
            held.update(rng.permutation(ids)[: max(1, round(len(ids) * cfg.val_fraction))].tolist())
    return (
        [r for r in train if source_episode(r.episode_id) not in held],
        [r for r in train if source_episode(r.episode_id) in held],
    )


def _load_set(ds: Dataset, recs: list[EpisodeRecord], vocab: dict[str, int], cfg: ClassifierConfig, progress: bool):
    videos, tasks = [], []
    for r in tqdm(recs, desc="load", unit="ep", disable=not progress):
        ep = ds.load(r.episode_id)
        key = task_key(ep.task, ep.instruction)
        if not key:
            raise DatasetError(ep.path, f"episode {r.episode_id} has neither a task nor an instruction", "task")
        if key not in vocab:
            raise DatasetError(ep.path, f"task '{key}' of a validation episode is not in the training set", "task")
        videos.append(prepare(check_video(ep.frames, str(ep.path)), cfg.frames, cfg.resolution))
        tasks.append(vocab[key])
    labels = torch.tensor([bool(r.success) for r in recs])
    return torch.stack(videos), torch.tensor(tasks), labels


def _logits(
    net: VideoClassifier, videos: torch.Tensor, tasks: torch.Tensor, bf16: bool, batch: int = 64
) -> torch.Tensor:
    """Logits on the CPU; computed on ``net``'s device, a batch at a time."""
    net.eval()
    device = next(net.parameters()).device
    out = []
    with torch.no_grad(), bf16_autocast(device, enabled=bf16):
        for i in range(0, len(videos), batch):
            out.append(net(videos[i : i + batch].to(device), tasks[i : i + batch].to(device)).float().cpu())
    return torch.cat(out) if out else torch.zeros(0)


Paths = str | Path | Sequence[str | Path]


def train_classifier(
    data: Paths,
    out: str | Path,
    config: ClassifierConfig | None = None,
    progress: bool = False,
    val_data: Paths | None = None,
) -> dict[str, Any]:
    """Train on a labelled dataset, calibrate and pick the threshold on validation, save to ``out``.

    Validation is every labelled episode of ``val_data`` when given (for instance rollouts on
    scenes that no training episode shows, with their world-model replays: the videos the
    classifier will judge), else a hold-out of ``data`` (`split_train_val`).
    """
    cfg = config or ClassifierConfig()
    with torch_threads(cfg.threads):
        return _train(data, out, cfg, progress, val_data)


def _train(
    data: Paths, out: str | Path, cfg: ClassifierConfig, progress: bool, val_data: Paths | None
) -> dict[str, Any]:
    torch.manual_seed(cfg.seed)
    # Only frames (resized) and labels are read, so world-model replays (at the model's frame rate,
    # with concatenated actions) train beside true videos.
    ds = open_datasets(data, match=())
    if val_data is None:
        val_ds = ds
        train, val = split_train_val(ds, cfg)
    else:
        val_ds = open_datasets(val_data, match=())
        train, val = _training(ds), [r for r in val_ds.records() if r.success is not None]
    if len({r.success for r in train}) < 2:
        raise DatasetError(ds.path, "training episodes must include both successes and failures", "success")
    if not val:
        need = "labelled episodes" if val_data is not None else "a 'val' split or more 'train' episodes"
        raise DatasetError(val_ds.path, f"no validation episodes: need {need}")
    t0 = time.time()
    vocab = {k: i for i, k in enumerate(sorted({task_key(r.task, r.instruction) for r in train} - {""}))}
    instructions = {r.instruction: task_key(r.task, r.instruction) for r in train if r.instruction and r.task}
    train_set = _load_set(ds, train, vocab, cfg, progress)
    xv, tv, yv = _load_set(val_ds, val, vocab, cfg, progress)

    device = resolve_device(cfg.device)
    net = VideoClassifier(len(vocab), cfg.frames, cfg.resolution, cfg.width).to(device)
    best_loss, best_step = _fit(net, train_set, (xv, tv, yv), cfg, progress)

    lv, labels = _logits(net, xv, tv, cfg.bf16).numpy().astype(np.float64), yv.numpy()
    temperature = fit_temperature(lv, labels)
    probs = 1 / (1 + np.exp(-lv / temperature))
    tasks, task_ids = list(vocab), tv.numpy()
    groups = [source_episode(r.episode_id) for r in val]
    threshold, own = choose_thresholds(probs, labels, task_ids, tasks, cfg.max_fpr, groups, cfg.seed)
    pred = _decide(probs, task_ids, tasks, threshold, own)
    validation = {"episodes": len(val), "positives": int(labels.sum()), "loss": best_loss, "best_step": best_step}
    validation.update(rates(pred, labels))
    validation["per_task"] = task_rates(pred, labels, task_ids, tasks)
    validation["per_task_crossfit"] = crossfit_task_rates(probs, labels, task_ids, groups, tasks, cfg.max_fpr, cfg.seed)
    meta = {
        "format": FORMAT,
        "version": 1,
        "tasks": list(vocab),
        "instructions": instructions,
        "frames": cfg.frames,
        "resolution": cfg.resolution,
        "width": cfg.width,
        "temperature": temperature,
        "threshold": threshold,
        "task_thresholds": own,
        "threshold_rule": THRESHOLD_RULE,
        "max_fpr": cfg.max_fpr,
        "bf16": cfg.bf16,
        "validation": validation,
        "train": {
            "data": [str(p.path) for p in ds.parts],
            "val_data": None if val_data is None else [str(p.path) for p in val_ds.parts],
            "episodes": len(train),
            "seconds": round(time.time() - t0, 1),
            **asdict(cfg),
            "device": device.type,
        },
    }
    with atomic_path(out, suffix=".safetensors") as tmp:
        save_file(
            {k: v.cpu().contiguous() for k, v in net.state_dict().items()},
            str(tmp),
            metadata={META_KEY: json.dumps(meta)},
        )
    return meta


def _fit(
    net: VideoClassifier,
    train: tuple[torch.Tensor, ...],
    val: tuple[torch.Tensor, ...],
    cfg: ClassifierConfig,
    progress: bool,
) -> tuple[float, int]:
    """Train on shuffled epochs of ``train`` (videos, tasks, labels), validating every ``eval_every``
    steps; leaves ``net`` with the weights of the best validation loss and returns it and its step."""
    device = next(net.parameters()).device
    (xt, tt, yt), (xv, tv, yv) = (x.to(device) for x in train), val  # `_logits` moves validation batches
    gen = torch.Generator().manual_seed(cfg.seed)  # the CPU's: the batch order is drawn there
    best_loss, best_state, best_step = math.inf, copy.deepcopy(net.state_dict()), 0
    order = torch.randperm(len(xt), generator=gen)
    pos = 0
    with TrainLoop(
        net,
        cfg.steps,
        lr=cfg.lr,
        weight_decay=cfg.weight_decay,
        bf16=cfg.bf16,
        progress=progress,
        schedule=lambda opt: OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.steps, pct_start=0.1),
    ) as loop:
        while not loop.done:
            if pos + cfg.batch_size > len(order):  # a fresh shuffle each epoch
                order, pos = torch.randperm(len(xt), generator=gen), 0
            b = order[pos : pos + cfg.batch_size].to(device)
            pos += cfg.batch_size
            with loop.forward():
                logits = net(random_shift(xt[b], cfg.shift, gen), tt[b]).float()
            loop.update(F.binary_cross_entropy_with_logits(logits, yt[b].float()))
            if loop.due(cfg.eval_every):
                vloss = F.binary_cross_entropy_with_logits(_logits(net, xv, tv, cfg.bf16), yv.float()).item()
                if vloss < best_loss:
                    best_loss, best_state, best_step = vloss, copy.deepcopy(net.state_dict()), loop.step
    net.load_state_dict(best_state)
    return best_loss, best_step


class ClassifierReward(RewardModel):
    def __init__(self, net: VideoClassifier, meta: dict[str, Any], spec: str = "classifier"):
        self.net, self.meta, self.spec = net.eval(), meta, spec
        self.vocab = {t: i for i, t in enumerate(meta["tasks"])}

    @classmethod
    def load(cls, path: str | Path, device: str = "auto") -> ClassifierReward:
        """A `train_classifier` checkpoint on ``device`` (`wpe.torch_utils.resolve_device`)."""
        path = Path(path)
        if not path.is_file():
            raise RewardError(f"{path}: classifier checkpoint not found")
        try:
            with safe_open(str(path), framework="pt") as f:
                meta = json.loads((f.metadata() or {})[META_KEY])
                state = {k: f.get_tensor(k) for k in f.keys()}
            if meta.get("format") != FORMAT:
                raise KeyError("format")
            net = VideoClassifier(len(meta["tasks"]), meta["frames"], meta["resolution"], meta["width"])
            net.load_state_dict(state, strict=True)
        except (SafetensorError, OSError, KeyError, TypeError, ValueError, RuntimeError) as e:
            raise RewardError(f"{path}: not a {FORMAT} checkpoint (safetensors with '{META_KEY}' metadata): {e}") from e
        return cls(net.to(resolve_device(device)), meta, spec=f"classifier:{path}")

    def _task_id(self, task: str, instruction: str) -> int:
        for key in (task, instruction, self.meta["instructions"].get(instruction, "")):
            if key and key in self.vocab:
                return self.vocab[key]
        check_text(task or instruction)
        raise RewardError(f"unknown task '{task or instruction}': this classifier was trained on {sorted(self.vocab)}")

    def judge(
        self, frames: np.ndarray, instruction: str, task: str = "", partial_criterion: str | None = None
    ) -> Verdict:
        return self.judge_many([frames], [instruction], [task])[0]  # a success or not: no partial score

    def judge_many(
        self, videos: Sequence[np.ndarray], instructions: Sequence[str], tasks: Sequence[str] | None = None
    ) -> list[Verdict]:
        tasks = tasks if tasks is not None else [""] * len(videos)
        if not len(videos) == len(instructions) == len(tasks):
            raise RewardError(f"judge_many: {len(videos)} videos, {len(instructions)} instructions, {len(tasks)} tasks")
        if not videos:
            return []
        m = self.meta
        ids = torch.tensor([self._task_id(t, i) for t, i in zip(tasks, instructions, strict=True)])
        x = torch.stack([prepare(check_video(v), m["frames"], m["resolution"]) for v in videos])
        probs = torch.sigmoid(_logits(self.net, x, ids, m["bf16"]) / m["temperature"]).tolist()
        cuts = [self.threshold(self.meta["tasks"][i]) for i in ids.tolist()]
        return [Verdict(p >= t, p, {"threshold": t}) for p, t in zip(probs, cuts, strict=True)]

    def threshold(self, task: str) -> float:
        """The probability at which it calls a video of ``task`` (a vocabulary key) a success:
        the task's own threshold, or the pooled one (checkpoints before 2026-12-24 have only that)."""
        return self.meta.get("task_thresholds", {}).get(task, self.meta["threshold"])
