"""Importing WorldGym checkpoints: exact parity with the authors' harness, and clear refusals.

tests/data/worldgym/golden.safetensors was made once, outside this repository, by running the
WorldGym harness itself (github.com/world-gymnast/world-model-eval at da8ae79: its model.py,
diffusion.py and world_model.py unchanged, imported as a package with vae.py stubbed out; torch 2.13
CPU, einops 0.8.1, fp32 throughout). It holds:
- ``weights.*``: their DiT(in_channels=16, patch_size=2, dim=32, num_layers=2, num_heads=2,
  action_dim=10, max_frames=20, standard rotary on both axes), every parameter redrawn from
  N(0, 0.08) after construction with seed 0 (their init zeroes adaLN and the output layer);
- ``schedule.alphas_cumprod``: their Diffusion(1000 steps, 10 sampling steps);
- ``net.*``: one forward pass without cache on x (2, 20, 8, 8, 16 channels-last), per-frame levels t
  (random, with frames at 14, 0 and 999) and actions (2, 20, 10); ``v_pixel_spatial`` the same
  weights with their "pixel" spatial rotary;
- ``block.*``: their WorldModel.generate_chunk (built without __init__, identity VAE, chunk 1):
  19 clean context latents and one new frame from ``block.noise`` (the loop's only randn), 10 DDIM
  steps, cfg 1 and 3 (their null action on every frame), with their KV cache (``out_cfg*``) and
  without (``out_cfg*_uncached``). Their autocast(cuda, fp16) is disabled on a CPU, so fp32;
- ``pyramid.*``: their Diffusion.generate(n_context_frames=4, n_frames=7, horizon=3, cfg=1.0),
  uncached, pyramid schedule, with the noise it drew.
Their KV-cached loop differs from their uncached one (7.7e-4 at cfg 1 on these weights): its first
cached step attends without the causal mask, so the context's cached keys see the noisy new frame.
wpe reproduces the uncached, causal function, the one their training computes.
"""

import json
import logging
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import load_file

from wpe.cli.main import main
from wpe.data.actions import ActionNormalizer
from wpe.evaluation.evaluate import ACTIONS, rollout_file
from wpe.evaluation.store import ResultStore
from wpe.io import write_json
from wpe.model.diffusion import Diffusion, ScheduleConfig, sigmoid_alphas_cumprod
from wpe.model.dit import DiT
from wpe.model.presets import PAPER
from wpe.model.run import RunConfig, RunData, load_world_model
from wpe.model.worldgym import (
    WorldGymImport,
    WorldGymImportError,
    import_worldgym,
    infer_config,
    load_vae,
    read_checkpoint,
    their_key,
    to_wpe_state_dict,
)
from wpe.rollout.config import SamplerConfig
from wpe.rollout.sampler import Rollouts, WindowSampler

from ._helpers import tiny_autoencoder_kl

GOLDEN = load_file(Path(__file__).parents[1] / "data" / "worldgym" / "golden.safetensors")
STATE = {k.removeprefix("weights."): v for k, v in GOLDEN.items() if k.startswith("weights.")}
OPTIONS = WorldGymImport(heads=2, size=64, spatial_rope="standard", action_dropout=0.1)


def channels_first(x: torch.Tensor) -> torch.Tensor:
    """Their latents (B, T, H, W, C) as wpe's (B, T, C, H, W)."""
    return x.permute(0, 1, 4, 2, 3)


def imported(spatial_rope: str = "standard") -> DiT:
    config = infer_config(STATE, replace(OPTIONS, spatial_rope=spatial_rope), latent_size=8)
    model = DiT(config).eval()
    model.load_state_dict(to_wpe_state_dict(STATE, config))
    return model


@pytest.mark.parametrize("rope, key", [("standard", "net.v_standard"), ("pixel", "net.v_pixel_spatial")])
def test_the_imported_network_predicts_their_v(rope, key):
    with torch.no_grad():
        v = imported(rope)(channels_first(GOLDEN["net.x"]), GOLDEN["net.t"], GOLDEN["net.actions"])
    torch.testing.assert_close(v, channels_first(GOLDEN[key]), rtol=0, atol=1e-5)


def test_the_float32_schedule_is_theirs_bit_for_bit_and_the_default_is_unchanged():
    theirs = GOLDEN["schedule.alphas_cumprod"]
    assert torch.equal(sigmoid_alphas_cumprod(ScheduleConfig(precision="float32")).float(), theirs)
    default = sigmoid_alphas_cumprod()
    assert default.dtype == torch.float64 and not torch.equal(default.float(), theirs)  # wpe's own runs: float64
    torch.testing.assert_close(default.float(), theirs, rtol=0, atol=1e-6)


def sampler(model: DiT, **settings) -> WindowSampler:
    return WindowSampler(
        model, Diffusion(ScheduleConfig(precision="float32")), SamplerConfig(precision="fp32", **settings)
    )


@pytest.mark.parametrize("use_cache", [True, False])
@pytest.mark.parametrize("guidance, key", [(1.0, "block.out_cfg1_uncached"), (3.0, "block.out_cfg3_uncached")])
def test_a_sampled_block_is_theirs(use_cache, guidance, key):
    actions = GOLDEN["block.actions"]
    s = sampler(imported(), context=19, horizon=1, use_cache=use_cache, action_guidance=guidance)
    new, _ = s.block(
        channels_first(GOLDEN["block.context"]), actions[:, :19], actions[:, 19:], channels_first(GOLDEN["block.noise"])
    )
    torch.testing.assert_close(new, channels_first(GOLDEN[key]), rtol=0, atol=1e-4)
    # Their KV-cached loop is another function (see the module docstring), further off than the tolerance.
    assert (new - channels_first(GOLDEN[key.removesuffix("_uncached")])).abs().max() > 1e-4


@pytest.mark.parametrize("use_cache", [True, False])
def test_a_pyramid_block_of_three_frames_is_theirs(use_cache):
    actions = GOLDEN["pyramid.actions"]
    s = sampler(imported(), context=4, horizon=3, lag=1, use_cache=use_cache)
    context = channels_first(GOLDEN["pyramid.x"])[:, :4]
    new, _ = s.block(context, actions[:, :4], actions[:, 4:], channels_first(GOLDEN["pyramid.noise"]))
    torch.testing.assert_close(new, channels_first(GOLDEN["pyramid.out"]), rtol=0, atol=1e-4)


def test_guidance_on_an_imported_model_withholds_every_frames_action_and_refuses_the_rolling_cache():
    model = imported()
    assert model.config.null_action == (0.0,) * 9 + (1.0,) and model.config.action_dropout_scope == "clip"
    x, t, a = channels_first(GOLDEN["net.x"]), GOLDEN["net.t"], GOLDEN["net.actions"]
    with torch.no_grad():
        withheld = model(x, t, a, action_mask=torch.zeros(t.shape, dtype=torch.bool))
        null = model(x, t, torch.zeros_like(a).index_fill_(-1, torch.tensor([9]), 1.0))
    torch.testing.assert_close(withheld, null)  # "no action" is their null action, not a zero embedding
    with pytest.raises(ValueError, match="rolling cache.*action dropout per clip"):
        sampler(model, context=4, action_guidance=3.0, rolling_cache=True)


# --- the import command --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def vae_dir(tmp_path_factory) -> Path:
    """A random 16-channel, 8x SD3-shaped VAE saved as diffusers saves one."""
    root = tmp_path_factory.mktemp("sd3") / "stable-diffusion-3-medium-diffusers"
    tiny_autoencoder_kl((8, 8, 8, 8), latent_channels=16).save_pretrained(str(root / "vae"), safe_serialization=True)
    return root


def test_loading_their_vae_says_nothing_about_accelerate(vae_dir, caplog):
    with caplog.at_level(logging.INFO):
        load_vae(vae_dir)
    assert not [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]


def checkpoint(tmp_path: Path, state: dict, name: str = "tiny.pt") -> Path:
    path = tmp_path / name
    torch.save(state, path)
    return path


@pytest.fixture(scope="module")
def run(tmp_path_factory, vae_dir) -> Path:
    """The golden weights as a checkpoint with an 'ema' entry, imported through the CLI."""
    tmp = tmp_path_factory.mktemp("import")
    ckpt = checkpoint(tmp, {"ema": STATE, "step": torch.tensor(5)})
    argv = ["import-worldgym", str(ckpt), "--vae", str(vae_dir), "--out", str(tmp / "run"), "--heads", "2"]
    assert main([*argv, "--size", "64", "--spatial-rope", "standard", "--action-dropout", "0.1"]) == 0
    return tmp / "run"


def test_an_imported_run_loads_like_a_trained_one_and_predicts_their_v(run, capsys):
    wm = load_world_model(run)
    assert wm.config.schedule.precision == "float32" and wm.codec.shift is False
    assert wm.config.action_dropout == 0.1 and wm.config.data.action_dim == 10
    with torch.no_grad():
        v = wm.model(channels_first(GOLDEN["net.x"]), GOLDEN["net.t"], GOLDEN["net.actions"])
    torch.testing.assert_close(v, channels_first(GOLDEN["net.v_standard"]), rtol=0, atol=1e-5)
    frames = torch.randint(0, 256, (1, 2, 64, 64, 3), dtype=torch.uint8)
    assert wm.codec.encode(frames).shape == (1, 2, 16, 8, 8)

    assert main(["model-info", "--run", str(run)]) == 0
    out = capsys.readouterr().out
    assert "parameters        91,200" in out and "2 (spatial + temporal block each), width 32, heads 2" in out


def test_model_info_on_the_imported_full_size_config_is_the_papers_model(tmp_path, capsys):
    """Their released WorldModel's shape (16 layers, width 1024, 16 heads, 10-dim actions, 32x32x16
    latents), as a state dict of meta tensors: no memory, no download."""
    with torch.device("meta"):
        paper = DiT(replace(PAPER, action_dim=10))
    state = {their_key(k): v for k, v in paper.state_dict().items()}
    model = infer_config(state, WorldGymImport(heads=16, spatial_rope="standard"), latent_size=32)
    assert replace(model, null_action=None, action_dropout_scope="frame") == paper.config
    data = RunData(
        height=256, width=256, action_dim=10, frame_skip=1, action_norm=ActionNormalizer((0.0,) * 10, (1.0,) * 10)
    )
    write_json(tmp_path / "config.json", RunConfig(model=model, data=data).to_json())
    assert main(["model-info", "--run", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "parameters        607,928,384 (607.9M)" in out and "211.27 GFLOP per frame (window 20)" in out


@pytest.mark.parametrize("guidance, solver", [(1.0, "ddim"), (3.0, "ddim"), (1.0, "dpm2m"), (3.0, "dpm2m")])
def test_on_an_imported_run_cached_batched_rollouts_equal_uncached_single_ones(run, guidance, solver):
    """With the exact 10-step sampler and with the few-step solver (4 steps) alike."""
    wm = load_world_model(run)
    g = torch.Generator().manual_seed(7)
    starts, actions = torch.randn(3, 2, 16, 8, 8, generator=g), torch.randn(3, 9, 10, generator=g)

    def roll(batch: list[int], use_cache: bool) -> dict[int, torch.Tensor]:
        steps = {"ddim": 10, "dpm2m": 4}[solver]
        config = SamplerConfig(
            context=4, horizon=2, precision="fp32", use_cache=use_cache, action_guidance=guidance, solver=solver,
            ddim_steps=steps,
        )  # fmt: skip
        rollouts = Rollouts(WindowSampler.for_world_model(wm, config), 3)
        for i in batch:
            rollouts.reset(i, starts[i], actions[i, :2], seed=100 + i)
        return rollouts.advance({i: actions[i, 2:] for i in batch})

    together = roll([0, 1, 2], use_cache=True)
    for i in range(3):
        alone = roll([i], use_cache=False)[i]
        torch.testing.assert_close(together[i], alone, rtol=0, atol=1e-4)


def test_known_checkpoints_need_no_options_and_others_must_say_their_heads_and_rotary(tmp_path, vae_dir, capsys):
    known = checkpoint(tmp_path, STATE, "bridge_v2_ckpt.pt")
    cfg = import_worldgym(known, vae_dir, tmp_path / "bridge", WorldGymImport(heads=2, size=64))
    assert cfg.model.spatial_rope == "pixel" and cfg.train["action_dropout"] == 0.0
    with pytest.raises(WorldGymImportError, match="tiny.pt: not a checkpoint this import knows.*spatial rotary"):
        import_worldgym(checkpoint(tmp_path, STATE), vae_dir, tmp_path / "x", WorldGymImport(heads=2))
    with pytest.raises(WorldGymImportError, match="bridge: exists and is not empty"):
        import_worldgym(known, vae_dir, tmp_path / "bridge", WorldGymImport(heads=2, size=64))
    # The head count is not in the weights and a wrong one gives another network without an error,
    # so a checkpoint not known by name must say it, as it says its rotary.
    argv = ["import-worldgym", str(checkpoint(tmp_path, STATE)), "--vae", str(vae_dir), "--size", "64"]
    assert main([*argv, "--out", str(tmp_path / "y"), "--spatial-rope", "standard"]) == 2
    assert "give --heads: the attention heads it was trained with (not stored" in capsys.readouterr().err
    assert main([*argv, "--out", str(tmp_path / "y"), "--spatial-rope", "standard", "--heads", "2"]) == 0
    printed = capsys.readouterr().out
    assert "2 heads of width 16," in printed and "action dropout 0\n" in printed
    assert "--action-guidance" not in printed  # nothing to guide with: it never learned to predict without actions
    with pytest.raises(
        ValueError, match="use 1, or if its checkpoint .* import it again with wpe import-worldgym --action-dropout P"
    ):
        WindowSampler.for_world_model(load_world_model(tmp_path / "y"), SamplerConfig(action_guidance=2.0))
    # With known weights the known head count is the default: 16, which does not fit this tiny width.
    with pytest.raises(WorldGymImportError, match="head_dim 2 must be divisible by 4"):
        import_worldgym(known, vae_dir, tmp_path / "z", WorldGymImport(size=64))


def test_the_hint_after_an_import_with_action_dropout_names_action_guidance(run, tmp_path, vae_dir, capsys):
    argv = ["import-worldgym", str(checkpoint(tmp_path, STATE)), "--vae", str(vae_dir), "--size", "64", "--heads", "2"]
    assert main([*argv, "--out", str(tmp_path / "g"), "--spatial-rope", "standard", "--action-dropout", "0.1"]) == 0
    printed = capsys.readouterr().out
    assert "action dropout 0.1" in printed and "--action-guidance W (W > 1) samples with action guidance" in printed


def test_a_renamed_key_and_a_wrong_shape_are_named(tmp_path, vae_dir):
    state = dict(STATE)
    state["blocks.1.t_block.attn.qkv.weight"] = state.pop("blocks.1.t_block.attn.qkv_proj.weight")
    with pytest.raises(
        WorldGymImportError,
        match=r"unknown keys \['blocks.1.t_block.attn.qkv.weight'\], "
        r"missing keys \['blocks.1.t_block.attn.qkv_proj.weight'\]",
    ):
        import_worldgym(checkpoint(tmp_path, state), vae_dir, tmp_path / "a", OPTIONS)
    state = dict(STATE)
    state["blocks.0.s_block.ffwd.2.bias"] = torch.zeros(33)
    with pytest.raises(WorldGymImportError, match=r"blocks.0.s_block.ffwd.2.bias: \(33,\), expected \(32,\)"):
        import_worldgym(checkpoint(tmp_path, state), vae_dir, tmp_path / "b", OPTIONS)
    with pytest.raises(WorldGymImportError, match="dim 32 is not divisible by num_heads 3"):
        import_worldgym(
            checkpoint(tmp_path, STATE),
            vae_dir,
            tmp_path / "c",
            WorldGymImport(heads=3, size=64, spatial_rope="standard"),
        )
    assert not any(tmp_path.glob("[abc]*"))  # nothing half-written


class Payload:
    def __reduce__(self):
        return (print, ("pickle code ran",))


def test_a_checkpoint_is_read_as_tensors_only(tmp_path, capsys):
    with pytest.raises(WorldGymImportError, match="not a plain tensor checkpoint readable with torch.load"):
        read_checkpoint(checkpoint(tmp_path, {"ema": STATE, "hook": Payload()}, "evil.pt"))
    assert "pickle code ran" not in capsys.readouterr().out
    with pytest.raises(WorldGymImportError, match="expected a state dict .* got list"):
        read_checkpoint(checkpoint(tmp_path, [STATE["x_proj.bias"]], "list.pt"))
    with pytest.raises(WorldGymImportError, match="entries that are not named tensors: \\['step'\\]"):
        read_checkpoint(checkpoint(tmp_path, {**STATE, "step": 3}, "int.pt"))
    (tmp_path / "cut.pt").write_bytes(checkpoint(tmp_path, STATE, "whole.pt").read_bytes()[:1000])
    with pytest.raises(WorldGymImportError, match="cut.pt: not a plain tensor checkpoint"):
        read_checkpoint(tmp_path / "cut.pt")
    with pytest.raises(WorldGymImportError, match="missing.pt: no such checkpoint file"):
        read_checkpoint(tmp_path / "missing.pt")


# --- evaluating a Bridge policy in the imported model ----------------------------------------------


def test_a_bridge_policy_is_evaluated_in_the_imported_model_from_start_images(run, tmp_path):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "reward"))
    from reward_helpers import FakeVLM, serve

    for task, name, text in [
        ("carrot", "a", "put the carrot on the plate"),
        ("carrot", "b", "put the carrot on the plate"),
    ]:
        start_image(tmp_path / "tasks" / task, name, text)
    start_image(tmp_path / "tasks" / "sink" / "eggplant", "c", "put the eggplant in the pot")
    store = tmp_path / "results.db"
    argv = ["evaluate", "--env", f"worldmodel:{run}", "--starts", str(tmp_path / "tasks"), "--episodes", "3"]
    argv += ["--max-steps", "3", "--context", "19", "--horizon", "1", "--action-guidance", "3", "--precision", "fp32"]
    argv += ["--policy", "bridge():sweep:dim=0,amp=0.05,period=4", "--store", str(store)]
    with serve(FakeVLM()) as fake:
        assert main([*argv, "--reward", f"vlm[worldgym]:test-vlm@{fake.url}"]) == 0
        prompts = [fake.prompt(i) for i in range(len(fake.requests))]
        assert main([*argv, "--reward", f"vlm[worldgym]:test-vlm@{fake.url}"]) == 0  # resumes: nothing to run
        assert len(fake.requests) == len(prompts)
        # Judged again from the stored videos, against each start image's own instruction.
        rescore = ["rescore", "--store", str(store), "--reward", f"vlm[paper]:test-vlm@{fake.url}"]
        assert main([*rescore, "--from-reward", f"vlm[worldgym]:test-vlm@{fake.url}"]) == 0
        prompts += [fake.prompt(i) for i in range(len(prompts), len(fake.requests))]
    with ResultStore(store, readonly=True) as s:
        rows = s.results(reward=f"vlm[worldgym]:test-vlm@{fake.url}")
        assert len(s.results(reward=f"vlm[paper]:test-vlm@{fake.url}")) == 6
    assert sorted((r.key.task, r.key.seed) for r in rows) == [
        (t, 1000 + i) for t in ("carrot", "sink/eggplant") for i in range(3)
    ]
    assert all(r.status == "ok" and r.success is not None for r in rows)
    assert len(prompts) == 12  # 6 episodes, each judged twice
    assert sum("put the carrot on the plate" in p for p in prompts) == 6
    assert sum("put the eggplant in the pot" in p for p in prompts) == 6
    actions = np.load(store.parent / rollout_file(rows[0].key, 0, ACTIONS, store.parent))["actions"]
    assert actions.shape == (3, 10) and (actions[:, 7:] == 0).all() and set(actions[:, 6]) == {1.0}  # bridge() ran


def start_image(folder: Path, name: str, instruction: str) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    pixels = np.random.default_rng(len(name)).integers(0, 256, (80, 60, 3), dtype=np.uint8)  # resized to 64x64
    Image.fromarray(pixels).save(folder / f"{name}.png")
    (folder / f"{name}.json").write_text(json.dumps({"instruction": instruction}))
