"""What a report reads: the episode rows of one (env, reward) source across results stores.

Values come from ``ResultStore.outcomes`` pooled over the stores, exactly as ``wpe compare``
pools them, so the report and ``compare`` agree on the same stores. The rows themselves are
kept for provenance (runs, seeds, counts) and to find the stored videos of each start.
Stores are opened read-only: a report reads stores on read-only media and changes no file.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

from wpe.errors import WpeError
from wpe.evaluation.calibrate import Cell
from wpe.evaluation.store import EpisodeResult, ResultStore, pool_outcomes
from wpe.secrets import scrub_spec

Start = tuple[str, str, int]  # (policy, task, seed): the same scene and policy noise in every env


class ReportError(WpeError, ValueError):
    """The stores do not hold what the report was asked to show."""


@dataclass(frozen=True)
class Row:
    store: Path
    result: EpisodeResult

    @property
    def start(self) -> Start:
        k = self.result.key
        return k.policy, k.task, k.seed

    @property
    def video(self) -> Path | None:
        """The stored video, resolved against the store's directory; None if absent."""
        if self.result.video is None:
            return None
        path = self.store.parent / self.result.video
        return path if path.is_file() else None


@dataclass
class Source:
    label: str  # "WPE" or "true"
    env: str
    reward: str  # scrubbed of credentials, as the store keys hold it
    run_id: str | None
    rows: list[Row]
    outcomes: dict[tuple[str, str], list[float | None]]  # (policy, task) -> per episode, as agreement() takes

    @property
    def stores(self) -> list[Path]:
        return sorted({r.store for r in self.rows})

    @property
    def runs(self) -> list[str]:
        return sorted({r.result.key.run_id for r in self.rows})

    @property
    def seeds(self) -> list[int]:
        return sorted({r.result.key.seed for r in self.rows})

    def counts(self, cell: tuple[str, str]) -> tuple[int, int]:
        """(episodes with a verdict, episodes without: errors or no verdict) of a (policy, task)."""
        x = self.outcomes.get(cell, [])
        valid = sum(o is not None for o in x)
        return valid, len(x) - valid

    def videos(self) -> dict[Start, Row]:
        """Per start, a row whose video file exists (an ok row before an errored one)."""
        out: dict[Start, Row] = {}
        for row in sorted(self.rows, key=lambda r: r.result.status != "ok"):
            if row.start not in out and row.video is not None:
                out[row.start] = row
        return out


def _open(path: Path) -> ResultStore:
    if not path.is_file():
        raise ReportError(f"{path}: no such results store")
    return ResultStore(path, readonly=True)


def load_rows(
    label: str,
    stores: list[Path],
    env: str,
    reward: str,
    run_id: str | None = None,
    cells: Collection[Cell] | None = None,
) -> Source:
    """The rows of (env, reward) in the stores, only those of ``cells`` where given; the source may
    be empty."""
    reward = scrub_spec(reward)
    where = {"env": env, "reward": reward} | ({"run_id": run_id} if run_id else {})
    rows: list[Row] = []
    for path in stores:
        with _open(path) as store:
            rows += [
                Row(path, r) for r in store.results(**where) if cells is None or (r.key.policy, r.key.task) in cells
            ]
    return Source(label, env, reward, run_id, rows, pool_outcomes(r.result for r in rows))


def load_source(
    label: str,
    stores: list[Path],
    env: str,
    reward: str,
    run_id: str | None = None,
    cells: Collection[Cell] | None = None,
) -> Source:
    """The rows of (env, reward) (of ``cells`` where given); a ReportError naming the stores and what
    they do hold if none."""
    source = load_rows(label, stores, env, reward, run_id, cells)
    if not source.rows:
        held = set()
        for path in stores:
            with _open(path) as store:
                held |= {(r.key.env, r.key.reward) for r in store.results(**({"run_id": run_id} if run_id else {}))}
        found = ", ".join(f"{e} / {r}" for e, r in sorted(held)) or "nothing"
        raise ReportError(
            f"{', '.join(map(str, stores))}: no {label} episodes of env {env!r} with reward {scrub_spec(reward)!r}"
            + (f" in run {run_id!r}" if run_id else "")
            + f" (the stores hold env / reward: {found})"
        )
    return source
