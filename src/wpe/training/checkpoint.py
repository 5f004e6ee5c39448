"""World-model run directories: config, codec, checkpoints; written atomically, loaded safely.

    RUN/config.json                 model, schedule, data (resolution, actions, frame skip), codec
    RUN/codec/                      a copy of the frame codec, so the run is self-contained
    RUN/checkpoints/step-NNNNNNNN/  ema.safetensors (sampling weights), model.safetensors,
                                    state.pt (optimizer, step, RNG; torch.load weights_only=True)
    RUN/latest.json                 which checkpoint is newest; replaced atomically after it is complete

A checkpoint directory is complete before latest.json points at it, so a kill at any time
leaves the previous checkpoint usable. Older checkpoints beyond ``keep`` are removed.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from wpe.errors import WpeError
from wpe.io import atomic_path, write_json
from wpe.model.codecs import FrameCodec, load_codec
from wpe.model.diffusion import Diffusion, ScheduleConfig
from wpe.model.dit import DiT
from wpe.model.presets import DiTConfig
from wpe.training.clips import ActionNormalizer

CONFIG = "config.json"
LATEST = "latest.json"


class CheckpointError(WpeError):
    """A run directory is missing, incomplete or does not fit the data."""


def _tensors(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}


def save_checkpoint(run: Path, step: int, model: torch.nn.Module, ema: torch.nn.Module, state: dict, keep: int = 2) -> Path:
    ckpt = run / "checkpoints" / f"step-{step:08d}"
    ckpt.mkdir(parents=True, exist_ok=True)
    for name, module in (("model", model), ("ema", ema)):
        with atomic_path(ckpt / f"{name}.safetensors") as tmp:
            save_file(_tensors(module), str(tmp))
    with atomic_path(ckpt / "state.pt") as tmp:
        torch.save(state, tmp)
    write_json(run / LATEST, {"step": step, "path": str(ckpt.relative_to(run))})
    for old in sorted((run / "checkpoints").glob("step-*"))[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return ckpt


def latest_checkpoint(run: Path) -> Path | None:
    if not (run / LATEST).is_file():
        return None
    return run / json.loads((run / LATEST).read_text())["path"]


def latest_step(run: Path) -> int:
    """Step of the run's newest checkpoint (latest.json must exist)."""
    return int(json.loads((Path(run) / LATEST).read_text())["step"])


def load_state(ckpt: Path) -> dict:
    return torch.load(ckpt / "state.pt", weights_only=True, map_location="cpu")


def load_weights(module: torch.nn.Module, path: Path) -> None:
    module.load_state_dict(load_file(str(path)))


def read_config(run: Path) -> dict:
    path = Path(run) / CONFIG
    if not path.is_file():
        raise CheckpointError(f"{path}: not a world-model run (config.json missing)")
    return json.loads(path.read_text())


@dataclass
class WorldModel:
    """What sampling needs from a run: the EMA network, codec, schedule and action handling."""

    model: DiT
    codec: FrameCodec
    diffusion: Diffusion
    normalizer: ActionNormalizer
    frame_skip: int
    config: dict
    step: int

    @property
    def action_dim(self) -> int:
        """Raw per-step action dimension (before frame-skip concatenation)."""
        return int(self.config["data"]["action_dim"])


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
    model = DiT(DiTConfig(**cfg["model"]))
    if not (ckpt / f"{weights}.safetensors").is_file():
        have = sorted(p.stem for p in ckpt.glob("*.safetensors"))
        raise CheckpointError(f"{ckpt}: no {weights!r} weights (this checkpoint holds {have}; an exported run "
                              "keeps only 'ema')")
    load_weights(model, ckpt / f"{weights}.safetensors")
    data = cfg["data"]
    return WorldModel(
        model=model.to(device).eval(),
        codec=load_codec(run / "codec").to(device).eval(),
        diffusion=Diffusion(ScheduleConfig(**cfg["schedule"])),
        normalizer=ActionNormalizer(tuple(data["action_norm"]["mean"]), tuple(data["action_norm"]["std"])),
        frame_skip=int(data["frame_skip"]),
        config=cfg,
        step=latest_step(run),
    )


def export_run(run: str | Path, out: str | Path, dtype: str = "bf16") -> Path:
    """A run reduced to what sampling needs, to ship or share: config, codec and the newest EMA
    weights (stored in ``dtype``; loading casts them back to the model's fp32). ``load_world_model``
    reads it like any run."""
    if dtype not in ("bf16", "fp32"):
        raise CheckpointError(f"export dtype must be 'bf16' or 'fp32', got {dtype!r}")
    run, out = Path(run), Path(out)
    cfg = read_config(run)
    ckpt = latest_checkpoint(run)
    if ckpt is None:
        raise CheckpointError(f"{run}: no checkpoint yet (latest.json missing)")
    step = latest_step(run)
    cast = torch.bfloat16 if dtype == "bf16" else torch.float32
    tensors = {k: v.to(cast) if v.is_floating_point() else v for k, v in load_file(str(ckpt / "ema.safetensors")).items()}
    # This machine's data paths mean nothing where the export goes (episode-id resets need dataset=).
    cfg["data"] = {k: v for k, v in cfg["data"].items() if k not in ("path", "paths")}
    cfg["train"] = {**cfg.get("train", {}), "steps": step}
    # Built beside the target and swapped in, so no stale files of an earlier export remain.
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(run / "codec", tmp / "codec")
    dst = tmp / "checkpoints" / f"step-{step:08d}"
    dst.mkdir(parents=True)
    save_file(tensors, str(dst / "ema.safetensors"), metadata={"dtype": dtype})
    write_json(tmp / CONFIG, cfg)
    write_json(tmp / LATEST, {"step": step, "path": str(dst.relative_to(tmp))})
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return out
