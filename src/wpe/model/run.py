"""A world-model run as inference reads it: the typed run config, the newest checkpoint, the loaded model.

    RUN/config.json                 `RunConfig`: model, schedule, data (resolution, actions, frame skip),
                                    codec, and the training recipe it was made with
    RUN/codec/                      a copy of the frame codec, so the run is self-contained
    RUN/checkpoints/step-NNNNNNNN/  ema.safetensors (sampling weights), model.safetensors (raw weights);
                                    training adds its own state (`wpe.training.checkpoint`)
    RUN/latest.json                 which checkpoint is newest; replaced atomically after it is complete

Everything that samples from a run (rollouts, the simulator's matching camera, evaluation, studies)
reads it through this module; only training writes runs.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

from wpe.data.actions import ActionNormalizer
from wpe.errors import WpeError
from wpe.model.codecs import FrameCodec, load_codec
from wpe.model.diffusion import SAMPLING_STEPS, Diffusion, ScheduleConfig
from wpe.model.dit import DiT
from wpe.model.presets import DiTConfig

CONFIG = "config.json"
LATEST = "latest.json"
FORMAT, VERSION = "wpe-world-model", 1


class CheckpointError(WpeError):
    """A run directory is missing, incomplete or does not fit the data."""


@dataclass(frozen=True)
class RunData:
    """What a run knows of the data it was trained on: frames, raw actions and their scaling."""

    height: int
    width: int
    action_dim: int  # raw per-step action dimension (before frame-skip concatenation)
    frame_skip: int  # dataset steps per world-model frame
    action_norm: ActionNormalizer
    fps: float | None = None  # dataset frames per second
    action_names: tuple[str, ...] = ()
    action_low: tuple[float, ...] | None = None  # the data's range: rollouts clip raw actions to it
    action_high: tuple[float, ...] | None = None
    camera: str | None = None
    render: dict[str, float | None] = field(default_factory=dict)  # `DatasetInfo.render`
    path: str | None = None  # the (first) training dataset on the machine that trained it; not exported
    paths: tuple[str, ...] = ()

    def check(self, info: Any, source: str | Path) -> None:
        """Refuse a dataset (its `DatasetInfo`) whose frames or actions do not fit this run."""
        for name in ("height", "width", "action_dim"):
            got, want = getattr(info, name), getattr(self, name)
            if got != want:
                raise CheckpointError(f"{source}: dataset {name} is {got}, but the run was trained with {want}")


@dataclass(frozen=True)
class RunConfig:
    """config.json of a run. ``train`` is the training recipe as training wrote it
    (`wpe.training.config.TrainConfig`), kept whole for resumes and provenance."""

    model: DiTConfig
    data: RunData
    schedule: ScheduleConfig = ScheduleConfig()
    train: dict[str, Any] = field(default_factory=dict)
    codec: str = "codec"  # the codec directory inside the run
    format: str = FORMAT
    version: int = VERSION

    @property
    def action_dropout(self) -> float:
        """Share of frame actions withheld in training: > 0 means the network also learned to
        predict without actions, which action guidance needs."""
        return float(self.train.get("action_dropout", 0.0))

    @property
    def sampling_steps(self) -> int:
        """Denoising steps per frame the network was trained to sample with: those of a distilled
        student (`wpe.training.distill`), else `SAMPLING_STEPS`."""
        return int(self.train.get("distill", {}).get("steps", SAMPLING_STEPS))

    def to_json(self) -> dict[str, Any]:
        """The JSON object of config.json (tuples as lists), its top-level keys in the order runs have
        always had."""
        out = json.loads(json.dumps(dataclasses.asdict(self)))
        return {k: out[k] for k in ("format", "version", "model", "schedule", "data", "codec", "train")}

    @classmethod
    def from_json(cls, raw: dict[str, Any], source: str | Path = "<config>") -> RunConfig:
        """A config as any version-1 run wrote it (older runs lack the newer optional keys)."""
        if raw.get("format", FORMAT) != FORMAT or raw.get("version", VERSION) != VERSION:
            raise CheckpointError(
                f"{source}: format {raw.get('format')!r} version {raw.get('version')!r}; "
                f"this wpe reads {FORMAT!r} version {VERSION}"
            )
        try:
            data = dict(raw["data"])
            data["action_norm"] = ActionNormalizer.from_json(data["action_norm"])
            for key in ("action_names", "action_low", "action_high", "paths"):
                if data.get(key) is not None:
                    data[key] = tuple(data[key])
            return cls(
                model=DiTConfig(**raw["model"]),
                data=RunData(**data),
                schedule=ScheduleConfig(**raw.get("schedule", {})),
                train=dict(raw.get("train", {})),
                codec=raw.get("codec", "codec"),
            )
        except KeyError as exc:
            raise CheckpointError(f"{source}: missing field {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:  # unknown or mistyped fields
            raise CheckpointError(f"{source}: {exc}") from None


def read_config(run: str | Path) -> RunConfig:
    path = Path(run) / CONFIG
    if not path.is_file():
        raise CheckpointError(f"{path}: not a world-model run (config.json missing)")
    return RunConfig.from_json(json.loads(path.read_text()), path)


def latest_checkpoint(run: str | Path) -> Path | None:
    run = Path(run)
    if not (run / LATEST).is_file():
        return None
    return run / json.loads((run / LATEST).read_text())["path"]


def latest_step(run: str | Path) -> int:
    """Step of the run's newest checkpoint (latest.json must exist)."""
    return int(json.loads((Path(run) / LATEST).read_text())["step"])


def load_weights(module: torch.nn.Module, path: Path) -> None:
    module.load_state_dict(load_file(str(path)))


@dataclass
class WorldModel:
    """What sampling needs from a run: the EMA network, codec, schedule and the run's config."""

    model: DiT
    codec: FrameCodec
    diffusion: Diffusion
    config: RunConfig
    step: int

    @property
    def normalizer(self) -> ActionNormalizer:
        return self.config.data.action_norm

    @property
    def frame_skip(self) -> int:
        return self.config.data.frame_skip

    @property
    def action_dim(self) -> int:
        """Raw per-step action dimension (before frame-skip concatenation)."""
        return self.config.data.action_dim


def load_world_model(run: str | Path, device: str | torch.device = "cpu", weights: str = "ema") -> WorldModel:
    """The run's newest checkpoint; ``weights`` "ema" (the default, what sampling should use)
    or "model" (the raw optimiser weights)."""
    if weights not in ("ema", "model"):
        raise CheckpointError(f"weights must be 'ema' or 'model', got {weights!r}")
    run = Path(run)
    cfg = read_config(run)
    ckpt = latest_checkpoint(run)
    if ckpt is None:
        raise CheckpointError(f"{run}: no checkpoint yet (latest.json missing)")
    model = DiT(cfg.model)
    if not (ckpt / f"{weights}.safetensors").is_file():
        have = sorted(p.stem for p in ckpt.glob("*.safetensors"))
        raise CheckpointError(
            f"{ckpt}: no {weights!r} weights (this checkpoint holds {have}; an exported run keeps only 'ema')"
        )
    load_weights(model, ckpt / f"{weights}.safetensors")
    return WorldModel(
        model=model.to(device).eval(),
        codec=load_codec(run / cfg.codec).to(device).eval(),
        diffusion=Diffusion(cfg.schedule),
        config=cfg,
        step=latest_step(run),
    )
