"""`wpe reproduce`: the recipe of the metaworld-5 benchmark suite, from nothing to the shipped directory.

Stages (each complete once its marker exists, so an interrupted reproduce resumes; collection,
world-model training and evaluation also resume inside a stage):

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
9. ``reward_bc``    the family rolled out on scenes 6000+: the policies' successes and near
                    misses, for the classifier and the last world model to train on (expert-heavy
                    training sets leave both blind to what the policies do)
10. ``world_model_bc``  fine-tuned again, on ``data`` + ``reward_data`` + ``failure_data`` +
                    ``reward_bc``: the last world model (`FINAL`), the teacher of ``distill``
11. ``replays``     its replays of ``reward_data``, ``failure_data`` and ``reward_bc`` (train
                    split) under their recorded actions, labelled with the true outcomes
12. ``reward_val``  the family rolled out on scenes 4000+, which no stage trains on, and that
                    world model's replays of them: the classifier's validation set, videos like
                    those it will judge (rollouts of scenes the world model has not seen)
13. ``reward``      the success classifier, on the true videos and the replays: generated frames
                    in which a failure looks like a success are labelled failures; its
                    early-stopping step, temperature and thresholds are chosen on ``reward_val``
14. ``truth``       the family's true values in Meta-World on scenes 1000+ (the evaluation scenes)
15. ``distill``     the last world model's one-step student (`wpe.training.distill`), trained on
                    its rollouts of ``reward_bc``'s episodes: the world model the suite ships
                    (`SHIPPED`), at 2.4-2.7x the teacher's world-model frames/s with 94% of its verdicts
                    (docs/benchmarks.md, "On the goal-render suite, with a distilled student")
16. ``pack``        the shipped directory: the student, classifier, policies, true outcomes and
                    the first seed's true videos

Nine stages make a product that later stages or the pack read: the codec, the four world models
(each exported as its bf16 EMA weights, which is what the next fine-tune starts from), the
policies, the classifier, the truth and the student. A products dir (``--products``, in the repository) keeps
each one as its stage finishes and gives it to a work dir that lacks it, so a lost machine costs the
stage in progress; the data sets are deterministic per seed and remade where a missing stage needs
them.

The suite directory it packs is what `wpe demo` reads. Every stage renders Meta-World one way, trains
in one precision and starts from scratch or from another world model (``warm_start``: its codec and
weights start the codec and world-model stages, with shorter schedules), all fixed in
``recipe.json`` by the first call on a work dir (default: the shipped suite's render; ``fovy`` and
``goal_marker`` make frames in which the goal shows, docs/evaluation.md; precision bf16, or fp32
on a CPU without native bf16). The world model carries its render to whatever samples from it.
"""

from __future__ import annotations

import contextlib
import json
import shutil
from collections.abc import Callable, Iterator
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
REPLAYED = ("reward_data", "failure_data", "reward_bc")
FINAL = "world_model_bc"  # the last world model: what replays, and the student's teacher
SHIPPED = "world_model_distilled"  # its one-step student: what the suite ships
VAL_SEED, VAL_EPISODES = 4000, 8
BC_SEED, BC_EPISODES = 6000, 16


def family(root: Path) -> dict[str, str]:
    """The recipe's policies as plain specs over the checkpoints in ``root``/policies."""
    return {n: s.replace("{root}", str(root.resolve())) for n, s in POLICIES.items()}


RECIPE = "recipe.json"  # what a work dir's first call fixed: {"render": ..., "precision": ..., "warm_start": ...}
LEGACY_RENDER = "render.json"  # before recipe.json (2026-12-22): the render alone, training in bf16


def _recipe(work: Path) -> dict:
    return json.loads((work / RECIPE).read_text())


def _describe(recipe: dict) -> str:
    start = f", warm-started from {recipe['warm_start']}" if recipe["warm_start"] else ""
    return f"{recipe['render'] or 'the default render'} in {recipe['precision']}{start}"


def fix_recipe(
    work: Path,
    fovy: float | None = None,
    goal_marker: float | None = None,
    precision: str = "auto",
    warm_start: str | None = None,
    products: Path | None = None,
) -> dict:
    """The work dir's settings, fixed by its first call: its Meta-World render (``fovy`` and
    ``goal_marker`` as `MetaWorldConfig` takes them; None: the default's), the precision of every
    training stage and world-model replay (``auto``: bf16, except fp32 on a CPU without native bf16,
    where bf16 training of the world model ran 30x slower) and the world-model run whose codec and
    weights the codec and world-model stages start from (``warm_start``, the path as given; None:
    from scratch). On a later call None and ``auto`` keep the work dir's; anything else that differs
    is refused. A products dir serves one recipe: a new work dir takes its settings, and a work dir
    of other settings is refused."""
    from wpe.model.run import read_config
    from wpe.sim.metaworld import MetaWorldConfig
    from wpe.torch_utils import resolve_device, resolve_precision

    path = work / RECIPE
    kept = products / RECIPE if products else None
    where = f"{work}: its stages render", "--work"
    if path.is_file():
        have = {"warm_start": None} | _recipe(work)  # recipes of before 2026-12-24 trained from scratch
    elif any(work.iterdir()):  # a work dir from before recipe.json
        legacy = work / LEGACY_RENDER
        render = json.loads(legacy.read_text()) if legacy.is_file() else {}
        have = {"render": render, "precision": "bf16", "warm_start": None}
    elif kept and kept.is_file():
        have, where = json.loads(kept.read_text()), (f"{products}: its products were made rendering", "--products")
    else:
        have = None
    asked = {k: v for k, v in (("fovy", fovy), ("goal_marker", goal_marker)) if v is not None}
    render = MetaWorldConfig(task=TASKS[0], **((have["render"] if have else {}) | asked)).render()
    precision = (
        have["precision"] if have and precision == "auto" else resolve_precision(precision, resolve_device("auto"))
    )
    if warm_start is None and have:
        warm_start = have["warm_start"]
    if warm_start is not None and have is None:
        read_config(Path(warm_start))  # refused now if it is no world-model run, not hours into the recipe
    want = {"render": render, "precision": precision, "warm_start": warm_start}
    if have is not None and want != have:
        raise SuiteError(
            f"{where[0]} Meta-World with {_describe(have)}, not {_describe(want)}; "
            f"use another {where[1]} for other settings"
        )
    if kept and kept.is_file() and (made := json.loads(kept.read_text())) != want:
        raise SuiteError(
            f"{products}: its products were made rendering Meta-World with {_describe(made)}, not "
            f"{_describe(want)} as {work}'s stages; use another --products for other settings"
        )
    if not path.is_file():
        write_json(path, want)
    if kept and not kept.is_file():
        write_json(kept, want)
    return want


def _collect(work: Path, name: str, **settings) -> None:
    from wpe.collect import CollectConfig, collect

    cfg = CollectConfig(
        env="metaworld", tasks=TASKS, max_steps=MAX_STEPS, test_fraction=0.25, **_recipe(work)["render"], **settings
    )
    collect(cfg, work / name)


@contextlib.contextmanager
def _whole(dst: Path) -> Iterator[Path]:
    """A path beside ``dst`` to build it at (not created), renamed to ``dst`` once built: a product,
    which may be its stage's marker, appears whole or not at all."""
    partial = dst.with_name(dst.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.parent.mkdir(parents=True, exist_ok=True)
    yield partial
    if dst.is_dir():
        shutil.rmtree(dst)
    partial.replace(dst)


# Warm-started from a world model of another render, the codec and the world model need fewer steps
# (measured in docs/evaluation.md, "Rebuilding on the goal render").
CODEC_STEPS, WARM_CODEC_STEPS = 1500, 500
WORLD_MODEL_STEPS, WARM_WORLD_MODEL_STEPS = 4750, 2000
WARM_START = "warm_start"  # the work dir's copy of the recipe's warm-start run


def _warm(work: Path) -> Path | None:
    return work / WARM_START if _recipe(work)["warm_start"] else None


def _codec(work: Path) -> None:
    from wpe.model.run import read_config
    from wpe.training.codec import CodecTrainConfig, train_codec

    warm = _warm(work)
    cfg = CodecTrainConfig(
        steps=WARM_CODEC_STEPS if warm else CODEC_STEPS,
        batch_size=32,
        base_channels=32,
        precision=_recipe(work)["precision"],
        init_from=str(warm / read_config(warm).codec) if warm else None,
    )
    with _whole(work / "codec") as partial:
        train_codec(work / "data", partial, cfg)


def _train_world_model(work: Path, name: str, data: tuple[str, ...], **settings) -> None:
    """Train (or resume) the run ``name``_train on ``data``, then export its EMA weights (bf16) as the
    stage's product ``exports/name``: what later stages start from, a products dir keeps and the
    pack ships."""
    from wpe.studies.validation import FidelityValidation
    from wpe.training.checkpoint import export_run
    from wpe.training.config import TrainConfig
    from wpe.training.latents import DEFAULT_CACHE
    from wpe.training.world_model import train

    run, paths = work / f"{name}_train", [work / d for d in data]
    codec = settings.pop("codec", "")
    cfg = TrainConfig(
        frame_skip=4, clip_length=8, batch_size=8, ckpt_every=250, precision=_recipe(work)["precision"], **settings
    )
    resume = (run / "latest.json").is_file()
    train(paths, codec, run, cfg, resume=resume, cache_dir=DEFAULT_CACHE, validate=FidelityValidation(paths))
    export_run(run, work / EXPORTS / name, "bf16")


def _world_model(work: Path) -> None:
    warm = _warm(work)
    _train_world_model(
        work,
        "world_model",
        ("data",),
        codec=str(work / "codec"),
        preset="cpu",
        lr=3e-4,
        warmup_steps=200,
        steps=WARM_WORLD_MODEL_STEPS if warm else WORLD_MODEL_STEPS,
        val_every=500 if warm else 1000,
        init_from=str(warm) if warm else None,
    )


def _fine_tune(work: Path, name: str, init: str, data: tuple[str, ...]) -> None:
    _train_world_model(
        work, name, data, lr=1e-4, warmup_steps=50, steps=1500, val_every=500, init_from=str(work / EXPORTS / init)
    )


# The student of docs/benchmarks.md: one step, 1,500 updates on 64 teacher rollouts of 32 frames (31 min).
DISTILL_STEPS, DISTILL_UPDATES = 1, 1500


def _distill(work: Path) -> None:
    from wpe.training.checkpoint import export_run
    from wpe.training.distill import DistillConfig, distill

    cfg = DistillConfig(
        steps=DISTILL_STEPS,
        episodes=64,
        frames=32,
        train_steps=DISTILL_UPDATES,
        batch_size=8,
        lr=5e-5,
        precision=_recipe(work)["precision"],
    )
    distill(work / EXPORTS / FINAL, work / "reward_bc", work / "distill_train", cfg)
    export_run(work / "distill_train", work / EXPORTS / SHIPPED, "bf16")


def _policies(work: Path) -> None:
    from wpe.policies.bc import BCConfig, train_bc

    train = work / "policies_train"
    train_bc(work / "data", train, BCConfig(steps=BC_STEPS[-1], save_at=BC_STEPS[:-1], max_noise=0.1))
    with _whole(work / "policies") as partial:
        partial.mkdir()
        for step in BC_STEPS:
            src = train / ("final" if step == BC_STEPS[-1] else f"step-{step:06d}")
            for ext in (".safetensors", ".json"):
                shutil.copyfile(src.with_suffix(ext), partial / f"bc-{step:04d}{ext}")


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
    model = work / EXPORTS / FINAL
    for name in names:
        replay_dataset(model, work / name, work / "replays" / name, "train", sampler=sampler)


def _rollouts_and_replays(work: Path, name: str, seed: int, episodes: int) -> None:
    _rollouts(work, name, seed, episodes, str(work / name))
    _replays(work, (name,))


def _reward(work: Path) -> None:
    from wpe.reward.classifier import ClassifierConfig, train_classifier

    train_classifier(
        [
            work / "reward_data",
            work / "data",
            work / "failure_data",
            work / "reward_bc",
            *(work / "replays" / n for n in REPLAYED),
        ],
        work / "reward.safetensors",
        ClassifierConfig(steps=1500, shift=4, bf16=_recipe(work)["precision"] == "bf16"),
        progress=True,
        val_data=[work / "reward_val", work / "replays" / "reward_val"],
    )


def _truth(work: Path) -> None:
    _rollouts(work, "truth", TRUE_SEED, TRUE_EPISODES, None)
    write_truth(work / "truth.db", work / "truth", {spec: name for name, spec in family(work).items()})


def write_truth(store_path: Path, out: Path, names: dict[str, str], truth_run: str = "truth") -> Path:
    """The truth as a suite ships it, from the true episodes of run ``truth_run`` in a store: ``out``
    /truth.json, every cell's outcomes on the evaluation scenes, and videos/ of the first scene of
    every cell (the report shows them). ``names`` maps the store's policy specs to suite names."""
    with ResultStore(store_path) as store:
        rows = store.results(run_id=truth_run, env="metaworld", reward=SIM_REWARD, status="ok")
    episodes, videos = [], {}  # videos: suite path -> the store's file
    for r in rows:
        if r.key.policy not in names:
            continue
        video = None
        if r.key.seed == TRUE_SEED and r.video:
            video = f"{names[r.key.policy]}/{r.key.task}.mp4"
            videos[video] = store_path.parent / r.video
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
    with _whole(out) as partial:
        for video, src in videos.items():
            (partial / "videos" / video).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, partial / "videos" / video)
        partial.mkdir(exist_ok=True)
        source = "Meta-World (metaworld 3.1.1), success at any step"
        write_json(partial / "truth.json", {"source": source, "episodes": episodes})
    return out


def pack(work: Path, out: Path) -> Path:
    """Write the shipped suite directory from a work dir's products: the distilled world model, the
    classifier, the policies and the truth."""
    out.mkdir(parents=True, exist_ok=True)
    shutil.copytree(work / EXPORTS / SHIPPED, out / "world_model", dirs_exist_ok=True)
    shutil.copyfile(work / "reward.safetensors", out / "reward.safetensors")
    shutil.copytree(work / "policies", out / "policies", dirs_exist_ok=True)
    shutil.copytree(work / "truth", out, dirs_exist_ok=True)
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


EXPORTS = "exports"  # the world-model stages' products, beside their training runs
# name -> (marker, what the stage reads, how it runs). A stage is complete once its marker exists: a
# ``.done`` file written when it returns, or its product, which appears whole (renamed into place).
STAGES: dict[str, tuple[str, tuple[str, ...], Callable[[Path], None]]] = {
    "data": ("data.done", (), lambda w: _collect(w, "data", noise=(0.0, 0.1, 0.3, 0.5, 1.0), episodes=16)),
    "codec": ("codec", ("data",), _codec),
    "world_model": (f"{EXPORTS}/world_model", ("data", "codec"), _world_model),
    "policies": ("policies", ("data",), _policies),
    "reward_data": (
        "reward_data.done",
        ("policies",),
        lambda w: _rollouts(w, "reward_data", REWARD_SEED, REWARD_EPISODES, str(w / "reward_data")),
    ),
    "world_model_tuned": (
        f"{EXPORTS}/world_model_tuned",
        ("data", "reward_data", "world_model"),
        lambda w: _fine_tune(w, "world_model_tuned", "world_model", ("data", "reward_data")),
    ),
    "failure_data": (
        "failure_data.done",
        (),
        lambda w: _collect(
            w, "failure_data", noise=FAILURE_NOISE, perturb=FAILURE_MODES, episodes=FAILURE_EPISODES, seed=FAILURE_SEED
        ),
    ),
    "world_model_failures": (
        f"{EXPORTS}/world_model_failures",
        ("data", "reward_data", "failure_data", "world_model_tuned"),
        lambda w: _fine_tune(w, "world_model_failures", "world_model_tuned", ("data", "reward_data", "failure_data")),
    ),
    "reward_bc": (
        "reward_bc.done",
        ("policies",),
        lambda w: _rollouts(w, "reward_bc", BC_SEED, BC_EPISODES, str(w / "reward_bc")),
    ),
    FINAL: (
        f"{EXPORTS}/{FINAL}",
        ("data", "reward_data", "failure_data", "reward_bc", "world_model_failures"),
        lambda w: _fine_tune(w, FINAL, "world_model_failures", ("data", "reward_data", "failure_data", "reward_bc")),
    ),
    "replays": ("replays.done", (*REPLAYED, FINAL), lambda w: _replays(w, REPLAYED)),
    "reward_val": (
        "reward_val.done",
        ("policies", FINAL),
        lambda w: _rollouts_and_replays(w, "reward_val", VAL_SEED, VAL_EPISODES),
    ),
    "reward": (
        "reward.safetensors",
        ("reward_data", "data", "failure_data", "reward_bc", "replays", "reward_val"),
        _reward,
    ),
    "truth": ("truth", ("policies",), _truth),
    "distill": (f"{EXPORTS}/{SHIPPED}", ("reward_bc", FINAL), _distill),
}
# The stages whose product later stages or the pack read, which a products dir keeps (the others
# make data sets, deterministic per seed, that are re-made where they are needed).
PRODUCTS = (
    "codec",
    "world_model",
    "policies",
    "world_model_tuned",
    "world_model_failures",
    FINAL,
    "reward",
    "truth",
    "distill",
)
PACKED = ("distill", "reward", "policies", "truth")  # what `pack` reads


def _copy(src: Path, dst: Path) -> None:
    """Copy a product file or directory so that it appears whole at ``dst``."""
    with _whole(dst) as partial:
        if src.is_dir():
            shutil.copytree(src, partial)
        else:
            shutil.copyfile(src, partial)


def _to_run(work: Path, goal: list[str]) -> list[str]:
    """The incomplete stages that ``goal`` needs, itself included, in recipe order: a complete stage
    needs nothing rerun, so data sets whose products are all there are not made again."""
    need: set[str] = set()
    todo = [g for g in goal if not (work / STAGES[g][0]).exists()]
    while todo:
        name = todo.pop()
        if name not in need:
            need.add(name)
            todo += [d for d in STAGES[name][1] if not (work / STAGES[d][0]).exists()]
    return [s for s in STAGES if s in need]


def reproduce(
    work: str | Path,
    out: str | Path,
    stages: list[str] | None = None,
    fovy: float | None = None,
    goal_marker: float | None = None,
    precision: str = "auto",
    warm_start: str | None = None,
    products: str | Path | None = None,
) -> Path | None:
    """Run the recipe's stages into ``work`` (skipping complete ones; training stages resume to
    their last checkpoint) and, once the pack's inputs are complete, pack the suite into ``out``.
    ``stages``: only these (each run if incomplete, whatever it needs being taken as there);
    default: every incomplete stage the pack needs. ``products``: a directory (in the repository,
    say) that keeps each finished stage's product: a stage's product found there is taken instead
    of running the stage, and a stage run here puts its product there, so a lost work dir costs at
    most the stage in progress and the data sets. ``fovy``, ``goal_marker``, ``precision`` and
    ``warm_start``: the settings of a new work dir (`fix_recipe`)."""
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    products = Path(products) if products else None
    recipe = fix_recipe(work, fovy, goal_marker, precision, warm_start, products)
    if recipe["warm_start"] and not (work / WARM_START).exists():
        kept = products / WARM_START if products else None
        _copy(kept if kept and kept.exists() else Path(recipe["warm_start"]), work / WARM_START)
    if products and recipe["warm_start"] and not (products / WARM_START).exists():
        _copy(work / WARM_START, products / WARM_START)
    for name in PRODUCTS:
        marker = STAGES[name][0]
        if products and (products / marker).exists() and not (work / marker).exists():
            print(f"== stage {name}: its product taken from {products}", flush=True)
            _copy(products / marker, work / marker)
    goal = [s for s in STAGES if s in stages] if stages else list(PACKED)
    for name in _to_run(work, goal) if not stages else [g for g in goal if not (work / STAGES[g][0]).exists()]:
        marker, _, run = STAGES[name]
        print(f"== stage {name}", flush=True)
        run(work)
        if marker.endswith(".done"):
            (work / marker).write_text("ok\n")
        if products and name in PRODUCTS:
            _copy(work / marker, products / marker)
    if not all((work / STAGES[s][0]).exists() for s in PACKED):
        return None
    print("== stage pack", flush=True)
    return pack(work, Path(out))
