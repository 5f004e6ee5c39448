"""The ``bridge(...)`` wrapper: 7-dim Bridge (WidowX) actions -> the 10-dim actions of WorldGym's
world model, as world-gymnast/world-model-eval's ``rescale_bridge_action`` maps them."""

from __future__ import annotations

import numpy as np
import pytest

from wpe.policies.base import BAD_SPEC, NON_FINITE, WRONG_SHAPE, Policy, PolicyError
from wpe.policies.factory import make_policy, policy_identity
from wpe.policies.wrappers import BridgeAdapter, BridgeConfig, bridge_to_world_model
from wpe.secrets import scrub_spec

FRAMES = np.zeros((1, 4, 4, 3), np.uint8)
WM_DIM = 10  # the action dim of WorldGym's world model


class Answering(Policy):
    """Answers whatever ``answer`` holds (the test sets it) and records its resets and calls."""

    def __init__(self) -> None:
        self.answer: object = np.zeros(7, np.float32)
        self.resets: list[tuple[str, int | None]] = []
        self.calls, self.closed = 0, False

    def reset(self, instruction: str, seed: int | None = None) -> None:
        self.resets.append((instruction, seed))

    def act(self, frames, instruction, state=None):
        self.calls += 1
        return self.answer

    def close(self) -> None:
        self.closed = True


def answering() -> Answering:
    """Factory for ``py:test_bridge_adapter:answering``."""
    return Answering()


ANSWERING = "py:test_bridge_adapter:answering"


def run(policy: Policy, steps: int) -> np.ndarray:
    policy.reset("put the carrot on the plate", seed=0)
    return np.concatenate([policy.act(FRAMES, "put the carrot on the plate") for _ in range(steps)])


# --- the mapping ------------------------------------------------------------------------

# (Bridge action, world-model action) by rescale_bridge_action's defaults: xyz [-0.05, 0.05] ->
# [-1.75, 1.75], rotations [-0.25, 0.25] -> [-1.4, 1.4], both clamped; gripper > 0.8 -> -1 (open),
# else +1 (closed); zeros in dims 7..9.
KNOWN = [
    ([0.05, 0.0, -0.1, 0.125, 0.0, -0.25, 0.9], [1.75, 0.0, -1.75, 0.7, 0.0, -1.4, -1]),
    ([0.025, -0.05, 0.2, 0.5, -0.125, 0.25, 0.5], [0.875, -1.75, 1.75, 1.4, -0.7, 1.4, 1]),
    ([-0.025, 0.01, -0.01, -1.0, 0.05, -0.05, 1.0], [-0.875, 0.35, -0.35, -1.4, 0.28, -0.28, -1]),
    ([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.8], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1]),  # 0.8 is not above 0.8
    ([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1]),
]


def test_known_answers_through_a_replayed_policy():
    recorded = np.array([bridge for bridge, _ in KNOWN], np.float32)
    want = np.array([wm + [0.0, 0.0, 0.0] for _, wm in KNOWN], np.float32)
    policy = make_policy("bridge():replay:", actions=recorded, action_dim=WM_DIM)
    assert isinstance(policy, BridgeAdapter) and policy.config == BridgeConfig()
    steps = [policy.act(FRAMES, "x") for _ in range(len(KNOWN))]
    assert all(a.shape == (1, WM_DIM) and a.dtype == np.float32 for a in steps)
    out = np.concatenate(steps)
    np.testing.assert_allclose(out, want, rtol=1e-6, atol=1e-6)
    assert (out[:, 7:] == 0).all()  # exactly zero: the world model's null action has a 1 in dim 9


def test_defaults_are_worldgyms():
    c = BridgeConfig()
    assert (c.xyz_low, c.xyz_high, c.xyz_out) == (-0.05, 0.05, 1.75)
    assert (c.rot_low, c.rot_high, c.rot_out) == (-0.25, 0.25, 1.4)
    assert (c.gripper_threshold, c.pad) == (0.8, 10)


def test_gripper_threshold_is_strict_in_float32():
    # Their runners threshold float32 tensors, and torch compares those with 0.8 in float32:
    # float32(0.8) (0.800000012 in float64) is not above it; the next float32 up is.
    a = np.zeros((4, 7), np.float32)
    a[:, 6] = [0.8, np.nextafter(np.float32(0.8), np.float32(1)), 0.79, 0.81]
    np.testing.assert_array_equal(bridge_to_world_model(a, BridgeConfig())[:, 6], [1, -1, 1, -1])
    np.testing.assert_array_equal(bridge_to_world_model(a, BridgeConfig(gripper_threshold=0.5))[:, 6], [-1] * 4)


def test_chunks_map_row_by_row():
    policy = make_policy(f"bridge():{ANSWERING}", action_dim=WM_DIM)
    chunk = np.array([bridge for bridge, _ in KNOWN], np.float64)  # any float dtype
    policy.inner.answer = chunk
    out = policy.act(FRAMES, "x")
    assert out.shape == (len(KNOWN), WM_DIM) and out.dtype == np.float32
    for row, bridge in zip(out, chunk):
        policy.inner.answer = bridge  # a single action (7,) is a chunk of one
        single = policy.act(FRAMES, "x")
        assert single.shape == (1, WM_DIM)
        np.testing.assert_array_equal(single[0], row)
    policy.inner.answer = chunk.tolist()  # plain lists too
    np.testing.assert_array_equal(policy.act(FRAMES, "x"), out)


def test_options():
    def one(spec: str, action: list[float], **ctx) -> np.ndarray:
        policy = make_policy(f"{spec}:{ANSWERING}", **ctx)
        policy.inner.answer = action
        return policy.act(FRAMES, "x")[0]

    a = [0.5, -0.5, 2.0, 0.5, -0.5, -2.0, 0.6]
    # Octo / SpatialVLA / RT-1 ranges of their runners (inputs already in [-1, 1]).
    normalized = "bridge(xyz_low=-1,xyz_high=1,rot_low=-1,rot_high=1)"
    np.testing.assert_allclose(one(normalized, a), [0.875, -0.875, 1.75, 0.7, -0.7, -1.4, 1, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(one("bridge(gripper_threshold=0.5)", a)[6], -1)
    np.testing.assert_allclose(
        one("bridge(xyz_out=1,rot_out=2)", [0.025] * 3 + [0.125] * 3 + [0])[:6], [0.5] * 3 + [1] * 3
    )
    assert one("bridge(pad=7)", a, action_dim=7).shape == (7,)
    wide = one("bridge(pad=12)", a, action_dim=12)
    assert wide.shape == (12,) and (wide[7:] == 0).all()


def test_real_actions_never_look_like_the_null_action():
    policy = make_policy("bridge():random:low=-1,high=1", action_dim=WM_DIM, seed=3)
    assert policy.inner.config.action_dim == 7  # the inner policy is built for Bridge actions
    out = run(policy, 200)
    assert out.shape == (200, WM_DIM)
    assert (np.abs(out[:, :3]) <= 1.75).all() and (np.abs(out[:, 3:6]) <= 1.4).all()
    assert set(np.unique(out[:, 6])) == {-1.0, 1.0}
    assert (out[:, 7:] == 0).all()


def test_inner_policy_sees_the_bridge_action_dim():
    # sweep's dim must be < the inner action dim: 6, the gripper, is valid only for 7.
    policy = make_policy("bridge():sweep:dim=6,amp=1,period=2", action_dim=WM_DIM)
    out = run(policy, 4)
    np.testing.assert_array_equal(out[:, 6], [-1, 1, -1, 1])  # open (1 > 0.8), closed, ...
    assert (np.delete(out, 6, axis=1) == 0).all()


def test_reset_and_close_reach_the_inner_policy():
    policy = make_policy(f"bridge():{ANSWERING}", action_dim=WM_DIM)
    policy.reset("stack the cups", seed=7)
    assert policy.inner.resets == [("stack the cups", 7)]
    with policy:
        pass
    assert policy.inner.closed


# --- spec identity and composition -------------------------------------------------------


@pytest.mark.parametrize(
    ("spec", "identity"),
    [
        ("bridge():openpi:ws://h:8000?timeout=5", "bridge():openpi:ws://h:8000"),
        (
            " noise(0.1):bridge(pad=10):http:http://h/act?timeout=2&unnorm_key=bridge_orig ",
            "noise(0.1):bridge(pad=10):http:http://h/act?unnorm_key=bridge_orig",
        ),
        ("bridge():chunk(4):openpi:ws://h:8000?timeout=5", "bridge():chunk(4):openpi:ws://h:8000"),
        (f"bridge(gripper_threshold=0.5):{ANSWERING}", f"bridge(gripper_threshold=0.5):{ANSWERING}"),
    ],
)
def test_identity(spec, identity):
    assert policy_identity(spec) == identity
    assert policy_identity(identity) == identity


def test_options_are_part_of_the_identity():
    specs = [ANSWERING, f"bridge():{ANSWERING}", f"bridge(pad=12):{ANSWERING}", f"bridge(xyz_out=1):{ANSWERING}"]
    assert len({policy_identity(s) for s in specs}) == len(specs)


def test_name_is_the_scrubbed_spec():
    spec = "bridge():replay:key=a"
    assert make_policy(spec, actions={"a": np.zeros((1, 7))}).name == scrub_spec(spec)


def test_noise_inside_perturbs_bridge_actions_only():
    recorded = np.array([bridge for bridge, _ in KNOWN], np.float32)

    def rollout(spec: str) -> np.ndarray:
        return run(make_policy(spec, actions=recorded, action_dim=WM_DIM, seed=0), len(KNOWN))

    clean = rollout("bridge():replay:")
    noisy = rollout("bridge():noise(0.002,seed=1):replay:")
    np.testing.assert_array_equal(noisy, rollout("bridge():noise(0.002,seed=1):replay:"))  # seeded
    assert not np.array_equal(noisy[:, :6], clean[:, :6]) and np.abs(noisy - clean)[:, :6].max() < 0.5
    assert set(np.unique(noisy[:, 6])) <= {-1.0, 1.0} and (noisy[:, 7:] == 0).all()


def test_noise_outside_sees_the_world_model_actions():
    recorded = np.array([bridge for bridge, _ in KNOWN], np.float32)
    policy = make_policy("noise(0.1,low=-1.75,high=1.75):bridge():replay:", actions=recorded, action_dim=WM_DIM)
    out = run(policy, len(KNOWN))
    assert out.shape == (len(KNOWN), WM_DIM) and np.abs(out).max() <= 1.75
    assert (out[:, 7:] != 0).any()  # it perturbs the padding too: hence noise goes inside bridge()


def test_chunk_broker_around_and_inside():
    outside = make_policy(f"chunk(2,serve=1):bridge():{ANSWERING}", action_dim=WM_DIM)
    answering_policy = outside.inner.inner
    answering_policy.answer = np.tile(np.float32([0.05, 0, 0, 0, 0, 0, 1]), (4, 1))
    out = run(outside, 4)
    assert out.shape == (4, WM_DIM) and answering_policy.calls == 2  # re-plans every 2 steps
    np.testing.assert_allclose(out[:, :7], np.tile([1.75, 0, 0, 0, 0, 0, -1], (4, 1)), atol=1e-6)
    inside = make_policy(f"bridge():chunk(3):{ANSWERING}", action_dim=WM_DIM)
    inside.inner.inner.answer = np.zeros((5, 7))
    assert inside.act(FRAMES, "x").shape == (3, WM_DIM)  # the chunk cut to k=3, then mapped


# --- errors -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "answer",
    [np.zeros(6), np.zeros((3, 10)), np.zeros((2, 8)), np.zeros(10)],
    ids=["single-6", "chunk-10", "chunk-8", "single-10"],
)
def test_actions_that_are_not_7_dim_are_refused(answer):
    policy = make_policy(f"bridge():{ANSWERING}", action_dim=WM_DIM)
    policy.inner.answer = answer
    with pytest.raises(PolicyError, match=r"7-dim Bridge actions .* \(k, 7\)") as err:
        policy.act(FRAMES, "x")
    assert err.value.reason == WRONG_SHAPE and str(answer.shape) in err.value.message
    assert err.value.policy == policy.name


@pytest.mark.parametrize(
    ("answer", "where"),
    [
        ([0, 0, 0, 0, 0, 0, np.nan], "step 0, dim 6"),
        ([[0] * 7, [0, 0, np.inf, 0, 0, 0, 0]], "step 1, dim 2"),
        ([0, 0, 0, -np.inf, 0, 0, 1], "step 0, dim 3"),
    ],
)
def test_non_finite_actions_are_refused(answer, where):
    policy = make_policy(f"bridge():{ANSWERING}", action_dim=WM_DIM)
    policy.inner.answer = answer
    with pytest.raises(PolicyError, match=where) as err:
        policy.act(FRAMES, "x")
    assert err.value.reason == NON_FINITE  # as validate_actions refuses them, never clamped


def test_other_bad_answers():
    policy = make_policy(f"bridge():{ANSWERING}", action_dim=WM_DIM)
    for bad in (np.zeros((0, 7)), np.zeros((2, 7, 1)), np.array(["a"] * 7), [[0] * 7, [0] * 6]):
        policy.inner.answer = bad
        with pytest.raises(PolicyError) as err:
            policy.act(FRAMES, "x")
        assert err.value.reason == WRONG_SHAPE


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("bridge(0.8):random:", r"bridge\(\.\.\.\) takes no positional values"),
        ("bridge(bogus=1):random:", r"unknown option\(s\) \['bogus'\]; valid: \['gripper_threshold'"),
        ("bridge(xyz_low=0.05,xyz_high=-0.05):random:", "xyz input range is empty: xyz_low 0.05 >= xyz_high -0.05"),
        ("bridge(rot_low=0.1,rot_high=0.1):random:", "rot input range is empty"),
        ("bridge(rot_out=0):random:", "rot_out must be > 0, got 0"),
        ("bridge(xyz_out=-1.75):random:", "xyz_out must be > 0"),
        ("bridge(pad=6):random:", "pad must be >= 7 .*, got 6"),
        ("bridge(pad=10.5):random:", "pad must be an integer, got 10.5"),
        ("bridge(gripper_threshold=high):random:", "gripper_threshold must be a finite number, got 'high'"),
        ("bridge(xyz_high=inf):random:", "xyz_high must be a finite number, got inf"),
        ("bridge(xyz_low=true):random:", "xyz_low must be a finite number, got True"),
        ("bridge(pad=12):random:", r"gives 12-dim actions \(pad=12\), but action_dim is 10"),
        ("bridge:random:", r"unknown scheme 'bridge' \(bridge is a wrapper: bridge\(...\):SPEC\)"),
        ("noise():random:", r"noise\(\.\.\.\) takes exactly one positional value \(sigma\), got \[\]"),
        ("chunk(2,3):random:", r"chunk\(\.\.\.\) takes exactly one positional value \(k\)"),
    ],
)
def test_bad_specs(spec, match):
    with pytest.raises(PolicyError, match=match) as err:
        make_policy(spec, action_dim=WM_DIM)
    assert err.value.reason == BAD_SPEC
