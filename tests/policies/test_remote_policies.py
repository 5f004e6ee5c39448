"""The openpi websocket and HTTP /act clients against real servers on loopback."""

from __future__ import annotations

import socket
import time

import msgpack
import numpy as np
import pytest
from policy_servers import ACTION_DIM, HORIZON, openpi_actions, openvla_action

from wpe.data.resize import resize_image
from wpe.policies.base import BAD_REPLY, DISCONNECT, NON_FINITE, SERVER_ERROR, TIMEOUT, WRONG_SHAPE, PolicyError
from wpe.policies.factory import make_policy
from wpe.policies.remote import json_numpy_dumps, json_numpy_loads, msgpack_dumps, msgpack_loads

RNG = np.random.default_rng(0)
FRAMES = RNG.integers(0, 256, size=(3, 12, 16, 3), dtype=np.uint8)
STATE = np.array([0.25, -0.5], dtype=np.float32)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- encodings --------------------------------------------------------------------------


def test_msgpack_encoding_matches_openpi_bytes():
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    expected = msgpack.packb(
        {"x": {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": "<f4", b"shape": (2, 3)}, "s": "hi"}
    )
    assert msgpack_dumps({"x": a, "s": "hi"}) == expected
    out = msgpack_loads(expected)
    assert out["x"].dtype == np.float32 and np.array_equal(out["x"], a) and out["x"].flags.writeable


def test_json_numpy_encoding_matches_reference():
    a = np.arange(4, dtype=np.uint8).reshape(2, 2)
    text = json_numpy_dumps({"image": a, "k": np.float32(1.5)})
    raw = __import__("json").loads(text)
    assert raw["image"] == {"__numpy__": "AAECAw==", "dtype": "|u1", "shape": [2, 2]}
    back = json_numpy_loads(text)
    assert np.array_equal(back["image"], a) and back["k"] == np.float32(1.5)


def test_resize_with_pad_keeps_aspect_ratio():
    img = np.full((4, 8, 3), 200, np.uint8)
    out = resize_image(img, (8, 8), pad=True)
    assert out.shape == (8, 8, 3)
    assert (out[:2] == 0).all() and (out[-2:] == 0).all() and (out[2:6] == 200).all()
    assert resize_image(img, (8, 8), pad=False).shape == (8, 8, 3)


# --- openpi -----------------------------------------------------------------------------


def test_openpi_round_trip(openpi_server):
    spec = f"openpi:{openpi_server.url}?resize=16x16&timeout=5"
    with make_policy(spec, action_dim=ACTION_DIM) as policy:
        policy.reset("pick up the cube")
        for _ in range(3):
            actions = policy.act(FRAMES, "pick up the cube", STATE)
        assert policy.metadata == openpi_server.metadata  # metadata message came first
    obs = openpi_server.received[-1]
    assert set(obs) == {"observation/image", "observation/state", "prompt"}
    assert obs["observation/image"].shape == (16, 16, 3) and obs["observation/image"].dtype == np.uint8
    assert obs["observation/state"].dtype == np.float32 and obs["prompt"] == "pick up the cube"
    assert actions.shape == (HORIZON, ACTION_DIM) and actions.dtype == np.float32
    np.testing.assert_allclose(actions, openpi_actions(obs), rtol=1e-6)
    assert len(openpi_server.received) == 3 and openpi_server.connections == 1


def test_openpi_key_mapping(openpi_server):
    spec = f"openpi:{openpi_server.url}?image_key=img&state_key=none&prompt_key=task"
    with make_policy(spec) as policy:
        actions = policy.act(FRAMES, "open drawer", STATE)
    obs = openpi_server.received[0]
    assert set(obs) == {"img", "task"}
    np.testing.assert_array_equal(obs["img"], FRAMES[-1])  # newest frame, not resized
    np.testing.assert_allclose(actions, openpi_actions(obs), rtol=1e-6)


@pytest.mark.parametrize(
    "behaviour, reason",
    [("wrong_shape", WRONG_SHAPE), ("nan", NON_FINITE), ("error", SERVER_ERROR), ("drop_always", DISCONNECT)],
)
def test_openpi_failures(openpi_server, behaviour, reason):
    openpi_server.behaviour = behaviour
    with make_policy(f"openpi:{openpi_server.url}?timeout=5", action_dim=ACTION_DIM) as policy:
        with pytest.raises(PolicyError) as err:
            policy.act(FRAMES, "x", STATE)
    assert err.value.reason == reason
    if behaviour == "error":
        assert "KeyError" in str(err.value)
    if behaviour == "drop_always":
        assert openpi_server.connections == 2  # reconnected once, then gave up


def test_openpi_timeout(openpi_server):
    openpi_server.behaviour = "sleep"
    with make_policy(f"openpi:{openpi_server.url}?timeout=0.2") as policy:
        start = time.perf_counter()
        with pytest.raises(PolicyError) as err:
            policy.act(FRAMES, "x", STATE)
        assert err.value.reason == TIMEOUT and time.perf_counter() - start < 0.9
        # The stale connection is dropped, so the next step gets its own reply.
        openpi_server.behaviour = "ok"
        np.testing.assert_allclose(policy.act(FRAMES, "x", STATE), openpi_actions(openpi_server.received[-1]))


def test_openpi_disconnect_mid_episode_reconnects_once(openpi_server):
    openpi_server.behaviour = "drop_once"
    with make_policy(f"openpi:{openpi_server.url}", action_dim=ACTION_DIM) as policy:
        actions = policy.act(FRAMES, "x", STATE)
    assert openpi_server.connections == 2 and len(openpi_server.received) == 2  # resent once
    np.testing.assert_allclose(actions, openpi_actions(openpi_server.received[-1]), rtol=1e-6)


def test_openpi_no_server():
    with make_policy(f"openpi:ws://127.0.0.1:{_free_port()}?connect_timeout=1") as policy:
        with pytest.raises(PolicyError) as err:
            policy.act(FRAMES, "x")
    assert err.value.reason == DISCONNECT


def test_openpi_missing_actions_key(openpi_server):
    with make_policy(f"openpi:{openpi_server.url}?actions_key=chunk") as policy:
        with pytest.raises(PolicyError, match="no 'chunk'") as err:
            policy.act(FRAMES, "x")
    assert err.value.reason == BAD_REPLY


# --- HTTP /act --------------------------------------------------------------------------


def test_http_round_trip(http_server):
    spec = f"http:{http_server.url}?unnorm_key=bridge_orig&timeout=5"
    with make_policy(spec, action_dim=7) as policy:
        policy.reset("put the spoon in the pot")
        actions = policy.act(FRAMES, "put the spoon in the pot", STATE)
    payload = http_server.received[0]
    assert set(payload) == {"image", "instruction", "unnorm_key"} and payload["unnorm_key"] == "bridge_orig"
    assert payload["image"].dtype == np.uint8 and payload["image"].shape == (12, 16, 3)
    np.testing.assert_array_equal(payload["image"], FRAMES[-1])
    assert actions.shape == (1, 7)  # one action -> a chunk of one
    np.testing.assert_allclose(actions[0], openvla_action(payload), rtol=1e-6)


def test_http_wrapped_reply_and_state(http_server):
    http_server.behaviour = "wrapped"
    with make_policy(f"http:{http_server.url}?state_key=proprio&resize=8") as policy:
        actions = policy.act(FRAMES, "x", STATE)
    payload = http_server.received[0]
    assert payload["image"].shape == (8, 8, 3)
    np.testing.assert_array_equal(payload["proprio"], STATE)
    np.testing.assert_allclose(actions[0], openvla_action(payload), rtol=1e-6)


@pytest.mark.parametrize(
    "behaviour, reason",
    [
        ("error", SERVER_ERROR),
        ("http500", SERVER_ERROR),
        ("nan", NON_FINITE),
        ("wrong_shape", WRONG_SHAPE),
        ("drop_always", DISCONNECT),
    ],
)
def test_http_failures(http_server, behaviour, reason):
    http_server.behaviour = behaviour
    with pytest.raises(PolicyError) as err:
        make_policy(f"http:{http_server.url}", action_dim=7).act(FRAMES, "x")
    assert err.value.reason == reason
    if behaviour == "drop_always":
        assert len(http_server.received) == 2  # retried once


def test_http_timeout(http_server):
    http_server.behaviour = "sleep"
    start = time.perf_counter()
    with pytest.raises(PolicyError) as err:
        make_policy(f"http:{http_server.url}?timeout=0.2").act(FRAMES, "x")
    assert err.value.reason == TIMEOUT and time.perf_counter() - start < 0.9


def test_http_drop_once_retries(http_server):
    http_server.behaviour = "drop_once"
    actions = make_policy(f"http:{http_server.url}", action_dim=7).act(FRAMES, "x")
    assert len(http_server.received) == 2
    np.testing.assert_allclose(actions[0], openvla_action(http_server.received[-1]), rtol=1e-6)


def test_http_no_server():
    with pytest.raises(PolicyError) as err:
        make_policy(f"http:http://127.0.0.1:{_free_port()}/act?timeout=2").act(FRAMES, "x")
    assert err.value.reason == DISCONNECT
