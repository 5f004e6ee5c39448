"""Train the latent video DiT with diffusion forcing, on one CPU or many processes (torchrun).

Every frame of a clip gets its own noise level (diffusion forcing). With probability
``context_prob`` a clip's first frames are instead held near-clean, as context is at
sampling time, and left out of the loss: it trains the case rollouts use most, predicting
noisy future frames from clean past ones and the actions in between.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from wpe.data.dataset import open_datasets
from wpe.errors import WpeError
from wpe.io import write_json
from wpe.model.codecs import load_codec
from wpe.model.diffusion import Diffusion, ScheduleConfig
from wpe.model.dit import DiT
from wpe.model.ema import EMA
from wpe.model.presets import DiTConfig, get_preset
from wpe.training.checkpoint import (
    CONFIG,
    CheckpointError,
    WorldModel,
    latest_checkpoint,
    latest_step,
    load_state,
    load_weights,
    read_config,
    save_checkpoint,
)
from wpe.training.clips import ActionNormalizer, ClipSampler
from wpe.training.latents import DEFAULT_CACHE, encode_episodes
from wpe.evaluation.fidelity import FidelityConfig, fidelity, frames_needed


class TrainingError(WpeError):
    """Training cannot go on (bad data, non-finite loss, mismatched checkpoint)."""


@dataclass
class TrainConfig:
    preset: str = "cpu"
    steps: int = 2000
    batch_size: int = 8
    clip_length: int | None = None  # world-model frames per clip; default: the preset's window
    frame_skip: int = 1
    lr: float = 8e-5
    weight_decay: float = 0.002
    betas: tuple[float, float] = (0.9, 0.99)
    warmup_steps: int = 0
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    precision: str = "bf16"  # or "fp32"
    context_prob: float = 0.5
    context_max_t: int = 50  # near-clean context frames get timesteps in [0, context_max_t)
    # Each frame's action is withheld (zero embedding) with this probability, so the model also
    # learns action-free predictions and sampling can use action guidance (SamplerConfig).
    action_dropout: float = 0.0
    train_split: str = "train"
    train_fraction: float = 1.0  # train on this share of each task's training episodes (data-size studies)
    val_split: str = "test"
    val_every: int = 500
    val_episodes: int = 4
    val_context: int = 4
    val_frames: int = 8
    ckpt_every: int = 250
    log_every: int = 10
    seed: int = 0
    model_overrides: dict = field(default_factory=dict)  # e.g. {"dim": 192, "depth": 3}
    # Fine-tune: start from this run's newest weights (raw and EMA), architecture and action
    # normalisation, on possibly other data; the optimiser and step count start afresh.
    init_from: str | None = None

    def __post_init__(self) -> None:
        if self.precision not in ("bf16", "fp32"):
            raise TrainingError(f"precision must be 'bf16' or 'fp32', got {self.precision!r}")
        if self.frame_skip < 1:
            raise TrainingError(f"frame_skip must be >= 1, got {self.frame_skip}")
        if not 0 <= self.action_dropout < 1:
            raise TrainingError(f"action_dropout must be in [0, 1), got {self.action_dropout}")
        if not 0 < self.train_fraction <= 1:
            raise TrainingError(f"train_fraction must be in (0, 1], got {self.train_fraction}")
        if self.clip_length is not None and self.clip_length < 2:
            raise TrainingError(f"clip_length must be >= 2 (context and a frame to predict), got {self.clip_length}")
        fixed = {"in_channels", "latent_size", "action_dim", "max_frames"} & set(self.model_overrides)
        if fixed:
            raise TrainingError(f"model overrides {sorted(fixed)} are set by the codec, data and clip length")
        self.betas = tuple(self.betas)


@dataclass
class _Dist:
    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed() -> _Dist:
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return _Dist()
    if torch.cuda.is_available():
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
    dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return _Dist(dist.get_rank(), dist.get_world_size())


def _device() -> torch.device:
    if torch.cuda.is_available():
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def _check_data(cfg: dict, info, path: Path) -> None:
    data = cfg["data"]
    for name, want in (("height", data["height"]), ("width", data["width"]), ("action_dim", data["action_dim"])):
        got = getattr(info, name)
        if got != want:
            raise CheckpointError(f"{path}: dataset {name} is {got}, but the run was trained with {want}")


def _timesteps(cfg: TrainConfig, b: int, frames: int, n_t: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-frame timesteps and loss mask: independent levels, or a near-clean context prefix."""
    t = torch.randint(0, n_t, (b, frames), generator=g)
    mask = torch.ones(b, frames)
    use_ctx = torch.rand(b, generator=g) < cfg.context_prob
    n_ctx = torch.randint(1, frames, (b,), generator=g)
    prefix = (torch.arange(frames)[None] < n_ctx[:, None]) & use_ctx[:, None]
    t = torch.where(prefix, torch.randint(0, cfg.context_max_t, (b, frames), generator=g), t)
    return t, torch.where(prefix, 0.0, mask)


def subset_episodes(dataset, ids: list[str], fraction: float, seed: int) -> list[str]:
    """``fraction`` of each task's episodes among ``ids`` (at least one per task), drawn with
    ``seed``; for one seed the subsets are nested, so a smaller fraction's episodes are all in a
    larger one's. Keeps the order of ``ids``."""
    if fraction >= 1:
        return ids
    wanted = set(ids)
    by_task: dict[str, list[str]] = {}
    for r in dataset.records():
        if r.episode_id in wanted:
            by_task.setdefault(r.task, []).append(r.episode_id)
    rng = np.random.default_rng(seed)
    keep: set[str] = set()
    for task in sorted(by_task):
        members = by_task[task]
        order = rng.permutation(len(members))
        keep.update(members[i] for i in order[: max(1, round(fraction * len(members)))])
    return [i for i in ids if i in keep]


TRAIN_LOG = "study_train.json"  # in a run trained by `ensure_trained`: steps and seconds over all calls
_SCHEDULE_ONLY = ("steps", "val_every", "ckpt_every", "log_every")  # follow the step budget; may differ on resume


def ensure_trained(data: str | Path | Sequence[str | Path], codec_dir: str | Path, run: str | Path,
                   cfg: TrainConfig, cache_dir: str | Path | None = DEFAULT_CACHE, progress: bool = True) -> dict:
    """Bring ``run`` to ``cfg.steps`` for a study: start it, resume it (only if it was started with
    this recipe, all but the step budget), or leave it if it has its steps. Returns its steps and
    the seconds spent training it, summed over calls."""
    run = Path(run)
    resume = latest_checkpoint(run) is not None
    log_path = run / TRAIN_LOG
    seconds = json.loads(log_path.read_text())["seconds"] if resume and log_path.is_file() else 0.0
    if resume:
        # Through TrainConfig, so a setting added since the run was made counts at its default.
        have, want = ({k: v for k, v in json.loads(json.dumps(asdict(c))).items() if k not in _SCHEDULE_ONLY}
                      for c in (TrainConfig(**read_config(run)["train"]), cfg))
        differ = sorted(k for k in want.keys() | have.keys() if want.get(k) != have.get(k))
        if differ:
            was = ", ".join(f"{k} {have.get(k)!r}" for k in differ)
            now = ", ".join(f"{k} {want.get(k)!r}" for k in differ)
            raise TrainingError(f"{run} was trained with {was}; this study asks for {now}: choose another --out")
        if latest_step(run) >= cfg.steps:
            return {"steps": latest_step(run), "seconds": seconds}
    start = time.perf_counter()
    train(data, codec_dir, run, cfg, resume=resume, cache_dir=cache_dir, progress=progress)
    log = {"steps": latest_step(run), "seconds": seconds + time.perf_counter() - start}
    write_json(log_path, log)
    return log


def _lr(cfg: TrainConfig, step: int) -> float:
    return cfg.lr * min(1.0, (step + 1) / cfg.warmup_steps) if cfg.warmup_steps else cfg.lr


def train(data: str | Path | Sequence[str | Path], codec_dir: str | Path, run: str | Path, cfg: TrainConfig,
          resume: bool = False, cache_dir: str | Path | None = DEFAULT_CACHE, progress: bool = True) -> dict:
    """Train (or resume) a world model on one dataset or several; returns the last logged metrics."""
    run, codec_dir = Path(run), Path(codec_dir)
    paths = [Path(data)] if isinstance(data, (str, Path)) else [Path(d) for d in data]
    dd = _init_distributed()
    device = _device()
    dataset = open_datasets(paths)
    info = dataset.info
    init_cfg, init_ckpt = None, None
    if cfg.init_from and not resume:
        init_cfg = read_config(Path(cfg.init_from))
        _check_data(init_cfg, info, paths[0])
        init_ckpt = latest_checkpoint(Path(cfg.init_from))
        if init_ckpt is None:
            raise CheckpointError(f"{cfg.init_from}: no checkpoint to start from")
        codec_dir = Path(cfg.init_from) / "codec"  # the latent space the weights were trained in
    torch.manual_seed(cfg.seed)

    if resume:
        if latest_checkpoint(run) is None:
            raise CheckpointError(f"{run}: nothing to resume (no checkpoint)")
        run_cfg = read_config(run)
        _check_data(run_cfg, info, paths[0])
        steps = cfg.steps
        cfg = TrainConfig(**{**run_cfg["train"], "steps": steps})
        codec_dir = run / "codec"
    elif latest_checkpoint(run) is not None:
        raise TrainingError(f"{run} already holds a run; pass --resume to continue it or choose another --out")
    # (a config without a checkpoint is a run killed before its first save: it starts afresh)
    codec = load_codec(codec_dir).to(device).eval()
    c, h, w = codec.latent_shape(info.height, info.width)
    if resume or init_cfg:  # the run's own normalisation, so training and sampling agree whatever the data says
        norm = (run_cfg if resume else init_cfg)["data"]["action_norm"]
        normalizer = ActionNormalizer(tuple(norm["mean"]), tuple(norm["std"]))
    elif not info.action_stats:
        raise TrainingError(f"{data}: dataset has no action statistics (an unfinished collection? re-run it)")
    else:
        normalizer = ActionNormalizer.from_stats(info.action_stats)

    train_ids = dataset.episode_ids(cfg.train_split)
    if not train_ids:
        raise TrainingError(f"{data}: no episodes in split {cfg.train_split!r}; splits: {sorted(dataset.splits())}")
    train_ids = subset_episodes(dataset, train_ids, cfg.train_fraction, cfg.seed)
    val_ids = dataset.episode_ids(cfg.val_split)[: cfg.val_episodes]

    preset = get_preset(cfg.preset)
    length = cfg.clip_length or preset.max_frames
    if resume or init_cfg:
        model_cfg = DiTConfig(**(run_cfg if resume else init_cfg)["model"])
        if model_cfg.max_frames != length or model_cfg.action_dim != cfg.frame_skip * info.action_dim:
            raise TrainingError(f"clip length {length} and frame skip {cfg.frame_skip} do not fit the model's "
                                f"window {model_cfg.max_frames} and action input {model_cfg.action_dim}")
    else:
        model_cfg = replace(preset, in_channels=c, latent_size=h, action_dim=cfg.frame_skip * info.action_dim,
                            max_frames=length, **cfg.model_overrides)
    if h != w:
        raise TrainingError(f"{data}: frames must be square, got {info.height}x{info.width}")

    # Rank 0 encodes (and fills the cache) first; the others then read the cache.
    if not dd.main:
        dist.barrier()
    latents, raw_actions = encode_episodes(dataset, train_ids + val_ids, codec, codec_dir, cache_dir,
                                           progress=progress and dd.main)
    if dd.main and dd.world > 1:
        dist.barrier()
    norm_actions = [normalizer(a) for a in raw_actions]
    sampler = ClipSampler(latents[: len(train_ids)], norm_actions[: len(train_ids)], length, cfg.frame_skip,
                          seed=cfg.seed + 1000 * dd.rank)
    # Validation: short open-loop rollouts of held-out episodes (rank 0), as `wpe fidelity` runs them.
    val_cfg = FidelityConfig(context=min(cfg.val_context, length - 1), frames=cfg.val_frames, precision=cfg.precision)
    need = frames_needed(val_cfg, cfg.frame_skip)
    val_episodes = [e for e in (dataset.load(i) for i in val_ids) if len(e) >= need] if dd.main else []

    model = DiT(model_cfg).to(device)
    diffusion = Diffusion(ScheduleConfig())
    ema = EMA(model, cfg.ema_decay)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, betas=cfg.betas)
    g = torch.Generator().manual_seed(cfg.seed + 7919 * dd.rank)
    step = 0
    if resume:
        ckpt = latest_checkpoint(run)
        state = load_state(ckpt)
        load_weights(model, ckpt / "model.safetensors")
        load_weights(ema.module, ckpt / "ema.safetensors")
        opt.load_state_dict(state["optimizer"])
        step = int(state["step"])
        ema.updates = step
        if len(state["generators"]) != dd.world:
            raise CheckpointError(f"{ckpt}: saved by {len(state['generators'])} processes, resumed with {dd.world}")
        g.set_state(state["generators"][dd.rank])
        sampler.set_state(state["samplers"][dd.rank])
        run_config = run_cfg
    else:
        if init_cfg:
            # An exported run keeps only its EMA weights: then both networks start from them.
            raw = init_ckpt / "model.safetensors"
            load_weights(model, raw if raw.is_file() else init_ckpt / "ema.safetensors")
            load_weights(ema.module, init_ckpt / "ema.safetensors")
            ema.updates = latest_step(Path(cfg.init_from))
        run_config = {
            "format": "wpe-world-model", "version": 1,
            "model": asdict(model_cfg), "schedule": asdict(ScheduleConfig()),
            "data": {"path": str(paths[0].resolve()), "paths": [str(p.resolve()) for p in paths], "fps": info.fps, "height": info.height, "width": info.width,
                     "action_dim": info.action_dim, "action_names": info.action_names, "frame_skip": cfg.frame_skip,
                     "action_norm": normalizer.to_json(), "action_low": info.action_stats.get("min"),
                     "action_high": info.action_stats.get("max"), "camera": info.camera},
            "codec": "codec", "train": asdict(cfg),
        }
        if dd.main:
            run.mkdir(parents=True, exist_ok=True)
            shutil.copytree(codec_dir, run / "codec", dirs_exist_ok=True)
            write_json(run / CONFIG, run_config)
    net = DistributedDataParallel(model) if dd.world > 1 else model
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.precision == "bf16")
    writer = _summary_writer(run) if dd.main else None
    tokens_per_step = cfg.batch_size * length * model_cfg.tokens_per_frame * dd.world

    def checkpoint() -> None:
        states = _gather({"generator": g.get_state(), "sampler": sampler.state()}, dd)
        checksum = _sync_check(model, dd)
        if dd.main:
            save_checkpoint(run, step, model, ema.module, {
                "step": step, "optimizer": opt.state_dict(),
                "generators": [s["generator"] for s in states], "samplers": [s["sampler"] for s in states],
                "param_checksum": checksum,
            })

    metrics: dict = {}
    bar = tqdm(total=cfg.steps, initial=step, desc="train", unit="step", disable=not (progress and dd.main))
    t_last, steps_last = time.perf_counter(), step
    last_saved = step if resume else 0
    try:
        while step < cfg.steps:
            x0, actions = sampler.sample(cfg.batch_size)
            x0, actions = x0.to(device), actions.to(device)
            t, mask = _timesteps(cfg, x0.shape[0], x0.shape[1], diffusion.num_timesteps, g)
            noise = torch.randn(x0.shape, generator=g).to(device)
            keep = None  # drawn only when used, so runs without dropout keep their random stream
            if cfg.action_dropout:
                keep = (torch.rand(x0.shape[:2], generator=g) >= cfg.action_dropout).to(device)
            for group in opt.param_groups:
                group["lr"] = _lr(cfg, step)
            with autocast:
                loss = diffusion.training_loss(lambda x, tt: net(x, tt, actions, keep), x0, t.to(device), noise,
                                               mask=mask.to(device))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            if not _all_finite(loss.detach() + grad_norm, dd):  # every rank stops together
                kept = f"the last good checkpoint (step {last_saved}) in {run} is kept" if last_saved else "no checkpoint was written"
                raise TrainingError(
                    f"loss is {loss.item()} (gradient norm {float(grad_norm)}) at step {step}; stopped before "
                    f"the update; {kept}. Start a new run with a lower --lr or --precision fp32"
                )
            opt.step()
            ema.update(model)
            step += 1
            bar.update(1)
            if step % cfg.log_every == 0 or step == cfg.steps:
                now = time.perf_counter()
                metrics = {"train/loss": loss.item(), "train/grad_norm": float(grad_norm),
                           "train/tokens_per_s": tokens_per_step * (step - steps_last) / (now - t_last),
                           "train/lr": _lr(cfg, step - 1)}
                t_last, steps_last = now, step
                bar.set_postfix(loss=f"{metrics['train/loss']:.4f}", tok_s=f"{metrics['train/tokens_per_s']:.0f}")
                if writer:
                    for k, v in metrics.items():
                        writer.add_scalar(k, v, step)
            if val_episodes and (step % cfg.val_every == 0 or step == cfg.steps):
                wm = WorldModel(ema.module, codec, diffusion, normalizer, cfg.frame_skip, run_config, step)
                report = fidelity(wm, val_episodes, val_cfg, swap=False)
                report.write_video(run / "samples" / f"step-{step:08d}.mp4", fps=info.fps / cfg.frame_skip)
                s = report.summary()
                vm = {"val/mse": s["model/mse"], "val/mse_repeat_last": s["baseline/mse"],
                      "val/mse_ratio": s["mse_ratio"], "val/moving_mse_ratio": s["moving_mse_ratio"]}
                metrics.update(vm)
                if writer:
                    for k, v in vm.items():
                        writer.add_scalar(k, v, step)
                bar.write(f"step {step}: " + ", ".join(f"{k} {v:.5f}" for k, v in vm.items()))
            if step % cfg.ckpt_every == 0 or step == cfg.steps:
                checkpoint()
                last_saved = step
    finally:
        bar.close()
        if writer:
            writer.close()
        if dd.world > 1 and dist.is_initialized():
            dist.destroy_process_group()
    return metrics


def _summary_writer(run: Path):
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(run / "tensorboard"))


def _all_finite(x: torch.Tensor, dd: _Dist) -> bool:
    ok = torch.isfinite(x).all().float().reshape(1).cpu()
    if dd.world > 1:
        dist.all_reduce(ok, op=dist.ReduceOp.MIN)
    return bool(ok.item())


def _gather(obj: dict, dd: _Dist) -> list[dict]:
    if dd.world == 1:
        return [obj]
    out: list = [None] * dd.world
    dist.all_gather_object(out, obj)
    return out


def _sync_check(model: torch.nn.Module, dd: _Dist) -> float:
    """Sum of all parameters; with several ranks, checks they agree (DDP keeps them in sync)."""
    s = float(sum(p.detach().double().sum() for p in model.parameters()))
    sums = _gather({"s": s}, dd)
    if any(not math.isclose(x["s"], s, rel_tol=0, abs_tol=1e-9) for x in sums):
        raise TrainingError(f"ranks diverged: parameter sums {[x['s'] for x in sums]}")
    return s
