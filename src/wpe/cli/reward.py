"""`wpe train-reward` and `wpe validate-reward`."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
from pathlib import Path
from typing import Any

from wpe.cli.args import add_device_arg
from wpe.io import write_json
from wpe.reward.base import RewardError
from wpe.reward.classifier import ClassifierConfig, train_classifier
from wpe.reward.factory import make_reward, vlm_protocol
from wpe.reward.protocols import WORLDGYM, WPE
from wpe.reward.validate import ALL_SPLITS, format_comparison, format_table, validate_reward

# validate-reward flags that only one judge protocol reads: given to that protocol's specs only.
_PROTOCOL_FLAGS = {"num_frames": ("--frames", WPE), "stride": ("--stride", WPE), "resize": ("--resize", WPE),
                   "partial_criteria": ("--partial-criteria", WORLDGYM)}  # fmt: skip


def default_cache() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "wpe" / "vlm-verdicts.sqlite"


def register(sub: argparse._SubParsersAction) -> None:
    d = ClassifierConfig()
    t = sub.add_parser("train-reward", help="train the offline success classifier on labelled episodes")
    t.add_argument(
        "--data",
        required=True,
        action="append",
        help="labelled dataset (repeat to train on several); trains on 'train', validates on 'val' or a hold-out",
    )
    t.add_argument(
        "--val-data",
        action="append",
        help="labelled dataset to validate on, every split (repeat for several); default: a hold-out of --data",
    )
    t.add_argument("--out", required=True, help="checkpoint file to write (.safetensors)")
    t.add_argument("--steps", type=int, default=d.steps)
    t.add_argument("--frames", type=int, default=d.frames, help="frames per video, evenly spaced")
    t.add_argument("--resolution", type=int, default=d.resolution, help="square input size (multiple of 16)")
    t.add_argument("--width", type=int, default=d.width, help="channels of the first conv stage")
    t.add_argument("--batch-size", type=int, default=d.batch_size)
    t.add_argument("--lr", type=float, default=d.lr)
    t.add_argument("--shift", type=int, default=d.shift, help="random-shift augmentation: up to this many pixels")
    t.add_argument("--max-fpr", type=float, default=d.max_fpr, help="threshold keeps validation FPR at or below this")
    t.add_argument("--val-fraction", type=float, default=d.val_fraction)
    t.add_argument("--bf16", action="store_true", help="bf16 autocast (faster only on CPUs with bf16 units)")
    t.add_argument("--threads", type=int, default=d.threads, help="torch threads while training (0: torch's choice)")
    t.add_argument("--seed", type=int, default=d.seed)
    add_device_arg(t, d.device)
    t.set_defaults(func=run_train)

    v = sub.add_parser("validate-reward", help="agreement of a reward model with true labels, per dataset")
    v.add_argument(
        "--reward",
        required=True,
        action="append",
        dest="rewards",
        help="vlm[:MODEL[@URL]], vlm[paper]:MODEL@URL, vlm[worldgym(,threshold=X)]:MODEL@URL, classifier:PATH or "
        "oracle; repeat to compare rewards (e.g. judge protocols) on the same episodes",
    )
    v.add_argument("--data", required=True, action="append", help="labelled dataset; repeat for more columns")
    v.add_argument("--split", default="test", help=f"split to judge ('{ALL_SPLITS}' for all episodes)")
    v.add_argument("--group-size", type=int, default=8, help="episodes per group for standard errors")
    v.add_argument("--out", help="write the results JSON here (several rewards: {'rewards': [one per reward]})")
    add_device_arg(v)  # a classifier's
    g = v.add_argument_group("VLM judge")
    g.add_argument("--n", type=int, help="sampled answers per video (majority vote)")
    g.add_argument("--frames", type=int, dest="num_frames", help="wpe protocol: frames sent per video, evenly spaced")
    g.add_argument("--stride", type=int, help="wpe protocol: send every STRIDE-th frame (and the last) instead")
    g.add_argument("--resize", type=int, help="wpe protocol: longer image side in pixels")
    g.add_argument(
        "--partial-criteria",
        metavar="JSON",
        help="worldgym protocol: a JSON file of {task: partial-credit criterion}, for the 0 / 0.5 / 1 rubric",
    )
    g.add_argument("--api-key-env", help="environment variable holding the API key (default OPENAI_API_KEY)")
    g.add_argument("--attempts", type=int, help="tries per request")
    g.add_argument("--timeout", type=float, dest="timeout_s", help="seconds per request")
    g.add_argument("--concurrency", type=int, help="parallel requests")
    g.add_argument("--cache", default=str(default_cache()), help="verdict cache (SQLite); default %(default)s")
    g.add_argument("--no-cache", action="store_true", help="do not read or write the verdict cache")
    v.set_defaults(func=run_validate)


def run_train(args: argparse.Namespace) -> int:
    names = "frames resolution width steps batch_size lr shift val_fraction max_fpr bf16 threads seed device".split()
    cfg = ClassifierConfig(**{k: getattr(args, k) for k in names})
    meta = train_classifier(args.data, args.out, cfg, progress=True, val_data=args.val_data)
    v = meta["validation"]
    print(f"wrote {args.out}: {len(meta['tasks'])} task(s), {meta['train']['episodes']} training episodes")
    tpr = "-" if v["tpr"] is None else f"{v['tpr']:.3f}"
    print(
        f"validation ({v['episodes']} episodes, {v['positives']} successes): accuracy {v['accuracy']:.3f}  "
        f"TPR {tpr}  FPR {v['fpr']:.3f}  temperature {meta['temperature']:.3f}  threshold {meta['threshold']:.3f}"
    )
    return 0


def _partial_criteria(path: str) -> dict[str, str]:
    try:
        criteria = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise RewardError(f"--partial-criteria {path}: cannot read it as JSON: {e}") from e
    if not isinstance(criteria, dict) or not all(isinstance(v, str) for v in criteria.values()):
        raise RewardError(f"--partial-criteria {path}: expected a JSON object of task -> criterion text")
    return criteria


def _reward_options(args: argparse.Namespace) -> list[dict[str, Any]]:
    """The VLM options of each --reward: the common ones, and those of its protocol's own flags."""
    common = {k: getattr(args, k) for k in ("n", "api_key_env", "attempts", "timeout_s", "concurrency")}
    common = {k: v for k, v in common.items() if v is not None} | {"cache": None if args.no_cache else args.cache}
    own = {k: getattr(args, k) for k in _PROTOCOL_FLAGS if getattr(args, k) is not None}
    if "partial_criteria" in own:
        own["partial_criteria"] = _partial_criteria(own["partial_criteria"])
    protocols = [p[0] if (p := vlm_protocol(spec)) else None for spec in args.rewards]
    for name in own:
        flag, protocol = _PROTOCOL_FLAGS[name]
        if protocol not in protocols:
            example = "vlm:MODEL@URL" if protocol == WPE else "vlm[worldgym]:MODEL@URL"
            raise RewardError(f"{flag} is an option of the {protocol} judge protocol ({example}); no --reward uses it")
    return [
        {} if p is None else common | {k: v for k, v in own.items() if _PROTOCOL_FLAGS[k][1] == p} for p in protocols
    ]


def run_validate(args: argparse.Namespace) -> int:
    results = []
    with contextlib.ExitStack() as stack:  # every spec is checked before the first is judged
        rewards = [
            stack.enter_context(make_reward(s, args.device, **o))
            for s, o in zip(args.rewards, _reward_options(args), strict=True)
        ]
        for reward in rewards:
            result = validate_reward(reward, args.data, args.split, args.group_size, progress=True)
            print(format_table(result))
            if result["reward_stats"]:
                print("reward stats " + json.dumps(result["reward_stats"]))
            results.append(result)
    if len(results) > 1:
        print(format_comparison(results))
    if args.out:
        write_json(args.out, results[0] if len(results) == 1 else {"rewards": results})
        print(f"wrote {args.out}")
    return 0
