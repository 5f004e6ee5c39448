"""The dataset interface every reader implements, and `ConcatDataset`, several read as one."""

from __future__ import annotations

import abc
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from wpe.data.episode import Episode
from wpe.errors import DatasetError


@dataclass
class EpisodeRecord:
    """What is known about an episode without decoding its video."""

    episode_id: str
    split: str
    length: int
    task: str = ""
    instruction: str = ""
    success: bool | None = None


@dataclass
class DatasetInfo:
    fps: float
    height: int
    width: int
    action_dim: int
    action_names: list[str] = field(default_factory=list)
    camera: str = ""
    source: str = ""
    action_stats: dict[str, list[float]] = field(default_factory=dict)  # mean, std, min, max, q01, q99
    # A simulator's render options beyond camera and resolution where they differ from its defaults
    # (Meta-World: `MetaWorldConfig.render`), so that the simulator can match these frames.
    render: dict[str, float | None] = field(default_factory=dict)

    def to_json(self) -> dict:
        return asdict(self)


def action_stats(actions: list[np.ndarray]) -> dict[str, list[float]]:
    """Per-dimension statistics used to normalise actions for the world model."""
    a = np.concatenate(actions, axis=0).astype(np.float64)
    return {
        "mean": a.mean(0).tolist(),
        "std": a.std(0).tolist(),
        "min": a.min(0).tolist(),
        "max": a.max(0).tolist(),
        "q01": np.quantile(a, 0.01, axis=0).tolist(),
        "q99": np.quantile(a, 0.99, axis=0).tolist(),
    }


class Dataset(abc.ABC):
    """A read-only collection of episodes with stable ids."""

    format_name: str = ""
    complete: bool = True  # False for a dataset whose writing was interrupted

    @property
    def parts(self) -> list[Dataset]:
        """The datasets this one reads: itself, or those it concatenates."""
        return [self]

    def __init__(self, path: str | Path):
        self.path = Path(path)

    def locate(self, episode_id: str) -> tuple[Dataset, str]:
        """The part holding ``episode_id`` and the episode's id there."""
        return self, episode_id

    @property
    @abc.abstractmethod
    def info(self) -> DatasetInfo: ...

    @abc.abstractmethod
    def records(self) -> list[EpisodeRecord]:
        """All episodes, in a stable order."""

    @abc.abstractmethod
    def load(self, episode_id: str) -> Episode: ...

    def quick_check(self, episode_id: str) -> str | None:
        """A problem with the episode found without decoding its video (NaN actions, a
        frame/action count mismatch, an unreadable file), or None. Readers that cannot tell
        cheaply return None; ``load`` is the full check."""
        return None

    def episode_ids(self, split: str | None = None) -> list[str]:
        return [r.episode_id for r in self.records() if split is None or r.split == split]

    def splits(self) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {}
        for r in self.records():
            out.setdefault(r.split, []).append(r.episode_id)
        return out

    def episodes(self, split: str | None = None) -> Iterator[Episode]:
        for eid in self.episode_ids(split):
            yield self.load(eid)

    def __iter__(self) -> Iterator[Episode]:
        return self.episodes()

    def __len__(self) -> int:
        return len(self.records())

    def summary(self) -> dict:
        """Episodes, frames, resolution, action stats, tasks and success rate."""
        recs = self.records()
        info = self.info
        tasks: dict[str, dict] = {}
        for r in recs:
            t = tasks.setdefault(r.task or r.instruction or "(none)", {"episodes": 0, "labelled": 0, "successes": 0})
            t["episodes"] += 1
            if r.success is not None:
                t["labelled"] += 1
                t["successes"] += int(r.success)
        labelled = [r.success for r in recs if r.success is not None]
        return {
            "path": str(self.path),
            "format": self.format_name,
            "complete": self.complete,
            "episodes": len(recs),
            "frames": int(sum(r.length for r in recs)),
            "splits": {k: len(v) for k, v in self.splits().items()},
            "resolution": [info.height, info.width],
            "fps": info.fps,
            "action_dim": info.action_dim,
            "action_names": info.action_names,
            "camera": info.camera,
            "render": info.render,
            "source": info.source,
            "action_stats": info.action_stats,
            "tasks": tasks,
            "success_rate": (sum(labelled) / len(labelled)) if labelled else None,
            "labelled_episodes": len(labelled),
        }


SAME_STREAM = ("height", "width", "action_dim", "fps", "camera", "render")


class ConcatDataset(Dataset):
    """Several datasets read as one. Episode ids get the part's index as a prefix (``"1:train/x"``)
    so they stay unique. Every part must share the ``match`` fields of their info (by default
    frame size, action dimension, frame rate, camera and render); ``info`` is the first part's with action
    statistics pooled over all parts (mean and std exact, weighted by frames; min/max exact;
    q01/q99 the outermost of the parts'), or none where action dimensions differ."""

    format_name = "concat"

    def __init__(self, parts: Sequence[Dataset], match: Sequence[str] = SAME_STREAM):
        if not parts:
            raise DatasetError(Path("."), "no datasets given")
        first = parts[0].info
        for part in parts[1:]:
            for name in match:
                if getattr(part.info, name) != getattr(first, name):
                    raise DatasetError(
                        part.path,
                        f"{name}={getattr(part.info, name)} differs from {getattr(first, name)} in {parts[0].path}",
                        name,
                    )
        super().__init__(parts[0].path)
        self._parts = list(parts)
        self.complete = all(p.complete for p in parts)
        self._info = replace(first, action_stats=_pool_stats(parts))

    @property
    def parts(self) -> list[Dataset]:
        return self._parts

    @property
    def info(self) -> DatasetInfo:
        return self._info

    def records(self) -> list[EpisodeRecord]:
        return [replace(r, episode_id=f"{i}:{r.episode_id}") for i, p in enumerate(self.parts) for r in p.records()]

    def locate(self, episode_id: str) -> tuple[Dataset, str]:
        index, _, inner = episode_id.partition(":")
        if not index.isdigit() or int(index) >= len(self.parts):
            raise DatasetError(self.path, f"episode id {episode_id!r} names no part of this concatenation")
        return self.parts[int(index)], inner

    def load(self, episode_id: str) -> Episode:
        part, inner = self.locate(episode_id)
        return part.load(inner)

    def quick_check(self, episode_id: str) -> str | None:
        part, inner = self.locate(episode_id)
        return part.quick_check(inner)


def _pool_stats(parts: Sequence[Dataset]) -> dict[str, list[float]]:
    stats = [p.info.action_stats for p in parts]
    if not all(stats) or len({p.info.action_dim for p in parts}) > 1:
        return {}
    n = np.array([sum(r.length for r in p.records()) for p in parts], np.float64)[:, None]
    mean = np.array([s["mean"] for s in stats])
    var = np.array([s["std"] for s in stats]) ** 2
    pooled = (n * mean).sum(0) / n.sum()
    std = np.sqrt(np.maximum((n * (var + mean**2)).sum(0) / n.sum() - pooled**2, 0.0))
    return {
        "mean": pooled.tolist(),
        "std": std.tolist(),
        "min": np.min([s["min"] for s in stats], 0).tolist(),
        "max": np.max([s["max"] for s in stats], 0).tolist(),
        "q01": np.min([s["q01"] for s in stats], 0).tolist(),
        "q99": np.max([s["q99"] for s in stats], 0).tolist(),
    }
