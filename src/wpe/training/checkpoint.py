"""Writing world-model runs: atomic checkpoints with the training state, and exports to ship.

The run layout is `wpe.model.run`'s; training adds RUN/checkpoints/step-NNNNNNNN/state.pt
(optimizer, step, RNG; read with torch.load weights_only=True). A checkpoint directory is
complete before latest.json points at it, so a kill at any time leaves the previous checkpoint
usable. Older checkpoints beyond ``keep`` are removed.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from wpe.io import atomic_path, write_json
from wpe.model.run import CONFIG, LATEST, CheckpointError, latest_checkpoint, latest_step, read_config


def _tensors(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}


def save_checkpoint(
    run: Path, step: int, model: torch.nn.Module, ema: torch.nn.Module, state: dict, keep: int = 2
) -> Path:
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


def load_state(ckpt: Path) -> dict:
    return torch.load(ckpt / "state.pt", weights_only=True, map_location="cpu")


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
    ema = load_file(str(ckpt / "ema.safetensors"))
    tensors = {k: v.to(cast) if v.is_floating_point() else v for k, v in ema.items()}
    # This machine's data paths mean nothing where the export goes (episode-id resets need dataset=).
    cfg = dataclasses.replace(
        cfg, data=dataclasses.replace(cfg.data, path=None, paths=()), train={**cfg.train, "steps": step}
    )
    # Built beside the target and swapped in, so no stale files of an earlier export remain.
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(run / cfg.codec, tmp / cfg.codec)
    dst = tmp / "checkpoints" / f"step-{step:08d}"
    dst.mkdir(parents=True)
    save_file(tensors, str(dst / "ema.safetensors"), metadata={"dtype": dtype})
    write_json(tmp / CONFIG, cfg.to_json())
    write_json(tmp / LATEST, {"step": step, "path": str(dst.relative_to(tmp))})
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return out
