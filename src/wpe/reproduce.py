"""`wpe reproduce`: the recipe of the metaworld-5 benchmark suite, from nothing to the shipped directory.

Stages (each writes one directory under the work dir and is skipped once complete, so an
interrupted reproduce resumes; collection, world-model training and evaluation also resume
inside a stage):

1. ``data``         expert demonstrations with Gaussian action noise, 5 tasks, 64 px
2. ``codec``        the conv autoencoder (frames <-> 16x16x8 latents)
3. ``world_model``  the ``cpu`` DiT, frame skip 4
4. ``policies``     behaviour cloning from pixels; checkpoints of graded training budget
5. ``reward_data``  the policy family rolled out in Meta-World on scenes 2000+, labelled by the
                    simulator: the failures a success classifier must learn to recognise, and
                    what the policies do, which expert data never shows the world model
6. ``world_model_tuned``  the world model fine-tuned on ``data`` + ``reward_data``
7. ``failure_data`` the expert made to fail (offsets, stalls, drops, random segments; scenes 3000+)
8. ``world_model_failures``  fine-tuned again, on ``data`` + ``reward_data`` + ``failure_data``
9. ``replays``      that world model's replays of ``reward_data`` and ``failure_data`` (train split)
                    under their recorded actions, labelled with the true outcomes
10. ``reward_val``  the family rolled out on scenes 4000+, which no stage trains on, and that
                    world model's replays of them: the classifier's validation set, videos like
                    those it will judge (rollouts of scenes the world model has not seen)
11. ``reward``      the success classifier, on the true videos and the replays: generated frames
                    in which a failure looks like a success are labelled failures; its
                    early-stopping step, temperature and threshold are chosen on ``reward_val``
12. ``truth``       the family's true values in Meta-World on scenes 1000+ (the evaluation scenes)
13. ``pack``        the shipped directory: exported world model (bf16 EMA weights), classifier,
                    policies, true outcomes and the first seed's true videos

The suite directory it packs is what `wpe demo` reads. Every stage renders Meta-World one way and
trains in one precision, both fixed in ``recipe.json`` by the first call on a work dir (default: the
shipped suite's render; ``fovy`` and ``goal_marker`` make frames in which the goal shows,
docs/evaluation.md; precision bf16, or fp32 on a CPU without native bf16). The world model carries
its render to whatever samples from it.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

from wpe.evaluation.evaluate import SIM_REWARD, EvalConfig, evaluate
from wpe.evaluation.store import ResultStore
from wpe.io import write_json
from wpe.policies.suite import SuiteError

TASKS = ("reach-v3", "push-v3", "pick-place-v3", "drawer-open-v3", "button-press-v3")
BC_STEPS = (150, 400, 1000, 3000)
# name -> spec; "{root}" is the suite directory (or, before packing, the work dir's policies).
POLICIES = {
    "bc-0150": "bc:{root}/policies/bc-0150.safetensors",
    "bc-0400": "bc:{root}/policies/bc-0400.safetensors",
    "bc-1000": "bc:{root}/policies/bc-1000.safetensors",
    "bc-3000": "bc:{root}/policies/bc-3000.safetensors",
    "bc-3000+noise0.3": "noise(0.3):bc:{root}/policies/bc-3000.safetensors",
    "bc-3000+noise0.6": "noise(0.6):bc:{root}/policies/bc-3000.safetensors",
    "random": "random:",
}
MAX_STEPS = 150
TRUE_SEED, TRUE_EPISODES = 1000, 24
REWARD_SEED, REWARD_EPISODES = 2000, 4
FAILURE_SEED, FAILURE_EPISODES = 3000, 4  # per (task, perturbation, noise)
FAILURE_MODES, FAILURE_NOISE = ("offset", "stall", "drop", "explore"), (0.1, 0.5)
REPLAYED = ("reward_data", "failure_data")
VAL_SEED, VAL_EPISODES = 4000, 8


def family(root: Path) -> dict[str, str]:
    """The recipe's policies as plain specs over the checkpoints in ``root``/policies."""
    return {n: s.replace("{root}", str(root.resolve())) for n, s in POLICIES.items()}


RECIPE = "recipe.json"  # what a work dir's first call fixed: {"render": ..., "precision": ...}
LEGACY_RENDER = "render.json"  # before recipe.json (2026-12-22): the render alone, training in bf16


def _recipe(work: Path) -> dict:
    return json.loads((work / RECIPE).read_text())


def _describe(recipe: dict) -> str:
    return f"{recipe['render'] or 'the default render'} in {recipe['precision']}"


def fix_recipe(
    work: Path, fovy: float | None = None, goal_marker: float | None = None, precision: str = "auto"
) -> dict:
    """The work dir's settings, fixed by its first call: its Meta-World render (``fovy`` and
    ``goal_marker`` as `MetaWorldConfig` takes them; None: the default's) and the precision of every
    training stage and world-model replay (``auto``: bf16, except fp32 on a CPU without native bf16,
    where bf16 training of the world model ran 30x slower). On a later call None and ``auto`` keep
    the work dir's; anything else that differs is refused."""
    from wpe.sim.metaworld import MetaWorldConfig
    from wpe.torch_utils import resolve_device, resolve_precision

    path = work / RECIPE
    if path.is_file():
        have = _recipe(work)
    elif any(work.iterdir()):  # a work dir from before recipe.json
        legacy = work / LEGACY_RENDER
        have = {"render": json.loads(legacy.read_text()) if legacy.is_file() else {}, "precision": "bf16"}
    else:
        have = None
    asked = {k: v for k, v in (("fovy", fovy), ("goal_marker", goal_marker)) if v is not None}
    render = MetaWorldConfig(task=TASKS[0], **((have["render"] if have else {}) | asked)).render()
    precision = (
        have["precision"] if have and precision == "auto" else resolve_precision(precision, resolve_device("auto"))
    )
    want = {"render": render, "precision": precision}
    if have is not None and want != have:
        raise SuiteError(
            f"{work}: its stages render Meta-World with {_describe(have)}, not {_describe(want)}; "
            "use another --work for other settings"
        )
    if not path.is_file():
        write_json(path, want)
    return want


def _collect(work: Path, name: str, **settings) -> None:
    from wpe.collect import CollectConfig, collect

    cfg = CollectConfig(
        env="metaworld", tasks=TASKS, max_steps=MAX_STEPS, test_fraction=0.25, **_recipe(work)["render"], **settings
    )
    collect(cfg, work / name)


def _codec(work: Path) -> None:
    from wpe.training.codec import CodecTrainConfig, train_codec

    cfg = CodecTrainConfig(steps=1500, batch_size=32, base_channels=32, precision=_recipe(work)["precision"])
    train_codec(work / "data", work / "codec", cfg)


def _world_model(work: Path) -> None:
    from wpe.studies.validation import FidelityValidation
    from wpe.training.config import TrainConfig
    from wpe.training.latents import DEFAULT_CACHE
    from wpe.training.world_model import train

    run = work / "world_model"
    cfg = TrainConfig(
        preset="cpu",
        frame_skip=4,
        clip_length=8,
        batch_size=8,
        lr=3e-4,
        warmup_steps=200,
        steps=4750,
        ckpt_every=250,
        val_every=1000,
        precision=_recipe(work)["precision"],
    )
    train(
        work / "data",
        work / "codec",
        run,
        cfg,
        resume=(run / "latest.json").is_file(),
        cache_dir=DEFAULT_CACHE,
        validate=FidelityValidation(work / "data"),
    )


def _fine_tune(work: Path, name: str, init: str, data: tuple[str, ...]) -> None:
    from wpe.studies.validation import FidelityValidation
    from wpe.training.config import TrainConfig
    from wpe.training.latents import DEFAULT_CACHE
    from wpe.training.world_model import train

    run = work / name
    cfg = TrainConfig(
        frame_skip=4,
        clip_length=8,
        batch_size=8,
        lr=1e-4,
        warmup_steps=50,
        steps=1500,
        ckpt_every=250,
        val_every=500,
        init_from=str(work / init),
        precision=_recipe(work)["precision"],
    )
    data = [work / d for d in data]
    train(
        data,
        "",
        run,
        cfg,
        resume=(run / "latest.json").is_file(),
        cache_dir=DEFAULT_CACHE,
        validate=FidelityValidation(data),
    )


def _policies(work: Path) -> None:
    from wpe.policies.bc import BCConfig, train_bc

    out = work / "policies"
    train_bc(work / "data", out / "train", BCConfig(steps=BC_STEPS[-1], save_at=BC_STEPS[:-1], max_noise=0.1))
    for step in BC_STEPS:
        src = out / "train" / ("final" if step == BC_STEPS[-1] else f"step-{step:06d}")
        for ext in (".safetensors", ".json"):
            shutil.copyfile(src.with_suffix(ext), out / f"bc-{step:04d}{ext}")


def _rollouts(work: Path, name: str, seed: int, episodes: int, record: str | None) -> None:
    cfg = EvalConfig(
        policies=tuple(family(work).values()),
        tasks=TASKS,
        episodes=episodes,
        seed=seed,
        max_steps=MAX_STEPS,
        run_id=name,
        record=record,
        save_videos=record is None,
        **_recipe(work)["render"],
    )
    evaluate(cfg, work / f"{name}.db")


def _replays(work: Path, names: tuple[str, ...]) -> None:
    from wpe.rollout.config import SamplerConfig
    from wpe.rollout.replay import replay_dataset

    sampler = SamplerConfig(precision=_recipe(work)["precision"])
    for name in names:
        replay_dataset(work / "world_model_failures", work / name, work / "replays" / name, "train", sampler=sampler)


def _reward_val(work: Path) -> None:
    _rollouts(work, "reward_val", VAL_SEED, VAL_EPISODES, str(work / "reward_val"))
    _replays(work, ("reward_val",))


def _reward(work: Path) -> None:
    from wpe.reward.classifier import ClassifierConfig, train_classifier

    train_classifier(
        [work / "reward_data", work / "data", work / "failure_data", *(work / "replays" / n for n in REPLAYED)],
        work / "reward.safetensors",
        ClassifierConfig(steps=1500, shift=4, bf16=_recipe(work)["precision"] == "bf16"),
        progress=True,
        val_data=[work / "reward_val", work / "replays" / "reward_val"],
    )


def pack(
    work: Path,
    out: Path,
    truth_store: Path | None = None,
    truth_run: str = "truth",
    names: dict[str, str] | None = None,
) -> Path:
    """Write the shipped suite directory from a work dir's stage outputs. ``names`` maps the
    policy specs of the truth store to suite names (default: the specs the recipe used)."""
    from wpe.training.checkpoint import export_run

    out.mkdir(parents=True, exist_ok=True)
    export_run(work / "world_model_failures", out / "world_model", "bf16")
    shutil.copyfile(work / "reward.safetensors", out / "reward.safetensors")
    (out / "policies").mkdir(exist_ok=True)
    for step in BC_STEPS:
        for ext in (".safetensors", ".json"):
            shutil.copyfile(work / "policies" / f"bc-{step:04d}{ext}", out / "policies" / f"bc-{step:04d}{ext}")
    names = names or {spec: name for name, spec in family(work).items()}
    episodes = []
    store_path = truth_store or work / "truth.db"
    with ResultStore(store_path) as store:
        rows = store.results(run_id=truth_run, env="metaworld", reward=SIM_REWARD, status="ok")
    for r in rows:
        if r.key.policy not in names:
            continue
        video = None
        if r.key.seed == TRUE_SEED and r.video:  # the report shows the first scene of every cell
            video = f"{names[r.key.policy]}/{r.key.task}.mp4"
            (out / "videos" / video).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(store_path.parent / r.video, out / "videos" / video)
        episodes.append(
            {
                "policy": names[r.key.policy],
                "task": r.key.task,
                "seed": r.key.seed,
                "index": r.episode_index,
                "success": r.success,
                "video": video,
            }
        )
    want = set(range(TRUE_SEED, TRUE_SEED + TRUE_EPISODES))
    cells: dict[tuple[str, str], set[int]] = {}
    for e in episodes:
        cells.setdefault((e["policy"], e["task"]), set()).add(e["seed"])
    short = sorted(f"{p}/{t}" for p in POLICIES for t in TASKS if cells.get((p, t)) != want)
    if short:  # suite.json promises these scenes for every cell; errored or missing episodes break that
        raise SuiteError(
            f"{store_path}: run {truth_run!r} lacks ok episodes of scenes {min(want)}-{max(want)} "
            f"for {short[:5]}{' ...' if len(short) > 5 else ''}"
        )
    write_json(
        out / "truth.json", {"source": "Meta-World (metaworld 3.1.1), success at any step", "episodes": episodes}
    )
    write_json(
        out / "suite.json",
        {
            "name": "metaworld-5",
            "tasks": list(TASKS),
            "policies": POLICIES,
            "seed": TRUE_SEED,
            "true_episodes": TRUE_EPISODES,
            "max_steps": MAX_STEPS,
        },
    )
    return out


STAGES: dict[str, tuple[str, Callable[[Path], None]]] = {
    "data": ("data.done", lambda w: _collect(w, "data", noise=(0.0, 0.1, 0.3, 0.5, 1.0), episodes=16)),
    "codec": ("codec/codec.json", _codec),
    "world_model": ("world_model/latest.json", _world_model),
    "policies": ("policies.done", _policies),
    "reward_data": (
        "reward_data.done",
        lambda w: _rollouts(w, "reward_data", REWARD_SEED, REWARD_EPISODES, str(w / "reward_data")),
    ),
    "world_model_tuned": (
        "world_model_tuned/latest.json",
        lambda w: _fine_tune(w, "world_model_tuned", "world_model", ("data", "reward_data")),
    ),
    "failure_data": (
        "failure_data.done",
        lambda w: _collect(
            w, "failure_data", noise=FAILURE_NOISE, perturb=FAILURE_MODES, episodes=FAILURE_EPISODES, seed=FAILURE_SEED
        ),
    ),
    "world_model_failures": (
        "world_model_failures/latest.json",
        lambda w: _fine_tune(w, "world_model_failures", "world_model_tuned", ("data", "reward_data", "failure_data")),
    ),
    "replays": ("replays.done", lambda w: _replays(w, REPLAYED)),
    "reward_val": ("reward_val.done", _reward_val),
    "reward": ("reward.safetensors", _reward),
    "truth": ("truth.done", lambda w: _rollouts(w, "truth", TRUE_SEED, TRUE_EPISODES, None)),
}


def reproduce(
    work: str | Path,
    out: str | Path,
    stages: list[str] | None = None,
    fovy: float | None = None,
    goal_marker: float | None = None,
    precision: str = "auto",
) -> Path | None:
    """Run the recipe's stages into ``work`` (skipping complete ones; a ``.done`` marker is written
    only when a stage returns) and, once every stage is complete, pack the suite into ``out``.
    ``fovy``, ``goal_marker`` and ``precision``: the settings of a new work dir (`fix_recipe`)."""
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    fix_recipe(work, fovy, goal_marker, precision)
    for name in [s for s in STAGES if s in (stages or STAGES)]:  # recipe order, whatever the order asked
        marker, run = STAGES[name]
        if name.startswith("world_model") or not (work / marker).exists():  # training resumes to its last step
            print(f"== stage {name}", flush=True)
            run(work)
            if marker.endswith(".done"):
                (work / marker).write_text("ok\n")
    if not all((work / marker).exists() for marker, _ in STAGES.values()):
        return None
    print("== stage pack", flush=True)
    return pack(work, Path(out))
