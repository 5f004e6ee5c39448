"""Noise and chunk wrappers, open-loop policies, the import-path adapter and spec parsing."""

from __future__ import annotations

import pickle
import sys
import textwrap

import numpy as np
import pytest

from wpe.policies.base import (
    BAD_SPEC,
    EXHAUSTED,
    NON_FINITE,
    RAISED,
    WRONG_SHAPE,
    Policy,
    PolicyError,
    validate_actions,
)
from wpe.policies.factory import make_policy
from wpe.policies.wrappers import ChunkBroker, ChunkConfig, NoiseConfig, NoisyPolicy
from wpe.secrets import scrub_spec

FRAMES = np.zeros((1, 4, 4, 3), np.uint8)


class Counting(Policy):
    """Closed-loop stand-in: answers chunks of ``horizon`` actions and counts its calls."""

    def __init__(self, horizon: int = 10, action_dim: int = 2, value: float = 0.0):
        self.horizon, self.action_dim, self.value, self.calls = horizon, action_dim, value, 0

    def reset(self, instruction: str, seed: int | None = None) -> None:
        self.calls = 0

    def act(self, frames, instruction, state=None):
        self.calls += 1
        steps = np.arange(self.horizon, dtype=np.float32)[:, None] + 100 * self.calls
        return self.value + steps + np.zeros((1, self.action_dim), np.float32)


# --- validate_actions -------------------------------------------------------------------


def test_policy_error_pickles():
    err = pickle.loads(pickle.dumps(PolicyError("openpi:ws://h:1", "timeout", "no reply")))
    assert (err.policy, err.reason, err.message) == ("openpi:ws://h:1", "timeout", "no reply")
    assert str(err) == "policy openpi:ws://h:1: timeout: no reply"


def test_validate_actions():
    assert validate_actions([0.1, 0.2], 2).shape == (1, 2)
    out = validate_actions(np.zeros((3, 2), np.float64), 2)
    assert out.dtype == np.float32 and out.shape == (3, 2)
    for bad in (np.zeros((3, 3)), np.zeros((0, 2)), np.zeros((2, 2, 2)), np.array(["a", "b"]), [[1, 2], [3]]):
        with pytest.raises(PolicyError) as err:
            validate_actions(bad, 2)
        assert err.value.reason == WRONG_SHAPE
    with pytest.raises(PolicyError, match="step 1, dim 0") as err:
        validate_actions([[0, 0], [np.inf, 0]], 2)
    assert err.value.reason == NON_FINITE


# --- noise ------------------------------------------------------------------------------


def test_noise_statistics():
    policy = NoisyPolicy(Counting(horizon=1000), NoiseConfig(sigma=0.3, low=None, high=None))
    policy.reset("x", seed=0)
    clean = Counting(horizon=1000).act(FRAMES, "x")
    noise = np.concatenate([policy.act(FRAMES, "x") - (clean + 100 * i) for i in range(10)])
    assert noise.shape == (10000, 2)
    assert abs(noise.mean()) < 0.01
    assert abs(noise.std() - 0.3) < 0.3 * 0.03
    assert abs(np.corrcoef(noise[:, 0], noise[:, 1])[0, 1]) < 0.05


def test_noise_determinism_and_clip():
    def run(seed: int, episode_seed: int) -> np.ndarray:
        p = make_policy(f"noise(0.5,seed={seed}):py:test_policy_wrappers:zeros")
        p.reset("x", seed=episode_seed)
        return np.concatenate([p.act(FRAMES, "x") for _ in range(5)])

    a = run(1, 7)
    np.testing.assert_array_equal(a, run(1, 7))  # same (noise seed, episode seed): same noise
    assert not np.array_equal(a, run(1, 8)) and not np.array_equal(a, run(2, 7))
    assert a.min() >= -1 and a.max() <= 1 and (np.abs(a) == 1).any()  # clipped to [-1, 1]
    p = make_policy("noise(5,low=-0.2,high=0.3):py:test_policy_wrappers:zeros")
    p.reset("x")
    out = p.act(FRAMES, "x")
    assert out.min() == pytest.approx(-0.2) and out.max() == pytest.approx(0.3)


def zeros():
    """Factory for the import-path adapter: a callable answering zeros (4, 2)."""
    return lambda frames, instruction, state: np.zeros((4, 2), np.float32)


# --- chunk broker -----------------------------------------------------------------------


def test_chunk_broker_replans_every_k_steps():
    inner = Counting(horizon=10)
    broker = ChunkBroker(inner, ChunkConfig(k=4, serve=1))
    broker.reset("x")
    served = [broker.act(FRAMES, "x") for _ in range(12)]
    assert all(a.shape == (1, 2) for a in served)
    assert inner.calls == 3  # once per 4 steps
    firsts = [a[0, 0] for a in served]
    assert firsts == [100, 101, 102, 103, 200, 201, 202, 203, 300, 301, 302, 303]


def test_chunk_broker_serves_k_at_once_and_short_chunks():
    broker = make_policy("chunk(4):py:test_policy_wrappers:counting")
    broker.reset("x")
    out = [broker.act(FRAMES, "x") for _ in range(3)]
    assert [a.shape for a in out] == [(4, 2)] * 3
    assert broker.inner.calls == 3  # a Policy from a factory is used as it is
    inner = Counting(horizon=2)
    broker = ChunkBroker(inner, ChunkConfig(k=4, serve=1))
    for _ in range(6):
        broker.act(FRAMES, "x")
    assert inner.calls == 3  # a 2-step chunk is used up after 2 steps


def counting(horizon: int = 10):
    return Counting(horizon=horizon)


# --- open-loop --------------------------------------------------------------------------


def test_sweep_moves_only_the_chosen_dim():
    p = make_policy("sweep:dim=2,amp=0.5,period=4", action_dim=7)
    p.reset("x")
    a = np.concatenate([p.act(FRAMES, "x") for _ in range(8)])
    assert a.shape == (8, 7)
    assert (np.delete(a, 2, axis=1) == 0).all()
    np.testing.assert_array_equal(a[:, 2], [0.5, 0.5, -0.5, -0.5] * 2)
    g = make_policy("sweep:dim=6,amp=1,period=2", action_dim=7)  # the gripper: open, close, ...
    g.reset("x")
    assert [g.act(FRAMES, "x")[0, 6] for _ in range(4)] == [1, -1, 1, -1]
    s = make_policy("sweep:dim=0,amp=1,wave=sine,period=4,action_dim=2")
    s.reset("x")
    np.testing.assert_allclose([s.act(FRAMES, "x")[0, 0] for _ in range(4)], [0, 1, 0, -1], atol=1e-6)


def test_random_policy():
    p = make_policy("random:low=-0.5,high=0.5", action_dim=3, seed=4)
    p.reset("x", seed=1)
    a = np.concatenate([p.act(FRAMES, "x") for _ in range(500)])
    assert a.shape == (500, 3) and a.min() >= -0.5 and a.max() <= 0.5 and a.std() > 0.25
    p.reset("x", seed=1)
    np.testing.assert_array_equal(a[:5], np.concatenate([p.act(FRAMES, "x") for _ in range(5)]))


def test_replay():
    rec = np.arange(6, dtype=np.float32).reshape(3, 2)
    p = make_policy("replay:", actions=rec)
    p.reset("x")
    np.testing.assert_array_equal(np.concatenate([p.act(FRAMES, "x") for _ in range(3)]), rec)
    with pytest.raises(PolicyError) as err:
        p.act(FRAMES, "x")
    assert err.value.reason == EXHAUSTED
    p = make_policy("replay:key=7,end=hold", actions={"7": rec})
    p.reset("x")
    out = [p.act(FRAMES, "x") for _ in range(5)]
    np.testing.assert_array_equal(out[-1], rec[-1:])


# --- import path and spec errors --------------------------------------------------------


def test_import_path_adapter(tmp_path, monkeypatch):
    (tmp_path / "my_policies.py").write_text(
        textwrap.dedent(
            """
            import numpy as np

            class Const:
                def __init__(self, value, dim=2):
                    self.value, self.dim, self.seen = value, dim, []
                def reset(self, instruction, seed=None):
                    self.seen.append((instruction, seed))
                def act(self, frames, instruction, state=None):
                    if self.value < 0:
                        raise RuntimeError("negative")
                    return np.full((2, self.dim), self.value)

            def make(value=1.0, dim=2):
                return Const(value, dim)
            """
        )
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    p = make_policy("my_policies:make?value=0.25&dim=3")
    p.reset("stack", seed=5)
    assert p.target.seen == [("stack", 5)]
    np.testing.assert_array_equal(p.act(FRAMES, "stack"), np.full((2, 3), 0.25))
    with pytest.raises(PolicyError) as err:
        make_policy("my_policies:make?value=-1").act(FRAMES, "x")
    assert err.value.reason == RAISED and "negative" in str(err.value)
    sys.modules.pop("my_policies", None)


@pytest.mark.parametrize(
    "spec, match",
    [
        ("nonsense", "expected SCHEME"),
        ("random:", "needs action_dim"),
        ("sweep:dim=1,amp=1,bogus=2,action_dim=3", r"unknown option\(s\) \['bogus'\]"),
        ("sweep:dim=5,amp=1,action_dim=3", "sweep dim must be in"),
        ("noise(-1):random:action_dim=2", "sigma must be >= 0"),
        ("chunk(0):random:action_dim=2", "k must be >= 1"),
        ("openpi:http://x:1", "ws:// or wss://"),
        ("http:ws://x:1", "http:// or https://"),
        ("no_such_module_xyz:make", "cannot import"),
        ("replay:", "needs the recorded actions"),
    ],
)
def test_bad_specs(spec, match):
    with pytest.raises(PolicyError, match=match) as err:
        make_policy(spec)
    assert err.value.reason == BAD_SPEC


def test_scrub_spec():
    spec = "noise(0.1):openpi:ws://user:pw@host:8000?api_key=abc123&image_key=img&token=t0k"
    assert scrub_spec(spec) == "noise(0.1):openpi:ws://***@host:8000?api_key=***&image_key=img&token=***"
    assert scrub_spec("http:http://h/act?unnorm_key=bridge_orig") == "http:http://h/act?unnorm_key=bridge_orig"
    assert scrub_spec("pkg:make?ckpt=hf_abcdefghijklmnop") == "pkg:make?ckpt=***"
