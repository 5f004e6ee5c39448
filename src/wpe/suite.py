"""A benchmark suite directory as `wpe demo` uses it: its tasks, policies and scene seeds, and the
specs of its world model and success classifier.

The description file and the ``suite:`` policy specs belong to ``wpe.policies.suite``; the recipe
that builds the shipped suite is ``wpe.reproduce``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from wpe.policies.suite import SUITE_DIR, SuiteError, read_description
from wpe.reproduce import EXPORTS, FINAL

# The world model the shipped suite's one-step student was distilled from, in the committed products
# of its recipe (`wpe reproduce --products artifacts/stages/metaworld-5-goal`).
SHIPPED_TEACHER = SUITE_DIR.parent / "stages" / "metaworld-5-goal" / EXPORTS / FINAL


@dataclass
class Suite:
    root: Path
    tasks: tuple[str, ...]
    policies: dict[str, str]
    seed: int  # episode i of every cell starts from scene seed + i, in both envs
    true_episodes: int
    max_steps: int

    @classmethod
    def load(cls, root: str | Path = SUITE_DIR) -> Suite:
        d = read_description(root)
        return cls(
            Path(root),
            tuple(d["tasks"]),
            dict(d["policies"]),
            int(d["seed"]),
            int(d["true_episodes"]),
            int(d["max_steps"]),
        )

    @property
    def world_model(self) -> Path:
        return self.root / "world_model"

    @property
    def reward(self) -> str:
        return f"classifier:{(self.root / 'reward.safetensors').resolve()}"

    @property
    def env(self) -> str:
        return f"worldmodel:{self.world_model.resolve()}"

    def specs(self, names: list[str] | None = None) -> dict[str, str]:
        """name -> ``suite:NAME`` spec (with the root when it is not the repository's suite)."""
        names = names or list(self.policies)
        if unknown := sorted(set(names) - set(self.policies)):
            raise SuiteError(f"unknown policies {unknown}; the suite has {list(self.policies)}")
        root = "" if self.root.resolve() == SUITE_DIR.resolve() else f"?root={self.root.resolve()}"
        return {n: f"suite:{n}{root}" for n in names}
