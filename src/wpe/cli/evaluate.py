"""`wpe evaluate`, `wpe compare`, `wpe flags`, `wpe rescore`, `wpe merge-results`: policy evaluation
in the world model or the simulator, how well the two agree, and which world-model verdicts to trust."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from wpe.cli.args import (
    add_device_arg,
    add_render_args,
    add_sampler_args,
    add_workers_arg,
    comma_list,
    config_from_args,
    sampler_config,
    write_table_and_json,
)
from wpe.evaluation.evaluate import SIM_REWARD, EvalConfig, EvaluationError
from wpe.secrets import scrub_spec


def register(sub: argparse._SubParsersAction) -> None:
    d = EvalConfig(policies=("x",), tasks=("x",))
    e = sub.add_parser("evaluate", help="success rates of policies by Monte Carlo rollouts (resumable)")
    e.add_argument(
        "--policy",
        required=True,
        action="append",
        dest="policies",
        help="policy spec (repeat for several), e.g. bc:runs/bc/final.safetensors, noise(0.3):bc:...",
    )
    e.add_argument("--env", required=True, help="'metaworld' (the true simulator) or 'worldmodel:RUN'")
    e.add_argument(
        "--tasks",
        type=comma_list(),
        help="comma-separated Meta-World tasks, e.g. reach-v3,push-v3; with --starts, some of its tasks (default all)",
    )
    e.add_argument(
        "--starts",
        metavar="DIR",
        help="world model only: start from the images under DIR (NAME.png + NAME.json with its 'instruction', "
        "WorldGym's layout; each folder a task) instead of the simulator's first frames",
    )
    e.add_argument("--episodes", type=int, default=d.episodes, help="rollouts per (policy, task)")
    e.add_argument(
        "--reward",
        default=SIM_REWARD,
        help="'sim' (simulator success; metaworld only), classifier:PATH, or a VLM judge: vlm[:MODEL[@URL]] "
        "(wpe's protocol), vlm[paper]:MODEL[@URL], vlm[worldgym(,threshold=X)]:MODEL[@URL] (docs/judge.md)",
    )
    e.add_argument("--store", required=True, help="results store (SQLite); videos go beside it")
    e.add_argument("--run-id", default=d.run_id, help="name of this evaluation inside the store")
    e.add_argument("--seed", type=int, default=d.seed, help="episode i starts from scene seed + i")
    e.add_argument("--max-steps", type=int, default=d.max_steps, help="raw simulator steps per episode")
    e.add_argument("--batch-size", type=int, default=d.batch_size, help="rollouts advanced together")
    add_workers_arg(e)
    e.add_argument("--shard", help="i/n: run this share of the plan (default under torchrun: RANK/WORLD_SIZE)")
    e.add_argument(
        "--retry-errors",
        action="store_true",
        help="run errored episodes again; one whose rollout finished but whose reward model gave no "
        "verdict (a reward_error) is judged again from its stored video, not rolled out again",
    )
    e.add_argument("--no-videos", action="store_true", help="do not store rollout videos (no re-scoring later)")
    e.add_argument(
        "--record",
        help="metaworld only: also write the episodes (raw frames, actions, success) "
        "into this native dataset, e.g. to train a reward classifier",
    )
    s = e.add_argument_group("simulator (a world model's data settings take precedence)")
    s.add_argument("--resolution", type=int, default=d.resolution)
    add_render_args(s, d.camera, d.fovy, d.goal_marker)
    s.add_argument("--frame-skip", type=int, default=d.frame_skip, help="raw steps per observation")
    w = e.add_argument_group("world model")
    add_sampler_args(w, d.sampler)
    w.add_argument("--weights", choices=["ema", "model"], default=d.weights)
    w.add_argument(
        "--samples",
        type=int,
        default=d.samples,
        metavar="K",
        help="world-model rollouts per start: the episode, and K-1 more of the same start under other sampling "
        "noise, stored apart (never in a value) for `wpe flags`' disagreement; raising K later adds only "
        f"the missing samples (default {d.samples})",
    )
    add_device_arg(e, d.device)  # the world model, BC policies and the reward classifier
    add_judge_args(e)
    e.set_defaults(func=run_evaluate)

    c = sub.add_parser("compare", help="agreement of world-model values with true values over policies")
    add_comparison_args(c)
    c.add_argument("--out", help="directory for agreement.json, agreement.md and scatter.png")
    c.set_defaults(func=run_compare)

    f = sub.add_parser(
        "flags", help="trust flags of world-model verdicts (judge margin, sample disagreement, action distance)"
    )
    add_comparison_args(f)
    f.add_argument(
        "--train-data",
        action="append",
        default=[],
        metavar="PATH",
        help="the world model's training dataset(s) (repeat for several): action distance to the nearest training "
        "frame action; without: the RMS z-score of the run's action statistics",
    )
    f.add_argument("--out", help="directory for flags.json and flags.md")
    f.set_defaults(func=run_flags)

    r = sub.add_parser("rescore", help="judge stored rollout videos with another reward model (no re-rolling)")
    r.add_argument("--store", required=True)
    r.add_argument(
        "--reward",
        required=True,
        help="the reward spec to judge with; its episodes that got no verdict (reward_error) are judged again",
    )
    r.add_argument(
        "--from-reward",
        required=True,
        help="the reward source whose stored videos to judge (the same as --reward: only retry its reward errors)",
    )
    r.add_argument("--env", help="only episodes of this env")
    r.add_argument("--run-id", help="only this evaluation run")
    add_judge_args(r).add_argument("--n", type=int, help="sampled answers per video, voted (default 5)")
    add_device_arg(r)  # a classifier's
    r.set_defaults(func=run_rescore)

    m = sub.add_parser("merge-results", help="merge shard stores into one (idempotent)")
    m.add_argument("--into", required=True, help="the store to merge into (alone: upgrades a store of an older schema)")
    m.add_argument("sources", nargs="*", help="shard stores")
    m.set_defaults(func=run_merge)


def add_judge_args(p: argparse.ArgumentParser) -> argparse._ArgumentGroup:
    """How a VLM judge (``--reward vlm:...``) is reached: client settings, not part of the reward's
    identity in the store, so changing them resumes the same run. Unset: the VLMConfig defaults.
    Returns the group, for a command's own judge flags."""
    g = p.add_argument_group("VLM judge (vlm:... rewards)")
    g.add_argument("--judge-attempts", type=int, metavar="N", help="tries per request (default 4)")
    g.add_argument("--judge-timeout", type=float, metavar="S", help="seconds per request (default 60)")
    g.add_argument(
        "--judge-api-key-env",
        metavar="VAR",
        help="environment variable holding the judge's API key (default OPENAI_API_KEY, sent only to OpenAI)",
    )
    g.add_argument("--judge-cache", metavar="PATH", help="verdict cache (SQLite), so judging a video again is free")
    return g


def judge_options(args: argparse.Namespace) -> dict[str, Any]:
    """The VLMConfig fields the `add_judge_args` flags set (only those given)."""
    names = {"judge_attempts": "attempts", "judge_timeout": "timeout_s", "judge_api_key_env": "api_key_env",
             "judge_cache": "cache"}  # fmt: skip
    return {field: getattr(args, flag) for flag, field in names.items() if getattr(args, flag) is not None}


def add_comparison_args(p: argparse.ArgumentParser) -> None:
    """The stores and the two (env, reward) sources that `compare` and `report` set side by side."""
    p.add_argument("--store", required=True, action="append", dest="stores", help="results store(s) to read")
    p.add_argument("--wpe-env", required=True, help="env of the estimates, e.g. worldmodel:RUN")
    p.add_argument("--wpe-reward", required=True, help="reward source of the estimates, e.g. classifier:PATH")
    p.add_argument("--true-env", default="metaworld")
    p.add_argument("--true-reward", default=SIM_REWARD)
    p.add_argument("--run-id", help="only this evaluation run (default: all in the stores)")
    p.add_argument("--n-boot", type=int, default=1000, help="bootstrap resamples of the intervals")


def _torchrun_shard() -> str | None:
    if "RANK" in os.environ and "WORLD_SIZE" in os.environ and int(os.environ["WORLD_SIZE"]) > 1:
        return f"{os.environ['RANK']}/{os.environ['WORLD_SIZE']}"
    return None


def run_evaluate(args: argparse.Namespace) -> int:
    from wpe.evaluation.evaluate import evaluate
    from wpe.processes import resolve_workers

    tasks = args.tasks
    if not tasks and args.starts:
        from wpe.evaluation.starts import StartImages

        tasks = sorted(StartImages(args.starts).tasks)
    if not tasks:
        raise EvaluationError("--tasks is needed (or --starts DIR, whose folders are the tasks)")
    cfg = config_from_args(
        EvalConfig,
        args,
        tasks=tuple(tasks),
        policies=tuple(args.policies),
        shard=args.shard or _torchrun_shard(),
        save_videos=not args.no_videos,
        sampler=sampler_config(args),
        reward_options=judge_options(args),
        workers=resolve_workers(args.workers, args.device),
    )
    summary = evaluate(cfg, args.store)
    print(summary.table())
    print(
        f"ran {summary.ran} episodes in {summary.seconds:.1f} s"
        + (f" by {summary.workers} processes" if summary.workers > 1 else "")
        + (f" ({summary.samples} of them extra world-model samples)" if summary.samples else "")
        + (f" ({summary.rejudged} re-judged from their stored videos)" if summary.rejudged else "")
        + f"; errors {summary.errors}"
        + (f" ({summary.error_reasons})" if summary.error_reasons else "")
        + (
            f"; {summary.errors_left} episodes stored as errors by an earlier run were not run again "
            "(--retry-errors runs them)"
            if summary.errors_left
            else ""
        )
    )
    if summary.ran and summary.errors == summary.ran:
        print(
            f"wpe: error: all {summary.ran} episodes of this run are errors; the store has each reason "
            "(--retry-errors runs them again)",
            file=sys.stderr,
        )
        return 1
    return 0


def _outcomes(stores: list[str], env: str, reward: str, run_id: str | None) -> dict[tuple[str, str], list[Any]]:
    from wpe.evaluation.store import StoreError, pooled_outcomes

    out = pooled_outcomes(stores, env, reward, run_id)
    if not out:
        raise StoreError(
            f"{', '.join(stores)}: no episodes of env {env!r} with reward {scrub_spec(reward)!r}"
            + (f" in run {run_id!r}" if run_id else "")
        )
    return out


def run_compare(args: argparse.Namespace) -> int:
    from wpe.evaluation.agreement import agreement, format_table, scatter_plot, write_table
    from wpe.evaluation.flags import blind_tasks
    from wpe.io import write_json

    wpe = _outcomes(args.stores, args.wpe_env, args.wpe_reward, args.run_id)
    true = _outcomes(args.stores, args.true_env, args.true_reward, args.run_id)
    result = agreement(wpe, true, n_boot=args.n_boot)
    notes = blind_tasks(args.wpe_reward, result.tasks)
    print(format_table(result, notes))
    if args.out:
        out = Path(args.out)
        write_table(result, out / "agreement.md", notes)
        scatter_plot(result, out / "scatter.png", title=f"{args.wpe_env} vs {args.true_env}")
        write_json(out / "agreement.json", result.to_dict())
        print(f"wrote {out / 'agreement.md'}, {out / 'agreement.json'}, {out / 'scatter.png'}")
    return 0


def run_flags(args: argparse.Namespace) -> int:
    from wpe.evaluation.flags import FlagConfig, compute_flags

    flags = compute_flags(
        args.stores,
        args.wpe_env,
        args.wpe_reward,
        args.true_env,
        args.true_reward,
        args.run_id,
        args.train_data,
        FlagConfig(n_boot=args.n_boot),
    )
    table = flags.table()
    print(table)
    if args.out:
        write_table_and_json(args.out, "flags", table, flags.to_dict())
    return 0


def run_rescore(args: argparse.Namespace) -> int:
    from wpe.evaluation.evaluate import rescore

    options = judge_options(args) | ({} if args.n is None else {"n": args.n})
    added = rescore(
        args.store, args.reward, args.from_reward, env=args.env, run_id=args.run_id, options=options, device=args.device
    )
    print(f"{args.store}: {added} episodes judged with {scrub_spec(args.reward)}")
    return 0


def run_merge(args: argparse.Namespace) -> int:
    from wpe.evaluation.store import ResultStore

    with ResultStore(args.into) as store:
        added = store.merge(args.sources)
    print(f"{args.into}: {added} episode rows added from {len(args.sources)} store(s)")
    return 0
