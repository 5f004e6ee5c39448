"""`TrainLoop`: the scaffolding of every trainer (world model, codec, success classifier, BC
policy). A trainer builds one over its network and writes its own step:

    with TrainLoop(net, cfg.steps, lr=cfg.lr, weight_decay=cfg.weight_decay, progress=progress) as loop:
        while not loop.done:
            with loop.forward():
                loss = ...
            loop.update(loss)
            if loop.due(cfg.eval_every):
                ...

The loop owns what is the same everywhere: AdamW (fused on CUDA), the learning-rate schedule,
bf16 autocast on the network's device, the update, the step count and the progress bar. Data,
losses, validation and checkpoint formats stay with each trainer. It draws no random numbers, so a trainer's random
stream is the one it writes. It lives outside `wpe.training` because the reward and
policy modules that train with it are also what evaluation loads, and evaluation must not depend
on training.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

import torch
from torch import Tensor, nn
from torch.optim.lr_scheduler import LRScheduler
from tqdm import tqdm

from wpe.torch_utils import bf16_autocast

# (loss, gradient norm or None, 0-based step index) -> None; raises to stop before the update
Check = Callable[[Tensor, Tensor | None, int], None]
Schedule = Callable[[torch.optim.Optimizer], LRScheduler]  # builds the LR scheduler on the loop's optimiser


class TrainLoop:
    """AdamW on ``model``'s parameters for ``steps`` updates; used as a context manager, which shows
    the progress bar and closes it however the loop ends.

    ``step`` counts the updates done: during a step it is the step's 0-based index, after
    `update` its 1-based number, which `due` tests. ``schedule`` builds an LR scheduler on the
    optimiser, stepped after each update; ``grad_clip`` clips the gradient norm before it.
    """

    def __init__(
        self,
        model: nn.Module,
        steps: int,
        *,
        lr: float,
        weight_decay: float,
        betas: tuple[float, float] = (0.9, 0.999),
        schedule: Schedule | None = None,
        grad_clip: float | None = None,
        bf16: bool = False,
        desc: str = "train",
        progress: bool = True,
    ):
        self.model, self.steps, self.step = model, steps, 0
        # Fused on CUDA: one kernel for the whole update instead of a few per parameter. Not on the
        # CPU, where the default (for-loop) implementation keeps results as they were.
        fused = True if next(model.parameters()).device.type == "cuda" else None
        self.opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay, betas=betas, fused=fused)
        self.schedule = schedule(self.opt) if schedule else None
        self.grad_clip, self.bf16 = grad_clip, bf16
        self.desc, self.progress = desc, progress
        self.bar: tqdm | None = None

    def __enter__(self) -> TrainLoop:
        self.bar = tqdm(total=self.steps, initial=self.step, desc=self.desc, unit="step", disable=not self.progress)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.close()

    def resume(self, step: int, optimizer: dict) -> None:
        """Continue a run from a checkpoint: the optimiser's saved state and the steps it had done.
        A schedule's state is not restored: a trainer that resumes sets its learning rate itself."""
        self.opt.load_state_dict(optimizer)
        self.step = step

    @property
    def done(self) -> bool:
        return self.step >= self.steps

    def due(self, every: int) -> bool:
        """Whether the step just done is a multiple of ``every`` or the last one."""
        return self.step % every == 0 or self.step == self.steps

    @contextlib.contextmanager
    def forward(self) -> Iterator[None]:
        """The forward pass: the model in training mode (validation may have left it in eval), under
        bf16 autocast on its device when ``bf16``."""
        self.model.train()
        device = next(self.model.parameters()).device
        with bf16_autocast(device, enabled=self.bf16):
            yield

    def update(self, loss: Tensor, check: Check | None = None) -> Tensor | None:
        """Backpropagate ``loss``, clip, let ``check`` refuse the update (by raising), step the
        optimiser and the schedule, count the step. Returns the gradient norm before clipping
        (None without ``grad_clip``)."""
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = None
        if self.grad_clip is not None:
            grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.grad_clip)
        if check is not None:
            check(loss, grad_norm, self.step)
        self.opt.step()
        if self.schedule is not None:
            self.schedule.step()
        self.step += 1
        if self.bar is not None:
            self.bar.update(1)
        return grad_norm

    def write(self, message: str) -> None:
        """Print a line above the progress bar (also when the bar is hidden)."""
        tqdm.write(message)

    def postfix(self, **values: str) -> None:
        if self.bar is not None:
            self.bar.set_postfix(**values)
