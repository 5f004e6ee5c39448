"""`wpe import-worldgym`: the paper authors' released world model as a wpe run."""

from __future__ import annotations

import argparse

from wpe.cli.args import config_from_args
from wpe.model.rope import SPATIAL_ROPES
from wpe.model.worldgym import KNOWN_CHECKPOINTS, WorldGymImport


def register(sub: argparse._SubParsersAction) -> None:
    d = WorldGymImport()  # every default is the import's
    p = sub.add_parser(
        "import-worldgym",
        help="import a WorldGym checkpoint (world-gymnast/world-model-eval) and its SD3 VAE as a wpe run",
        description="Read a WorldGym DiT checkpoint (tensors only, torch.load weights_only) and write a wpe run "
        f"every command loads. Known checkpoints: {', '.join(sorted(KNOWN_CHECKPOINTS))}.",
    )
    p.add_argument("checkpoint", help="the .pt file (a state dict, or a dict with an 'ema' state dict)")
    p.add_argument("--vae", required=True, help="local diffusers SD3 VAE directory (or a pipeline directory with vae/)")
    p.add_argument("--out", required=True, help="run directory to write (must not exist)")
    p.add_argument(
        "--heads", type=int, help="attention heads (not stored in the weights; default: the known checkpoint's)"
    )
    p.add_argument("--window", type=int, default=d.window, help="frames the model was trained on")
    p.add_argument("--size", type=int, default=d.size, help="frame height and width in pixels")
    p.add_argument(
        "--spatial-rope", choices=SPATIAL_ROPES, help="spatial rotary kind (default: the known checkpoint's)"
    )
    p.add_argument("--action-dropout", type=float, help="share of clips trained without actions (default: known)")
    p.add_argument("--fps", type=float, help="frames per second of the model's data, for videos")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from wpe.model.worldgym import import_worldgym

    cfg = import_worldgym(args.checkpoint, args.vae, args.out, config_from_args(WorldGymImport, args))
    m = cfg.model
    print(
        f"imported {args.checkpoint} to {args.out}: {m.depth} layers, width {m.dim}, {m.num_heads} heads of width "
        f"{m.dim // m.num_heads}, {m.action_dim}-dim actions, {m.max_frames}-frame window, spatial rotary "
        f"{m.spatial_rope}, action dropout {cfg.action_dropout:g}"
    )
    guidance = cfg.train["action_guidance"]
    print(
        f"to sample as their harness does: --context {m.max_frames - 1} --horizon 1"
        + (f" --action-guidance {guidance:g}" if guidance != 1 else "")
    )
    if cfg.action_dropout and guidance == 1:
        print(
            "it learned to predict without actions, so --action-guidance W (W > 1) samples with action guidance "
            f"(their runners use {max(k.action_guidance for k in KNOWN_CHECKPOINTS.values()):g} with the released "
            "checkpoint trained with action dropout)"
        )
    return 0
