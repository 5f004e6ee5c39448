"""Few-step sampling against the default 10-step DDIM on the demo's cells and seeds (issue 37).

Every setting runs the demo's world-model evaluation (`wpe.demo.demo_configs`: the suite's 7
policies x 5 tasks, 4 rollouts per cell on scenes 1000-1003, the suite's classifier judging) with
only the world model and the sampler's solver and step count changed, into a store of its own under ``--work``
(resumable: a rerun adds what is missing). The 10-step run also draws a second sample of every
start under other sampling noise: how often two 10-step runs disagree on a verdict is the noise
floor that a few-step setting's disagreement is read against.

Per setting: the world model's time (the episodes' summed ``env_s``: the sampler's share of the
rollouts, policies and judge left out) and its ratio to the 10-step run's (one pass per setting,
minutes apart: the speed figure to quote is `few_step_speed.py`'s, interleaved), verdict agreement with
the 10-step run's verdicts of the same episodes, and the demo's agreement with the truth (pooled
Pearson, Spearman, MMRV, MAE with their bootstrap intervals). The 10-step run and a setting
without a run sample the teacher (``--teacher``: by default the suite's recipe's last world model,
whose one-step student the suite ships); ``SOLVER:STEPS:RUN`` samples another run of the same codec
and window, a few-step student (`wpe distill`), judged against the teacher's 10-step run on the same
starts and seeds. ``+rolling`` after the solver also keeps context keys/values across blocks
(`SamplerConfig.rolling_cache`).

    python benchmarks/few_step.py --work runs/few_step --out benchmarks/results/few_step.json \\
        --setting ddim:1 --setting dpm2m:3 --setting ddim:1:artifacts/metaworld-5/world_model
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, replace
from pathlib import Path

from machine import machine
from wpe.demo import RUN_ID, demo_configs, load_truth
from wpe.evaluation.agreement import agreement
from wpe.evaluation.evaluate import SIM_REWARD, evaluate
from wpe.evaluation.store import ResultStore
from wpe.io import write_json
from wpe.suite import SHIPPED_TEACHER, Suite


@dataclass(frozen=True)
class Setting:
    solver: str
    steps: int
    run: str | None = None  # another world-model run (a distilled student); None: the teacher
    rolling: bool = False  # the rolling context cache (`SamplerConfig.rolling_cache`)

    @property
    def name(self) -> str:
        return f"{self.solver}{'+rolling' * self.rolling}:{self.steps}" + (f":{self.run}" if self.run else "")

    def env(self, teacher: Path) -> str:
        return f"worldmodel:{Path(self.run or teacher).resolve()}"


BASELINE = Setting("ddim", 10)


def parse_setting(text: str) -> Setting:
    """``SOLVER[+rolling]:STEPS[:RUN]``."""
    solver, steps, *run = text.split(":", 2)
    solver, plus, flag = solver.partition("+")
    if plus and flag != "rolling":
        raise argparse.ArgumentTypeError(f"{text}: the only option after the solver is +rolling")
    return Setting(solver, int(steps), run[0] if run else None, bool(plus))


def run_setting(suite: Suite, teacher: Path, work: Path, setting: Setting, samples: int, workers: int | None) -> dict:
    """Evaluate the demo's cells with this sampler (and run, else ``teacher``) into
    work/SOLVER-STEPS[-RUN]/results.db; returns the store's path and the evaluation's wall time (this call's)."""
    specs = suite.specs(None)
    _, cfg = demo_configs(suite, specs, suite.tasks, workers=workers)
    sampler = replace(cfg.sampler, solver=setting.solver, ddim_steps=setting.steps, rolling_cache=setting.rolling)
    cfg = replace(cfg, env=setting.env(teacher), sampler=sampler, samples=samples)
    parts = [setting.solver + "-rolling" * setting.rolling, str(setting.steps)]
    store = work / "-".join(parts + ([Path(setting.run).name] if setting.run else []))
    store = store / "results.db"
    store.parent.mkdir(parents=True, exist_ok=True)
    with ResultStore(store) as s:
        load_truth(suite, s, specs, suite.tasks)
    start = time.perf_counter()
    summary = evaluate(cfg, store, progress=True)
    return {
        "store": store,
        "env": cfg.env,
        "wall_s": time.perf_counter() - start,
        "ran": summary.ran,
        "precision": cfg.sampler.precision,
    }


def verdicts(run: dict, suite: Suite, sample: int = 0) -> dict[tuple, bool | None]:
    with ResultStore(run["store"], readonly=True) as s:
        rows = (
            s.results(env=run["env"], reward=suite.reward)
            if sample == 0
            else s.samples(env=run["env"], reward=suite.reward, sample=sample)
        )
    return {(r.key.policy, r.key.task, r.key.seed): r.success if r.status == "ok" else None for r in rows}


def world_model_seconds(run: dict, suite: Suite) -> float:
    with ResultStore(run["store"], readonly=True) as s:
        return sum(r.timings.get("env_s", 0.0) for r in s.results(env=run["env"], reward=suite.reward))


def agree(a: dict, b: dict) -> dict:
    both = [k for k in a if k in b and a[k] is not None and b[k] is not None]
    same = sum(a[k] == b[k] for k in both)
    return {"episodes": len(both), "agree": same, "share": same / len(both) if both else None}


def truth_agreement(run: dict, suite: Suite) -> dict:
    with ResultStore(run["store"], readonly=True) as s:
        wpe = s.outcomes(run["env"], suite.reward, RUN_ID)
        true = s.outcomes("metaworld", SIM_REWARD, RUN_ID)
    pooled = agreement(wpe, true).to_dict()["pooled"]
    return {k: pooled[k] for k in ("pearson", "spearman", "mmrv", "mae", "bias") if k in pooled}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default=None, help="suite directory (default: the shipped one)")
    p.add_argument(
        "--teacher",
        type=Path,
        default=SHIPPED_TEACHER,
        help="the world model the 10-step run and the settings without a run sample (default: the shipped "
        "suite's teacher, artifacts/stages/metaworld-5-goal/exports/world_model_bc)",
    )
    p.add_argument("--work", required=True, help="directory of the settings' stores (resumable)")
    p.add_argument("--out", required=True, help="results JSON")
    p.add_argument(
        "--setting", action="append", type=parse_setting, default=[], help="SOLVER[+rolling]:STEPS[:RUN], repeatable"
    )
    p.add_argument("--workers", type=int, default=None)
    args = p.parse_args()
    suite = Suite.load(args.suite) if args.suite else Suite.load()
    work = Path(args.work)
    runs = {BASELINE: run_setting(suite, args.teacher, work, BASELINE, samples=2, workers=args.workers)}
    for setting in args.setting:
        runs[setting] = run_setting(suite, args.teacher, work, setting, samples=1, workers=args.workers)
    base = verdicts(runs[BASELINE], suite)
    base_s = world_model_seconds(runs[BASELINE], suite)
    results = {
        "teacher": str(args.teacher.resolve()),
        "noise_floor": agree(base, verdicts(runs[BASELINE], suite, sample=1)),
        "settings": {},
        "machine": machine(),
    }
    for setting, run in runs.items():
        seconds = world_model_seconds(run, suite)
        results["settings"][setting.name] = {
            "world_model_s": seconds,
            "speedup": base_s / seconds if seconds else None,
            "wall_s_this_call": run["wall_s"],
            "precision": run["precision"],
            "verdicts_vs_10_step": agree(base, verdicts(run, suite)),
            "vs_truth": truth_agreement(run, suite),
        }
    write_json(args.out, results)
    floor = results["noise_floor"]
    print(f"noise floor (10 steps vs 10 steps, other noise): {floor['agree']}/{floor['episodes']} verdicts agree")
    for name, r in results["settings"].items():
        v, t = r["verdicts_vs_10_step"], r["vs_truth"]
        print(
            f"{name:10s} speed x{r['speedup']:.2f}  verdicts {v['agree']}/{v['episodes']}  "
            + "  ".join(f"{k} {t[k]}" for k in t)
        )


if __name__ == "__main__":
    main()
