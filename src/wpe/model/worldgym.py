"""Import a WorldGym world model (the paper authors' harness, world-gymnast/world-model-eval) as a wpe run.

Their DiT and wpe's compute the same function up to parameter names and two fixed channel orders,
which the import maps instead of adding architecture options:
- rotary pairs: theirs rotate adjacent channels (2i, 2i+1) of a head, wpe's (i, i + d/2), at the
  same frequencies. Permuting the q and k rows of the bias-free qkv projection the same way leaves
  every attention score, and so the network, unchanged;
- patch values: their final linear writes a patch as (row, column, channel), wpe's as
  (channel, row, column).
What is not a permutation is a config option that defaults to wpe's own behaviour: their "pixel"
spatial rotary (`DiTConfig.spatial_rope`), their null action (zeros with the last component 1)
and clip-wise action dropout (`DiTConfig.null_action`, `action_dropout_scope`), the float32
rounding of their schedule (`ScheduleConfig.precision`), and their SD3 VAE latents without the
shift (`DiffusersVAE(shift=False)`). Their stabilisation level (14), DDIM levels (-1, 99, ..., 999),
pyramid schedule and guidance rule ((1 - w) v_null + w v_cond) are wpe's defaults already.

Their actions enter the network raw (the normaliser is the identity) and a frame's action is the
one that led to it, as in wpe; a 7-dim Bridge policy action maps onto their 10 dims with the
``bridge`` policy wrapper (`wpe.policies.wrappers`).

The checkpoint is read with ``torch.load(weights_only=True)``: tensors only, never pickled code.
"""

from __future__ import annotations

import dataclasses
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import save_file
from torch import Tensor

from wpe.data.actions import ActionNormalizer
from wpe.errors import WpeError
from wpe.io import write_json
from wpe.model.codecs import DiffusersVAE
from wpe.model.diffusion import ScheduleConfig
from wpe.model.dit import DiT
from wpe.model.presets import DiTConfig
from wpe.model.rope import SPATIAL_ROPES
from wpe.model.run import CONFIG, LATEST, RunConfig, RunData


class WorldGymImportError(WpeError):
    """A checkpoint that is not a WorldGym DiT state dict, or does not fit the options given."""


@dataclass(frozen=True)
class KnownCheckpoint:
    """What the harness's runners (run_openvla.py and the others) set for a released checkpoint."""

    spatial_rope: str
    action_dropout: float  # share of training clips whose actions were withheld
    action_guidance: float  # the guidance weight the runners use
    heads: int = 16  # their WorldModel's


KNOWN_CHECKPOINTS = {
    "mixed_openx_9robots_20frames_0p1actiondropout_580ksteps.pt": KnownCheckpoint("standard", 0.1, 3.0),
    "bridge_v2_ckpt.pt": KnownCheckpoint("pixel", 0.0, 1.0),
}


@dataclass(frozen=True)
class WorldGymImport:
    """What a checkpoint does not say about itself. Defaults: their `WorldModel` (a 20-frame window,
    256x256 frames); ``heads``, ``spatial_rope`` and ``action_dropout`` None take the values of a
    known checkpoint (`KNOWN_CHECKPOINTS`, by file name); heads and the rotary must be given for any
    other, since a wrong head count gives another network from the same weights with no error."""

    heads: int | None = None
    window: int = 20  # frames the model was trained on
    size: int = 256  # frame height and width in pixels
    spatial_rope: str | None = None
    action_dropout: float | None = None
    fps: float | None = None  # the data's frames per second, for videos (their Bridge videos: 20)

    def resolved(self, name: str) -> tuple[WorldGymImport, float]:
        """These options with every None filled in for the checkpoint file ``name``, and the guidance
        weight their runners use with it (1 for a checkpoint this import does not know)."""
        known = KNOWN_CHECKPOINTS.get(name)
        if known is None and (missing := [f"--{f}" for f in ("heads", "spatial_rope") if getattr(self, f) is None]):
            raise WorldGymImportError(
                f"{name}: not a checkpoint this import knows ({sorted(KNOWN_CHECKPOINTS)}): give "
                f"{' and '.join(m.replace('_', '-') for m in missing)}: the attention heads it was trained with "
                f"(not stored in the weights) and its spatial rotary kind ({'/'.join(SPATIAL_ROPES)}; their "
                "WorldModel's use_pixel_rope)"
            )
        rope = self.spatial_rope or known.spatial_rope
        if rope not in SPATIAL_ROPES:
            raise WorldGymImportError(f"spatial rotary {rope!r} is not one of {list(SPATIAL_ROPES)}")
        dropout = self.action_dropout if self.action_dropout is not None else (known.action_dropout if known else 0.0)
        heads = self.heads if self.heads is not None else known.heads
        options = dataclasses.replace(self, heads=heads, spatial_rope=rope, action_dropout=dropout)
        return options, known.action_guidance if known else 1.0


# --- reading and mapping the state dict ----------------------------------------------------------


def read_checkpoint(path: str | Path) -> dict[str, Tensor]:
    """The state dict of a WorldGym checkpoint: a plain state dict, or a dict with an ``ema`` entry
    holding one (their `WorldModel` loads the EMA weights when present)."""
    path = Path(path)
    if not path.is_file():
        raise WorldGymImportError(f"{path}: no such checkpoint file")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as e:  # weights_only refuses pickled code; a truncated or foreign file fails to parse
        raise WorldGymImportError(
            f"{path}: not a plain tensor checkpoint readable with torch.load(weights_only=True): "
            f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
        ) from None
    state = raw.get("ema", raw) if isinstance(raw, dict) else raw
    if not isinstance(state, dict) or not state:
        raise WorldGymImportError(
            f"{path}: expected a state dict (name -> tensor) or a dict with an 'ema' state dict, "
            f"got {type(raw).__name__}"
        )
    bad = sorted(str(k) for k, v in state.items() if not isinstance(k, str) or not isinstance(v, Tensor))
    if bad:
        raise WorldGymImportError(f"{path}: entries that are not named tensors: {bad[:5]}")
    return state


_BLOCK_PARTS = (("attn.qkv.", "attn.qkv_proj."), ("attn.proj.", "attn.out_proj."), ("mlp.", "ffwd."))
_TOP_LEVEL = {"patch_embed": "x_proj", "action_embed": "action_embedder"}


def their_key(key: str) -> str:
    """The WorldGym name of wpe's parameter ``key``: wpe's block 2i is their layer i's spatial
    block, block 2i + 1 its temporal block."""
    head, _, rest = key.partition(".")
    if head != "blocks":
        return f"{_TOP_LEVEL.get(head, head)}.{rest}"
    index, _, rest = rest.partition(".")
    for ours, theirs in _BLOCK_PARTS:
        if rest.startswith(ours):
            rest = theirs + rest[len(ours) :]
    i = int(index)
    return f"blocks.{i // 2}.{'t_block' if i % 2 else 's_block'}.{rest}"


def infer_config(state: dict[str, Tensor], options: WorldGymImport, latent_size: int) -> DiTConfig:
    """wpe's `DiTConfig` of the WorldGym network whose weights are ``state``: widths, depth and patch
    from the tensor shapes, the rest from ``options`` (`WorldGymImport.resolved`)."""
    for key in ("x_proj.weight", "action_embedder.weight", "blocks.0.s_block.ffwd.0.weight"):
        if key not in state:
            raise WorldGymImportError(f"missing key {key!r}: not a WorldGym DiT state dict")
    dim, in_channels, patch, _ = state["x_proj.weight"].shape
    action_dim = state["action_embedder.weight"].shape[1]
    depth = 1 + max(int(m.group(1)) for k in state if (m := re.match(r"blocks\.(\d+)\.", k)))
    try:
        return DiTConfig(
            in_channels=in_channels,
            latent_size=latent_size,
            patch_size=patch,
            dim=dim,
            depth=depth,
            num_heads=options.heads,
            mlp_ratio=state["blocks.0.s_block.ffwd.0.weight"].shape[0] / dim,
            action_dim=action_dim,
            max_frames=options.window,
            spatial_rope=options.spatial_rope,
            null_action=(0.0,) * (action_dim - 1) + (1.0,),  # their get_null_cond
            action_dropout_scope="clip",  # their get_cond drops a clip's actions together
        )
    except ValueError as e:
        raise WorldGymImportError(f"the checkpoint's shapes with the options given: {e}") from None


def rotary_order(head_dim: int) -> Tensor:
    """wpe channel i of a head is their channel order[i]: wpe pairs (i, i + d/2) are their (2i, 2i + 1)."""
    return torch.cat([torch.arange(0, head_dim, 2), torch.arange(1, head_dim, 2)])


def to_wpe_state_dict(state: dict[str, Tensor], config: DiTConfig) -> dict[str, Tensor]:
    """wpe's state dict for ``config`` from their ``state``; refuses unknown and missing keys and
    wrong shapes, naming them."""
    with torch.device("meta"):
        expected = {k: v.shape for k, v in DiT(config).state_dict().items()}
    names = {their_key(k): k for k in expected}
    unknown, missing = sorted(set(state) - set(names)), sorted(set(names) - set(state))
    if unknown or missing:
        raise WorldGymImportError(
            "the checkpoint does not match a WorldGym DiT of "
            f"{config.depth} layers: unknown keys {unknown or 'none'}, missing keys {missing or 'none'}"
        )
    wrong = [
        f"{theirs}: {tuple(state[theirs].shape)}, expected {tuple(expected[ours])}"
        for theirs, ours in names.items()
        if state[theirs].shape != expected[ours]
    ]
    if wrong:
        raise WorldGymImportError(f"wrong shapes (with {config.num_heads} heads): {'; '.join(wrong)}")

    out = {ours: state[theirs] for theirs, ours in names.items()}
    order = rotary_order(config.head_dim)
    d, h = config.dim, config.num_heads
    for i in range(2 * config.depth):
        key = f"blocks.{i}.attn.qkv.weight"
        q, k, v = out[key].view(3, h, config.head_dim, d).unbind(0)
        out[key] = torch.stack([q[:, order], k[:, order], v]).reshape(3 * d, d)
    p, c = config.patch_size, config.in_channels
    w, b = out["final_layer.linear.weight"], out["final_layer.linear.bias"]
    out["final_layer.linear.weight"] = w.view(p, p, c, d).permute(2, 0, 1, 3).reshape(-1, d)
    out["final_layer.linear.bias"] = b.view(p, p, c).permute(2, 0, 1).reshape(-1)
    return {k: v.contiguous() for k, v in out.items()}


# --- writing the run ---------------------------------------------------------------------------------


def load_vae(directory: str | Path) -> DiffusersVAE:
    """Their SD3 VAE from a local diffusers directory (the VAE itself, or a pipeline directory with a
    ``vae`` subfolder, as stabilityai/stable-diffusion-3-medium-diffusers), normalised as theirs."""
    directory = Path(directory)
    subfolder = "vae" if (directory / "vae" / "config.json").is_file() else None
    return DiffusersVAE.from_pretrained(directory, subfolder=subfolder, shift=False)


def import_worldgym(
    checkpoint: str | Path, vae: str | Path, out: str | Path, options: WorldGymImport = WorldGymImport()
) -> RunConfig:
    """Write the WorldGym ``checkpoint`` with its ``vae`` as the wpe run ``out`` (which must not
    exist yet): config.json, codec/ (a copy of the VAE), checkpoints/step-00000000/ema.safetensors
    and latest.json, built beside ``out`` and renamed into place when complete."""
    checkpoint, out = Path(checkpoint), Path(out)
    if out.exists() and any(out.iterdir()):
        raise WorldGymImportError(f"{out}: exists and is not empty; choose a new run directory")
    options, guidance = options.resolved(checkpoint.name)
    codec = load_vae(vae)
    if options.size % codec.downsample:
        raise WorldGymImportError(
            f"frame size {options.size} is not divisible by the VAE's downsampling {codec.downsample}"
        )
    state = read_checkpoint(checkpoint)
    model = infer_config(state, options, options.size // codec.downsample)
    if model.in_channels != codec.channels:
        raise WorldGymImportError(
            f"the checkpoint takes {model.in_channels}-channel latents, the VAE at {vae} makes {codec.channels}"
        )
    weights = to_wpe_state_dict(state, model)
    a = model.action_dim
    config = RunConfig(
        model=model,
        data=RunData(
            height=options.size,
            width=options.size,
            action_dim=a,
            frame_skip=1,
            action_norm=ActionNormalizer((0.0,) * a, (1.0,) * a),  # their actions enter the network raw
            fps=options.fps,
        ),
        schedule=ScheduleConfig(precision="float32"),
        train={
            "source": "worldgym",
            "checkpoint": checkpoint.name,
            "action_dropout": options.action_dropout,
            "action_guidance": guidance,
            "options": dataclasses.asdict(options),
        },
    )
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    codec.save(tmp / config.codec)
    ckpt = tmp / "checkpoints" / "step-00000000"
    ckpt.mkdir(parents=True)
    save_file(weights, str(ckpt / "ema.safetensors"), metadata={"source": f"worldgym:{checkpoint.name}"})
    write_json(tmp / CONFIG, config.to_json())
    write_json(tmp / LATEST, {"step": 0, "path": str(ckpt.relative_to(tmp))})
    if out.exists():
        out.rmdir()
    tmp.rename(out)
    return config
