"""``suite:NAME[?root=DIR]`` policy specs: a benchmark suite's policies by their short names.

A suite directory describes itself in ``suite.json`` (tasks, policies, scene seeds); results of
suite policies are stored under these names, so they do not depend on where the suite or the
working directory is. Resolving a name needs only that file, so this module imports nothing of
the evaluation or training code that builds and reads suites.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from wpe.errors import WpeError
from wpe.policies.base import BAD_SPEC, PolicyError

SUITE_DIR = Path(__file__).resolve().parents[3] / "artifacts" / "metaworld-5"


class SuiteError(WpeError):
    """The suite directory is missing or incomplete."""


def read_description(root: str | Path = SUITE_DIR) -> dict[str, Any]:
    """The parsed ``suite.json`` of the suite directory ``root``."""
    path = Path(root) / "suite.json"
    if not path.is_file():
        raise SuiteError(f"{path}: no suite description (is the checkout complete, or run `wpe reproduce`?)")
    return json.loads(path.read_text())


def policy_spec(spec: str, name: str, opts: dict[str, Any]) -> str:
    """The spec the suite policy ``name`` of ``spec`` stands for, with the suite's root filled in."""
    if set(opts) - {"root"}:
        raise PolicyError(spec, BAD_SPEC, f"suite policies take only a root= option, got {sorted(opts)}")
    root = Path(opts.get("root", SUITE_DIR))
    try:
        policies = read_description(root)["policies"]
    except SuiteError as exc:
        raise PolicyError(spec, BAD_SPEC, str(exc)) from None
    if name not in policies:
        raise PolicyError(spec, BAD_SPEC, f"unknown suite policy {name!r}; the suite has {list(policies)}")
    return policies[name].replace("{root}", str(root.resolve()))
