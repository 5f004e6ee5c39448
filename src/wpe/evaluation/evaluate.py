"""Monte Carlo policy evaluation (Eq. 2 of the paper): N rollouts per (policy, task), in the
world model or in the true simulator, with one loop for both.

The loop only sees the shared vector-env interface (`wpe.rollout.base`), so a policy meets the
same frames, frame rate and chunk rules in both. World-model rollouts start from the
simulator's first frame of the same scene seed the true run uses, and every policy instance
is reset with that seed, so a noisy policy draws the same noise in both runs. Where there is no
simulator (e.g. Bridge with the WorldGym model), ``starts`` names a directory of start images
with their instructions (`wpe.evaluation.starts`), whose folders are the tasks.

Episodes are planned in the results store first and each is stored as soon as its batch ends: a
killed run started again runs only what is missing. A policy that fails (wrong shape, NaN,
time-out, disconnect, an exception) ends only its own episode, which is stored as an error
with the reason; errors are never counted as success or failure. So does a reward model that
gives no judgement (it raised, or a VLM judge got no answer past its retries): the episode is
stored as a ``reward_error`` with its video, and ``retry_errors`` judges that stored video again
instead of rolling the episode out again.

World-model rollouts also store the raw actions they executed (``actions/...npz`` beside the
store, `rollout_file`), so how far a policy drove the world model from its training actions can
be computed later (`wpe.evaluation.flags`) without rolling out again. ``samples`` K > 1 rolls every
world-model start out K times: sample 0 is the episode (the same rows and values as with K = 1),
samples 1..K-1 start from the same frame with the same policy seed under other sampling noise
(`sample_seed`) and are stored apart (`ResultStore.samples`), never counted in a value.

Policy and reward specs are scrubbed of credentials wherever they are stored or printed.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from concurrent.futures import FIRST_EXCEPTION, wait
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from wpe.data.video import read_video, write_lossless, write_video
from wpe.errors import WpeError
from wpe.evaluation.starts import StartImages
from wpe.evaluation.stats import SuccessEstimate, success_rate
from wpe.evaluation.store import (  # the rollout files' layout is the store's; re-exported for readers
    ACTIONS,
    FRAMES,
    REWARD_ERROR,
    VIDEOS,
    EpisodeKey,
    EpisodeResult,
    ResultStore,
    StoreError,
    file_slug,
    plan_grid,
    rollout_file,
    select_shard,
)
from wpe.identity import canonical
from wpe.io import atomic_path
from wpe.policies.base import RAISED, TIMEOUT, WRONG_SHAPE, Policy, PolicyError, validate_actions
from wpe.policies.factory import make_policy
from wpe.rollout.config import SamplerConfig
from wpe.secrets import scrub_spec

SIM_REWARD = "sim"  # the simulator's own success flag (success at any step)
WORLD_MODEL = "worldmodel:"
# A policy that timed out this many times in a row (each time ending its episode) counts as hung: its
# other episodes in this run are stored as timeout errors at once instead of each waiting out the
# timeout (a hung server would cost hours), and --retry-errors runs them once it answers again.
HUNG_AFTER = 3
PARTIAL_CRITERIA = "partial_criteria"  # the run setting of its trials' criteria (`criteria_setting`)


class EvaluationError(WpeError, ValueError):
    """An evaluation that cannot run as configured."""


@dataclass
class EvalConfig:
    policies: tuple[str, ...]
    tasks: tuple[str, ...]
    env: str = "metaworld"  # "metaworld", or "worldmodel:RUN" for a trained world-model run
    reward: str = SIM_REWARD  # "sim" (Meta-World only), or a reward spec: classifier:PATH, vlm:..., ...
    # How the reward model is reached, not what it judges, so not part of the reward's identity
    # (a changed timeout resumes the same run): VLMConfig fields such as attempts, timeout_s,
    # api_key_env, cache. Only VLM specs take them.
    reward_options: dict[str, Any] = field(default_factory=dict)
    episodes: int = 8  # per (policy, task)
    # Episode i starts from scene seed + i. `wpe collect` uses seeds 0, 1, ...: the default
    # keeps evaluation scenes out of any collected training data.
    seed: int = 1000
    max_steps: int = 150  # raw simulator steps per episode
    batch_size: int = 8  # rollouts advanced together
    run_id: str = "eval"
    shard: str | None = None  # "i/n": this process runs its share of the plan
    retry_errors: bool = False
    save_videos: bool = True
    # Also write every finished true-simulator episode (every raw frame, the executed actions, the
    # simulator's state at each frame and its success label) into this native dataset: labelled
    # policy rollouts to train a reward classifier or a world model on.
    record: str | None = None
    # The simulator: Meta-World runs and the first frames of world-model rollouts. A world model's
    # own data settings (resolution, camera, fovy, goal marker, frame skip) override these, so its
    # start frames look like its training frames.
    resolution: int = 64
    camera: str = "corner2"
    fovy: float = 40.0
    goal_marker: float | None = None  # `MetaWorldConfig.goal_marker`
    frame_skip: int = 4
    # World-model episodes start from these images (`wpe.evaluation.starts`: the WorldGym harness's
    # layout, its folders the tasks) instead of the simulator's first frames of the scene seeds.
    starts: str | None = None
    sampler: SamplerConfig = SamplerConfig()  # world-model sampling
    weights: str = "ema"
    # auto|cpu|cuda|cuda:N (`wpe.torch_utils.resolve_device`): the world model, BC policies and the
    # reward classifier run there. The run's settings record the type it resolved to, cpu or cuda,
    # which a resume must match (stores from before it was recorded ran on the CPU).
    device: str = "auto"
    history: int = 8  # most recent frames handed to the policy
    max_calls: int = 64  # policy calls allowed to fill one env step with whole world-model frames
    # World-model rollouts per start: sample 0 is the episode, 1..K-1 the same start under other
    # sampling noise, stored apart to measure the world model's disagreement. Not a setting of the
    # run: raising it later adds the missing samples and re-runs nothing.
    samples: int = 1
    # Processes on this machine that split the episodes, batch by batch, each with its share of
    # torch's CPU threads (`evaluate`). On a CPU, single-threaded processes outrun one process's
    # thread pool, which the small kernels of a rollout leave idle much of the time.
    workers: int = 1

    def __post_init__(self) -> None:
        if not self.policies or not self.tasks:
            raise EvaluationError("evaluation needs at least one policy and one task")
        for name in ("episodes", "batch_size", "history", "samples", "workers"):
            if getattr(self, name) < 1:
                raise EvaluationError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.env != "metaworld" and not (self.env.startswith(WORLD_MODEL) and len(self.env) > len(WORLD_MODEL)):
            raise EvaluationError(f"env must be 'metaworld' or 'worldmodel:RUN', got {self.env!r}")
        if self.env != "metaworld" and self.reward == SIM_REWARD:
            raise EvaluationError(
                "reward 'sim' reads the simulator's success flag, which a world model does not "
                "have: pass a reward model (classifier:PATH, vlm[:MODEL[@URL]], vlm[paper]:..., vlm[worldgym]:...)"
            )
        if self.reward == SIM_REWARD and self.reward_options:
            raise EvaluationError(f"reward 'sim' takes no options, got {sorted(self.reward_options)}")
        if self.record and self.env != "metaworld":
            raise EvaluationError(f"record: only true-simulator episodes are recorded as data, not {self.env!r}")
        if self.record and self.shard:
            raise EvaluationError("record: shards would overwrite each other's dataset index; record unsharded")
        if self.starts and not self.world_model_run:
            raise EvaluationError(f"starts: only world-model rollouts start from images, not {self.env!r}")
        if self.samples > 1 and not self.world_model_run:
            raise EvaluationError(
                f"samples: only world-model rollouts have sampling noise to draw again, not {self.env!r} "
                f"(got samples={self.samples})"
            )

    @property
    def world_model_run(self) -> str | None:
        return self.env[len(WORLD_MODEL) :] if self.env.startswith(WORLD_MODEL) else None

    @property
    def seeds(self) -> list[int]:
        return [self.seed + i for i in range(self.episodes)]


@dataclass
class Summary:
    """Per (policy, task): the success estimate of this run's stored episodes."""

    env: str
    reward: str
    estimates: dict[tuple[str, str], SuccessEstimate]
    ran: int  # episodes run (or re-judged) by this call
    errors: int  # of those, stored as errors
    seconds: float
    error_reasons: dict[str, int] = field(default_factory=dict)
    rejudged: int = 0  # of ``ran``, reward errors judged again from their stored video, not re-rolled
    samples: int = 0  # of ``ran``, extra world-model samples (not in ``estimates``)
    # Episodes left to another live evaluation of the store that claimed them, by holder.
    elsewhere: dict[str, int] = field(default_factory=dict)
    workers: int = 1  # processes that ran episodes
    # Of ``errors``, episodes stored without asking their policy, which counted as hung (HUNG_AFTER), by policy.
    hung: dict[str, int] = field(default_factory=dict)
    # Planned episodes and samples stored as errors before this call and left as they are (no retry_errors).
    errors_left: int = 0

    def table(self) -> str:
        lines = [
            f"{self.env}, reward {scrub_spec(self.reward)}: success rate ± SE (over groups of 8 episodes; per episode "
            "with fewer than 16) [95% bootstrap]",
            "",
            "| policy | task | n | success | errors or no verdict |",
            "|---|---|---|---|---|",
        ]
        for (p, t), e in sorted(self.estimates.items()):
            lines.append(
                f"| {p} | {t} | {e.n} | {e.mean:.3f} ± {e.se:.3f} [{e.low:.3f}, {e.high:.3f}] | {e.n_errors} |"
            )
        return "\n".join(lines) + "\n"


def _reason(exc: BaseException) -> str:
    reason = exc.reason if isinstance(exc, PolicyError) else RAISED
    return f"{reason}: {type(exc).__name__}: {exc}"


def _protocol(reward: str) -> str:
    """The judge protocol of a VLM reward spec; "" for other rewards."""
    from wpe.reward.factory import vlm_protocol

    return (vlm_protocol(reward) or ("",))[0]


def judges_mp4(reward: str) -> bool:
    """Whether ``reward`` judges a rollout's mp4 rather than its frames: the paper's judge does, as
    the authors judged their saved H.264 videos."""
    from wpe.reward.protocols import PAPER

    return _protocol(reward) == PAPER


def judged_video(root: Path, row: EpisodeResult, mp4: bool) -> np.ndarray:
    """What a judge is given of ``row``'s stored rollout (``root``: its store's directory), as a
    live judge was: the mp4's frames where ``mp4`` (`judges_mp4`), else the rollout's own frames
    from their lossless copy (the mp4's in a store from before those were kept)."""
    frames = root / rollout_file(row.key, row.sample, FRAMES, root)
    return read_video(root / row.video if mp4 or not frames.is_file() else frames)


def sample_seed(seed: int, sample: int) -> int:
    """The world model's noise seed of sample ``sample`` of the start of scene seed ``seed``:
    the seed itself for sample 0 (the episode), else one drawn from (seed, sample), reproducible
    and unrelated to the noise of any other start's samples."""
    return seed if sample == 0 else int(np.random.SeedSequence([seed, sample]).generate_state(1)[0])


def policy_keys(specs: Iterable[str]) -> dict[str, str]:
    """Store key -> spec of each policy, in order. Keys are policy identities (specs without
    client-only options such as ?timeout=, so changing one resumes a run) with their paths
    resolved (`wpe.identity.canonical`), scrubbed of credentials: what `EpisodeKey` holds."""
    from wpe.policies.factory import policy_identity

    keys: dict[str, str] = {}
    for spec in specs:
        key = scrub_spec(canonical(policy_identity(spec)))
        if keys.setdefault(key, spec) != spec:
            raise EvaluationError(
                "two policy specs differ only in credentials, client-only options or how they name a file, "
                f"and would share results: {key}"
            )
    return keys


def planned_episodes(cfg: EvalConfig) -> list[tuple[EpisodeKey, int]]:
    """The (key, episode index) pairs an evaluation runs: its grid, or its shard of the grid."""
    entries = plan_grid(cfg.run_id, list(policy_keys(cfg.policies)), cfg.tasks, cfg.seeds, cfg.env, cfg.reward)
    return list(select_shard(entries, cfg.shard)) if cfg.shard else entries


def pending_episodes(
    cfg: EvalConfig, store: ResultStore, plan: list[tuple[EpisodeKey, int]]
) -> list[tuple[EpisodeKey, int, int]]:
    """What is left to run of ``plan`` (`planned_episodes`, planned in the store), as (key, index,
    sample): the episodes (sample 0) first, then each extra sample of every planned start."""
    mine = {key for key, _ in plan}
    return [
        (k, i, s) for s in range(cfg.samples) for k, i in store.pending(cfg.run_id, cfg.retry_errors, s) if k in mine
    ]


def errors_left(
    cfg: EvalConfig, store: ResultStore, plan: list[tuple[EpisodeKey, int]], pending: list[tuple[EpisodeKey, int, int]]
) -> int:
    """How many of ``plan``'s episodes and samples are stored as errors that ``pending`` (`pending_episodes`
    of ``cfg``) leaves as they are: all of them without ``retry_errors``, none with it."""
    if cfg.retry_errors:
        return 0
    return len(pending_episodes(replace(cfg, retry_errors=True), store, plan)) - len(pending)


def batches(
    pending: list[tuple[EpisodeKey, int, int]], batch_size: int
) -> Iterator[tuple[str, int, list[tuple[EpisodeKey, int]]]]:
    """The batches ``pending`` (`pending_episodes`) runs in, as (task, sample, entries): one task and
    sample each (a Meta-World env holds one scene per rollout; the episodes batch as they would
    without extra samples), near-equal in size, at most ``batch_size``."""
    groups: dict[tuple[int, str], list[tuple[EpisodeKey, int]]] = {}
    for key, index, sample in pending:
        groups.setdefault((sample, key.task), []).append((key, index))
    for (sample, task), entries in groups.items():
        count = -(-len(entries) // batch_size)
        for part in np.array_split(np.arange(len(entries)), count):
            yield task, sample, [entries[j] for j in part]


def estimates(cfg: EvalConfig, store: ResultStore) -> dict[tuple[str, str], SuccessEstimate]:
    """Per (policy, task), over exactly the planned episodes (a store may hold more seeds)."""
    planned = {key for key, _ in planned_episodes(cfg)}
    cells: dict[tuple[str, str], list[float | None]] = {}
    for r in store.results(run_id=cfg.run_id, env=cfg.env, reward=cfg.reward):
        if r.key in planned:
            cells.setdefault((r.key.policy, r.key.task), []).append(r.outcome)
    return {cell: success_rate(x) for cell, x in cells.items()}


class Evaluator:
    """Runs the pending episodes of an `EvalConfig` into a results store."""

    def __init__(self, cfg: EvalConfig, store: ResultStore, progress: bool = True):
        self.cfg, self.store, self.progress = cfg, store, progress
        self.root = store.path.parent  # rollout files lie under it, at `rollout_file`
        self._wm = None
        self._sims: dict[tuple[str, int], Any] = {}
        self._reward = None
        self._writer = None
        self._timeouts: dict[str, int] = {}  # policy -> time-outs in a row (`HUNG_AFTER`)
        self.hung: dict[str, int] = {}  # policy -> episodes stored without asking it, as it counted as hung
        from wpe.torch_utils import resolve_device

        self.device = resolve_device(cfg.device)
        if run := cfg.world_model_run:
            from wpe.model.run import load_world_model

            self._wm = load_world_model(run, self.device, weights=cfg.weights)
        self._starts = None
        if cfg.starts:
            self._starts = StartImages(cfg.starts)
            if unknown := sorted(set(cfg.tasks) - set(self._starts.tasks)):
                raise EvaluationError(f"{cfg.starts}: no tasks {unknown}; its tasks are {sorted(self._starts.tasks)}")
        from wpe.sim.metaworld import MetaWorldSim
        from wpe.sim.vector import world_model_render

        self.action_dim = self._wm.action_dim if self._wm else MetaWorldSim.action_dim
        # The simulator's render (`MetaWorldVectorEnv` arguments): a world model's own where there is one.
        self.render = (
            world_model_render(self._wm.config.data)
            if self._wm
            else {
                "frame_skip": cfg.frame_skip,
                "resolution": cfg.resolution,
                "camera": cfg.camera,
                "fovy": cfg.fovy,
                "goal_marker": cfg.goal_marker,
            }
        )
        self._judges_mp4 = judges_mp4(cfg.reward)
        if cfg.reward != SIM_REWARD:
            from wpe.reward.factory import make_reward

            self._reward = make_reward(cfg.reward, str(self.device), **cfg.reward_options)
        # Policies are built from the raw specs, their weights on the evaluation's device unless a
        # spec names one.
        self._specs = policy_keys(cfg.policies)
        for spec in self._specs.values():
            self._make_policy(spec, cfg.seed).close()  # fail now, not hours later

    def _make_policy(self, spec: str, seed: int) -> Policy:
        return make_policy(spec, action_dim=self.action_dim, seed=seed, device=str(self.device))

    def _is_hung(self, policy: str) -> bool:
        return self._timeouts.get(policy, 0) >= HUNG_AFTER

    def _not_asked(self, policy: str) -> str:
        """The error of an episode of ``policy`` (hung: `HUNG_AFTER`) stored without asking it."""
        self.hung[policy] = self.hung.get(policy, 0) + 1
        why = f"not asked: it timed out on {HUNG_AFTER} episodes in a row, so it counts as hung in this run"
        name = scrub_spec(self._specs[policy])  # as the policy names itself in its own errors
        return _reason(PolicyError(name, TIMEOUT, f"{why} (--retry-errors runs this episode again)"))

    # --- environments ----------------------------------------------------------------------

    def _sim(self, task: str, n: int):
        """A Meta-World vector env of n rollouts of ``task``, kept for the next batch of n. Batches
        come task by task, so the envs of other tasks are closed (each sim holds a renderer)."""
        from wpe.sim.vector import MetaWorldVectorEnv

        for old in [k for k in self._sims if k[0] != task]:
            self._sims.pop(old).close()
        key = (task, n)
        if key not in self._sims:
            if self._wm is not None:
                env = MetaWorldVectorEnv.from_world_model(self._wm, n, task, max_steps=self.cfg.max_steps)
            else:
                env = MetaWorldVectorEnv(n, task, max_steps=self.cfg.max_steps, **self.render)
            self._sims[key] = env
        return self._sims[key]

    def _start(self, task: str, seeds: list[int], sample: int = 0):
        """Reset the env a batch runs in (world-model noise: that of ``sample``); returns (env,
        first observations, info)."""
        if self._wm is None:
            sim = self._sim(task, len(seeds))
            obs, info = sim.reset(seed=seeds)
            return sim, obs, info
        from wpe.rollout.env import WorldModelEnv

        if self._starts is not None:  # episode i of a task: its start image i (`StartImages.trial`)
            data = self._wm.config.data
            episodes = [s - self.cfg.seed for s in seeds]
            obs = np.stack([self._starts.frame(task, i, data.height, data.width) for i in episodes])
            instructions = [_instruction(task, i, self._starts) for i in episodes]
        else:  # the simulator's first frames: one sim renders them all
            obs, instructions = self._sim(task, 1).first_frames(seeds)
        env = WorldModelEnv(self._wm, len(seeds), max_steps=self.cfg.max_steps, sampler=self.cfg.sampler)
        noise = [sample_seed(s, sample) for s in seeds]
        obs, info = env.reset(seed=noise, options={"frames": obs, "instruction": instructions})
        return env, obs, info

    # --- episodes --------------------------------------------------------------------------

    def _chunk(
        self, policy: Policy, frames: np.ndarray, instruction: str, k: int, state: np.ndarray | None = None
    ) -> np.ndarray:
        """Ask until the actions fill whole world-model frames (a multiple of the frame skip); ``state``
        is the env's proprioceptive state (None in the world model)."""
        parts, n = [], 0
        for _ in range(self.cfg.max_calls):
            a = validate_actions(policy.act(frames, instruction, state), self.action_dim, policy.name)
            parts.append(a)
            n += len(a)
            if n % k == 0:
                return np.concatenate(parts)
        raise PolicyError(
            policy.name,
            WRONG_SHAPE,
            f"{self.cfg.max_calls} calls gave {n} actions, not a multiple of the frame skip {k}",
        )

    def run_batch(self, task: str, entries: list[tuple[EpisodeKey, int]], sample: int = 0) -> Iterator[EpisodeResult]:
        """Roll out one batch of episodes of ``task`` together (they end together; with ``sample``
        k >= 1, their extra sample k) and yield each one's result as soon as it is judged."""
        if all(self._is_hung(key.policy) for key, _ in entries):  # nothing to roll out
            for key, index in entries:
                yield EpisodeResult(key, index, "error", error=self._not_asked(key.policy), sample=sample)
            return
        seeds = [k.seed for k, _ in entries]
        t0 = time.perf_counter()
        env, obs, info = self._start(task, seeds, sample)
        n, k = len(entries), env.frame_skip
        instructions = [str(s) for s in info["instruction"]]
        policy_s, errors = [0.0] * n, [None] * n
        policies: list[Policy | None] = []
        try:
            for i, (key, _) in enumerate(entries):
                try:
                    p = self._make_policy(self._specs[key.policy], key.seed)
                    p.reset(instructions[i], key.seed)
                    policies.append(p)
                except Exception as exc:  # e.g. a policy server that is down: this episode errs
                    policies.append(None)
                    errors[i] = _reason(exc)
                    env.stop([i])
            history = [[o] for o in obs]
            executed: list[list[np.ndarray]] = [[] for _ in range(n)]
            env_s = time.perf_counter() - t0
            while not env.done.all():
                chunks: list[np.ndarray] = [np.zeros((k, self.action_dim), np.float32)] * n
                for i in np.flatnonzero(~env.done):
                    policy = entries[i][0].policy
                    if self._is_hung(policy):  # since this batch started
                        errors[i] = self._not_asked(policy)
                        env.stop([i])
                        continue
                    start = time.perf_counter()
                    try:
                        frames = np.stack(history[i][-self.cfg.history :])
                        chunks[i] = self._chunk(policies[i], frames, instructions[i], k, env.state(i))
                        self._timeouts[policy] = 0
                    except Exception as exc:
                        errors[i] = _reason(exc)
                        env.stop([i])
                        if isinstance(exc, PolicyError) and exc.reason == TIMEOUT:
                            self._timeouts[policy] = self._timeouts.get(policy, 0) + 1
                    policy_s[i] += time.perf_counter() - start
                if env.done.all():
                    break
                start = time.perf_counter()
                obs, _, _, _, info = env.step(chunks)
                env_s += time.perf_counter() - start
                for i in np.flatnonzero(info["active"]):
                    history[i].append(obs[i])
                    executed[i].append(np.clip(chunks[i], env.action_low, env.action_high))
        finally:
            for p in policies:
                if p is not None:
                    p.close()
        for i, (key, index) in enumerate(entries):
            timings = {"policy_s": policy_s[i], "env_s": env_s / n}
            try:
                yield self._finish(env, info, i, key, index, errors[i], timings, executed[i], sample)
            except Exception as exc:  # e.g. disk full writing the video: this episode errs, the rest are kept
                yield EpisodeResult(
                    key,
                    index,
                    "error",
                    timings=timings,
                    error=f"{RAISED}: storing the episode failed: {type(exc).__name__}: {exc}",
                    sample=sample,
                )

    def _record(self, env, i: int, key: EpisodeKey, success: bool, executed: list[np.ndarray]) -> None:
        """Write a finished simulator episode to the ``record`` dataset, one action per frame."""
        from wpe.data.dataset import DatasetInfo
        from wpe.data.episode import Episode
        from wpe.data.native import NativeWriter

        sim = env.sims[i]
        if self._writer is None:
            c = self.cfg
            info = DatasetInfo(
                fps=sim.fps,
                height=env.height,
                width=env.width,
                action_dim=env.action_dim,
                action_names=list(sim.action_names),
                camera=sim.config.camera,
                source="metaworld",
                render=sim.config.render(),
            )
            # Plus the render options that are not the defaults, so records from before they were resume.
            provenance = {
                "writer": "wpe evaluate",
                "env": "metaworld",
                "resolution": env.height,
                "camera": sim.config.camera,
                "fovy": sim.config.fovy,
                **sim.config.render(),
            }
            self._writer = NativeWriter(c.record, info, provenance)
        episode_id = f"train/{key.task}__{file_slug(key.policy)}__{key.seed:06d}"
        if self._writer.has(episode_id):
            return
        frames = env.video(i, raw=True)
        actions = np.concatenate(executed)[: len(frames) - 1]
        # The last frame's action was never executed; repeat the one before, as a placeholder.
        actions = np.concatenate([actions, actions[-1:]]).astype(np.float32)
        self._writer.add(
            episode_id,
            Episode(
                frames=frames,
                actions=actions,
                instruction=sim.instruction,
                success=success,
                states=env.states(i),
                task=key.task,
                source=f"wpe evaluate: {key.policy}",
                seed=key.seed,
            ),
        )

    def _finish(
        self,
        env,
        info: dict,
        i: int,
        key: EpisodeKey,
        index: int,
        error: str | None,
        timings: dict[str, float],
        executed: list[np.ndarray],
        sample: int = 0,
    ) -> EpisodeResult:
        if error is not None:
            return EpisodeResult(key, index, "error", error=error, timings=timings, sample=sample)
        if self.cfg.record:
            self._record(env, i, key, bool(info["success_any"][i]), executed)
        if self._wm is not None:
            # Past the episode's end a chunk's actions were not executed: n frames took n*k of them.
            actions = np.concatenate(executed)[: int(info["frame"][i]) * env.frame_skip]
            with atomic_path(self.root / rollout_file(key, sample, ACTIONS, self.root)) as tmp:
                np.savez(tmp, actions=actions.astype(np.float32), frame_skip=np.int64(env.frame_skip))
        # World-model videos are decoded on demand: only when stored or judged.
        video = env.video(i) if self.cfg.save_videos or self._reward is not None else None
        path = None
        if self.cfg.save_videos:
            rel, fps = rollout_file(key, sample, VIDEOS, self.root), env.metadata["render_fps"]
            write_video(self.root / rel, video, fps=fps)
            # The mp4 is lossy: a rescore judges these, the frames this run's judge sees.
            write_lossless(self.root / rollout_file(key, sample, FRAMES, self.root), video, fps)
            path = str(rel)
            if self._judges_mp4:  # the authors' judge saw their saved, H.264-compressed video
                video = read_video(self.root / rel)
        if self._reward is None:
            ok = bool(info["success_any"][i])
            return EpisodeResult(key, index, "ok", ok, float(ok), path, timings)
        return self._judge(video, str(info["instruction"][i]), key, index, path, timings, sample)

    def _judge(
        self,
        video: np.ndarray,
        instruction: str,
        key: EpisodeKey,
        index: int,
        path: str | None,
        timings: dict,
        sample: int = 0,
    ) -> EpisodeResult:
        """The reward model's verdict on a finished rollout. No judgement (the model raised, or
        gave a verdict with an error, e.g. a VLM judge past its retries) is a reward error that
        keeps the video, not a failure."""
        start = time.perf_counter()
        try:
            verdict = self._reward.judge(video, instruction, key.task, _criterion(key.task, index, self._starts))
            error = None if verdict.error is None else f"{REWARD_ERROR}: no verdict: {verdict.error}"
        except Exception as exc:  # the reward model failed on this video: no verdict, not a failure
            error = f"{REWARD_ERROR}: {type(exc).__name__}: {exc}"
        timings["reward_s"] = time.perf_counter() - start
        if error is not None:
            return EpisodeResult(key, index, "error", video=path, timings=timings, error=error, sample=sample)
        return EpisodeResult(key, index, "ok", verdict.success, verdict.score, path, timings, sample=sample)

    def _discard(self, result: EpisodeResult) -> None:
        """Delete the files a rollout wrote for ``result``, whose row the store failed to commit: the
        episode is still pending, and nothing must point a later reader at files of no row."""
        files = [result.video, str(rollout_file(result.key, result.sample, FRAMES, self.root))] if result.video else []
        if self._wm is not None and (result.status == "ok" or result.reward_error):
            files.append(str(rollout_file(result.key, result.sample, ACTIONS, self.root)))
        for rel in files:
            (self.root / rel).unlink(missing_ok=True)

    def _rejudgeable(self, row: EpisodeResult | None) -> bool:
        """A reward error whose rollout's video is stored: judged again, not rolled out again."""
        return (
            self._reward is not None
            and row is not None
            and row.reward_error
            and row.video is not None
            and (self.root / row.video).is_file()
        )

    def rejudge(self, row: EpisodeResult) -> EpisodeResult:
        """Judge the stored video of a reward-error row again (its rollout's timings are kept)."""
        timings = {k: v for k, v in row.timings.items() if k != "reward_s"}
        key, index, sample = row.key, row.episode_index, row.sample
        try:
            video = judged_video(self.root, row, self._judges_mp4)
        except Exception as exc:  # an unreadable video stays a reward error
            error = f"{REWARD_ERROR}: reading the stored video failed: {type(exc).__name__}: {exc}"
            return EpisodeResult(key, index, "error", video=row.video, timings=timings, error=error, sample=sample)
        return self._judge(video, _instruction(key.task, index, self._starts), key, index, row.video, timings, sample)

    def settings(self) -> dict[str, Any]:
        """What shapes an episode's outcome besides its key; a resumed run must match them."""
        c = self.cfg
        out: dict[str, Any] = {
            "max_steps": c.max_steps,
            "history": c.history,
            "max_calls": c.max_calls,
            "fovy": self.render["fovy"],
            "device": self.device.type,  # cpu or cuda: the two draw different noise and round differently
        }
        if self.render["goal_marker"] is not None:  # only where drawn: earlier stores resume
            out["goal_marker"] = self.render["goal_marker"]
        if self._wm is None:
            out.update(resolution=c.resolution, camera=c.camera, frame_skip=c.frame_skip)
        else:
            sampler = c.sampler.with_steps(self._wm.config.sampling_steps)  # what runs, as earlier stores have it
            out.update(asdict(sampler), weights=c.weights, world_model_step=self._wm.step, starts=c.starts)
            out.update(criteria_setting(c.reward, self._starts))
            if distilled := self._wm.config.train.get("distill"):  # only for students: earlier stores resume
                out["distilled_steps"] = distilled["steps"]  # a student is not its teacher at the same path and step
        return out

    def run(self) -> Summary:
        start = time.perf_counter()
        # A sampler setting added since a store was written counts as recorded at its default; a
        # store from before the device was recorded ran on the CPU.
        self.store.check_settings(
            self.cfg.run_id,
            self.cfg.env,
            self.cfg.reward,
            self.settings(),
            defaults={**({**asdict(SamplerConfig()), "starts": None} if self._wm else {}), "device": "cpu"},
        )
        plan = planned_episodes(self.cfg)
        self.store.plan(plan)
        pending = pending_episodes(self.cfg, self.store, plan)
        left = errors_left(self.cfg, self.store, plan, pending)
        run_id = self.cfg.run_id
        # Retried reward errors with a stored video are judged again from it: the rollout finished.
        stored: dict[tuple[EpisodeKey, int], EpisodeResult] = {}
        if pending:
            failed = [
                *self.store.results(run_id=run_id, status="error"),
                *self.store.samples(run_id=run_id, status="error"),
            ]
            stored = {(r.key, r.sample): r for r in failed}
        rejudge = [stored[k, s] for k, _, s in pending if self._rejudgeable(stored.get((k, s)))]
        again = {(r.key, r.sample) for r in rejudge}
        pending = [(k, i, s) for k, i, s in pending if (k, s) not in again]
        ran = errors = samples = 0
        reasons: dict[str, int] = {}
        elsewhere: dict[str, int] = {}  # episodes another live evaluation of this store has claimed
        total = len(pending) + len(rejudge)
        try:
            with tqdm(total=total, desc=f"evaluate {self.cfg.env}", unit="ep", disable=not self.progress) as bar:
                for result in self._claimed(rejudge, pending, bar, elsewhere):
                    try:
                        self.store.record(result)
                    except StoreError:  # e.g. disk full; a re-judged row's video is its stored row's
                        if (result.key, result.sample) not in again:
                            self._discard(result)
                        raise
                    ran += 1
                    samples += result.sample > 0
                    if result.status == "error":
                        errors += 1
                        reason = (result.error or "").split(":", 1)[0]
                        reasons[reason] = reasons.get(reason, 0) + 1
                    bar.update()
        finally:
            self.store.release_claims()
        return Summary(
            self.cfg.env,
            scrub_spec(self.cfg.reward),
            estimates(self.cfg, self.store),
            ran,
            errors,
            time.perf_counter() - start,
            reasons,
            rejudged=len(rejudge),
            samples=samples,
            elsewhere=elsewhere,
            workers=int(ran > 0),
            hung=dict(self.hung),
            errors_left=left,
        )

    def _claimed(
        self,
        rejudge: list[EpisodeResult],
        pending: list[tuple[EpisodeKey, int, int]],
        bar: tqdm,
        elsewhere: dict[str, int],
    ) -> Iterator[EpisodeResult]:
        """The results of the episodes this process claims in the store, batch by batch (each claim
        is one transaction, just before its batch runs): evaluations of one store started together
        split its work, and an episode another live one claimed is left to it (counted in
        ``elsewhere`` by holder) and taken off the progress bar. ``pending``: (key, index, sample)."""

        def claim(entries: list[tuple[EpisodeKey, int]], sample: int) -> list[tuple[EpisodeKey, int]]:
            claimed, others = self.store.claim(entries, self.cfg.retry_errors, sample)
            for holder, n in others.items():
                elsewhere[holder] = elsewhere.get(holder, 0) + n
            if skipped := len(entries) - len(claimed):
                bar.total -= skipped
                bar.refresh()
            return claimed

        for row in rejudge:
            if claim([(row.key, row.episode_index)], row.sample):
                yield self.rejudge(row)
        for task, sample, batch in batches(pending, self.cfg.batch_size):
            if claimed := claim(batch, sample):
                yield from self.run_batch(task, claimed, sample)

    def close(self, finished: bool = True) -> None:
        """Release simulators and the reward model; a finished run also completes its recorded dataset
        (an interrupted one stays incomplete, and resumes)."""
        try:
            if finished and self._writer is not None:
                self._writer.finalize()
        finally:
            for env in self._sims.values():
                env.close()
            self._sims.clear()
            if self._reward is not None:
                self._reward.close()


def _note_elsewhere(store: Path, run_id: str, elsewhere: dict[str, int]) -> None:
    import sys

    holders = ", ".join(f"{n} by {holder}" for holder, n in sorted(elsewhere.items()))
    print(
        f"wpe: note: {sum(elsewhere.values())} episodes of run {run_id!r} were left to another evaluation "
        f"of {store} that holds them ({holders}); they are stored there as it finishes them",
        file=sys.stderr,
    )


def _note_hung(hung: dict[str, int]) -> None:
    import sys

    for policy, n in sorted(hung.items()):
        print(
            f"wpe: note: policy {policy} timed out on {HUNG_AFTER} episodes in a row; {n} more of its episodes "
            "were stored as timeout errors without asking it (once its server answers, --retry-errors runs them)",
            file=sys.stderr,
        )


def evaluate(cfg: EvalConfig, store_path: str | Path, progress: bool = True) -> Summary:
    """Run (or finish) an evaluation into the store at ``store_path``; returns its summary. With
    ``cfg.workers`` N > 1, spawned processes run it together (`_in_workers`)."""
    summary = _in_workers(cfg, store_path, progress) if cfg.workers > 1 else _in_process(cfg, store_path, progress)[0]
    if summary.elsewhere:
        _note_elsewhere(Path(store_path), cfg.run_id, summary.elsewhere)
    if summary.hung:
        _note_hung(summary.hung)
    return summary


def _in_process(
    cfg: EvalConfig, store_path: str | Path, progress: bool, threads: int | None = None
) -> tuple[Summary, str]:
    """This process's evaluation of the store, on ``threads`` torch threads (None: as they are):
    its summary and its name as a holder of claims."""
    from wpe.torch_utils import torch_threads

    with torch_threads(threads), ResultStore(store_path) as store:
        evaluator = Evaluator(cfg, store, progress)
        try:
            summary = evaluator.run()
        except BaseException:
            evaluator.close(finished=False)
            raise
        evaluator.close()
        return summary, store.holder


def _in_workers(cfg: EvalConfig, store_path: str | Path, progress: bool) -> Summary:
    """Run an evaluation in up to ``cfg.workers`` spawned processes, no more than it has batches
    left (an idle worker would only take threads from the rest), each an evaluation of the same
    store with an equal share of this process's torch threads: the store's claims split the
    batches between them, and one progress bar follows the store. Started together, the workers
    plan the same batches as one process would, so the episodes (and, where kernels do not depend
    on the thread count, their every bit) are the same as one process's."""
    import torch

    from wpe.processes import worker_pool

    start = time.perf_counter()
    one = replace(cfg, workers=1)
    with ResultStore(store_path) as store:
        plan = planned_episodes(one)
        store.plan(plan)
        pending = pending_episodes(one, store, plan)
        workers = min(cfg.workers, sum(1 for _ in batches(pending, cfg.batch_size)))
        if workers < 2:
            return _in_process(one, store_path, progress)[0]
        threads = max(1, torch.get_num_threads() // workers)
        total, left = len(pending), errors_left(one, store, plan, pending)
        with (
            tqdm(total=total, desc=f"evaluate {cfg.env}", unit="ep", disable=not progress) as bar,
            worker_pool(workers) as pool,
        ):
            futures = [pool.submit(_in_process, one, str(store_path), False, threads) for _ in range(workers)]
            while True:
                done, running = wait(futures, timeout=5.0, return_when=FIRST_EXCEPTION)  # a poll costs ~30 ms
                bar.update(total - len(pending_episodes(one, store, plan)) - bar.n)
                for f in done:
                    f.result()  # a worker's error ends the others (`worker_pool`) and is raised here
                if not running:
                    break
            parts = [f.result() for f in futures]
        holders = {holder for _, holder in parts}
        elsewhere: dict[str, int] = {}
        reasons: dict[str, int] = {}
        hung: dict[str, int] = {}
        for s, _ in parts:
            for holder, n in s.elsewhere.items():
                if holder not in holders:
                    elsewhere[holder] = max(elsewhere.get(holder, 0), n)
            for counts, part in ((reasons, s.error_reasons), (hung, s.hung)):
                for name, n in part.items():
                    counts[name] = counts.get(name, 0) + n
        return Summary(
            cfg.env,
            scrub_spec(cfg.reward),
            estimates(one, store),
            sum(s.ran for s, _ in parts),
            sum(s.errors for s, _ in parts),
            time.perf_counter() - start,
            reasons,
            rejudged=sum(s.rejudged for s, _ in parts),
            samples=sum(s.samples for s, _ in parts),
            elsewhere=elsewhere,
            workers=sum(s.workers for s, _ in parts),
            hung=hung,
            errors_left=left,
        )


def rescore(
    store_path: str | Path,
    reward: str,
    from_reward: str,
    env: str | None = None,
    run_id: str | None = None,
    options: dict[str, Any] | None = None,
    device: str = "auto",
) -> int:
    """Judge the stored videos of ``from_reward`` episodes with the reward model ``reward`` and
    store the verdicts under it (resumable: judged episodes are skipped, reward errors are judged
    again; with ``reward`` equal to ``from_reward`` only those are), against the instruction each
    episode was run with and its start image's partial-credit criterion. The judge is given what a
    live one is (`judged_video`), so a rescore agrees with ``wpe evaluate`` under the same reward;
    stored verdicts judged under other criteria are refused (`_check_criteria`). ``options``: the
    reward model's client options, as `EvalConfig.reward_options`; a classifier runs on ``device``.
    Returns rows added or turned ok."""
    from wpe.reward.factory import make_reward

    path = Path(store_path)
    if not path.is_file():
        raise EvaluationError(f"{path}: no such results store")
    where = {k: v for k, v in (("env", env), ("run_id", run_id)) if v}
    mp4 = judges_mp4(reward)
    with ResultStore(path) as store, make_reward(reward, device, **(options or {})) as model:
        for run in sorted({(r.key.run_id, r.key.env) for r in store.results(**where, reward=from_reward)}):
            _check_criteria(store, *run, from_reward, reward)
        starts: dict[tuple[str, str, str], StartImages | None] = {}  # per source run: its start images, if any

        def trials(src: EpisodeResult) -> StartImages | None:
            k = src.key
            if (run := (k.run_id, k.env, k.reward)) not in starts:
                root = (store.run_settings(*run) or {}).get("starts")
                starts[run] = StartImages(root) if root else None
            return starts[run]

        def score(src: EpisodeResult) -> tuple[bool | None, float | None]:
            task, index, images = src.key.task, src.episode_index, trials(src)
            text, criterion = _instruction(task, index, images), _criterion(task, index, images)
            verdict = model.judge(judged_video(path.parent, src, mp4), text, task, criterion)
            if verdict.error is not None:  # no judgement: a reward error, judged again next time
                raise RewardNoVerdict(verdict.error)
            return verdict.success, verdict.score

        return store.rescore(score, reward, from_reward, **where)


class RewardNoVerdict(WpeError, RuntimeError):
    """The reward model gave no judgement of a video (e.g. a VLM judge past its retries)."""


def _check_criteria(store: ResultStore, run_id: str, env: str, source: str, reward: str) -> None:
    """Before ``reward`` judges the videos of run ``run_id`` (``env``) of ``source``: refuse where its
    stored verdicts of the run were judged under other partial-credit criteria than its trials give
    now (`criteria_setting`), as they would be kept, not judged again; else record the criteria, as
    a setting of the run under ``reward`` (the source run's others with them: the same rollouts)."""
    settings = store.run_settings(run_id, env, source) or {}
    root = settings.get("starts")
    want = criteria_setting(reward, StartImages(root) if root else None).get(PARTIAL_CRITERIA, {})
    have = store.run_settings(run_id, env, reward)
    judged = (have or {}).get(PARTIAL_CRITERIA, {})
    if (have is not None or store.results(run_id=run_id, env=env, reward=reward)) and judged != want:
        trials = sorted(t for t in {*judged, *want} if judged.get(t) != want.get(t))
        raise EvaluationError(
            f"{store.path}: run {run_id!r} ({env}) has verdicts of {scrub_spec(reward)} judged under other "
            f"partial-credit criteria than the start images under {root} give now, for {trials}; a stored verdict "
            "is never reused under another rubric: use another --run-id or store"
        )
    if want and have is None:
        others = {k: v for k, v in settings.items() if k != PARTIAL_CRITERIA}
        store.check_settings(run_id, env, reward, {**others, PARTIAL_CRITERIA: want})


def criteria_setting(reward: str, starts: StartImages | None) -> dict[str, Any]:
    """The partial-credit criteria of a run's trials (`StartImages.criteria`) as a setting of the run,
    where its judge's rubric reads them (worldgym) and a trial has one: a verdict is never reused
    under another rubric. Nothing otherwise, so runs from before criteria were read resume."""
    from wpe.reward.protocols import WORLDGYM

    criteria = starts.criteria() if starts is not None and _protocol(reward) == WORLDGYM else {}
    return {PARTIAL_CRITERIA: criteria} if criteria else {}


def _criterion(task: str, episode: int, starts: StartImages | None) -> str | None:
    """The partial-credit criterion of episode ``episode`` of ``task``: its start image's, if any."""
    return None if starts is None else starts.trial(task, episode).partial_criterion


def _instruction(task: str, episode: int, starts: StartImages | None) -> str:
    """The instruction episode ``episode`` of ``task`` ran with: its start image's where the run had
    start images, else the Meta-World task's."""
    if starts is not None:
        return starts.trial(task, episode).instruction
    from wpe.sim.metaworld import INSTRUCTIONS

    return INSTRUCTIONS.get(task, task)
