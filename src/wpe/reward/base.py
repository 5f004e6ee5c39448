"""The reward-model interface: a judge that says whether a video shows the task done.

Also its error type, the input checks every judge shares, and the oracle judge; spec strings
that name a judge are parsed by `wpe.reward.factory`.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wpe.data.episode import Episode
from wpe.errors import WpeError


class RewardError(WpeError, ValueError):
    """Bad reward input or configuration: an unusable video, a wrong model name, a missing key."""


@dataclass(frozen=True)
class Verdict:
    """One judgement. ``success`` is None when the judge could not decide or errored.

    ``error`` tells the two apart: None for a judgement that decided nothing (a tie, answers that
    name no verdict), else why the judge gave no judgement at all (a server that kept failing):
    an evaluation stores such an episode as a reward error, to judge again later."""

    success: bool | None
    score: float | None = None  # probability of success, where the judge gives one
    detail: dict[str, Any] = field(default_factory=dict)
    error: str | None = None

    def __post_init__(self) -> None:
        if self.error is not None and self.success is not None:
            raise RewardError(f"a verdict with an error has no success value, got {self.success!r}")


def check_video(frames: np.ndarray, where: str = "frames") -> np.ndarray:
    """A judge needs at least two uint8 RGB frames: one frame cannot show a task being done."""
    f = np.asarray(frames)
    if f.ndim != 4 or f.shape[-1] != 3 or f.dtype != np.uint8:
        raise RewardError(f"{where}: expected uint8 frames of shape (T, H, W, 3), got {f.dtype} {f.shape}")
    if f.shape[0] < 2:
        raise RewardError(f"{where}: video has {f.shape[0]} frame(s); a success judgement needs at least 2")
    return f


def check_text(instruction: str, where: str = "instruction") -> str:
    """The task text as given (a judge protocol decides what to make of surrounding whitespace:
    the authors' send it as it is), refused when there is none."""
    if not (instruction or "").strip():
        raise RewardError(f"{where}: missing task text (empty instruction and task)")
    return instruction


def episode_text(ep: Episode) -> str:
    """The task text a judge is asked about: the instruction, else the task name."""
    where = f"episode {ep.episode_id or '?'}" + (f" ({ep.path})" if ep.path else "")
    return check_text(ep.instruction or ep.task, where)


class RewardModel(abc.ABC):
    """Judges whether videos show their task completed."""

    spec: str = ""

    @abc.abstractmethod
    def judge(
        self, frames: np.ndarray, instruction: str, task: str = "", partial_criterion: str | None = None
    ) -> Verdict:
        """Judge one video, uint8 (T, H, W, 3), against its task text (``task``: the task id, if known).
        ``partial_criterion``: what counts as partly done for this video (a WorldGym trial's
        ``partial_credit_criteria``), for a judge whose rubric has a partial score; others ignore it."""

    def judge_many(
        self, videos: Sequence[np.ndarray], instructions: Sequence[str], tasks: Sequence[str] | None = None
    ) -> list[Verdict]:
        if len(videos) != len(instructions) or (tasks is not None and len(tasks) != len(videos)):
            raise RewardError(f"judge_many: {len(videos)} videos but {len(instructions)} instructions/tasks")
        tasks = tasks if tasks is not None else [""] * len(videos)
        return [self.judge(v, i, t) for v, i, t in zip(videos, instructions, tasks, strict=True)]

    def judge_episodes(self, episodes: Sequence[Episode]) -> list[Verdict]:
        texts = [episode_text(ep) for ep in episodes]
        return self.judge_many([ep.frames for ep in episodes], texts, [ep.task for ep in episodes])

    def stats(self) -> dict[str, Any]:
        """Counters worth reporting (requests, tokens, unparsed answers); empty where none apply."""
        return {}

    def close(self) -> None:  # noqa: B027 (optional: most rewards hold nothing)
        """Release connections and files; nothing to release by default."""

    def __enter__(self) -> RewardModel:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class OracleReward(RewardModel):
    """The episode's own label: an upper bound to read the other judges against."""

    spec = "oracle"

    def judge(
        self, frames: np.ndarray, instruction: str, task: str = "", partial_criterion: str | None = None
    ) -> Verdict:
        raise RewardError("the oracle reward reads an episode's success label; call judge_episodes, not judge")

    def judge_episodes(self, episodes: Sequence[Episode]) -> list[Verdict]:
        return [
            Verdict(ep.success, None if ep.success is None else float(ep.success), {"source": "label"})
            for ep in episodes
        ]
