"""Image behaviour cloning: a small task-conditioned CNN from pixels to chunks of raw actions.

Pixel policies of graded true quality, evaluated both in the world model and in the
simulator (Meta-World's scripted experts read simulator state, which a world model lacks).

Timing matches evaluation: the policy observes a frame every ``frame_stride`` raw steps (the
world model's frame skip) and answers with ``chunk`` raw actions run before its next
observation. A training sample is therefore the frames at raw indices
t - (history-1)*stride, ..., t (clamped at 0, newest last) and the target the raw actions
t .. t+chunk-1 of the same episode (``actions[t]`` is chosen after seeing ``frames[t]``).

Network: the ``history`` frames stacked on channels, four strided conv stages (GroupNorm,
SiLU) to a 4x4 map that is flattened (so *where* the arm is survives), an MLP head on
[image features, task embedding]. Actions are predicted normalised by the dataset's per-dim
mean/std and are de-normalised and clipped to the data's range when acting.

Checkpoints: ``OUT/step-NNNNNN.safetensors`` at each ``save_at`` step and ``OUT/final``, the
JSON config (task vocabulary, action statistics, resolution, losses, data) embedded as
safetensors metadata so weights and config are replaced together atomically; the ``.json``
beside each is a readable copy. Loading never unpickles.
"""

from __future__ import annotations

import functools
import json
import math
import re
import time
from collections import Counter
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
from torch.optim.lr_scheduler import LambdaLR
from tqdm import tqdm

from wpe.data import open_dataset
from wpe.data.actions import ActionNormalizer
from wpe.data.dataset import Dataset, EpisodeRecord
from wpe.errors import DatasetError, WpeError
from wpe.io import atomic_path, write_json
from wpe.policies.base import BAD_SPEC, WRONG_SHAPE, Policy, PolicyError, configure
from wpe.reward.classifier import task_key
from wpe.secrets import scrub_spec
from wpe.torch_utils import bf16_autocast, conv_stage, random_shift, resolve_device, to_device, torch_threads
from wpe.train_loop import TrainLoop

FORMAT = "wpe-bc-policy"
META_KEY = "wpe_config"
FINAL = "final"
SCHEDULES = ("cosine", "constant")


@dataclass
class BCConfig:
    steps: int = 2000
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    schedule: str = "cosine"  # or "constant"
    history: int = 2  # frames in, stacked on channels, newest last
    chunk: int = 4  # raw actions out per observation
    frame_stride: int = 4  # raw steps between observations: the world model's frame skip
    width: int = 32  # channels of the first conv stage (then 2x, 4x, 4x)
    shift: int = 4  # random-shift augmentation: replicate-pad by this many pixels, crop back; 0: off
    max_noise: float | None = None  # train only on episodes whose behaviour noise is at most this
    demos_per_task: int | None = None  # at most this many training episodes per task (None: all)
    save_at: tuple[int, ...] = ()  # steps that also get a checkpoint: one run, a family of qualities
    bf16: bool = False  # bf16 autocast; only faster on CPUs with bf16 units (AMX/AVX512-BF16)
    threads: int | None = 1  # torch threads while training (0/None: torch's choice); see ClassifierConfig
    seed: int = 0
    device: str = "auto"  # auto|cpu|cuda|cuda:N (`wpe.torch_utils.resolve_device`)

    def __post_init__(self) -> None:
        self.save_at = tuple(sorted({int(s) for s in self.save_at}))
        bad = [
            f"{name}={value!r}"
            for name, value, ok in [
                ("steps", self.steps, self.steps >= 1),
                ("batch_size", self.batch_size, self.batch_size >= 1),
                ("history", self.history, self.history >= 1),
                ("chunk", self.chunk, self.chunk >= 1),
                ("frame_stride", self.frame_stride, self.frame_stride >= 1),
                ("width", self.width, self.width >= 8 and self.width % 8 == 0),
                ("shift", self.shift, self.shift >= 0),
                ("schedule", self.schedule, self.schedule in SCHEDULES),
                ("max_noise", self.max_noise, self.max_noise is None or self.max_noise >= 0),
                ("demos_per_task", self.demos_per_task, self.demos_per_task is None or self.demos_per_task >= 1),
                ("save_at", self.save_at, all(1 <= s <= self.steps for s in self.save_at)),
            ]
            if not ok
        ]
        if bad:
            raise WpeError(
                f"bc config: invalid {', '.join(bad)} (need steps, batch_size, history, chunk, frame_stride >= 1; "
                f"width a multiple of 8; shift >= 0; schedule in {SCHEDULES}; max_noise >= 0; "
                f"demos_per_task >= 1; save_at steps within [1, steps])"
            )


class BCNet(nn.Module):
    """Frames (B, K, 3, H, W) in pixel units (uint8 or float) + task ids (B,) -> normalised
    actions (B, chunk, A)."""

    def __init__(self, n_tasks: int, history: int, chunk: int, action_dim: int, width: int):
        super().__init__()
        w, d = width, 8 * width
        chans = [3 * history, w, 2 * w, 4 * w, 4 * w]
        stages = [conv_stage(cin, cout) for cin, cout in zip(chans, chans[1:])]
        # 64 px -> 4x4 after four strided stages; the pooling only acts at other resolutions.
        self.encoder = nn.Sequential(*stages, nn.AdaptiveAvgPool2d(4), nn.Flatten(), nn.Linear(64 * w, d), nn.SiLU())
        self.task = nn.Embedding(n_tasks, d)
        self.head = nn.Sequential(nn.Linear(2 * d, d), nn.SiLU(), nn.Linear(d, chunk * action_dim))
        nn.init.zeros_(self.head[-1].weight)  # start at the mean action
        nn.init.zeros_(self.head[-1].bias)
        self.chunk, self.action_dim = chunk, action_dim

    def forward(self, frames: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        x = frames.float().flatten(1, 2) / 127.5 - 1
        h = torch.cat([self.encoder(x), self.task(task)], dim=-1)
        return self.head(h).view(-1, self.chunk, self.action_dim)


# --- data -------------------------------------------------------------------------------

_NOISE_IN_ID = re.compile(r"-(\d+(?:\.\d*)?(?:e-?\d+)?)__\d+$")  # collect: SPLIT/TASK__POLICY-SIGMA__INDEX
_NOISE_IN_SOURCE = re.compile(r"noise=([^,)]+)")  # collect: ENV:POLICY(noise=SIGMA)


def behaviour_noise(ds: Dataset, rec: EpisodeRecord) -> float:
    """The behaviour noise of an episode: from its id as `wpe collect` names it, else from the
    loaded episode's source field; DatasetError naming the episode if neither says."""
    m = _NOISE_IN_ID.search(rec.episode_id) or _NOISE_IN_SOURCE.search(ds.load(rec.episode_id).source)
    try:
        return float(m.group(1) if m else "")
    except ValueError:
        raise DatasetError(
            ds.path,
            f"cannot tell the behaviour noise of episode {rec.episode_id}: expected an id ending in "
            "'-SIGMA__INDEX' or a source like 'metaworld:expert(noise=SIGMA)' (as `wpe collect` writes them)",
            "source",
        ) from None


def select_episodes(ds: Dataset, split: str, cfg: BCConfig, training: bool) -> list[EpisodeRecord]:
    """Episodes of ``split`` with behaviour noise <= max_noise; for training also at most
    demos_per_task per task, a seeded choice (so a larger cap keeps a smaller one's episodes).

    For training, a filter that leaves nothing is an error naming what there was."""
    recs = [r for r in ds.records() if r.split == split]
    if training and not recs:
        raise DatasetError(ds.path, f"no episodes in split '{split}' (splits: {sorted(ds.splits())})")
    if cfg.max_noise is not None:
        noise = {r.episode_id: behaviour_noise(ds, r) for r in recs}
        kept = [r for r in recs if noise[r.episode_id] <= cfg.max_noise]
        if training and not kept:
            raise DatasetError(
                ds.path,
                f"no '{split}' episodes with behaviour noise <= max_noise={cfg.max_noise:g}; "
                f"noise levels there: {sorted(set(noise.values()))}",
            )
        recs = kept
    if training and cfg.demos_per_task is not None:
        rng = np.random.default_rng(cfg.seed)
        by_task: dict[str, list[EpisodeRecord]] = {}
        for r in recs:
            by_task.setdefault(task_key(r.task, r.instruction), []).append(r)
        chosen = {g[i].episode_id for g in by_task.values() for i in rng.permutation(len(g))[: cfg.demos_per_task]}
        recs = [r for r in recs if r.episode_id in chosen]
    return recs


@dataclass
class Samples:
    """Training pairs of some episodes, in memory: their frames end to end, uint8 (N, H, W, 3),
    and normalised actions (N, A); per sample its history frames' rows (S, K), its first
    action's row (S,) and its task id (S,)."""

    frames: torch.Tensor
    actions: torch.Tensor
    frame_rows: torch.Tensor
    action_rows: torch.Tensor
    tasks: torch.Tensor
    chunk: int

    def __len__(self) -> int:
        return len(self.action_rows)

    def get(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """uint8 frames (B, K, 3, H, W), task ids (B,), normalised actions (B, chunk, A)."""
        frames = self.frames[self.frame_rows[idx]].permute(0, 1, 4, 2, 3)
        actions = self.actions[self.action_rows[idx, None] + torch.arange(self.chunk)]
        return frames, self.tasks[idx], actions


def load_samples(
    ds: Dataset,
    recs: Sequence[EpisodeRecord],
    vocab: dict[str, int],
    normalizer: ActionNormalizer,
    cfg: BCConfig,
    progress: bool = False,
) -> Samples:
    """Every start step t whose chunk t .. t+chunk-1 lies inside its episode, with the frames
    t - (history-1)*stride .. t (clamped at 0)."""
    size = (ds.info.height, ds.info.width)
    back = np.arange(cfg.history - 1, -1, -1) * cfg.frame_stride  # newest last
    frames, actions, frame_rows, action_rows, tasks = [], [], [], [], []
    offset = 0
    for r in tqdm(recs, desc="load", unit="ep", disable=not progress):
        ep = ds.load(r.episode_id)
        key = task_key(ep.task, ep.instruction)
        if key not in vocab:
            raise DatasetError(
                ep.path,
                f"task '{key}' of episode {r.episode_id} is not among the training tasks {sorted(vocab)}",
                "task",
            )
        if ep.resolution != size:
            raise DatasetError(ep.path, f"episode {r.episode_id} is {ep.resolution}, the dataset {size}", "frames")
        t = np.arange(len(ep) - cfg.chunk + 1)
        if not len(t):
            continue
        frames.append(ep.frames)
        actions.append(normalizer(ep.actions))
        frame_rows.append(offset + np.maximum(t[:, None] - back, 0))
        action_rows.append(offset + t)
        tasks.append(np.full(len(t), vocab[key]))
        offset += len(ep)
    if not action_rows:
        raise DatasetError(ds.path, f"none of {len(recs)} episodes is as long as one chunk of {cfg.chunk} actions")
    return Samples(
        *(torch.from_numpy(np.concatenate(x)) for x in (frames, actions, frame_rows, action_rows, tasks)),
        chunk=cfg.chunk,
    )


# --- training ---------------------------------------------------------------------------


def train_bc(data: str | Path, out: str | Path, cfg: BCConfig | None = None, progress: bool = True) -> list[dict]:
    """Train on split ``train`` and write a checkpoint at each ``save_at`` step and at the end
    (``final``); return their configs, each with the held-out action MSE on ``test`` (None
    without a test split), in normalised units."""
    cfg = cfg or BCConfig()
    with torch_threads(cfg.threads):
        return _train(data, Path(out), cfg, progress)


def _mse(net: BCNet, samples: Samples, bf16: bool, batch: int = 256) -> float:
    net.eval()
    device = next(net.parameters()).device
    total = 0.0
    with torch.no_grad(), bf16_autocast(device, enabled=bf16):
        for i in range(0, len(samples), batch):
            rows = torch.arange(i, min(i + batch, len(samples)))
            frames, tasks, target = (to_device(x, device) for x in samples.get(rows))
            total += F.mse_loss(net(frames, tasks).float(), target, reduction="sum").item()
    return total / (len(samples) * samples.chunk * samples.actions.shape[1])


def _lr_factor(cfg: BCConfig, step: int) -> float:
    return 0.5 * (1 + math.cos(math.pi * step / cfg.steps)) if cfg.schedule == "cosine" else 1.0


def save_checkpoint(out: Path, name: str, net: BCNet, meta: dict[str, Any]) -> None:
    """Write OUT/NAME.safetensors (weights, ``meta`` embedded) atomically, and its readable .json."""
    path = out / f"{name}.safetensors"
    with atomic_path(path) as tmp:
        tensors = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
        save_file(tensors, str(tmp), metadata={META_KEY: json.dumps(meta)})
    write_json(path.with_suffix(".json"), meta)


def _train(data: str | Path, out: Path, cfg: BCConfig, progress: bool) -> list[dict]:
    t0 = time.time()
    torch.manual_seed(cfg.seed)
    ds = open_dataset(data)
    info = ds.info
    if not info.action_stats:
        raise DatasetError(
            ds.path, "dataset has no action statistics (an unfinished collection? re-run it)", "action_stats"
        )
    normalizer = ActionNormalizer.from_stats(info.action_stats)
    train_recs = select_episodes(ds, "train", cfg, training=True)
    test_recs = select_episodes(ds, "test", cfg, training=False)
    if untitled := [r.episode_id for r in train_recs if not task_key(r.task, r.instruction)]:
        raise DatasetError(ds.path, f"episodes without a task or instruction: {untitled[:5]}", "task")
    demos = dict(sorted(Counter(task_key(r.task, r.instruction) for r in train_recs).items()))
    vocab = {k: i for i, k in enumerate(sorted(demos))}
    instructions = {r.instruction: r.task for r in train_recs if r.instruction and r.task}
    train = load_samples(ds, train_recs, vocab, normalizer, cfg, progress)
    test = load_samples(ds, test_recs, vocab, normalizer, cfg, progress) if test_recs else None

    device = resolve_device(cfg.device)
    net = BCNet(len(vocab), cfg.history, cfg.chunk, info.action_dim, cfg.width).to(device)
    gen = torch.Generator().manual_seed(cfg.seed)  # on the CPU, where the samples are drawn
    base = {
        "format": FORMAT,
        "version": 1,
        "tasks": list(vocab),
        "instructions": instructions,
        "action_dim": info.action_dim,
        "actions": {
            "mean": list(normalizer.mean),
            "std": list(normalizer.std),
            "low": info.action_stats["min"],
            "high": info.action_stats["max"],
        },
        "resolution": [info.height, info.width],
        "data": str(ds.path),
        "demos": len(train_recs),
        "demos_per_task": demos,
        "test_episodes": len(test_recs),
        "samples": {"train": len(train), "test": len(test) if test else 0},
        # as JSON reads it back, with the device type it trained on
        "config": {**asdict(cfg), "save_at": list(cfg.save_at), "device": device.type},
    }
    saved, losses = [], []
    with TrainLoop(
        net,
        cfg.steps,
        lr=cfg.lr,
        weight_decay=cfg.weight_decay,
        bf16=cfg.bf16,
        progress=progress,
        schedule=lambda opt: LambdaLR(opt, functools.partial(_lr_factor, cfg)),
    ) as loop:
        while not loop.done:
            batch = train.get(torch.randint(len(train), (cfg.batch_size,), generator=gen))
            frames, tasks, target = (to_device(x, device) for x in batch)  # uint8 frames: 4x less to copy
            with loop.forward():
                pred = net(random_shift(frames, cfg.shift, gen), tasks)
            loss = F.mse_loss(pred.float(), target)
            loop.update(loss)
            losses.append(loss.item())
            if loop.step % 10 == 0:
                loop.postfix(loss=f"{np.mean(losses[-10:]):.4f}")
            names = ([f"step-{loop.step:06d}"] if loop.step in cfg.save_at else []) + ([FINAL] if loop.done else [])
            if names:
                meta = {
                    **base,
                    "step": loop.step,
                    "train_loss": float(np.mean(losses)),  # augmented batches since the previous checkpoint
                    "test_loss": _mse(net, test, cfg.bf16) if test else None,
                    "seconds": round(time.time() - t0, 1),
                }
                for name in names:
                    saved.append({**meta, "name": name})
                    save_checkpoint(out, name, net, saved[-1])
                losses = []
    return saved


# --- the policy -------------------------------------------------------------------------


@functools.lru_cache(maxsize=16)
def _load(path: str, mtime_ns: int, size: int, device: str) -> tuple[BCNet, dict[str, Any]]:
    # mtime_ns and size only key the cache: a checkpoint rewritten in place is read afresh.
    with safe_open(path, framework="pt", device=device) as f:
        meta = json.loads((f.metadata() or {})[META_KEY])
        state = {k: f.get_tensor(k) for k in f.keys()}
    if meta.get("format") != FORMAT:
        raise ValueError(f"format {meta.get('format')!r}")
    c = meta["config"]
    net = BCNet(len(meta["tasks"]), c["history"], c["chunk"], meta["action_dim"], c["width"])
    net.load_state_dict(state, strict=True)
    return net.to(device).eval().requires_grad_(False), meta


def load_checkpoint(path: str | Path, device: str = "cpu", name: str = "bc") -> tuple[BCNet, dict[str, Any]]:
    """Network and config of a checkpoint (a .safetensors file, or a directory: its final one),
    read once per process and shared by every policy made from it (they only run inference)."""
    path = Path(path)
    if path.is_dir():
        path = path / f"{FINAL}.safetensors"
    if not path.is_file():
        raise PolicyError(
            name,
            BAD_SPEC,
            f"{path}: checkpoint not found (expected a .safetensors file written by "
            "`wpe train-policy`, or its output directory)",
        )
    st = path.stat()
    try:
        return _load(str(path.resolve()), st.st_mtime_ns, st.st_size, device)
    except (SafetensorError, OSError, KeyError, TypeError, ValueError, RuntimeError) as e:
        raise PolicyError(
            name,
            BAD_SPEC,
            f"{path}: not a {FORMAT} checkpoint (safetensors with '{META_KEY}' metadata): {type(e).__name__}: {e}",
        ) from None


@dataclass
class BCPolicyConfig:
    device: str = "auto"  # auto|cpu|cuda|cuda:N (`wpe.torch_utils.resolve_device`)


class BCPolicy(Policy):
    """A `train_bc` checkpoint as a deterministic policy.

    ``act`` takes the recent observations, newest last, one per ``frame_stride`` raw steps as
    the rollout environments return them (pass at least the last ``history``; fewer are padded
    by repeating the first, as at an episode's start), at any resolution (resized to the
    checkpoint's), and answers ``chunk`` raw actions, clipped to the training data's range.
    The instruction may be a training task name or a training instruction.
    """

    def __init__(self, path: str | Path, device: str = "auto", name: str | None = None):
        self.name = name or f"bc:{path}"
        self.device = resolve_device(device)
        self.net, self.meta = load_checkpoint(path, str(self.device), self.name)
        c = self.meta["config"]
        self.history, self.chunk, self.frame_stride = c["history"], c["chunk"], c["frame_stride"]
        self.action_dim = int(self.meta["action_dim"])
        self.resolution = tuple(self.meta["resolution"])
        self._vocab = {t: i for i, t in enumerate(self.meta["tasks"])}
        a = self.meta["actions"]
        self._mean, self._std, self._low, self._high = (
            np.asarray(a[k], np.float32) for k in ("mean", "std", "low", "high")
        )

    def task_id(self, instruction: str) -> int:
        key = instruction if instruction in self._vocab else self.meta["instructions"].get(instruction)
        if key not in self._vocab:
            known = sorted({*self._vocab, *self.meta["instructions"]})
            raise PolicyError(
                self.name,
                BAD_SPEC,
                f"unknown task or instruction {instruction!r}; this checkpoint was trained on {known}",
            )
        return self._vocab[key]

    def reset(self, instruction: str, seed: int | None = None) -> None:
        self.task_id(instruction)  # an unknown task fails at the episode's start, not at its first step

    def inputs(self, frames: np.ndarray) -> torch.Tensor:
        """The network's input for one observation history: uint8 (history, 3, H, W) on the policy's
        device, at the checkpoint's resolution (`act`; batches of them train `wpe improve`'s policies)."""
        f = np.asarray(frames)
        if f.ndim != 4 or f.shape[0] == 0 or f.shape[-1] != 3 or f.dtype != np.uint8:
            raise PolicyError(
                self.name, WRONG_SHAPE, f"expected uint8 frames of shape (n >= 1, H, W, 3), got {f.dtype} {f.shape}"
            )
        f = f[-self.history :]
        f = np.concatenate([np.repeat(f[:1], self.history - len(f), axis=0), f])
        x = torch.from_numpy(np.ascontiguousarray(f)).to(self.device).permute(0, 3, 1, 2)
        if x.shape[-2:] != self.resolution:
            # Rounded back to whole pixel values, as the training frames were.
            x = F.interpolate(x.float(), size=self.resolution, mode="bilinear", antialias=True, align_corners=False)
            x = x.round().clamp(0, 255).to(torch.uint8)
        return x

    def to_actions(self, normalised: np.ndarray) -> np.ndarray:
        """Raw actions from the network's normalised ones (any leading shape), clipped to the data's range."""
        return np.clip(normalised * self._std + self._mean, self._low, self._high).astype(np.float32)

    def act(self, frames: np.ndarray, instruction: str, state: np.ndarray | None = None) -> np.ndarray:
        task = self.task_id(instruction)
        x = self.inputs(frames)
        with torch.no_grad():
            y = self.net(x[None], torch.tensor([task], device=self.device))[0].float().cpu().numpy()
        return self.to_actions(y)


def build(spec: str, path: str, opts: dict[str, Any], ctx: dict[str, Any]) -> BCPolicy:
    if not path:
        raise PolicyError(spec, BAD_SPEC, "bc needs a checkpoint: bc:PATH[?device=cpu]")
    # The evaluation's device (``ctx["device"]``) unless the spec names one.
    cfg = configure(BCPolicyConfig, {"device": ctx.get("device", BCPolicyConfig.device), **opts}, spec)
    policy = BCPolicy(path, cfg.device, scrub_spec(spec))
    if ctx.get("action_dim") not in (None, policy.action_dim):
        raise PolicyError(
            spec, BAD_SPEC, f"{path} gives {policy.action_dim}-dim actions; the environment wants {ctx['action_dim']}"
        )
    return policy
