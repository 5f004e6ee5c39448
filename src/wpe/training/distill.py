"""Few-step students of a world model: `wpe distill RUN --steps K --out RUN2`.

The student starts as a copy of the teacher and learns to take in one DDIM step what the teacher's
sampler takes in ``teacher_steps / K`` (progressive distillation's target, Salimans & Ho 2022,
arXiv 2202.00512, straight from the teacher's grid to the student's in one round). The student's
grid is the teacher's every (teacher_steps / K)-th level (`ddim_timesteps` nests for divisors), so
the student samples with the ordinary sampler at K steps, which its run records as its own
(`RunConfig.sampling_steps`: a sampler asked for no steps takes K), and loads like any run.

What it trains on is the teacher's own rollouts, as a sampler meets them:
1. ``teacher/``: recorded episodes' first frame and actions replayed through the teacher
   (`WorldModelEnv`, the default sampler at the student's context and horizon), their latents and
   frame actions kept. Written per batch, atomically; a restart skips finished batches.
2. training: each update draws windows of those rollouts (a block's context, up to c frames, and
   its h new frames' actions), samples the new frames again with the teacher from fresh noise,
   recording the frames at every level of the student's grid, and regresses the student's v at
   each grid level onto the v whose DDIM step lands where the teacher's steps landed. Context is
   shown stabilised, as in sampling; windows are grouped by context length, as `Rollouts` batches.

Blocks of h > 1 frames are distilled with every frame at one level (``lag`` 0): the student's
pyramid schedule would pair other levels than the teacher's.

The output is a run directory (config.json with the distillation recorded under ``train``, the
codec, checkpoints with the optimiser and random state), resumable at any checkpoint bit for bit.
"""

from __future__ import annotations

import copy
import shutil
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import Tensor

from wpe.data import open_dataset
from wpe.errors import DatasetError
from wpe.io import atomic_path, write_json
from wpe.model.diffusion import CLEAN, Diffusion, ddim_timesteps, stabilize
from wpe.model.ema import EMA
from wpe.model.run import CONFIG, RunConfig, WorldModel, latest_checkpoint, load_weights, load_world_model, read_config
from wpe.rollout.config import SamplerConfig
from wpe.rollout.env import WorldModelEnv
from wpe.rollout.sampler import WindowSampler
from wpe.torch_utils import resolve_device
from wpe.train_loop import TrainLoop
from wpe.training.checkpoint import load_state, save_checkpoint
from wpe.training.config import TrainingError

TEACHER = "teacher"
RESUMABLE = {"train_steps"}  # what a resume may change: a longer run continues the same one


@dataclass(frozen=True)
class DistillConfig:
    steps: int = 2  # the student's denoising steps per frame
    teacher_steps: int | None = None  # None: the teacher's own (`RunConfig.sampling_steps`)
    context: int = 4  # c and h of the blocks distilled for (the demo's sampler)
    horizon: int = 1
    episodes: int = 64  # teacher rollouts made first, from the data's episodes
    frames: int = 32  # world-model frames per teacher rollout (its first is the episode's)
    split: str = "train"
    train_steps: int = 1500
    batch_size: int = 8  # windows per update, each giving one pair per student step
    lr: float = 2e-5
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    ema_decay: float = 0.99
    precision: str = "bf16"  # the teacher's sampling and the student's autocast
    stabilization_t: int = 14
    ckpt_every: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        checks = {
            "steps": self.steps >= 1 and (self.teacher_steps is None or self.teacher_steps % self.steps == 0),
            "teacher_steps": self.teacher_steps is None or self.teacher_steps > self.steps,
            "context": self.context >= 1,
            "horizon": self.horizon >= 1,
            "episodes": self.episodes >= 1,
            "frames": self.frames >= 2,
            "train_steps": self.train_steps >= 1,
            "batch_size": self.batch_size >= 1,
            "ckpt_every": self.ckpt_every >= 1,
            "precision": self.precision in ("bf16", "fp32"),
        }
        if bad := [k for k, ok in checks.items() if not ok]:
            raise TrainingError(
                f"distill: invalid {', '.join(f'{k}={getattr(self, k)!r}' for k in bad)} (steps must divide "
                f"teacher_steps and be fewer; context, horizon, episodes, train_steps, batch_size, ckpt_every >= 1; "
                f"frames >= 2; precision bf16 or fp32)"
            )

    @property
    def teacher_sampler(self) -> SamplerConfig:
        return SamplerConfig(
            context=self.context,
            horizon=self.horizon,
            ddim_steps=self.teacher_steps,
            lag=0,
            stabilization_t=self.stabilization_t,
            precision=self.precision,
        )


# --- 1. the teacher's rollouts ----------------------------------------------------------------


def teacher_rollouts(teacher: WorldModel, data: str | Path, out: Path, cfg: DistillConfig, progress: bool) -> None:
    """``cfg.episodes`` episodes of ``data``'s split (at least ``cfg.frames`` world-model frames long,
    taken in turn from each task) replayed through the teacher into ``out``/batch-NNNN.safetensors: latents
    (B, F, C, h, w) and frame actions (B, F, D). Finished batches are kept."""
    ds = open_dataset(data)
    k = teacher.frame_skip
    need = (cfg.frames - 1) * k + 1
    recs = _across_tasks([r for r in ds.records() if r.split == cfg.split and r.length >= need])[: cfg.episodes]
    if len(recs) < cfg.episodes:
        raise DatasetError(
            ds.path,
            f"{len(recs)} episodes of split {cfg.split!r} have the {need} frames ({cfg.frames} world-model frames "
            f"at frame skip {k}) a teacher rollout needs; asked for {cfg.episodes}",
            "episodes",
        )
    out.mkdir(parents=True, exist_ok=True)
    steps = (cfg.frames - 1) * k
    batch = 8
    for b, start in enumerate(range(0, len(recs), batch)):
        path = out / f"batch-{b:04d}.safetensors"
        if path.is_file():
            continue
        chunk = recs[start : start + batch]
        episodes = [ds.load(r.episode_id) for r in chunk]
        env = WorldModelEnv(teacher, len(chunk), max_steps=steps, sampler=cfg.teacher_sampler, dataset=ds)
        env.reset(
            seed=[cfg.seed * 100_003 + start + i for i in range(len(chunk))],
            options={"episodes": [r.episode_id for r in chunk]},
        )
        for t in range(0, steps, k):
            env.step(np.stack([e.actions[t : t + k] for e in episodes]))
        latents = torch.stack([env.latents(i) for i in range(len(chunk))]).to(device="cpu", dtype=torch.float32)
        actions = torch.stack([env.rollouts.actions(i) for i in range(len(chunk))]).cpu().float()
        with atomic_path(path) as tmp:
            save_file({"latents": latents.contiguous(), "actions": actions.contiguous()}, str(tmp))
        if progress:
            print(f"teacher rollouts: {min(start + batch, len(recs))} of {len(recs)}", flush=True)


def _across_tasks(records: list) -> list:
    """The records taken in turn from each task (in order within a task), so that a prefix covers
    every task alike."""
    by_task: dict[str, list] = {}
    for r in records:
        by_task.setdefault(r.task, []).append(r)
    rounds = max((len(v) for v in by_task.values()), default=0)
    return [v[i] for i in range(rounds) for v in by_task.values() if i < len(v)]


def load_rollouts(out: Path) -> tuple[Tensor, Tensor]:
    parts = [load_file(str(p)) for p in sorted(out.glob("batch-*.safetensors"))]
    return torch.cat([p["latents"] for p in parts]), torch.cat([p["actions"] for p in parts])


# --- 2. the student ---------------------------------------------------------------------------


def student_targets(diffusion: Diffusion, x: Tensor, t: Tensor, x_next: Tensor, t_next: Tensor) -> Tensor:
    """The v at (x, t) whose DDIM step lands on x_next at t_next: with x = a x0 + s eps and
    x_next = a' x0 + s' eps for the same (x0, eps), x0 = (x_next - (s'/s) x) / (a' - a s'/s)
    (x_next itself where t_next is CLEAN), and v = (a x - x0) / s."""
    a, s = diffusion.coefficients(t, x)
    a2, s2 = diffusion.coefficients(t_next, x)
    ratio = s2 / s
    x0 = (x_next - ratio * x) / (a2 - a * ratio)
    return (a * x - x0) / s


class Windows:
    """Random blocks of the teacher's rollouts: each a context of up to c frames (fewer at a
    rollout's start, as `Rollouts` has them) and h new frames' actions."""

    def __init__(self, latents: Tensor, actions: Tensor, context: int, horizon: int, seed: int):
        self.latents, self.actions, self.c, self.h = latents, actions, context, horizon
        self.ends = np.arange(1, latents.shape[1] - horizon + 1)  # a block's first new frame
        self.rng = np.random.default_rng(seed)

    def sample(self, n: int) -> dict[int, tuple[Tensor, Tensor, Tensor]]:
        """context length -> (context latents (B, u, ...), context actions (B, u, D), new actions (B, h, D))."""
        rows = self.rng.integers(self.latents.shape[0], size=n)
        ends = self.rng.choice(self.ends, size=n)
        groups: dict[int, list[tuple[int, int]]] = {}
        for r, e in zip(rows.tolist(), ends.tolist()):
            groups.setdefault(min(self.c, e), []).append((r, e))
        out = {}
        for u, items in sorted(groups.items()):
            ctx = torch.stack([self.latents[r, e - u : e] for r, e in items])
            ctx_a = torch.stack([self.actions[r, e - u : e] for r, e in items])
            new_a = torch.stack([self.actions[r, e : e + self.h] for r, e in items])
            out[u] = (ctx, ctx_a, new_a)
        return out

    def state(self) -> dict:
        return self.rng.bit_generator.state

    def set_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state


class Distiller:
    """The student (a trainable copy of the teacher's network), its EMA, the loop and the random
    streams (the teacher's sampling noise, the windows' draws), all restored on a resume."""

    def __init__(self, teacher: WorldModel, windows: Windows, cfg: DistillConfig, out: Path, progress: bool):
        self.teacher, self.windows, self.cfg, self.out = teacher, windows, cfg, out
        self.device = next(teacher.model.parameters()).device
        self.sampler = WindowSampler.for_world_model(teacher, cfg.teacher_sampler)
        self.student = copy.deepcopy(teacher.model).train().requires_grad_(True)
        self.ema = EMA(self.student, cfg.ema_decay)
        self.loop = TrainLoop(
            self.student,
            cfg.train_steps,
            lr=cfg.lr,
            weight_decay=cfg.weight_decay,
            grad_clip=cfg.grad_clip,
            bf16=cfg.precision == "bf16",
            desc="distill",
            progress=progress,
        )
        self.g = torch.Generator(device=self.device).manual_seed(cfg.seed)
        teacher_steps = self.sampler.config.ddim_steps  # cfg's, else the teacher's own
        levels = ddim_timesteps(teacher_steps, teacher.diffusion.num_timesteps).flip(0)  # noisiest first
        self.stride = teacher_steps // cfg.steps
        self.levels = levels  # the teacher's rows: levels[m] before its step m
        self.history: list[dict[str, float]] = []

    def resume(self, ckpt: Path) -> None:
        state = load_state(ckpt)
        load_weights(self.student, ckpt / "model.safetensors")
        load_weights(self.ema.module, ckpt / "ema.safetensors")
        self.loop.resume(int(state["step"]), state["optimizer"])
        self.ema.updates = self.loop.step
        self.g.set_state(state["generator"])
        self.windows.set_state(state["windows"])
        self.history = [dict(zip(("step", "loss"), row)) for row in state["history"].tolist()]

    def pairs(self, ctx: Tensor, ctx_a: Tensor, new_a: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The teacher's sample of the new frames from fresh noise, at every level of the student's
        grid: inputs x (K*B, h, ...), their levels (K*B,) and the v targets."""
        b, h = new_a.shape[:2]
        noise = torch.randn((b, h, *ctx.shape[2:]), generator=self.g, device=self.device)
        trajectory: list[Tensor] = []
        self.sampler.block(ctx, ctx_a, new_a, noise, trajectory=trajectory)
        states = [noise, *(x.float() for x in trajectory)]  # states[m]: at levels[m]
        xs, ts, targets = [], [], []
        for i in range(self.cfg.steps):
            m, m2 = i * self.stride, (i + 1) * self.stride
            t = torch.full((b, h), int(self.levels[m]), device=self.device)
            t2 = torch.full((b, h), int(self.levels[m2]), device=self.device)
            xs.append(states[m])
            ts.append(t)
            targets.append(student_targets(self.teacher.diffusion, states[m], t, states[m2], t2))
        return torch.cat(xs), torch.cat(ts), torch.cat(targets)

    def loss(self) -> Tensor:
        """The student's v error on the new frames of one batch of windows (mean over elements)."""
        d, stab = self.teacher.diffusion, self.cfg.stabilization_t
        total, count = 0.0, 0
        for u, (ctx, ctx_a, new_a) in self.windows.sample(self.cfg.batch_size).items():
            ctx, ctx_a, new_a = (x.to(self.device) for x in (ctx, ctx_a, new_a))
            x_new, t_new, target = self.pairs(ctx, ctx_a, new_a)
            k = self.cfg.steps
            b = ctx.shape[0]
            x_ctx, t_ctx = stabilize(
                d, ctx.repeat(k, 1, 1, 1, 1), torch.full((k * b, u), CLEAN, device=self.device), stab
            )
            x = torch.cat([x_ctx, x_new], 1)
            t = torch.cat([t_ctx, t_new], 1)
            actions = torch.cat([ctx_a, new_a], 1).repeat(k, 1, 1)
            with self.loop.forward():
                v = self.student(x, t, actions)[:, u:].float()
            total = total + ((v - target) ** 2).sum()
            count += target.numel()
        return total / count

    def fit(self) -> None:
        loop = self.loop
        with loop:
            while not loop.done:
                loss = self.loss()
                if not torch.isfinite(loss):
                    raise TrainingError(
                        f"distill: loss is {loss.item()} at step {loop.step}; the last checkpoint is kept"
                    )
                loop.update(loss)
                self.ema.update(self.student)
                self.history.append({"step": loop.step, "loss": float(loss.detach())})
                loop.postfix(loss=f"{self.history[-1]['loss']:.4f}")
                if loop.due(self.cfg.ckpt_every):
                    self.checkpoint()

    def checkpoint(self) -> None:
        history = torch.tensor([[h["step"], h["loss"]] for h in self.history], dtype=torch.float64)
        save_checkpoint(
            self.out,
            self.loop.step,
            self.student,
            self.ema.module,
            {
                "step": self.loop.step,
                "optimizer": self.loop.opt.state_dict(),
                "generator": self.g.get_state(),
                "windows": self.windows.state(),
                "history": history,
            },
        )


def _run_config(teacher: WorldModel, run: Path, data: Path, cfg: DistillConfig) -> RunConfig:
    return replace(
        teacher.config,
        train={
            "distill": {**asdict(cfg), "teacher": str(run.resolve()), "data": str(data)},
            "teacher_train": teacher.config.train,
        },
    )


def distill(
    run: str | Path,
    data: str | Path,
    out: str | Path,
    cfg: DistillConfig = DistillConfig(),
    device: str = "auto",
    progress: bool = True,
) -> dict[str, Any]:
    """Distil ``run`` into a ``cfg.steps``-step student at ``out`` (a run directory), from the teacher's
    rollouts of ``data``'s episodes; resumes a directory made with the same settings."""
    run, data, out = Path(run), Path(data), Path(out)
    on = resolve_device(device)
    teacher = load_world_model(run, on)
    teacher.model.requires_grad_(False)
    if cfg.teacher_steps is None:  # a student distilled again learns from its own few steps
        own = teacher.config.sampling_steps
        if own <= cfg.steps or own % cfg.steps:
            student = " (a distilled student)" if "distill" in teacher.config.train else ""
            raise TrainingError(
                f"{run}: samples with {own} steps{student}, which {cfg.steps} steps cannot distil (fewer, and "
                "dividing them); distil its teacher, or give --teacher-steps"
            )
        cfg = replace(cfg, teacher_steps=own)
    config = _run_config(teacher, run, data, cfg)
    if (out / CONFIG).is_file():
        was = read_config(out).train.get("distill", {})
        now = config.train["distill"]
        if changed := sorted(k for k in now if was.get(k) != now[k] and k not in RESUMABLE):
            raise TrainingError(
                f"{out}: a distillation with other settings ({', '.join(f'{k}={was.get(k)!r}' for k in changed)}); "
                f"use another --out, or the same settings (only {', '.join(sorted(RESUMABLE))} may change)"
            )
        write_json(out / CONFIG, config.to_json())
    else:
        out.mkdir(parents=True, exist_ok=True)
        shutil.copytree(run / teacher.config.codec, out / teacher.config.codec, dirs_exist_ok=True)
        write_json(out / CONFIG, config.to_json())
    start = time.perf_counter()
    teacher_rollouts(teacher, data, out / TEACHER, cfg, progress)
    rollout_s = time.perf_counter() - start
    latents, actions = load_rollouts(out / TEACHER)
    windows = Windows(latents, actions, cfg.context, cfg.horizon, cfg.seed)
    distiller = Distiller(teacher, windows, cfg, out, progress)
    if (ckpt := latest_checkpoint(out)) is not None:
        distiller.resume(ckpt)
    distiller.fit()
    summary = {
        "steps": distiller.loop.step,
        "teacher_rollout_s": rollout_s,
        "seconds": time.perf_counter() - start,
        "loss_first": distiller.history[0]["loss"] if distiller.history else None,
        "loss_last": distiller.history[-1]["loss"] if distiller.history else None,
    }
    write_json(out / "distill.json", summary)
    return summary
