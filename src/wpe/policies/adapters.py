"""The Python import-path adapter: ``module.path:factory?k=v`` -> ``factory(k=v)``.

The factory may return a ``Policy``, any object with ``act`` and ``reset`` methods of the
same signatures (``reset`` may omit ``seed``), or a plain callable
``f(frames, instruction, state) -> actions``.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable
from typing import Any

import numpy as np

from wpe.policies.base import BAD_SPEC, RAISED, Policy, PolicyError
from wpe.secrets import scrub_spec


class PythonPolicy(Policy):
    """Adapts a duck-typed object or a callable; its exceptions become PolicyError(RAISED)
    so one bad step fails one episode, not the whole run."""

    def __init__(self, target: Any, name: str):
        self.target, self.name = target, name
        self._act: Callable[..., Any] = target.act if hasattr(target, "act") else target
        reset = getattr(target, "reset", None)
        self._reset = reset
        self._reset_takes_seed = reset is not None and "seed" in inspect.signature(reset).parameters

    def reset(self, instruction: str, seed: int | None = None) -> None:
        if self._reset is None:
            return
        try:
            self._reset(instruction, seed=seed) if self._reset_takes_seed else self._reset(instruction)
        except Exception as exc:
            raise PolicyError(self.name, RAISED, f"reset raised {type(exc).__name__}: {exc}") from exc

    def act(self, frames: np.ndarray, instruction: str, state: np.ndarray | None = None) -> np.ndarray:
        try:
            return self._act(frames, instruction, state)
        except PolicyError:
            raise
        except Exception as exc:
            raise PolicyError(self.name, RAISED, f"act raised {type(exc).__name__}: {exc}") from exc

    def close(self) -> None:
        if callable(close := getattr(self.target, "close", None)):
            close()


def from_import_path(module: str, factory: str, opts: dict[str, Any], spec: str) -> Policy:
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        raise PolicyError(spec, BAD_SPEC, f"cannot import module {module!r}: {exc}") from None
    fn = getattr(mod, factory, None)
    if not callable(fn):
        raise PolicyError(spec, BAD_SPEC, f"module {module!r} has no callable {factory!r}")
    try:
        target = fn(**opts)
    except TypeError as exc:
        raise PolicyError(spec, BAD_SPEC, f"{module}:{factory}({opts}) failed: {exc}") from None
    if isinstance(target, Policy):
        return target
    if not (hasattr(target, "act") or callable(target)):
        got = type(target).__name__
        raise PolicyError(spec, BAD_SPEC, f"{module}:{factory} returned {got}, not a policy or callable")
    return PythonPolicy(target, scrub_spec(spec))
