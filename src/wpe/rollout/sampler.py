"""Sliding-window generation: condition on h future actions, generate h frames, slide by h.

A *block* takes the last c generated (or given) frames as context, with the actions that caused
them, and the h actions of the next frames, and denoises those h frames. Context frames enter
at the low stabilisation noise level; within a block the new frames follow a diffusion-forcing
schedule: the pyramid (``lag=1``: frame j starts j DDIM steps after frame 0, so later frames are
always noisier) or all frames together (``lag=0``). h may change from block to block (a policy's
action-chunk size per call), up to the model's trained window ``max_frames - c``.

With ``use_cache`` the context frames' temporal keys/values are computed once per block (in
the first denoising step's pass) and reused by every later step of that block; new frames that
have finished join the cache, and pyramid frames that have not started yet are left out of the
pass (see `WindowSampler._cached_block`). Without it every step re-runs the network over
context and new frames together. Temporal attention is causal and context frames do not change
within a block, so both give the same frames (up to float rounding; tested within 1e-4 in fp32).
Per block of h frames after c context frames with S DDIM steps, the network sees c + h*S + h - 1
frames with the cache (c + h*S for lag 0) against (c + h)(S + lag*(h - 1)) without.

``rolling_cache`` goes further, across blocks (an approximation, off by default): a context
frame's keys/values are computed once, in the first block that has it as context, and kept
while it stays in the window, so a block computes only the u = min(h, c) context frames that
are new since the last block: u + h*S + h - 1 frames, 11 instead of 18 at c=8, h=1, S=10. It
is not exact because a kept frame's keys/values were computed while it attended to frames
that have since left the window; rotary embeddings see only position differences, so the kept
keys are stored unrotated and re-rotated to their place in each new window. Its fidelity cost
against the exact cache is measured in benchmarks/rollout.py.

``action_guidance`` w (classifier-free guidance on actions, for a model trained with action
dropout) runs each pass twice, once with the block's new actions and once with them withheld,
and steps along v_free + w (v_actions - v_free): w > 1 makes the frames follow their actions more
than the plain model does. The context keeps its actions in both passes, so both share its k/v;
for a network whose action dropout withheld whole clips (``action_dropout_scope`` "clip", as
WorldGym's) the free pass withholds the context's actions too, as it was trained, and each pass
keeps its own context k/v (the rolling cache, which keeps one, is refused then).

The settings are `wpe.rollout.config.SamplerConfig`, the DDIM step and the stabilisation
`wpe.model.diffusion`'s, the cache a `wpe.model.kv_cache.KVCache`.

`Rollouts` advances B independent rollouts together (each with its own history length, episode
step, noise generator and done state): per block the rollouts that still need frames are
gathered (index-selected) into one batch per (context length, block length, rolling-cache
frames kept), so finished rollouts cost nothing. Noise comes from each rollout's own
generator, so a rollout's frames do not depend on which other rollouts share its batch.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable, Mapping
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from wpe.model.diffusion import CLEAN, Diffusion, ddim_sample, rollout_schedule, stabilize
from wpe.model.dit import DiT
from wpe.model.kv_cache import KVCache
from wpe.model.solvers import Solver, make_solver
from wpe.rollout.config import SamplerConfig
from wpe.torch_utils import bf16_autocast

if TYPE_CHECKING:
    from wpe.model.run import WorldModel


class WindowSampler:
    """Samples blocks of frames from ``model`` with ``config`` (its default context made concrete for
    the model's window, which a block must fit)."""

    def __init__(self, model: DiT, diffusion: Diffusion, config: SamplerConfig):
        config = config.for_window(model.config.max_frames)
        if config.rolling_cache and config.action_guidance != 1.0 and model.config.action_dropout_scope == "clip":
            raise ValueError(
                "the rolling cache keeps one copy of the context's k/v, but action guidance on this network "
                "withholds the context's actions too (action dropout per clip): use rolling_cache off"
            )
        self.model, self.diffusion, self.config = model, diffusion, config
        self.frame_passes = 0  # frames run through the network (x batch), for benchmarks and tests
        self._net: Callable = model.forward_with_cache
        if config.compile:
            # Shapes change with the batch (rollouts finish) and the past length: compile dynamically.
            self._net = torch.compile(model.forward_with_cache, dynamic=True)

    @classmethod
    def for_world_model(cls, wm: WorldModel, config: SamplerConfig) -> WindowSampler:
        """The sampler of a loaded run, at the run's own denoising steps where none were asked, refusing
        guidance for a network that never learned to predict without actions (action guidance would
        contrast it with an input it never saw)."""
        if config.action_guidance != 1.0 and not wm.config.action_dropout:
            fix = (
                "if its checkpoint was trained with action dropout, import it again with "
                "wpe import-worldgym --action-dropout P"
                if wm.config.train.get("source") == "worldgym"
                else "train one with wpe train --action-dropout"
            )
            raise ValueError(
                f"action_guidance {config.action_guidance} needs a world model trained with action "
                f"dropout; this one was not (use 1, or {fix})"
            )
        return cls(wm.model, wm.diffusion, config.with_steps(wm.config.sampling_steps))

    @property
    def max_frames(self) -> int:
        return self.model.config.max_frames

    @property
    def guided(self) -> bool:
        return self.config.action_guidance != 1.0

    def autocast(self, device: torch.device) -> contextlib.AbstractContextManager:
        # fp32: no context at all, so an autocast the caller opened stays as it is
        return bf16_autocast(device) if self.config.precision == "bf16" else contextlib.nullcontext()

    def network(
        self, x: Tensor, t: Tensor, actions: Tensor, past_kv: KVCache | None = None, action_mask: Tensor | None = None
    ) -> tuple[Tensor, KVCache]:
        """One counted pass of the network (`DiT.forward_with_cache`)."""
        self.frame_passes += x.shape[0] * x.shape[1]
        return self._net(x, t, actions, past_kv, action_mask)

    @torch.no_grad()
    def block(
        self,
        context: Tensor,
        context_actions: Tensor,
        actions: Tensor,
        noise: Tensor | None = None,
        past_kv: KVCache | None = None,
        trajectory: list[Tensor] | None = None,
    ) -> tuple[Tensor, KVCache | None]:
        """One block: ``context`` (B, u, C, h, w) clean latents with the actions that caused them,
        ``actions`` (B, n, A) for the n new frames; returns the n new latents and the context's
        temporal k/v (None without the cache).

        ``past_kv`` (cache only): k/v of P earlier context frames, rotated to positions 0..P-1,
        that ``context`` follows (the rolling cache); the window is then P + u + n frames.
        ``trajectory`` (cache only): a list that gets the new frames after every step of the
        schedule (what a few-step student is distilled from, `wpe.training.distill`).
        """
        cfg = self.config
        if (past_kv is not None or trajectory is not None) and not cfg.use_cache:
            raise ValueError("past_kv (the rolling cache) and trajectory need use_cache")
        b, n = actions.shape[:2]
        c = context.shape[1] + (0 if past_kv is None else past_kv.frames)
        if c + n > self.max_frames:
            raise ValueError(
                f"block of {c} context + {n} new frames exceeds the model's trained window of {self.max_frames} frames"
            )
        noise = torch.randn(b, n, *context.shape[2:], device=context.device) if noise is None else noise
        schedule = rollout_schedule(context.shape[1], n, cfg.ddim_steps, cfg.lag, self.diffusion.num_timesteps)
        with self.autocast(context.device):
            if not cfg.use_cache:
                all_actions = torch.cat([context_actions, actions], dim=1)

                def model_fn(x: Tensor, t: Tensor) -> Tensor:
                    return self._guided(x, t, all_actions, None, context.shape[1])[0]

                x = torch.cat([context, noise], dim=1)
                solver = make_solver(cfg.solver, self.diffusion, *x.shape[:2])
                return ddim_sample(model_fn, self.diffusion, x, schedule, cfg.stabilization_t, solver.step)[:, c:], None
            solver = make_solver(cfg.solver, self.diffusion, b, n)
            return self._cached_block(
                context, context_actions, actions, noise, schedule[:, context.shape[1] :], past_kv, solver, trajectory
            )

    def _guided(
        self, x: Tensor, t: Tensor, actions: Tensor, past_kv: KVCache | None, context: int
    ) -> tuple[Tensor, KVCache]:
        """v for x (B, T) whose first ``context`` frames are context, with action guidance.

        Guided, the batch runs twice in one pass: as given, and with the new frames' actions
        withheld (the context keeps its actions, so both halves share the context's k/v), or every
        frame's for a network trained with clip-wise action dropout. The returned k/v then hold
        both halves (2B batch elements, the conditional half first), as ``past_kv`` must. (The
        first pass thus computes the context twice; with frame-wise dropout the two copies agree.)
        The action-free half withholds all of the block's new actions at once, a pattern per-frame
        action dropout trains with probability p^h: guidance suits h = 1 best.
        """
        if not self.guided:
            return self.network(x, t, actions, past_kv)
        b, n = x.shape[:2]
        mask = torch.ones(2 * b, n, dtype=torch.bool, device=x.device)
        mask[b:, 0 if self.model.config.action_dropout_scope == "clip" else context :] = False
        out, kv = self.network(torch.cat([x, x]), torch.cat([t, t]), torch.cat([actions, actions]), past_kv, mask)
        cond, free = out[:b].float(), out[b:].float()  # combined in fp32: under bf16 the difference is small
        return free + self.config.action_guidance * (cond - free), kv

    def _cached_block(
        self,
        context: Tensor,
        context_actions: Tensor,
        actions: Tensor,
        x: Tensor,
        schedule: Tensor,
        past_kv: KVCache | None,
        solver: Solver,
        trajectory: list[Tensor] | None = None,
    ) -> tuple[Tensor, KVCache]:
        """The solver's steps (DDIM's by default) over the new frames with the context (and finished
        new frames) in the KV cache.

        Exactly what ``ddim_sample`` computes on context + new frames (`block` without the
        cache), with less work. Temporal attention is causal, so a frame's keys/values depend
        only on itself and earlier frames:
        - context frames never change: their k/v come from the first step's pass, then the cache;
        - a new frame that has finished (CLEAN, shown at the stabilisation level from then on)
          no longer changes either: its k/v join the cache in the step after it finishes;
        - frames after the last one that changes in a step (not yet started in a pyramid) are
          attended by none that change: they are left out of that step's pass.
        Each step runs the network once, on the frames from the first unfinished one to the
        last changing one. Within a pyramid block of h frames this makes c + h*S + h - 1 frame
        passes instead of (c + h)(S + h - 1) for S DDIM steps.
        The schedule steers the loop from the CPU, so on CUDA nothing waits for the device.
        """
        stab = self.config.stabilization_t
        b, n = x.shape[:2]
        u = context.shape[1]
        p = 0 if past_kv is None else past_kv.frames
        schedule_dev = schedule.to(x.device)
        x_ctx, t_ctx = stabilize(self.diffusion, context, torch.full((b, u), CLEAN, device=x.device), stab)
        context_kv: KVCache | None = None
        cached = 0  # new frames whose k/v are in past_kv
        if self.guided and past_kv is not None:  # both halves of the guided batch see the same context
            past_kv = past_kv.repeat_batch(2)
        for step in range(len(schedule) - 1):
            t, t_next = schedule[step], schedule[step + 1]
            changing = torch.nonzero(t != t_next).flatten().tolist()
            if not changing:
                if trajectory is not None:
                    trajectory.append(x)
                continue
            lo, hi = cached, changing[-1] + 1
            t_dev = schedule_dev[step].expand(b, n)
            x_in, t_in = stabilize(self.diffusion, x, t_dev, stab)
            xs, ts, acts = x_in[:, lo:hi], t_in[:, lo:hi], actions[:, lo:hi]
            first = context_kv is None  # the first pass also computes the context's k/v
            if first:
                xs, ts, acts = (
                    torch.cat([x_ctx, xs], 1),
                    torch.cat([t_ctx, ts], 1),
                    torch.cat([context_actions, acts], 1),
                )
            out, kv = self._guided(xs, ts, acts, past_kv, u if first else 0)
            if first:
                context_kv = kv.batch_range(0, b).frame_range(p, p + u)  # the conditional half
            v = out[:, -(hi - lo) :].to(x.dtype)
            t_next_dev = schedule_dev[step + 1, lo:hi].expand(b, hi - lo)
            stepped = solver.step(x[:, lo:hi], t_dev[:, lo:hi], t_next_dev, v, slice(lo, hi))
            x = torch.cat([x[:, :lo], stepped, x[:, hi:]], 1)
            if trajectory is not None:
                trajectory.append(x)
            # Cache every new frame that was already finished in this pass: the cache grows to the
            # context and new frames [0, finished).
            finished = lo
            clean = (t == CLEAN).tolist()
            while finished < hi and clean[finished]:
                finished += 1
            past_kv = kv.frame_range(0, p + u + finished)
            cached = finished
        return x, context_kv

    @torch.no_grad()
    def generate(self, context: Tensor, actions: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Open-loop rollout: ``context`` (B, c0, ...) latents, ``actions`` (B, c0 + N, A) for the
        context frames and the N frames to generate; returns (B, N, ...) latents, in blocks of at
        most ``config.horizon`` frames."""
        b, c0 = context.shape[:2]
        rollouts = Rollouts(self, b, generator=generator)
        for i in range(b):
            rollouts.reset(i, context[i], actions[i, :c0])
        new = rollouts.advance({i: actions[i, c0:] for i in range(b)}, max_block=self.config.horizon)
        return torch.stack([new[i] for i in range(b)])


class Rollouts:
    """B closed-loop rollouts in latent space, advanced together block by block.

    Each rollout holds its own latent history (context and generated frames), the frame
    actions that caused them, and a noise generator. `advance` takes new frame actions for
    any subset of rollouts (the others, e.g. finished ones, are not computed at all) and
    returns their new latents. Blocks are at most ``max_block`` frames (default: as many as
    the actions ask for, capped by the trained window), so a chunk of h actions is generated
    as one block of h frames when it fits. With the sampler's ``rolling_cache`` each rollout
    also keeps the unrotated temporal k/v of its newest context frames, per layer
    (tokens, heads, frames, head_dim).
    """

    def __init__(self, sampler: WindowSampler, num: int, generator: torch.Generator | None = None):
        self.sampler = sampler
        self.num = num
        self._latents: list[list[Tensor]] = [[] for _ in range(num)]
        self._actions: list[list[Tensor]] = [[] for _ in range(num)]
        self._generators: list[torch.Generator | None] = [None] * num
        self._shared_generator = generator  # for rollouts reset without a seed
        self._kv: list[KVCache | None] = [None] * num  # rolling cache: k/v of frames [end - F, end) of the history
        self._kv_end = [0] * num
        self.model_calls = 0  # blocks run (one batched model pass sequence each), for tests and reports

    def reset(self, index: int, latents: Tensor, actions: Tensor, seed: int | None = None) -> None:
        """Start rollout ``index`` from ``latents`` (n0, C, h, w) and their frame actions (n0, D)."""
        if latents.dim() != 4 or latents.shape[0] < 1:
            raise ValueError(
                f"rollout {index}: expected context latents (n0 >= 1, C, h, w), got {tuple(latents.shape)}"
            )
        if actions.shape[0] != latents.shape[0]:
            raise ValueError(f"rollout {index}: {latents.shape[0]} context frames but {actions.shape[0]} actions")
        self._latents[index] = list(latents.float().unbind(0))
        self._actions[index] = list(actions.float().unbind(0))
        self._kv[index] = None
        if seed is None:
            self._generators[index] = self._shared_generator
        else:
            self._generators[index] = torch.Generator(device=latents.device).manual_seed(int(seed))

    def release(self, indices: Iterable[int]) -> None:
        """Drop the rolling-cache k/v of rollouts that have ended (~67 MB each at the paper preset in
        bf16), which would otherwise stay on the device until their next reset; their latents stay
        (the video decodes them). A released rollout that is advanced again recomputes its context."""
        for i in indices:
            self._kv[i] = None

    def length(self, index: int) -> int:
        return len(self._latents[index])

    def latents(self, index: int) -> Tensor:
        """All latents of rollout ``index`` (T, C, h, w): context first, then generated."""
        return torch.stack(self._latents[index])

    def actions(self, index: int) -> Tensor:
        """The frame actions (T, D) that caused rollout ``index``'s latents, row for row."""
        return torch.stack(self._actions[index])

    def _noise(self, index: int, n: int, like: Tensor) -> Tensor:
        return torch.randn(n, *like.shape, device=like.device, dtype=like.dtype, generator=self._generators[index])

    def _kept(self, index: int, c: int) -> int:
        """Context frames of rollout ``index``'s next block whose k/v the rolling cache holds:
        the oldest c - u of the window, u >= 1 being those generated since the last block."""
        kv = self._kv[index]
        need = c - (len(self._latents[index]) - self._kv_end[index])
        return need if kv is not None and 0 < need <= kv.frames else 0

    @torch.no_grad()
    def advance(self, actions: Mapping[int, Tensor], max_block: int | None = None) -> dict[int, Tensor]:
        """Generate one frame per action row: ``actions`` maps rollout index -> (n_i, D) frame
        actions; returns index -> (n_i, C, h, w) new latents (also appended to the history)."""
        cfg, max_frames = self.sampler.config, self.sampler.max_frames
        for i, a in actions.items():
            if not self._latents[i]:
                raise ValueError(f"rollout {i} was never reset")
            if a.dim() != 2:
                raise ValueError(f"rollout {i}: expected frame actions (n, D), got {tuple(a.shape)}")
        todo = {i: a for i, a in actions.items() if a.shape[0] > 0}
        done = {i: 0 for i in todo}
        out: dict[int, list[Tensor]] = {i: [] for i in actions}
        while todo:
            groups: dict[tuple[int, int, int], list[int]] = {}
            for i, a in todo.items():
                c = min(cfg.context, len(self._latents[i]))
                n = min(a.shape[0] - done[i], max_frames - c, max_block or max_frames)
                kept = self._kept(i, c) if cfg.rolling_cache else 0
                groups.setdefault((c, n, kept), []).append(i)
            for (c, n, kept), idx in groups.items():
                ctx = torch.stack([torch.stack(self._latents[i][-(c - kept) :]) for i in idx])
                ctx_a = torch.stack([torch.stack(self._actions[i][-(c - kept) :]) for i in idx])
                new_a = torch.stack([todo[i][done[i] : done[i] + n] for i in idx]).to(ctx_a)
                noise = torch.stack([self._noise(i, n, ctx[0, 0]) for i in idx])
                past = self._gather_kv(idx, kept) if kept else None
                new, context_kv = self.sampler.block(ctx, ctx_a, new_a, noise, past)
                new = new.float()
                self.model_calls += 1
                if cfg.rolling_cache and n < cfg.context:  # else the next block keeps none of this context
                    self._store_kv(idx, context_kv, kept, c)
                for row, i in enumerate(idx):
                    frames = list(new[row].unbind(0))
                    self._latents[i].extend(frames)
                    self._actions[i].extend(new_a[row].unbind(0))
                    out[i].extend(frames)
                    done[i] += n
            todo = {i: a for i, a in todo.items() if done[i] < a.shape[0]}
        empty = next(iter(self._latents[i][0] for i in actions), None)
        return {i: torch.stack(f) if f else empty.new_zeros((0, *empty.shape)) for i, f in out.items()}

    def _gather_kv(self, idx: list[int], kept: int) -> KVCache:
        """The rolling cache's last ``kept`` frames of each rollout, batched and rotated to 0..kept-1."""
        latest = [self._kv[i] for i in idx]
        return KVCache.join([kv.frame_range(kv.frames - kept, kv.frames) for kv in latest]).positioned(0, +1)

    def _store_kv(self, idx: list[int], context_kv: KVCache, kept: int, c: int) -> None:
        """Add the k/v of the block's new context frames (positions kept..c-1) to each rollout's
        rolling cache, unrotated, keeping the last c frames."""
        unrotated = context_kv.positioned(kept, -1)
        for row, i in enumerate(idx):
            fresh = unrotated.batch_range(row, row + 1)
            # Copies either way (cat copies), not views pinning the whole batch's tensors.
            self._kv[i] = self._kv[i].then(fresh, keep=c) if kept else fresh.clone()
            self._kv_end[i] = len(self._latents[i])  # the cache ends where this block's context ends
