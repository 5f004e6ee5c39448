"""Train the latent video DiT with diffusion forcing, on one CPU or many processes (torchrun).

Every frame of a clip gets its own noise level (diffusion forcing). With probability
``context_prob`` a clip's first frames are instead held near-clean, as context is at
sampling time, and left out of the loss: it trains the case rollouts use most, predicting
noisy future frames from clean past ones and the actions in between.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from wpe.data.actions import ActionNormalizer
from wpe.data.dataset import DatasetInfo
from wpe.data.formats import open_datasets
from wpe.io import write_json
from wpe.model.codecs import FrameCodec, load_codec
from wpe.model.diffusion import Diffusion, ScheduleConfig
from wpe.model.dit import DiT
from wpe.model.ema import EMA
from wpe.model.presets import DiTConfig, get_preset
from wpe.model.run import (
    CONFIG,
    CheckpointError,
    RunConfig,
    RunData,
    WorldModel,
    latest_checkpoint,
    latest_step,
    load_weights,
    read_config,
)
from wpe.torch_utils import resolve_device, to_device
from wpe.train_loop import TrainLoop
from wpe.training.checkpoint import load_state, save_checkpoint
from wpe.training.clips import ClipSampler
from wpe.training.config import TrainConfig, TrainingError, Validation, subset_episodes
from wpe.training.distributed import Dist, all_finite, gather, init_distributed, sync_check
from wpe.training.latents import DEFAULT_CACHE, encode_episodes


def _timesteps(
    cfg: TrainConfig, b: int, frames: int, n_t: int, g: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-frame timesteps and loss mask: independent levels, or a near-clean context prefix. Drawn
    on ``g``'s device, so a GPU step waits for no host work or copy."""
    d = g.device
    t = torch.randint(0, n_t, (b, frames), generator=g, device=d)
    mask = torch.ones(b, frames, device=d)
    use_ctx = torch.rand(b, generator=g, device=d) < cfg.context_prob
    n_ctx = torch.randint(1, frames, (b,), generator=g, device=d)
    prefix = (torch.arange(frames, device=d)[None] < n_ctx[:, None]) & use_ctx[:, None]
    t = torch.where(prefix, torch.randint(0, cfg.context_max_t, (b, frames), generator=g, device=d), t)
    return t, torch.where(prefix, 0.0, mask)


TRAIN_LOG = "study_train.json"  # in a run trained by `ensure_trained`: steps and seconds over all calls
_SCHEDULE_ONLY = ("steps", "val_every", "ckpt_every", "log_every")  # follow the step budget; may differ on resume
# Asked for as auto|cpu|cuda|cuda:N, recorded as the device type it resolved to: `train` checks it.
_DEVICE = ("device",)


def ensure_trained(
    data: str | Path | Sequence[str | Path],
    codec_dir: str | Path,
    run: str | Path,
    cfg: TrainConfig,
    cache_dir: str | Path | None = DEFAULT_CACHE,
    progress: bool = True,
    validate: Validation | None = None,
) -> dict:
    """Bring ``run`` to ``cfg.steps`` for a study: start it, resume it (only if it was started with
    this recipe, all but the step budget), or leave it if it has its steps; ``validate`` goes to
    `train`. Returns its steps and the seconds spent training it, summed over calls."""
    run = Path(run)
    resume = latest_checkpoint(run) is not None
    log_path = run / TRAIN_LOG
    seconds = json.loads(log_path.read_text())["seconds"] if resume and log_path.is_file() else 0.0
    if resume:
        # Through TrainConfig, so a setting added since the run was made counts at its default.
        have, want = (
            {k: v for k, v in json.loads(json.dumps(asdict(c))).items() if k not in _SCHEDULE_ONLY + _DEVICE}
            for c in (TrainConfig(**read_config(run).train), cfg)
        )
        differ = sorted(k for k in want.keys() | have.keys() if want.get(k) != have.get(k))
        if differ:
            was = ", ".join(f"{k} {have.get(k)!r}" for k in differ)
            now = ", ".join(f"{k} {want.get(k)!r}" for k in differ)
            raise TrainingError(f"{run} was trained with {was}; this study asks for {now}: choose another --out")
        if latest_step(run) >= cfg.steps:
            return {"steps": latest_step(run), "seconds": seconds}
    start = time.perf_counter()
    train(data, codec_dir, run, cfg, resume=resume, cache_dir=cache_dir, progress=progress, validate=validate)
    log = {"steps": latest_step(run), "seconds": seconds + time.perf_counter() - start}
    write_json(log_path, log)
    return log


def _lr(cfg: TrainConfig, step: int) -> float:
    return cfg.lr * min(1.0, (step + 1) / cfg.warmup_steps) if cfg.warmup_steps else cfg.lr


def train(
    data: str | Path | Sequence[str | Path],
    codec_dir: str | Path,
    run: str | Path,
    cfg: TrainConfig,
    resume: bool = False,
    cache_dir: str | Path | None = DEFAULT_CACHE,
    progress: bool = True,
    validate: Validation | None = None,
) -> dict:
    """Train (or resume) a world model on one dataset or several; returns the last logged metrics."""
    run = Path(run)
    paths = [Path(data)] if isinstance(data, (str, Path)) else [Path(d) for d in data]
    dd = init_distributed()
    device = resolve_device(cfg.device)
    torch.manual_seed(cfg.seed)  # the caller's seed, also on resume: the codec and DiT draw their init from it
    dataset = open_datasets(paths)
    info = dataset.info
    start = _start_from(info, paths, Path(codec_dir) if codec_dir else None, run, cfg, resume, device)
    codec = load_codec(start.codec_dir).to(device).eval()
    latent_shape = codec.latent_shape(info.height, info.width)
    normalizer = _normalizer(start, info, data)
    cfg = start.cfg
    train_ids = dataset.episode_ids(cfg.train_split)
    if not train_ids:
        raise TrainingError(f"{data}: no episodes in split {cfg.train_split!r}; splits: {sorted(dataset.splits())}")
    train_ids = subset_episodes(dataset, train_ids, cfg.train_fraction, cfg.seed)
    model_cfg = _model_config(start, info, latent_shape, data)

    # Rank 0 encodes (and fills the cache) first; the others then read the cache.
    if not dd.main:
        dd.wait()
    latents, raw_actions = encode_episodes(
        dataset, train_ids, codec, start.codec_dir, cache_dir, progress=progress and dd.main
    )
    if dd.main:
        dd.wait()
    sampler = ClipSampler(
        latents,
        [normalizer(a) for a in raw_actions],
        model_cfg.max_frames,
        cfg.frame_skip,
        seed=cfg.seed + 1000 * dd.rank,
    )
    recorded = replace(cfg, device=device.type)  # the device a resume must match, not the request
    run_config = start.base if start.resume else _run_config(recorded, model_cfg, info, normalizer, paths)
    return _Trainer(start, run_config, codec, sampler, run, dd, device, progress).fit(validate)


@dataclass
class _Start:
    """What a run starts from: the recipe in force (a resumed run's own), the codec, and the run
    it continues (``base``, resumed or fine-tuned from) with the checkpoint whose weights it takes."""

    cfg: TrainConfig
    codec_dir: Path
    base: RunConfig | None = None
    ckpt: Path | None = None
    resume: bool = False


def _start_from(
    info: DatasetInfo,
    paths: list[Path],
    codec_dir: Path | None,
    run: Path,
    cfg: TrainConfig,
    resume: bool,
    device: torch.device,
) -> _Start:
    start = _Start(cfg, codec_dir)
    if cfg.init_from and not resume:
        init_cfg = read_config(Path(cfg.init_from))
        init_cfg.data.check(info, paths[0])
        init_ckpt = latest_checkpoint(Path(cfg.init_from))
        if init_ckpt is None:
            raise CheckpointError(f"{cfg.init_from}: no checkpoint to start from")
        # A fine-tune keeps the latent space of its weights; a warm start names a codec of its own.
        start = _Start(cfg, codec_dir or Path(cfg.init_from) / init_cfg.codec, init_cfg, init_ckpt)
    if resume:
        if latest_checkpoint(run) is None:
            raise CheckpointError(f"{run}: nothing to resume (no checkpoint)")
        run_cfg = read_config(run)
        run_cfg.data.check(info, paths[0])
        recorded = run_cfg.train.get("device", "cpu")  # runs from before it was recorded drew CPU noise
        if recorded != device.type:
            raise TrainingError(
                f"{run} was trained on {recorded} and would resume on {device}: CPU and CUDA draw different "
                f"noise from one seed, so it would not continue the run exactly; pass --device {recorded}"
            )
        return _Start(
            TrainConfig(**{**run_cfg.train, "steps": cfg.steps}),
            run / "codec",
            run_cfg,
            latest_checkpoint(run),
            resume=True,
        )
    if latest_checkpoint(run) is not None:
        raise TrainingError(f"{run} already holds a run; pass --resume to continue it or choose another --out")
    # (a config without a checkpoint is a run killed before its first save: it starts afresh)
    return start


def _normalizer(start: _Start, info: DatasetInfo, data: object) -> ActionNormalizer:
    if start.base:  # the run's own normalisation, so training and sampling agree whatever the data says
        return start.base.data.action_norm
    if not info.action_stats:
        raise TrainingError(f"{data}: dataset has no action statistics (an unfinished collection? re-run it)")
    return ActionNormalizer.from_stats(info.action_stats)


def _model_config(start: _Start, info: DatasetInfo, latent_shape: tuple[int, int, int], data: object) -> DiTConfig:
    cfg = start.cfg
    preset = get_preset(cfg.preset)
    length = cfg.clip_length or preset.max_frames
    c, h, w = latent_shape
    if start.base:
        model_cfg = start.base.model
        if model_cfg.max_frames != length or model_cfg.action_dim != cfg.frame_skip * info.action_dim:
            raise TrainingError(
                f"clip length {length} and frame skip {cfg.frame_skip} do not fit the model's "
                f"window {model_cfg.max_frames} and action input {model_cfg.action_dim}"
            )
        if (model_cfg.in_channels, model_cfg.latent_size) != (c, h):
            raise TrainingError(
                f"{start.codec_dir}: its latents are {c}x{h}x{w}, the model takes "
                f"{model_cfg.in_channels}x{model_cfg.latent_size}x{model_cfg.latent_size}"
            )
    else:
        model_cfg = replace(
            preset,
            in_channels=c,
            latent_size=h,
            action_dim=cfg.frame_skip * info.action_dim,
            max_frames=length,
            **cfg.model_overrides,
        )
    if h != w:
        raise TrainingError(f"{data}: frames must be square, got {info.height}x{info.width}")
    return model_cfg


def _run_config(
    cfg: TrainConfig, model_cfg: DiTConfig, info: DatasetInfo, normalizer: ActionNormalizer, paths: list[Path]
) -> RunConfig:
    low, high = info.action_stats.get("min"), info.action_stats.get("max")
    return RunConfig(
        model=model_cfg,
        schedule=ScheduleConfig(),
        train=json.loads(json.dumps(asdict(cfg))),
        data=RunData(
            height=info.height,
            width=info.width,
            action_dim=info.action_dim,
            frame_skip=cfg.frame_skip,
            action_norm=normalizer,
            fps=info.fps,
            action_names=tuple(info.action_names or ()),
            action_low=None if low is None else tuple(low),
            action_high=None if high is None else tuple(high),
            camera=info.camera,
            render=dict(info.render),
            path=str(paths[0].resolve()),
            paths=tuple(str(p.resolve()) for p in paths),
        ),
    )


class _Trainer:
    """One process's training run: the networks, the loop, its random streams, logging and checkpoints."""

    def __init__(
        self,
        start: _Start,
        run_config: RunConfig,
        codec: FrameCodec,
        sampler: ClipSampler,
        run_dir: Path,
        dd: Dist,
        device: torch.device,
        progress: bool,
    ):
        cfg = self.cfg = start.cfg
        self.run_config, self.codec, self.sampler = run_config, codec, sampler
        self.run_dir, self.dd, self.device = run_dir, dd, device
        self.model = DiT(run_config.model).to(device)
        self.diffusion = Diffusion(ScheduleConfig())
        self.ema = EMA(self.model, cfg.ema_decay)
        self.loop = TrainLoop(
            self.model,
            cfg.steps,
            lr=cfg.lr,
            weight_decay=cfg.weight_decay,
            betas=cfg.betas,
            grad_clip=cfg.grad_clip,
            bf16=cfg.precision == "bf16",
            progress=progress and dd.main,
        )
        self.g = torch.Generator(device=device).manual_seed(cfg.seed + 7919 * dd.rank)  # noise drawn where it is used
        self.last_saved = 0
        if start.resume:
            self._resume(start.ckpt)
        else:
            self._begin(start)
        self.net = DistributedDataParallel(self.model) if dd.world > 1 else self.model
        self.writer = _summary_writer(run_dir) if dd.main else None
        model = run_config.model
        self.tokens_per_step = cfg.batch_size * model.max_frames * model.tokens_per_frame * dd.world

    def _resume(self, ckpt: Path) -> None:
        state = load_state(ckpt)
        load_weights(self.model, ckpt / "model.safetensors")
        load_weights(self.ema.module, ckpt / "ema.safetensors")
        self.loop.resume(int(state["step"]), state["optimizer"])
        self.ema.updates = self.last_saved = self.loop.step
        if len(state["generators"]) != self.dd.world:
            raise CheckpointError(
                f"{ckpt}: saved by {len(state['generators'])} processes, resumed with {self.dd.world}"
            )
        self.g.set_state(state["generators"][self.dd.rank])
        self.sampler.set_state(state["samplers"][self.dd.rank])

    def _begin(self, start: _Start) -> None:
        """A new run, or a fine-tune from ``start.ckpt``: its first weights, config and codec copy."""
        if start.base:
            # An exported run keeps only its EMA weights: then both networks start from them.
            raw = start.ckpt / "model.safetensors"
            load_weights(self.model, raw if raw.is_file() else start.ckpt / "ema.safetensors")
            load_weights(self.ema.module, start.ckpt / "ema.safetensors")
            self.ema.updates = latest_step(Path(self.cfg.init_from))
        if self.dd.main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            shutil.copytree(start.codec_dir, self.run_dir / self.run_config.codec, dirs_exist_ok=True)
            write_json(self.run_dir / CONFIG, self.run_config.to_json())

    def fit(self, validate: Validation | None) -> dict:
        """Steps to ``cfg.steps``; returns the last logged metrics."""
        cfg, loop = self.cfg, self.loop
        metrics: dict = {}
        self._timed = (time.perf_counter(), loop.step)  # since the last log: for tokens/s
        try:
            with loop:
                while not loop.done:
                    loss, grad_norm = self._step()
                    if loop.due(cfg.log_every):
                        metrics = self._log(loss, grad_norm)
                    if validate and self.dd.main and loop.due(cfg.val_every):
                        metrics.update(self._validate(validate))
                    if loop.due(cfg.ckpt_every):
                        self._checkpoint()
                        self.last_saved = loop.step
        finally:
            if self.writer:
                self.writer.close()
            if self.dd.world > 1 and dist.is_initialized():
                dist.destroy_process_group()
        return metrics

    def _step(self) -> tuple[torch.Tensor, torch.Tensor]:
        """One update of the diffusion-forcing loss; the random draws in a fixed order (resumes replay them)."""
        cfg, device = self.cfg, self.device
        x0, actions = self.sampler.sample(cfg.batch_size)
        x0, actions = to_device(x0, device), to_device(actions, device)
        t, mask = _timesteps(cfg, x0.shape[0], x0.shape[1], self.diffusion.num_timesteps, self.g)
        noise = torch.randn(x0.shape, generator=self.g, device=device)
        keep = None  # drawn only when used, so runs without dropout keep their random stream
        if cfg.action_dropout:
            keep = torch.rand(x0.shape[:2], generator=self.g, device=device) >= cfg.action_dropout
        for group in self.loop.opt.param_groups:
            group["lr"] = _lr(cfg, self.loop.step)
        with self.loop.forward():
            loss = self.diffusion.training_loss(lambda x, tt: self.net(x, tt, actions, keep), x0, t, noise, mask=mask)
        grad_norm = self.loop.update(loss, check=self._check_finite)
        self.ema.update(self.model)
        return loss, grad_norm

    def _check_finite(self, loss: torch.Tensor, grad_norm: torch.Tensor, step: int) -> None:
        if not all_finite(loss.detach() + grad_norm, self.dd):  # every rank stops together
            kept = (
                f"the last good checkpoint (step {self.last_saved}) in {self.run_dir} is kept"
                if self.last_saved
                else "no checkpoint was written"
            )
            raise TrainingError(
                f"loss is {loss.item()} (gradient norm {float(grad_norm)}) at step {step}; stopped before "
                f"the update; {kept}. Start a new run with a lower --lr or --precision fp32"
            )

    def _log(self, loss: torch.Tensor, grad_norm: torch.Tensor) -> dict:
        step, (then, steps_then) = self.loop.step, self._timed
        now = time.perf_counter()
        metrics = {
            "train/loss": loss.item(),
            "train/grad_norm": float(grad_norm),
            "train/tokens_per_s": self.tokens_per_step * (step - steps_then) / (now - then),
            "train/lr": _lr(self.cfg, step - 1),
        }
        self._timed = (now, step)
        self.loop.postfix(loss=f"{metrics['train/loss']:.4f}", tok_s=f"{metrics['train/tokens_per_s']:.0f}")
        self._scalars(metrics)
        return metrics

    def _validate(self, validate: Validation) -> dict[str, float]:
        step = self.loop.step
        wm = WorldModel(self.ema.module, self.codec, self.diffusion, self.run_config, step)
        scores = validate(wm, step, self.run_dir)
        if scores:
            self._scalars(scores)
            self.loop.write(f"step {step}: " + ", ".join(f"{k} {v:.5f}" for k, v in scores.items()))
        return scores

    def _scalars(self, values: dict[str, float]) -> None:
        if self.writer:
            for k, v in values.items():
                self.writer.add_scalar(k, v, self.loop.step)

    def _checkpoint(self) -> None:
        states = gather({"generator": self.g.get_state(), "sampler": self.sampler.state()}, self.dd)
        checksum = sync_check(self.model, self.dd)
        if self.dd.main:
            save_checkpoint(
                self.run_dir,
                self.loop.step,
                self.model,
                self.ema.module,
                {
                    "step": self.loop.step,
                    "optimizer": self.loop.opt.state_dict(),
                    "generators": [s["generator"] for s in states],
                    "samplers": [s["sampler"] for s in states],
                    "param_checksum": checksum,
                },
            )


def _summary_writer(run: Path):
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(run / "tensorboard"))
