"""`SamplerConfig`: how world-model frames are sampled, declared once.

Every sampling path carries one whole: `WindowSampler` and `Rollouts`, `WorldModelEnv`,
`EvalConfig` (policy evaluation), `FidelityConfig` (fidelity and the studies). Stores and
reports record it with `dataclasses.asdict`, and `wpe.cli.args.add_sampler_args` makes the CLI
flags from its fields (help from each field's metadata), so every setting has one default.
A command may start from another base instance (fidelity generates one frame per block), but
the settings and their meaning are these.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from wpe.model.diffusion import SAMPLING_STEPS
from wpe.model.solvers import SOLVERS
from wpe.torch_utils import PRECISIONS

DEFAULT_CONTEXT = 4


@dataclass(frozen=True)
class SamplerConfig:
    # None: min(DEFAULT_CONTEXT, the model's window - 1).
    context: int | None = field(
        default=None,
        metadata={"help": "c: context frames per block", "none": f"min({DEFAULT_CONTEXT}, the model's window - 1)"},
    )
    # None: as many frames per block as the actions given at once (a policy's chunk), up to the window.
    horizon: int | None = field(
        default=None,
        metadata={
            "help": "h: at most this many frames per block",
            "none": "as many as the actions given at once, e.g. a policy's chunk, up to the window",
        },
    )
    # None: the model's own (`RunConfig.sampling_steps`).
    ddim_steps: int | None = field(
        default=None,
        metadata={
            "help": "denoising steps per frame (DDIM's, or the solver's)",
            "none": f"the model's own: {SAMPLING_STEPS}, or the steps a student was distilled for (wpe distill)",
        },
    )
    solver: str = field(
        default="ddim",
        metadata={
            "help": "update rule per denoising step: ddim (first order, the paper's) or dpm2m (DPM-Solver++ 2M, "
            "second order at no extra pass, for fewer steps)",
            "choices": SOLVERS,
        },
    )
    lag: int = field(
        default=1,
        metadata={
            "help": "pyramid schedule: frame j of a block starts j*lag steps after frame 0; 0 = all frames together"
        },
    )
    stabilization_t: int = field(
        default=14,
        metadata={"help": "noise level at which clean context frames are shown to the network (diffusion forcing)"},
    )
    use_cache: bool = field(
        default=True,
        metadata={"help": "compute context keys/values once per block (exact; off: every step re-runs the context)"},
    )
    rolling_cache: bool = field(
        default=False, metadata={"help": "also keep context keys/values across blocks: fewer frame passes, approximate"}
    )
    precision: str = field(
        default="bf16",
        metadata={"help": "network precision: bf16 autocast (CPU and CUDA) or fp32", "choices": PRECISIONS},
    )
    compile: bool = field(default=False, metadata={"help": "torch.compile the network (dynamic shapes)"})
    # Needs a model trained with action dropout; costs a second pass per step.
    action_guidance: float = field(
        default=1.0,
        metadata={
            "metavar": "W",
            "help": "classifier-free guidance on the actions, w > 1 follows them more (needs a model "
            "trained with --action-dropout; 2 network passes per step)",
        },
    )

    def __post_init__(self) -> None:
        if (
            (self.context is not None and self.context < 1)
            or (self.horizon is not None and self.horizon < 1)
            or (self.ddim_steps is not None and self.ddim_steps < 1)
            or self.lag < 0
        ):
            raise ValueError(
                f"need context >= 1, horizon >= 1, ddim_steps >= 1 and lag >= 0, got context={self.context}, "
                f"horizon={self.horizon}, ddim_steps={self.ddim_steps}, lag={self.lag}"
            )
        if self.rolling_cache and not self.use_cache:
            raise ValueError("rolling_cache needs use_cache")
        if not self.action_guidance >= 0:  # NaN too
            raise ValueError(f"action_guidance must be >= 0 (1 = off), got {self.action_guidance}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.solver!r}")

    def with_steps(self, steps: int) -> SamplerConfig:
        """These settings with ``steps`` denoising steps where none were asked: a model's own
        (`RunConfig.sampling_steps`), so that what is recorded is what runs."""
        return self if self.ddim_steps is not None else replace(self, ddim_steps=steps)

    def for_window(self, max_frames: int) -> SamplerConfig:
        """These settings for a network trained on ``max_frames``-frame windows: the default context
        made concrete, and a block of context + horizon checked to fit (a network without its run's
        record samples with `SAMPLING_STEPS` where no steps were asked)."""
        out = self.with_steps(SAMPLING_STEPS)
        out = out if out.context is not None else replace(out, context=min(DEFAULT_CONTEXT, max_frames - 1))
        window = out.context + (out.horizon or 1)
        if window > max_frames:
            raise ValueError(
                f"context {out.context} + horizon {out.horizon or 1} = {window} exceeds the model's "
                f"trained window of {max_frames} frames"
            )
        return out


# Open-loop rollouts from true frames (fidelity and the studies): 4 frames of context, one new frame per block.
OPEN_LOOP = SamplerConfig(context=DEFAULT_CONTEXT, horizon=1)
