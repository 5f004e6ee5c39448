"""Collect labelled episodes from a ground-truth simulator into a native dataset.

Jobs are (task, noise, index); each runs in a worker process and writes its episode files
atomically, and the parent commits it to meta.json. Re-running with the same arguments
skips committed episodes, so a killed collection resumes where it stopped.
"""

from __future__ import annotations

import contextlib
import time
from concurrent.futures import as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from wpe.data.dataset import DatasetInfo, EpisodeRecord
from wpe.data.episode import Episode
from wpe.data.native import NativeDataset, NativeWriter, write_episode_files
from wpe.errors import WpeError
from wpe.processes import worker_pool


@dataclass(frozen=True)
class CollectConfig:
    env: str  # "metaworld" or "gridworld"
    tasks: tuple[str, ...]
    noise: tuple[float, ...] = (0.0,)
    episodes: int = 10  # per (task, noise)
    max_steps: int = 150
    policy: str = "expert"  # "expert" or "random"
    perturb: tuple[str, ...] = ("none",)  # Meta-World expert only: wpe.policies.scripted.PERTURBATIONS
    resolution: int = 64
    camera: str = "corner2"
    fovy: float = 40.0  # Meta-World: vertical field of view (degrees); smaller zooms in
    goal_marker: float | None = None  # Meta-World: `MetaWorldConfig.goal_marker`
    n_squares: int = 1  # gridworld only
    test_fraction: float = 0.2  # share of scene indices held out as the test split
    seed: int = 0
    workers: int = 2
    masks: bool = True


@dataclass(frozen=True)
class Job:
    task: str
    noise: float
    perturb: str
    index: int
    seed: int
    episode_id: str


@dataclass
class CollectResult:
    dataset: NativeDataset
    collected: int
    skipped: int
    frames: int
    seconds: float
    episode_seconds: list[float] = field(default_factory=list)


def is_test_index(i: int, fraction: float) -> bool:
    """Every 1/fraction-th scene index is held out; unlike "the last n", adding episodes later
    never moves an index from one split to the other."""
    return int((i + 1) * fraction) > int(i * fraction)


def provenance(cfg: CollectConfig) -> dict:
    """What must stay the same for a re-run to add to (or resume) an existing dataset."""
    keep = ("env", "max_steps", "policy", "resolution", "camera", "n_squares", "test_fraction", "seed", "masks")
    # The render only where it is not the default, so datasets from before it was an option resume.
    render = _metaworld_config(cfg, cfg.tasks[0]).render() if cfg.env == "metaworld" else {}
    return {"collect": {k: v for k, v in asdict(cfg).items() if k in keep} | render}


def plan_jobs(cfg: CollectConfig) -> list[Job]:
    """Deterministic jobs: episode i of every (task, noise, perturbation) starts from the same
    seed, so noise levels and perturbations share initial scenes, and the test split holds whole
    scenes."""
    jobs = []
    for task in cfg.tasks:
        for perturb in cfg.perturb:
            behaviour = cfg.policy if perturb == "none" else f"{cfg.policy}-{perturb}"
            for noise in cfg.noise:
                for i in range(cfg.episodes):
                    split = "test" if is_test_index(i, cfg.test_fraction) else "train"
                    eid = f"{split}/{task}__{behaviour}-{noise:g}__{i:04d}"
                    jobs.append(Job(task, float(noise), perturb, i, cfg.seed + i, eid))
    return jobs


def _metaworld_config(cfg: CollectConfig, task: str):
    from wpe.sim.metaworld import MetaWorldConfig

    return MetaWorldConfig(
        task=task,
        camera=cfg.camera,
        resolution=cfg.resolution,
        fovy=cfg.fovy,
        max_steps=cfg.max_steps,
        masks=cfg.masks,
        goal_marker=cfg.goal_marker,
    )


def make_sim(cfg: CollectConfig, task: str):
    """The simulator for one task; also validates task and camera names."""
    if cfg.env == "metaworld":
        from wpe.sim.metaworld import MetaWorldSim

        return MetaWorldSim(_metaworld_config(cfg, task))
    if cfg.env == "gridworld":
        from wpe.sim.gridworld import GridWorld, GridWorldConfig

        return GridWorld(GridWorldConfig(n_squares=cfg.n_squares, size=cfg.resolution, max_steps=cfg.max_steps))
    raise WpeError(f"unknown env '{cfg.env}': expected 'metaworld' or 'gridworld'")


def check_behaviour(cfg: CollectConfig) -> None:
    from wpe.policies.scripted import PERTURBATIONS

    if cfg.policy not in ("expert", "random"):
        raise WpeError(f"unknown behaviour policy '{cfg.policy}': expected 'expert' or 'random'")
    if unknown := [m for m in cfg.perturb if m not in PERTURBATIONS]:
        raise WpeError(f"unknown perturbation {unknown[0]!r}: expected one of {', '.join(PERTURBATIONS)}")
    if set(cfg.perturb) != {"none"} and (cfg.env, cfg.policy) != ("metaworld", "expert"):
        raise WpeError(f"perturbations act on the Meta-World expert, not on env {cfg.env!r} policy {cfg.policy!r}")


def make_policy(cfg: CollectConfig, sim, job: Job, seed: int):
    from wpe.policies.scripted import ExpertPolicy, GridExpertPolicy, RandomPolicy

    if cfg.policy == "random":
        return RandomPolicy(sim.action_dim, seed=seed)
    if cfg.env == "gridworld":
        return GridExpertPolicy(sim.config, noise=job.noise, seed=seed)
    return ExpertPolicy(job.task, noise=job.noise, seed=seed, perturb=job.perturb, horizon=cfg.max_steps)


def run_episode(sim, policy, seed: int, max_steps: int) -> tuple[list, list, list, list, bool]:
    """Roll a behaviour policy for max_steps; success if the simulator reported it at any step.

    One action per frame: the last frame's action is chosen but not executed.
    """
    obs = sim.reset(seed)
    policy.reset()
    frames, masks, states, actions = [obs.frame], [obs.mask], [obs.state], []
    success = False
    for _ in range(max_steps):
        action = policy.act(obs)
        actions.append(action)
        obs, ok = sim.step(action)
        success |= bool(ok)
        frames.append(obs.frame)
        masks.append(obs.mask)
        states.append(obs.state)
    actions.append(policy.act(obs))
    return frames, masks, states, actions, success


class _Worker:
    """Per-process state: one simulator per task, built on first use."""

    sims: dict = {}

    @classmethod
    def run(cls, args: tuple[CollectConfig, Job, str]) -> tuple[EpisodeRecord, float]:
        cfg, job, root = args
        start = time.perf_counter()
        if job.task not in cls.sims:
            cls.sims[job.task] = make_sim(cfg, job.task)
        sim = cls.sims[job.task]
        # A policy seed per (scene, noise, perturbation): jobs sharing a scene draw different noise.
        # Unperturbed jobs keep the seed they had before perturbations existed.
        entropy = [job.seed, int(round(job.noise * 1e6))]
        if job.perturb != "none":
            entropy.append(int.from_bytes(job.perturb.encode(), "little"))
        seed = int(np.random.SeedSequence(entropy).generate_state(1)[0])
        policy = make_policy(cfg, sim, job, seed)
        frames, masks, states, actions, success = run_episode(sim, policy, job.seed, cfg.max_steps)
        episode = Episode(
            frames=np.stack(frames),
            actions=np.stack(actions).astype(np.float32),
            instruction=sim.instruction,
            success=success,
            states=np.stack(states),
            masks=np.stack(masks) if masks[0] is not None else None,
            task=job.task,
            source=f"{cfg.env}:{cfg.policy}(noise={job.noise:g}"
            + ("" if job.perturb == "none" else f", perturb={job.perturb}")
            + ")",
            seed=job.seed,
        )
        record = write_episode_files(root, job.episode_id, episode, sim.fps)
        return record, time.perf_counter() - start


def _dataset_info(cfg: CollectConfig) -> DatasetInfo:
    sim = make_sim(cfg, cfg.tasks[0])
    try:
        return DatasetInfo(
            fps=sim.fps,
            height=cfg.resolution,
            width=cfg.resolution,
            action_dim=sim.action_dim,
            action_names=list(sim.action_names),
            camera=cfg.camera if cfg.env == "metaworld" else "",
            source=cfg.env,
            render=sim.config.render() if cfg.env == "metaworld" else {},
        )
    finally:
        sim.close()


def collect(cfg: CollectConfig, out: str | Path, progress: bool = True) -> CollectResult:
    check_behaviour(cfg)
    for task in cfg.tasks[1:]:
        make_sim(cfg, task).close()  # fail on a bad task name before any work starts
    start = time.perf_counter()
    writer = NativeWriter(out, _dataset_info(cfg), provenance(cfg))
    jobs = plan_jobs(cfg)
    todo = [j for j in jobs if not writer.has(j.episode_id)]
    frames, seconds = 0, []
    args = [(cfg, j, str(out)) for j in todo]
    bar = tqdm(total=len(todo), desc="collect", unit="ep", disable=not progress)
    with contextlib.ExitStack() as stack:
        if cfg.workers <= 1:
            results = map(_Worker.run, args)
        else:
            pool = stack.enter_context(worker_pool(cfg.workers))
            results = (f.result() for f in as_completed([pool.submit(_Worker.run, a) for a in args]))
        try:
            for record, secs in results:
                writer.commit(record)
                frames += record.length
                seconds.append(secs)
                bar.update(1)
                bar.set_postfix(fps=f"{frames / (time.perf_counter() - start):.0f}")
        finally:
            bar.close()
            for sim in _Worker.sims.values():
                sim.close()
            _Worker.sims.clear()
    dataset = writer.finalize()
    return CollectResult(dataset, len(todo), len(jobs) - len(todo), frames, time.perf_counter() - start, seconds)
