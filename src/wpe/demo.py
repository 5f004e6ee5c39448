"""The main job: rank a family of policies inside the shipped metaworld-5 world model, compare
with the policies' true values in Meta-World, and write an HTML report.

The suite directory (``artifacts/metaworld-5``) holds everything needed without training:
the world model (a one-step student of the recipe's last world model, `wpe.reproduce`: exported
EMA weights + codec, sampled at the one step its run records), the success classifier that judges its
videos, the behaviour-cloning policies, and the true per-episode outcomes of every policy
measured in Meta-World (``truth.json``, with the true videos of the first seed for the report).
``--verify-truth`` measures the true side again in the simulator instead of reading it.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from wpe.evaluation.evaluate import SIM_REWARD, EvalConfig, evaluate
from wpe.evaluation.store import EpisodeKey, EpisodeResult, ResultStore, SettingsError
from wpe.model.run import read_config
from wpe.policies.suite import SUITE_DIR, SuiteError
from wpe.processes import resolve_workers
from wpe.rollout.config import SamplerConfig
from wpe.sim.vector import world_model_render
from wpe.suite import Suite
from wpe.torch_utils import resolve_device, resolve_precision

RUN_ID = "demo"


def load_truth(suite: Suite, store: ResultStore, specs: dict[str, str], tasks: tuple[str, ...]) -> int:
    """Store the shipped true outcomes of the chosen (policy, task) cells as Meta-World rows of this
    run (idempotent); their videos are copied beside the store. Returns rows added."""
    path = suite.root / "truth.json"
    if not path.is_file():
        raise SuiteError(f"{path}: no shipped true values; run with --verify-truth to measure them")
    added = 0
    plan = []
    for row in json.loads(path.read_text())["episodes"]:
        if row["policy"] not in specs or row["task"] not in tasks:
            continue
        key = EpisodeKey(RUN_ID, specs[row["policy"]], row["task"], row["seed"], "metaworld", SIM_REWARD)
        video = None
        if row.get("video"):
            video = str(Path("videos", "truth", row["video"]))
            dst = store.path.parent / video
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(suite.root / "videos" / row["video"], dst)
        plan.append((key, row["index"]))
        success = None if row["success"] is None else bool(row["success"])
        added += store.record(
            EpisodeResult(key, row["index"], "ok", success, None if success is None else float(success), video)
        )
    store.plan(plan)
    return added


def demo_configs(
    suite: Suite,
    specs: dict[str, str],
    tasks: tuple[str, ...],
    episodes: int = 4,
    batch_size: int = 14,
    device: str = "auto",
    workers: int | None = None,
    precision: str = "auto",
) -> tuple[EvalConfig, EvalConfig]:
    """The demo's two evaluations of the policies ``specs`` (`Suite.specs`): the true one in
    Meta-World (the suite's number of true episodes) and the WPE one, ``episodes`` rollouts per cell
    in the suite's world model sampled at ``precision`` (`resolve_precision`: auto is bf16 except on
    a CPU without native bf16) and the model's own denoising steps, in ``workers`` processes (None:
    `resolve_workers`'s choice)."""
    common = dict(
        policies=tuple(specs.values()),
        tasks=tasks,
        seed=suite.seed,
        max_steps=suite.max_steps,
        run_id=RUN_ID,
        batch_size=batch_size,
        device=device,
        workers=resolve_workers(workers, device),
    )
    config = read_config(suite.world_model)
    render = world_model_render(config.data)  # the true frames look like the model's
    sampler = SamplerConfig(precision=resolve_precision(precision, resolve_device(device)))
    sampler = sampler.with_steps(config.sampling_steps)
    return (
        EvalConfig(**common, env="metaworld", episodes=suite.true_episodes, **render),
        EvalConfig(**common, env=suite.env, reward=suite.reward, episodes=episodes, sampler=sampler),
    )


def run_demo(
    out: str | Path,
    episodes: int = 4,
    tasks: tuple[str, ...] | None = None,
    policies: list[str] | None = None,
    verify_truth: bool = False,
    batch_size: int = 14,
    suite_dir: str | Path = SUITE_DIR,
    progress: bool = True,
    device: str = "auto",
    workers: int | None = None,
    precision: str = "auto",
) -> dict:
    """Evaluate the suite's policies in its world model and write ``out/report.html``, in
    ``workers`` processes (None: `resolve_workers`'s choice for ``device``), sampling at ``precision``."""
    from wpe.evaluation.agreement import agreement, format_table, write_table
    from wpe.evaluation.flags import blind_tasks
    from wpe.io import write_json
    from wpe.report import write_report

    suite = Suite.load(suite_dir)
    tasks = tasks or suite.tasks
    if unknown := sorted(set(tasks) - set(suite.tasks)):
        raise SuiteError(f"unknown tasks {unknown}; the suite has {list(suite.tasks)}")
    specs = suite.specs(policies)
    out = Path(out)
    store_path = out / "results.db"
    true_cfg, wpe_cfg = demo_configs(suite, specs, tuple(tasks), episodes, batch_size, device, workers, precision)
    with ResultStore(store_path) as store:
        # Shipped and measured truth share keys: mixing them in one store would pass one off as the other.
        truth = store.results(env="metaworld", reward=SIM_REWARD, run_id=RUN_ID)
        measured = any(r.timings for r in truth)
        shipped = bool(truth) and not measured
        if (verify_truth and shipped) or (not verify_truth and measured):
            raise SuiteError(
                f"{store_path} already holds {'shipped' if shipped else 'measured'} true values; "
                "use a fresh --out for " + ("--verify-truth" if verify_truth else "the shipped values")
            )
        if not verify_truth:
            load_truth(suite, store, specs, tuple(tasks))
    if verify_truth:
        evaluate(true_cfg, store_path, progress)
    wpe_env = suite.env
    try:
        summary = evaluate(wpe_cfg, store_path, progress)
    except SettingsError as exc:  # e.g. a demo_out written before the suite shipped another world model
        raise SuiteError(f"{exc}; the suite's world model or its sampling changed since: use a fresh --out") from None
    cells = {(p, t) for p in specs.values() for t in tasks}  # a store may hold cells of earlier calls
    with ResultStore(store_path) as store:
        wpe = {c: x for c, x in store.outcomes(wpe_env, suite.reward, RUN_ID).items() if c in cells}
        true = {c: x for c, x in store.outcomes("metaworld", SIM_REWARD, RUN_ID).items() if c in cells}
    result = agreement(wpe, true)
    notes = blind_tasks(suite.reward, result.tasks)
    write_table(result, out / "agreement.md", notes)
    write_json(out / "agreement.json", result.to_dict())
    report = write_report(
        out,
        [store_path],
        wpe_env,
        suite.reward,
        run_id=RUN_ID,
        title="wpe demo: metaworld-5 policy family",
        cells=cells,
    )
    steps = wpe_cfg.sampler.ddim_steps
    print(format_table(result, notes))
    print(
        f"world-model episodes run now: {summary.ran} in {summary.seconds:.0f} s"
        + (f" by {summary.workers} processes" if summary.workers > 1 else "")
        + f", sampled in {wpe_cfg.sampler.precision} at {steps} denoising step{'s' * (steps > 1)} per frame; "
        f"report: {report}"
    )
    return {"report": str(report), "agreement": result.to_dict(), "seconds": summary.seconds}
