"""`wpe select`: the best of several candidate policies from as few true rollouts as a stated
confidence allows (LUCB over a results store; resumable)."""

from __future__ import annotations

import argparse

from wpe.cli.args import add_device_arg, add_render_args, comma_list
from wpe.evaluation.evaluate import SIM_REWARD, EvalConfig
from wpe.evaluation.select import RULES, SelectConfig, Selection
from wpe.secrets import scrub_spec


def register(sub: argparse._SubParsersAction) -> None:
    d, e = SelectConfig(budget=1), EvalConfig(policies=("x",), tasks=("x",))
    s = sub.add_parser(
        "select",
        help="identify the best policy at a stated confidence with adaptively allocated true rollouts (resumable)",
    )
    s.add_argument("--policy", required=True, action="append", dest="policies", help="candidate policy spec (repeat)")
    s.add_argument(
        "--tasks",
        required=True,
        type=comma_list(),
        help="comma-separated tasks; a policy's value is its mean success over them (one task: per task)",
    )
    s.add_argument("--store", required=True, help="results store (SQLite): its episodes count, new ones go in it")
    s.add_argument(
        "--budget", required=True, type=int, help="true rollouts in all, stored ones included (a round: one per task)"
    )
    s.add_argument("--confidence", type=float, default=d.confidence, help="probability of naming the best (1 - delta)")
    s.add_argument("--epsilon", type=float, default=d.epsilon, help="a policy this close to the best counts as best")
    s.add_argument("--batch", type=int, default=d.batch, help="rounds added to each sampled policy per step")
    s.add_argument("--rule", choices=RULES, default=d.rule, help="lucb (adaptive) or uniform (the baseline)")
    s.add_argument("--json", help="also write the selection to this JSON file")
    t = s.add_argument_group("the true rollouts (as `wpe evaluate`; a stored run must match its settings)")
    t.add_argument("--env", default=e.env, help="where the rollouts run (default metaworld)")
    t.add_argument("--reward", default=SIM_REWARD, help="'sim' (simulator success) or a reward spec")
    t.add_argument("--run-id", default=e.run_id, help="evaluation run inside the store whose episodes count")
    t.add_argument("--seed", type=int, default=e.seed, help="round j of every policy starts from scene seed + j")
    t.add_argument("--max-steps", type=int, default=e.max_steps)
    t.add_argument("--batch-size", type=int, default=e.batch_size, help="rollouts advanced together")
    t.add_argument("--no-videos", action="store_true", help="do not store rollout videos")
    t.add_argument("--resolution", type=int, default=e.resolution)
    add_render_args(t, e.camera, e.fovy, e.goal_marker)
    t.add_argument("--frame-skip", type=int, default=e.frame_skip)
    add_device_arg(t, e.device)
    p = s.add_argument_group("prior: values the allocation starts from (never in the bounds)")
    p.add_argument("--prior-env", help="env of stored prior values, e.g. worldmodel:RUN")
    p.add_argument("--prior-reward", help="reward source of the prior values, e.g. classifier:PATH")
    p.add_argument("--prior-store", help="store holding the prior values (default --store)")
    p.add_argument("--prior-run-id", help="run of the prior values (default: all runs in the store)")
    p.add_argument("--prior-weight", type=float, default=d.prior_weight, help="pseudo-rounds of the prior")
    s.set_defaults(func=run_select)


def run_select(args: argparse.Namespace) -> int:
    from wpe.evaluation.select import SelectError, StoreArms, select_best, store_prior
    from wpe.io import write_json

    cfg = SelectConfig(args.budget, args.confidence, args.epsilon, args.batch, args.rule, args.prior_weight)
    true = EvalConfig(
        policies=tuple(args.policies),
        tasks=tuple(args.tasks),
        env=args.env,
        reward=args.reward,
        seed=args.seed,
        max_steps=args.max_steps,
        batch_size=args.batch_size,
        run_id=args.run_id,
        save_videos=not args.no_videos,
        resolution=args.resolution,
        camera=args.camera,
        fovy=args.fovy,
        goal_marker=args.goal_marker,
        frame_skip=args.frame_skip,
        device=args.device,
    )
    arms = StoreArms(args.store, true, progress=True)
    prior = None
    if args.prior_env or args.prior_reward:
        if not (args.prior_env and args.prior_reward):
            raise SelectError("a prior needs both --prior-env and --prior-reward")
        prior = store_prior(
            args.prior_store or args.store, args.prior_env, args.prior_reward, arms.names, true.tasks, args.prior_run_id
        )
    selection = select_best(arms, cfg, prior)
    print(format_selection(selection))
    if args.json:
        write_json(args.json, selection.to_dict())
        print(f"wrote {args.json}")
    return 0


def format_selection(s: Selection) -> str:
    """The allocation table, the decision, the rollouts against uniform allocation, the paired difference."""
    level = f"{s.confidence:.0%}"
    lines = [
        f"{s.rule} over {len(s.arms)} policies, {s.cost} task(s) per round; bounds at {level}, anytime-valid",
        "",
        "| policy | rounds | rollouts | errored rounds | mean | bounds | prior | status |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for i, name in enumerate(s.arms):
        status = "best" if i == s.best else ("not ruled out" if i in s.unresolved else "ruled out")
        prior = "" if s.prior is None else f"{s.prior[i]:.3f}"
        lines.append(
            f"| {scrub_spec(name)} | {s.rounds[i]} | {s.rounds[i] * s.cost} | {s.errors[i]} | {s.means[i]:.3f} "
            f"| [{s.low[i]:.3f}, {s.high[i]:.3f}] | {prior} | {status} |"
        )
    lines.append("")
    best = scrub_spec(s.best_name)
    margin = f" (within {s.epsilon})" if s.epsilon else ""
    if s.identified:
        lines.append(f"best: {best}{margin} at confidence {level} (the data reach {s.confidence_reached:.4f})")
    else:
        lines.append(
            f"budget spent before a decision at {level}: leader {best}, confidence reached "
            f"{s.confidence_reached:.3f}; not ruled out: {', '.join(scrub_spec(s.arms[j]) for j in s.unresolved)}"
        )
    uniform = (
        "would never separate at these means"
        if s.uniform_rollouts is None
        else f"would need about {s.uniform_rollouts} (plug-in estimate at these means and variances)"
    )
    lines.append(
        f"true rollouts: {s.rollouts} of budget {s.budget} ({s.ran} run now, {s.rollouts - s.ran} from the store); "
        f"uniform allocation {uniform}"
    )
    if p := s.paired:
        lines.append(
            f"paired difference {scrub_spec(p.best)} - {scrub_spec(p.other)} over {p.pairs} common rounds "
            f"(same scenes and noise): {p.mean:+.3f} [{p.low:+.3f}, {p.high:+.3f}] at {level}, anytime-valid"
        )
    return "\n".join(lines)
