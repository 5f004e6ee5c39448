"""`wpe fidelity` and `wpe study context-horizon|sweep|action-encoding|data-size`: how faithfully a
world-model run follows actions, how to feed actions in, and how much data it takes."""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, replace
from pathlib import Path

from wpe.cli.args import add_device_arg, add_sampler_args, comma_list, config_from_args, sampler_config
from wpe.model.diffusion import SAMPLING_STEPS
from wpe.rollout.config import OPEN_LOOP, SamplerConfig
from wpe.studies.action_encoding import SCORING
from wpe.training.config import TrainConfig


def register(sub: argparse._SubParsersAction) -> None:
    run, data = _shared_parents()
    _register_fidelity(sub, run, data)
    _register_replay(sub)
    s = sub.add_parser("study", help="world-model studies: context-horizon grid, action sweeps")
    studies = s.add_subparsers(dest="study", required=True, metavar="STUDY")
    _register_context_horizon(studies, run, data)
    _register_sweep(studies, run)
    _register_action_encoding(studies)
    _register_data_size(studies)


def _shared_parents() -> tuple[argparse.ArgumentParser, argparse.ArgumentParser]:
    """The flags naming a run, and those picking its held-out episodes."""
    run = argparse.ArgumentParser(add_help=False)
    run.add_argument("--run", required=True, help="world-model run directory")
    run.add_argument("--weights", choices=["ema", "model"], default="ema")
    add_device_arg(run)
    data = argparse.ArgumentParser(add_help=False)
    data.add_argument("--data", required=True, help="dataset the episodes come from (same resolution and actions)")
    data.add_argument("--split", default="test")
    data.add_argument("--episodes-per-task", type=int, default=4)
    data.add_argument(
        "--masks-dir",
        help="segmentation masks for real data: one <episode id>.npz per episode "
        "holding 'masks', ints (T, H, W): 0 background, 1 robot, 2 object",
    )
    return run, data


def _register_fidelity(
    sub: argparse._SubParsersAction, run: argparse.ArgumentParser, data: argparse.ArgumentParser
) -> None:
    p = sub.add_parser(
        "fidelity",
        parents=[run, data],
        help="open-loop rollouts of held-out episodes vs the truth; "
        "--context: the true frames each rollout starts from",
    )
    p.add_argument("--frames", type=int, default=32, help="frames generated open-loop")
    add_sampler_args(p.add_argument_group("sampling"), OPEN_LOOP)
    p.add_argument(
        "--sim-reference",
        action="store_true",
        help="Meta-World data: replay the swapped actions in the simulator, for what a perfect or a "
        "fully action-following model would score (wpe.studies.swap_reference)",
    )
    p.add_argument("--videos", type=int, default=4, help="write true | generated | difference videos of N episodes")
    p.add_argument(
        "--lpips",
        action="store_true",
        help="also LPIPS (AlexNet), from local weights in $TORCH_HOME/hub/checkpoints (see wpe.studies.lpips)",
    )
    p.add_argument("--out", help="output directory (default RUN/fidelity)")
    p.set_defaults(func=run_fidelity)


def _register_replay(sub: argparse._SubParsersAction) -> None:
    g = sub.add_parser(
        "replay",
        help="world-model videos of recorded episodes under their actions, as a labelled "
        "dataset (validate a reward on them: the paper's WPE accuracy)",
    )
    g.add_argument("--run", required=True, help="world-model run directory")
    g.add_argument("--data", required=True, help="labelled dataset to replay")
    g.add_argument("--split", default="test")
    g.add_argument("--episodes-per-task", type=int, default=None, help="at most this many episodes per task")
    g.add_argument("--batch-size", type=int, default=8)
    g.add_argument("--out", required=True, help="native dataset to write (resumable)")
    add_device_arg(g)
    add_sampler_args(g.add_argument_group("sampling"))
    g.set_defaults(func=run_replay)


def _register_context_horizon(
    ssub: argparse._SubParsersAction, run: argparse.ArgumentParser, data: argparse.ArgumentParser
) -> None:
    ch = ssub.add_parser("context-horizon", parents=[run, data], help="open-loop error per context c and horizon h")
    ch.add_argument("--contexts", type=comma_list(int), default=(1, 2, 4))
    ch.add_argument("--horizons", type=comma_list(int), default=(1, 2, 4))
    ch.add_argument("--frames", type=int, default=16, help="frames generated open-loop per cell")
    ch.add_argument("--out", required=True, help="output directory")
    add_sampler_args(ch.add_argument_group("sampling"), OPEN_LOOP, exclude=("context", "horizon"))
    ch.set_defaults(func=run_context_horizon)


def _register_sweep(ssub: argparse._SubParsersAction, run: argparse.ArgumentParser) -> None:
    sw = ssub.add_parser("sweep", parents=[run], help="drive each action dim both ways: world model vs Meta-World")
    sw.add_argument("--task", default="reach-v3")
    sw.add_argument("--seeds", type=comma_list(int), default=(0, 1), help="simulator seeds of the start frames")
    sw.add_argument("--amplitude", type=float, default=1.0, help="action value of each sweep (raw units)")
    sw.add_argument("--frames", type=int, default=8, help="world-model frames per sweep")
    sw.add_argument("--out", required=True, help="output directory")
    add_sampler_args(sw.add_argument_group("sampling"))
    sw.set_defaults(func=run_sweep)


def _register_action_encoding(ssub: argparse._SubParsersAction) -> None:
    ae = ssub.add_parser(
        "action-encoding",
        help="gridworld: train a small model per action encoding (linear, "
        "bins, digits) and n squares, score square positions",
    )
    ae.add_argument("--squares", type=comma_list(int), default=(1, 3), help="numbers of squares n")
    ae.add_argument("--encodings", type=comma_list(str), default=("linear", "bins", "digits"))
    ae.add_argument("--episodes", type=int, default=40, help="scenes per (policy, noise); every 5th is a test scene")
    ae.add_argument("--max-steps", type=int, default=30, help="steps per episode")
    ae.add_argument(
        "--noise",
        type=comma_list(float),
        default=(0.3, 1.0),
        help="expert action-noise sigmas (a random-policy set is added)",
    )
    ae.add_argument("--resolution", type=int, default=64, help="frame size, pixels")
    ae.add_argument("--steps", type=int, default=800, help="training steps per model")
    ae.add_argument("--batch-size", type=int, default=16)
    ae.add_argument("--clip-length", type=int, default=4, help="world-model frames per training clip (the window)")
    ae.add_argument("--dim", type=int, default=128)
    ae.add_argument("--depth", type=int, default=2, help="layers (spatial + temporal block each)")
    ae.add_argument("--num-heads", type=int, default=4)
    ae.add_argument("--patch-size", type=int, default=8, help="pixels per patch side (64 px / 8: 64 tokens)")
    ae.add_argument("--lr", type=float, default=5e-4)
    ae.add_argument("--warmup-steps", type=int, default=100)
    ae.add_argument("--action-bins", type=int, default=21, help="bins: bins per action dim")
    ae.add_argument(
        "--action-range",
        type=float,
        default=3.0,
        help="bins, digits: normalised actions are clipped to [-range, range]",
    )
    ae.add_argument("--action-decimals", type=int, default=2, help="digits: decimals per value")
    ae.add_argument("--frames", type=int, default=20, help="frames generated open-loop per test episode")
    ae.add_argument("--test-episodes", type=int, default=16, help="at most, per dataset (expert, random) and n")
    ae.add_argument("--precision", choices=["bf16", "fp32"], default="bf16")
    ae.add_argument("--workers", type=int, default=2, help="collection worker processes")
    ae.add_argument("--seed", type=int, default=0)
    add_device_arg(ae)
    ae.add_argument("--out", required=True, help="output directory: data, runs and the report (re-running resumes)")
    # --precision is the training's; the scoring sampler takes it too
    add_sampler_args(ae.add_argument_group("scoring"), SCORING, exclude=("precision",))
    ae.set_defaults(func=run_action_encoding)


def _register_data_size(ssub: argparse._SubParsersAction) -> None:
    ds = ssub.add_parser(
        "data-size",
        help="one training recipe on fractions of a dataset, scored on the same held-out episodes (Table 2)",
    )
    ds.add_argument("--data", required=True, help="dataset with train and test splits")
    ds.add_argument("--codec", required=True, help="codec directory (from train-codec), shared by every run")
    ds.add_argument(
        "--fractions", type=comma_list(float), default=(0.1, 1.0), help="shares of each task's training episodes"
    )
    ds.add_argument("--preset", default="cpu")
    ds.add_argument("--model", default="{}", help="JSON overrides of the preset, e.g. '{\"dim\": 192}'")
    ds.add_argument("--steps", type=int, default=1500, help="training steps of every run")
    ds.add_argument("--batch-size", type=int, default=8)
    ds.add_argument("--clip-length", type=int, help="frames per training clip (default: the preset's window)")
    ds.add_argument("--frame-skip", type=int, default=1, help="dataset steps per world-model frame")
    ds.add_argument("--lr", type=float, default=TrainConfig.lr, help="learning rate")
    ds.add_argument("--precision", choices=["bf16", "fp32"], default="bf16")
    ds.add_argument("--seed", type=int, default=0)
    ds.add_argument("--episodes-per-task", type=int, default=4, help="held-out test episodes per task")
    ds.add_argument("--frames", type=int, default=32, help="frames generated open-loop per test episode")
    add_device_arg(ds)
    ds.add_argument("--out", required=True, help="output directory: runs and the report (re-running resumes)")
    add_sampler_args(ds.add_argument_group("scoring"), OPEN_LOOP, exclude=("precision",))
    ds.set_defaults(func=run_data_size)


def run_replay(args: argparse.Namespace) -> int:
    from wpe.rollout.replay import replay_dataset

    n = replay_dataset(
        args.run,
        args.data,
        args.out,
        args.split,
        args.episodes_per_task,
        args.batch_size,
        sampler_config(args),
        device=args.device,
    )
    print(f"{args.out}: {n} episodes replayed in the world model {args.run}")
    return 0


def _load(args: argparse.Namespace):
    from wpe.model.run import load_world_model
    from wpe.torch_utils import resolve_device

    return load_world_model(args.run, device=resolve_device(args.device), weights=args.weights)


def _sampler(args: argparse.Namespace, wm, base: SamplerConfig = SamplerConfig()) -> SamplerConfig:
    """The sampling flags over ``base``, at the run's own denoising steps where none were asked, so
    that a study records the steps it ran (a student's K, else 10)."""
    return sampler_config(args, base).with_steps(wm.config.sampling_steps)


def _publish(out: str, name: str, result: dict, table: str, plot) -> int:
    """Write a study's report files (`wpe.studies.common.write_study`) and print its table."""
    from wpe.studies.common import write_study

    paths = write_study(out, name, result, table, plot)
    print(table)
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0


def _run_info(args: argparse.Namespace, wm) -> dict:
    return {"run": str(args.run), "step": wm.step, "weights": args.weights}


def run_fidelity(args: argparse.Namespace) -> int:
    from wpe.io import write_json
    from wpe.studies.fidelity import (
        FidelityConfig,
        codec_floor,
        fidelity,
        format_table,
        frames_needed,
        plot_error_vs_time,
    )
    from wpe.studies.heldout import heldout_episodes

    wm = _load(args)
    cfg = FidelityConfig(frames=args.frames, sampler=_sampler(args, wm, OPEN_LOOP), lpips=args.lpips)
    out = Path(args.out) if args.out else Path(args.run) / "fidelity"
    episodes = heldout_episodes(
        wm, args.data, args.split, args.episodes_per_task, frames_needed(cfg, wm.frame_skip), args.masks_dir
    )
    if args.sim_reference:  # (imports the simulator)
        from wpe.studies.swap_reference import check_replayable, swap_reference

        check_replayable(episodes)
    start = time.perf_counter()
    report = fidelity(wm, episodes, cfg)
    result = {
        **_run_info(args, wm),
        "data": str(args.data),
        "split": args.split,
        "masks_dir": args.masks_dir,
        "config": asdict(cfg),
        **report.to_json(),
        "codec_floor": codec_floor(wm, report.true),
        "seconds": time.perf_counter() - start,
    }
    if args.sim_reference:
        result["swap_reference"] = swap_reference(wm, episodes, report)
    write_json(out / "fidelity.json", result)
    plot_error_vs_time(result["per_frame"], out / "error_vs_time.png")
    videos = report.write_videos(out / "videos", args.videos, fps=float(wm.config.data.fps) / wm.frame_skip)
    print(format_table(result["summary"]))
    for key, value in result.get("swap_reference", {}).items():
        if isinstance(value, (int, float)):  # the per-frame lists and the blur curve are in the JSON
            print(f"swap reference {key}: {value:.4g}")
    print(f"wrote {out / 'fidelity.json'}, {out / 'error_vs_time.png'} and {len(videos)} videos in {out / 'videos'}")
    return 0


def run_context_horizon(args: argparse.Namespace) -> int:
    from wpe.studies.context_horizon import ContextHorizonConfig, context_horizon, format_table, heatmap
    from wpe.studies.fidelity import FidelityConfig, frames_needed
    from wpe.studies.heldout import heldout_episodes

    wm = _load(args)
    cfg = ContextHorizonConfig(
        contexts=args.contexts,
        horizons=args.horizons,
        base=FidelityConfig(frames=args.frames, sampler=_sampler(args, wm, OPEN_LOOP)),
    )
    window = wm.model.config.max_frames
    need = frames_needed(cfg.cell_config(cfg.max_context(window), 1, window), wm.frame_skip)
    episodes = heldout_episodes(wm, args.data, args.split, args.episodes_per_task, need, args.masks_dir)
    result = {**_run_info(args, wm), "data": str(args.data), "split": args.split, **context_horizon(wm, episodes, cfg)}
    return _publish(args.out, "context_horizon", result, format_table(result), heatmap)


def run_sweep(args: argparse.Namespace) -> int:
    from wpe.io import write_json
    from wpe.studies.sweep import SweepConfig, contact_sheet, format_table, sweep

    wm = _load(args)
    cfg = config_from_args(SweepConfig, args, sampler=_sampler(args, wm))
    result, true, gen = sweep(wm, cfg)
    result = {**_run_info(args, wm), **result}
    out = Path(args.out)
    write_json(out / "sweep.json", result)
    contact_sheet(result, true, gen, out / "sweep.png")
    print(format_table(result))
    print(f"wrote {out / 'sweep.json'} and {out / 'sweep.png'}")
    return 0


def run_action_encoding(args: argparse.Namespace) -> int:
    from wpe.studies.action_encoding import ActionEncodingStudyConfig, action_encoding_study, format_table, plot
    from wpe.torch_utils import resolve_device

    # The networks it trains sample at the trained default: recorded as they run.
    sampler = sampler_config(args, replace(SCORING, precision=args.precision)).with_steps(SAMPLING_STEPS)
    cfg = config_from_args(ActionEncodingStudyConfig, args, sampler=sampler)
    result = action_encoding_study(cfg, args.out, device=resolve_device(args.device))
    return _publish(args.out, "action_encoding", result, format_table(result), plot)


def run_data_size(args: argparse.Namespace) -> int:
    from wpe.studies.data_size import DataSizeConfig, data_size_study, format_table, plot
    from wpe.studies.fidelity import FidelityConfig
    from wpe.torch_utils import resolve_device

    cfg = DataSizeConfig(
        fractions=args.fractions,
        train=config_from_args(TrainConfig, args, model_overrides=json.loads(args.model)),
        fidelity=FidelityConfig(  # the networks it trains sample at the trained default
            frames=args.frames,
            sampler=sampler_config(args, replace(OPEN_LOOP, precision=args.precision)).with_steps(SAMPLING_STEPS),
        ),
        episodes_per_task=args.episodes_per_task,
    )
    result = data_size_study(args.data, args.codec, args.out, cfg, device=resolve_device(args.device))
    return _publish(args.out, "data_size", result, format_table(result), plot)
