"""The policy interface the evaluators drive, its error type, and the parsing of spec options.

A policy sees the recent frames (newest last), the instruction and optionally the robot
state, and answers with a chunk of ``k`` actions (``k`` may change from call to call); the
evaluation loop executes the chunk and asks again.

Spec strings (grammar in ``wpe.policies.factory``) configure a policy with options; the helpers
here parse them into the fields of each policy's config dataclass, for the factory and every
scheme module alike.
"""

from __future__ import annotations

import abc
from types import MappingProxyType
from typing import Any

import numpy as np

from wpe.data.episode import first_non_finite
from wpe.errors import WpeError

# Reasons a PolicyError carries, so the results store can count failures by kind.
WRONG_SHAPE = "wrong_shape"
NON_FINITE = "non_finite"
TIMEOUT = "timeout"
DISCONNECT = "disconnect"
SERVER_ERROR = "server_error"
BAD_REPLY = "bad_reply"
EXHAUSTED = "exhausted"
BAD_SPEC = "bad_spec"
RAISED = "raised"  # a Python policy raised an exception of its own


class PolicyError(WpeError, RuntimeError):
    """A policy failed to give usable actions; ``reason`` is one of the constants above."""

    def __init__(self, policy: str, reason: str, message: str):
        self.policy, self.reason, self.message = policy, reason, message
        super().__init__(f"policy {policy}: {reason}: {message}")

    def __reduce__(self) -> tuple:
        # Survives pickling, so worker processes can hand failures back to the parent.
        return type(self), (self.policy, self.reason, self.message)


class Policy(abc.ABC):
    """Base class of every policy; ``name`` identifies it in errors."""

    name: str = "policy"

    @abc.abstractmethod
    def reset(self, instruction: str, seed: int | None = None) -> None:
        """Start an episode. ``seed`` (the episode's seed, where the caller knows it) makes
        any randomness a function of the episode alone, so results do not depend on the
        order episodes run in, and a resumed run matches an uninterrupted one."""

    @abc.abstractmethod
    def act(self, frames: np.ndarray, instruction: str, state: np.ndarray | None = None) -> np.ndarray:
        """Return float32 actions of shape (k, A) for uint8 ``frames`` (n, H, W, 3)."""

    def close(self) -> None:  # noqa: B027 (optional: most policies hold nothing)
        """Release connections; the default holds none."""

    def __enter__(self) -> Policy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def validate_actions(actions: Any, action_dim: int | None, policy: str = "policy") -> np.ndarray:
    """Return ``actions`` as float32 (k, A), or raise PolicyError naming what was wrong.

    A 1-D array of ``action_dim`` values is taken as a chunk of one (many servers, OpenVLA's
    among them, answer with a single action). ``action_dim=None`` checks only rank and values.
    """
    try:
        a = np.asarray(actions)
    except Exception as exc:  # ragged lists and the like
        raise PolicyError(policy, WRONG_SHAPE, f"actions are not an array ({exc})") from None
    if a.dtype.kind not in "fiub":
        raise PolicyError(policy, WRONG_SHAPE, f"expected numeric actions, got dtype {a.dtype}")
    if a.ndim == 1 and a.size and (action_dim is None or a.shape[0] == action_dim):
        a = a[None]
    want = f"(k, {action_dim})" if action_dim is not None else "(k, A)"
    if a.ndim != 2 or a.shape[0] == 0 or (action_dim is not None and a.shape[1] != action_dim):
        raise PolicyError(policy, WRONG_SHAPE, f"expected actions of shape {want} with k >= 1, got {a.shape}")
    a = a.astype(np.float32)
    if (bad := first_non_finite(a)) is not None:
        t, d = bad
        raise PolicyError(policy, NON_FINITE, f"non-finite action {a[t, d]} at chunk step {t}, dim {d}")
    return a


# --- spec options -----------------------------------------------------------------------


def parse_value(text: str) -> Any:
    """Spec option value: int, float, bool, None, else the string itself."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    if low in ("none", "null"):
        return None
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def parse_options(text: str, sep: str, spec: str) -> tuple[list[Any], dict[str, Any]]:
    """Split ``a,b,k=v`` (or ``k=v&k=v``) into positional and keyword values."""
    args: list[Any] = []
    kwargs: dict[str, Any] = {}
    for part in filter(None, (p.strip() for p in text.split(sep))):
        key, eq, value = part.partition("=")
        if eq:
            if not key.isidentifier():
                raise PolicyError(spec, BAD_SPEC, f"option name {key!r} is not an identifier")
            kwargs[key] = parse_value(value)
        elif kwargs:
            raise PolicyError(spec, BAD_SPEC, f"positional value {part!r} after keyword options")
        else:
            args.append(parse_value(part))
    return args, kwargs


def split_url(rest: str, spec: str) -> tuple[str, dict[str, Any]]:
    """``URL?k=v&k=v`` -> (URL, options)."""
    url, _, query = rest.partition("?")
    args, kwargs = parse_options(query, "&", spec)
    if args:
        raise PolicyError(spec, BAD_SPEC, f"URL options must be key=value, got {args}")
    return url, kwargs


def drop_url_options(rest: str, drop: frozenset[str]) -> str:
    """``URL?k=v&k=v`` without the options named in ``drop``; the others keep their text and order,
    and the ``?`` goes when none is left."""
    url, q, query = rest.partition("?")
    if not q:
        return rest
    kept = [p.strip() for p in query.split("&") if p.strip() and p.partition("=")[0].strip() not in drop]
    return url + ("?" + "&".join(kept) if kept else "")


# Field metadata of a config option that only changes how the client talks to its server
# (timeouts, where the API key is read from), never which policy answers: such options are left
# out of the policy's identity, the ``policy`` of the results store's keys.
CLIENT_ONLY = MappingProxyType({"client_only": True})


def client_only_options(cls: type) -> frozenset[str]:
    """The options of config dataclass ``cls`` marked client-only (``CLIENT_ONLY``)."""
    return frozenset(name for name, f in cls.__dataclass_fields__.items() if f.metadata.get("client_only"))


def configure(cls: type, kwargs: dict[str, Any], spec: str) -> Any:
    """Build a config dataclass from spec options, naming unknown ones and the valid set."""
    fields = cls.__dataclass_fields__
    unknown = sorted(set(kwargs) - set(fields))
    if unknown:
        raise PolicyError(spec, BAD_SPEC, f"unknown option(s) {unknown}; valid: {sorted(fields)}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise PolicyError(spec, BAD_SPEC, str(exc)) from None
