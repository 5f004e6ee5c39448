"""The openpi websocket and HTTP /act clients against real servers on loopback."""

from __future__ import annotations

import base64
import http
import json
import os
import re
import socket
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
from policy_servers import (
    ACTION_DIM,
    EXAMPLE_ACTION_DIMS,
    HORIZON,
    OpenPIServer,
    check_example_input,
    openpi_actions,
    openvla_action,
)
from websockets.sync.server import serve

from wpe.data.resize import resize_image
from wpe.policies import remote
from wpe.policies.base import BAD_REPLY, DISCONNECT, NON_FINITE, SERVER_ERROR, TIMEOUT, WRONG_SHAPE, PolicyError
from wpe.policies.factory import make_policy
from wpe.policies.remote import (
    MAX_ARRAY_BYTES,
    ArrayDecodeError,
    json_numpy_dumps,
    json_numpy_loads,
    msgpack_dumps,
    msgpack_loads,
)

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


# --- hostile encodings (issue 19) -------------------------------------------------------

# The issue's one-liner, reporting the refusal instead of dying of SIGSEGV.
REPRODUCE = """
import msgpack
from wpe.policies.remote import msgpack_loads
try:
    msgpack_loads(msgpack.packb({b'__ndarray__':True,b'data':b'A'*8,b'dtype':'|O',b'shape':(1,)}))
except ValueError as exc:
    print(exc)
else:
    print("decoded an object array")
"""


def test_object_dtype_is_refused_not_a_crash():
    proc = subprocess.run([sys.executable, "-c", REPRODUCE], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"exit {proc.returncode} (negative: killed by that signal): {proc.stderr[-800:]}"
    assert "array dtype '|O' (object) is refused" in proc.stdout


def _msgpack_array(data, dtype, shape) -> bytes:
    return msgpack.packb({"a": {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}})


def _json_array(data, dtype, shape) -> str:
    return json.dumps({"a": {"__numpy__": base64.b64encode(data).decode(), "dtype": dtype, "shape": shape}})


def _decode(fmt: str, data, dtype, shape):
    if fmt == "msgpack":
        return msgpack_loads(_msgpack_array(data, dtype, shape))["a"]
    return json_numpy_loads(_json_array(data, dtype, shape))["a"]


HOSTILE = [
    # (data, dtype, shape, what the error says)
    (b"A" * 8, "|O", (1,), "array dtype '|O' (object) is refused"),
    (b"A" * 16, "|O", (2,), "(object) is refused"),
    (b"\0" * 8, "f4,i4", (1,), "array dtype 'f4,i4' (structured) is refused"),
    (b"\0" * 8, "|V8", (1,), "array dtype '|V8' (void) is refused"),
    (b"\0" * 8, "(2,)<f4", (1,), "(subarray) is refused"),
    (b"\0" * 8, "<c8", (1,), "array dtype '<c8' (complex) is refused"),
    (b"\0" * 8, "<U2", (1,), "array dtype '<U2' (str) is refused"),
    (b"\0" * 4, "|S4", (1,), "array dtype '|S4' (bytes) is refused"),
    (b"\0" * 8, "<M8[s]", (1,), "array dtype '<M8[s]' (datetime) is refused"),
    (b"\0" * 8, "<m8", (1,), "(timedelta) is refused"),
    (b"\0" * 16, "<f16", (1,), "array dtype '<f16'"),  # long double: its layout is the platform's
    (b"\0" * 4, "zz", (1,), "array dtype 'zz' is not a numpy dtype"),
    (b"\0" * 4, None, (1,), "array dtype must be a string such as '<f4', got NoneType"),
    (b"\0" * 4, [["a", "<f4"]], (1,), "array dtype must be a string such as '<f4', got list"),
    (b"\0" * 7, "<f4", (2,), "array data is 7 bytes, but shape (2,) of dtype <f4 needs 8"),
    (b"\0" * 9, "<f4", (2,), "array data is 9 bytes, but shape (2,) of dtype <f4 needs 8"),
    (b"", "<f4", (), "array data is 0 bytes, but shape () of dtype <f4 needs 4"),
    (b"\0" * 4, "<f4", (-1,), "array shape (-1,) has a negative dimension"),
    (b"\0" * 4, "<f4", (2, -2), "array shape (2, -2) has a negative dimension"),
    (b"", "<f4", (2**20, 2**20), f"array shape (1048576, 1048576) of dtype <f4 is too large: {2**42} bytes, over"),
    (b"", "|u1", (0, 2**40, 2**40), "array shape (0, 1099511627776, 1099511627776) of dtype |u1 is too large"),
    (b"", "<f8", (2**62,) * 2, "is too large"),
    (b"\0" * 4, "<f4", (1.5,), "array shape must be a list of at most 32 ints, got [1.5]"),
    (b"\0" * 4, "<f4", ("1",), "array shape must be a list of at most 32 ints, got ['1']"),
    (b"\0" * 4, "<f4", (True,), "array shape must be a list of at most 32 ints, got [True]"),
    (b"\0" * 4, "<f4", 1, "array shape must be a list of at most 32 ints, got 1"),
    (b"\0" * 4, "<f4", None, "array shape must be a list of at most 32 ints, got None"),
    (b"\0" * 4, "<f4", (1,) * 33, "array shape must be a list of at most 32 ints"),
    (b"\x02", "|b1", (1,), "bool array data holds bytes other than 0 and 1"),
]


@pytest.mark.parametrize("fmt", ["msgpack", "json"])
@pytest.mark.parametrize("data, dtype, shape, message", HOSTILE, ids=[h[3][:40] for h in HOSTILE])
def test_hostile_arrays_are_refused_with_the_reason(fmt, data, dtype, shape, message):
    with pytest.raises(ArrayDecodeError, match=re.escape(message)):
        _decode(fmt, data, dtype, shape)


@pytest.mark.parametrize(
    "payload, message",
    [
        (
            {b"__ndarray__": True, b"data": [65] * 8, b"dtype": "<f8", b"shape": (1,)},
            "array data must be bytes, got list",
        ),
        ({b"__ndarray__": True, b"data": "AAAA", b"dtype": "<f4", b"shape": (1,)}, "array data must be bytes, got str"),
        ({b"__ndarray__": True, b"data": b"\0" * 4, b"dtype": "<f4"}, "encoded array has no 'shape' field"),
        ({b"__ndarray__": True, b"dtype": "<f4", b"shape": (1,)}, "encoded array has no 'data' field"),
        ({b"__npgeneric__": True, b"data": 1, b"dtype": "|O"}, "array dtype '|O' (object) is refused"),
        ({b"__npgeneric__": True, b"data": 1, b"dtype": "<c16"}, "(complex) is refused"),
        ({b"__npgeneric__": True, b"data": "x", b"dtype": "<f4"}, "scalar data must be a number, got str 'x'"),
        ({b"__npgeneric__": True, b"data": [1], b"dtype": "<f4"}, "scalar data must be a number, got list"),
        ({b"__npgeneric__": True, b"data": -1, b"dtype": "|u1"}, "scalar -1 does not fit dtype |u1"),
    ],
)
def test_hostile_msgpack_maps_are_refused(payload, message):
    with pytest.raises(ArrayDecodeError, match=re.escape(message)):
        msgpack_loads(msgpack.packb(payload))


@pytest.mark.parametrize(
    "payload, message",
    [
        ({"__numpy__": 12, "dtype": "<f4", "shape": [1]}, "array data must be a base64 string, got int"),
        ({"__numpy__": "A", "dtype": "<f4", "shape": [1]}, "array data is not base64"),
        ({"__numpy__": "AAAAAA==", "shape": [1]}, "array dtype must be a string such as '<f4', got NoneType"),
        ({"__numpy__": "AAAAAA==", "dtype": [["x", "<f4"]], "shape": [1]}, "got list"),
        ({"__numpy__": "AAAAAA==", "dtype": "<f4"}, "array shape must be a list of at most 32 ints, got None"),
    ],
)
def test_hostile_json_maps_are_refused(payload, message):
    with pytest.raises(ArrayDecodeError, match=re.escape(message)):
        json_numpy_loads(json.dumps(payload))


def test_arrays_over_the_size_limit_are_refused_before_decoding(monkeypatch):
    monkeypatch.setattr(remote, "MAX_ARRAY_BYTES", 64)
    ok = np.arange(16, dtype=np.float32)  # exactly 64 bytes
    assert np.array_equal(_decode("msgpack", ok.tobytes(), "<f4", (16,)), ok)
    assert np.array_equal(_decode("json", ok.tobytes(), "<f4", (16,)), ok)
    for fmt in ("msgpack", "json"):
        with pytest.raises(ArrayDecodeError, match="of dtype <f4 is too large: 68 bytes, over the limit of 64"):
            _decode(fmt, b"\0" * 68, "<f4", (17,))
    with pytest.raises(ArrayDecodeError, match="array data is 2000 base64 characters, over the limit of 64 bytes"):
        json_numpy_loads(json.dumps({"__numpy__": "A" * 2000, "dtype": "|u1", "shape": [1500]}))
    assert remote.MAX_ARRAY_BYTES == 64 and 128 * 2**20 <= MAX_ARRAY_BYTES <= 2**30  # the real one is generous


GOOD = [
    np.array([[1.5, -2.25, 3.0], [np.pi, -0.0, 1e-30]], np.float32),
    np.array([np.iinfo(np.int64).min, -1, 0, np.iinfo(np.int64).max], np.int64),
    np.array([True, False, True]),
    np.array([1.5, -2.25, np.pi, 1e30], ">f4"),  # big-endian: decoded to the same values, native order
    np.array([0.1, -65504.0, 6e-8], np.float16),
    np.array([[1, 2], [3, 4]], ">i2"),
    np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3),
    np.array([np.iinfo(np.uint64).max], np.uint64),
    np.zeros((0, 7), np.float32),
    np.array([[np.nan, np.inf]], np.float64),  # decoded as sent; validate_actions refuses it later
]


@pytest.mark.parametrize("fmt", ["msgpack", "json"])
@pytest.mark.parametrize("a", GOOD, ids=[f"{a.dtype.str}{a.shape}" for a in GOOD])
def test_plain_arrays_decode_exactly(fmt, a):
    out = _decode(fmt, a.tobytes(), a.dtype.str, a.shape)
    assert out.dtype == a.dtype.newbyteorder("=") and out.dtype.isnative and out.shape == a.shape
    assert out.tobytes() == a.astype(out.dtype).tobytes()  # bit for bit (NaN, -0.0 included)
    assert out.flags.writeable and out.flags.c_contiguous


def test_plain_scalars_decode():
    packed = msgpack.packb(
        {
            "f": {b"__npgeneric__": True, b"data": 1.5, b"dtype": "<f4"},
            "i": {b"__npgeneric__": True, b"data": -3, b"dtype": ">i8"},
            "b": {b"__npgeneric__": True, b"data": True, b"dtype": "|b1"},
        }
    )
    out = msgpack_loads(packed)
    assert out == {"f": 1.5, "i": -3, "b": True}
    assert [type(v) for v in out.values()] == [np.float32, np.int64, np.bool_]
    back = json_numpy_loads(json_numpy_dumps({"f": np.float16(0.5), "u": np.uint8(200)}))
    assert back == {"f": 0.5, "u": 200} and type(back["f"]) is np.float16 and type(back["u"]) is np.uint8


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
    [
        ("wrong_shape", WRONG_SHAPE),
        ("nan", NON_FINITE),
        ("error", SERVER_ERROR),
        ("drop_always", DISCONNECT),
        ("object_dtype", BAD_REPLY),
    ],
)
def test_openpi_failures(openpi_server, behaviour, reason):
    openpi_server.behaviour = behaviour
    with make_policy(f"openpi:{openpi_server.url}?timeout=5", action_dim=ACTION_DIM) as policy:
        with pytest.raises(PolicyError) as err:
            policy.act(FRAMES, "x", STATE)
    assert err.value.reason == reason
    if behaviour == "object_dtype":
        assert "refused an array in the actions: array dtype '|O' (object) is refused" in str(err.value)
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


def test_openpi_refused_handshake_is_no_disconnect(monkeypatch):
    # A server behind a key check (openpi's api_key): the handshake is answered with HTTP 401.
    state, handshakes = OpenPIServer(), []

    def check_key(connection, request):
        handshakes.append(request.headers.get("Authorization"))
        if request.headers.get("Authorization") != "Api-Key s3cret":
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "bad key\n")
        return None

    server = serve(state.handler, "127.0.0.1", 0, compression=None, process_request=check_key)
    url = f"ws://127.0.0.1:{server.socket.getsockname()[1]}"
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        with make_policy(f"openpi:{url}") as policy, pytest.raises(PolicyError) as err:
            policy.act(FRAMES, "x")
        assert err.value.reason == SERVER_ERROR and handshakes == [None]  # refused once, not retried
        assert re.search("HTTP 401; no key was sent: .* api_key_env=VAR", str(err.value))
        monkeypatch.setenv("WPE_TEST_OPENPI_KEY", "wrong")
        with make_policy(f"openpi:{url}?api_key_env=WPE_TEST_OPENPI_KEY") as policy, pytest.raises(PolicyError) as err:
            policy.act(FRAMES, "x")
        assert "the key in $WPE_TEST_OPENPI_KEY (api_key_env) was refused" in str(err.value)
        assert "wrong" not in str(err.value)
        monkeypatch.setenv("WPE_TEST_OPENPI_KEY", "s3cret")
        with make_policy(f"openpi:{url}?api_key_env=WPE_TEST_OPENPI_KEY", action_dim=ACTION_DIM) as policy:
            actions = policy.act(FRAMES, "x")
        np.testing.assert_allclose(actions, openpi_actions(state.received[-1]), rtol=1e-6)
    finally:
        server.shutdown()


def test_openpi_missing_actions_key(openpi_server):
    with make_policy(f"openpi:{openpi_server.url}?actions_key=chunk") as policy:
        with pytest.raises(PolicyError, match="no 'chunk'") as err:
            policy.act(FRAMES, "x")
    assert err.value.reason == BAD_REPLY


GOOD_REPLY = {"actions": {b"__ndarray__": True, b"data": b"\0" * 4 * HORIZON * ACTION_DIM, b"dtype": "<f4",
                          b"shape": (HORIZON, ACTION_DIM)}}  # fmt: skip


@pytest.mark.parametrize(
    "reply, metadata, message",
    [
        (msgpack.packb({b"\xff\xfe": 1, **GOOD_REPLY}), None, r"actions map key b'\\xff\\xfe' is not UTF-8"),
        (None, {b"\xff": 1}, r"metadata map key b'\\xff' is not UTF-8"),
        (b"\xc1 no msgpack", None, r"undecodable actions \(not msgpack\): b'\\xc1 no msgpack'"),
        (b"\x91" * 5000 + b"\x01", None, r"undecodable actions \(maps or arrays nested deeper than msgpack's limit\)"),
        (msgpack.packb(GOOD_REPLY) + b"\x01", None, r"undecodable actions \(ExtraData: unpack\(b\) received extra"),
    ],
    ids=["non-utf8-key", "non-utf8-metadata-key", "garbage", "deeply-nested", "trailing-bytes"],
)
def test_openpi_undecodable_replies_are_bad_replies_with_the_reason(openpi_server, reply, metadata, message):
    openpi_server.reply_bytes = reply
    if metadata is not None:
        openpi_server.metadata = metadata
    spec = f"openpi:{openpi_server.url}?timeout=5"
    with make_policy(spec, action_dim=ACTION_DIM) as policy, pytest.raises(PolicyError) as err:
        policy.act(FRAMES, "x", STATE)
    assert err.value.reason == BAD_REPLY
    assert re.search(rf"^policy {re.escape(spec)}: bad_reply: {message}", str(err.value)), str(err.value)


def test_openpi_server_that_sends_no_metadata_times_out_after_connect_timeout(openpi_server):
    openpi_server.metadata = None  # accepts the connection, then says nothing
    spec = f"openpi:{openpi_server.url}?connect_timeout=0.3&timeout=30"
    with make_policy(spec) as policy, pytest.raises(PolicyError) as err:
        start = time.perf_counter()
        policy.act(FRAMES, "x", STATE)
    assert err.value.reason == TIMEOUT and time.perf_counter() - start < 5
    assert f"{openpi_server.url} did not send its metadata after the handshake in 0.3 s (connect_timeout)" in str(
        err.value
    )


def test_openpi_server_that_never_answers_the_handshake_times_out_after_connect_timeout():
    with socket.socket() as listener:  # accepts TCP connections (the kernel does), answers nothing
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        url = f"ws://127.0.0.1:{listener.getsockname()[1]}"
        with make_policy(f"openpi:{url}?connect_timeout=0.3&timeout=30") as policy, pytest.raises(PolicyError) as err:
            policy.act(FRAMES, "x", STATE)
    assert err.value.reason == TIMEOUT
    assert f"{url} did not complete the websocket handshake in 0.3 s (connect_timeout)" in str(err.value)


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
        ("object_dtype", BAD_REPLY),
        ("complex", BAD_REPLY),
    ],
)
def test_http_failures(http_server, behaviour, reason):
    http_server.behaviour = behaviour
    with pytest.raises(PolicyError) as err:
        make_policy(f"http:{http_server.url}", action_dim=7).act(FRAMES, "x")
    assert err.value.reason == reason
    refused = {"object_dtype": "'|O' (object)", "complex": "'<c8' (complex)"}
    if behaviour in refused:
        assert f"refused an array in the reply: array dtype {refused[behaviour]} is refused" in str(err.value)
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


# --- a hostile server inside `wpe evaluate` ---------------------------------------------


def test_hostile_reply_is_an_error_row_and_the_batch_goes_on(openpi_server, tmp_path):
    """One openpi server plays two policies (by URL path): one answers an object-dtype array.
    The evaluation, in its own process so that a crash shows as one, stores that episode as a
    bad_reply error and finishes the other policy's episode of the same batch."""
    from wpe.evaluation.store import ResultStore
    from wpe.sim.metaworld import MetaWorldSim

    openpi_server.action_dim = MetaWorldSim.action_dim
    good, bad = (f"openpi:{openpi_server.url}/{b}?timeout=20" for b in ("ok", "object_dtype"))
    store = tmp_path / "s.db"
    args = ["evaluate", "--env", "metaworld", "--tasks", "reach-v3", "--policy", good, "--policy", bad]
    args += ["--episodes", "1", "--max-steps", "8", "--batch-size", "2", "--no-videos", "--store", str(store)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "wpe.cli.main", *args], capture_output=True, text=True, timeout=300, env=env
    )
    assert proc.returncode == 0, f"exit {proc.returncode} (negative: killed by that signal): {proc.stderr[-1500:]}"
    assert "errors 1 ({'bad_reply': 1})" in proc.stdout
    with ResultStore(store) as s:
        rows = {r.key.policy: r for r in s.results()}
    good, bad = (spec.removesuffix("?timeout=20") for spec in (good, bad))  # stored by identity: no client options
    assert set(rows) == {good, bad}
    assert rows[good].status == "ok" and rows[good].success is not None and rows[good].error is None
    assert rows[bad].status == "error" and rows[bad].success is None
    assert rows[bad].error.startswith("bad_reply: PolicyError: ")
    assert "refused an array in the actions: array dtype '|O' (object) is refused" in rows[bad].error
    assert len(openpi_server.received) > 2  # the good policy was asked every step, the bad one once


# --- openpi's example servers: presets --------------------------------------------------

SIM_STATE = np.linspace(-1.0, 1.0, 39, dtype=np.float32)  # as long as Meta-World's observation vector


def _main_view(preset: str, obs: dict) -> np.ndarray:
    if preset == "aloha":
        return obs["images"]["cam_high"].transpose(1, 2, 0)
    return obs["observation/image" if preset == "libero" else "observation/exterior_image_1_left"]


def _state(preset: str, obs: dict) -> np.ndarray:
    if preset == "droid":
        return np.concatenate([obs["observation/joint_position"], obs["observation/gripper_position"]])
    return obs["state" if preset == "aloha" else "observation/state"]


@pytest.mark.parametrize("preset", ["libero", "droid", "aloha"])
def test_openpi_presets_give_what_the_example_input_transforms_read(openpi_server, preset):
    dim = EXAMPLE_ACTION_DIMS[preset]
    with make_policy(f"openpi:{openpi_server.url}/{preset}?preset={preset}&timeout=10", action_dim=dim) as policy:
        with_state = policy.act(FRAMES, "pick up the cube", SIM_STATE)  # Meta-World: its state
        without = policy.act(FRAMES, "pick up the cube")  # the world model: no state
    assert with_state.shape == without.shape == (HORIZON, dim)  # no traceback reply: the checks held
    first, second = openpi_server.received
    for obs in first, second:
        check_example_input(preset, obs)
        np.testing.assert_array_equal(_main_view(preset, obs), resize_image(FRAMES[-1], (224, 224), pad=True))
    size = {"libero": 8, "droid": 8, "aloha": 14}[preset]
    np.testing.assert_array_equal(_state(preset, first), SIM_STATE[:size])  # the first values of the env's state
    np.testing.assert_array_equal(_state(preset, second), np.zeros(size))  # zeros of the preset's size
    wrist = {"libero": "observation/wrist_image", "droid": "observation/wrist_image_left"}
    for image in [first[wrist[preset]]] if preset in wrist else first["images"].values():
        if image is not first.get("images", {}).get("cam_high"):
            assert not image.any()  # cameras the environment does not render: black by default


def test_openpi_preset_options_can_be_overridden(openpi_server):
    spec = (
        f"openpi:{openpi_server.url}?preset=aloha&fill=copy&cameras=images/cam_left_wrist,images/cam_low:zeros"
        "&resize=none&layout=hwc&state_key=state&extra=robot:aloha,episode:3"
    )
    with make_policy(spec) as policy:
        policy.act(FRAMES, "fold", SIM_STATE[:5])
        policy.act(FRAMES, "fold")
    with_state, without = openpi_server.received
    assert set(with_state) == {"images", "state", "prompt", "robot", "episode"}
    assert with_state["robot"] == "aloha" and with_state["episode"] == 3
    images = with_state["images"]
    assert set(images) == {"cam_high", "cam_left_wrist", "cam_low"}
    np.testing.assert_array_equal(images["cam_high"], FRAMES[-1])  # not resized, channels last
    np.testing.assert_array_equal(images["cam_left_wrist"], FRAMES[-1])  # fill=copy
    assert images["cam_low"].shape == FRAMES[-1].shape and not images["cam_low"].any()  # :zeros
    np.testing.assert_array_equal(with_state["state"], SIM_STATE[:5])  # a bare key: the state as it is
    assert "state" not in without  # ... and none where the environment has none


def test_openpi_without_preset_is_unchanged(openpi_server):
    with make_policy(f"openpi:{openpi_server.url}") as policy:
        policy.act(FRAMES, "x", STATE)
    assert set(openpi_server.received[0]) == {"observation/image", "observation/state", "prompt"}


@pytest.mark.parametrize(
    "query, message",
    [
        ("preset=pi0", "preset: unknown preset 'pi0'; expected one of ['aloha', 'droid', 'libero']"),
        ("fill=black", "fill: expected one of ['zeros', 'copy'], got 'black'"),
        ("cameras=wrist:grey", "cameras: fill of 'wrist' must be one of ['zeros', 'copy'], got 'grey'"),
        ("cameras=:zeros", "cameras: empty key"),
        ("layout=nchw", "layout: expected one of ['hwc', 'chw'], got 'nchw'"),
        ("state_key=s:x", "state_key: size of 's' must be a positive int, got 'x'"),
        ("state_key=s:0", "state_key: size of 's' must be a positive int, got '0'"),
        ("state_key=a:3,b", "state_key: expected one KEY (the state as it is) or KEY:N,KEY:N,..."),
        ("extra=robot", "extra: 'robot' has no value"),
        ("preset=libero&cameras=prompt", "key(s) ['prompt'] are given twice"),
        ("preset=aloha&state_key=images:3", "nest: key 'images' names a map that other keys nest under"),
        ("preset=aloha&extra=images//x:1", "nest: key 'images//x' has an empty part between separators '/'"),
        ("nest=", "nest: expected a separator such as '/' or none, got ''"),
        ("preset=aloha&extra=images/cam_high/x:1", "nest: key 'images/cam_high/x' nests under 'images/cam_high'"),
        ("preset=droid&resize=big", "resize must be N or HxW"),
        ("preset=libero&wrist_key=x", "unknown option(s) ['wrist_key']"),
    ],
)
def test_openpi_bad_options_are_refused(query, message):
    with pytest.raises(PolicyError, match=re.escape(message)) as info:
        make_policy(f"openpi:ws://127.0.0.1:1?{query}")
    assert info.value.reason == "bad_spec"


def test_evaluation_passes_the_simulator_state_to_openpi(openpi_server, tmp_path):
    """Meta-World's state reaches the server as it is (a bare state_key) and, with the LIBERO preset,
    as its first 8 values, step by step: replaying the server's replies in a fresh simulator gives
    back every state the server received."""
    from wpe.evaluation.evaluate import EvalConfig, evaluate
    from wpe.sim.metaworld import MetaWorldSim
    from wpe.sim.vector import MetaWorldVectorEnv

    openpi_server.action_dim = openpi_server.reply_dim = MetaWorldSim.action_dim
    full = f"openpi:{openpi_server.url}/ok?preset=libero&state_key=observation/state&timeout=20"
    libero = f"openpi:{openpi_server.url}/libero?preset=libero&timeout=20"
    cfg = EvalConfig(policies=(full, libero), tasks=("reach-v3",), episodes=1, max_steps=12, batch_size=2, frame_skip=1)
    summary = evaluate(cfg, tmp_path / "s.db", progress=False)
    assert summary.ran == 2 and summary.errors == 0
    for path, size in ("/ok", 39), ("/libero", 8):
        calls = [j for j, p in enumerate(openpi_server.paths) if p == path]
        env = MetaWorldVectorEnv(1, "reach-v3", frame_skip=1, max_steps=12, resolution=cfg.resolution, fovy=cfg.fovy)
        try:
            env.reset(seed=[cfg.seed])
            expected = []
            while not env.done.all():
                expected.append(env.state(0))
                env.step([openpi_server.replies[calls[len(expected) - 1]]])
        finally:
            env.close()
        assert len(calls) == len(expected) == 3  # chunks of 5 over 12 steps
        for j, state in zip(calls, expected):
            got = openpi_server.received[j]["observation/state"]
            assert got.shape == (size,) and got.dtype == np.float32
            np.testing.assert_array_equal(got, state[:size])
        assert len(np.unique([openpi_server.received[j]["observation/state"][0] for j in calls])) > 1  # it moved


def test_a_hung_server_costs_a_few_timeouts_not_one_per_episode(openpi_server, tmp_path, capsys):
    """A server that stops answering is asked until it timed out on HUNG_AFTER episodes in a row; its
    other episodes are stored as timeout errors at once (not each after the timeout), and the run says
    so. The other policy's episodes run as ever."""
    from wpe.evaluation.evaluate import HUNG_AFTER, EvalConfig, evaluate
    from wpe.evaluation.store import ResultStore

    openpi_server.behaviour, openpi_server.sleep_s = "sleep", 2.0
    hung = f"openpi:{openpi_server.url}?timeout=0.3"
    cfg = EvalConfig(
        policies=(hung, "random:"), tasks=("reach-v3",), episodes=8, max_steps=8, batch_size=4, save_videos=False
    )
    summary = evaluate(cfg, tmp_path / "s.db", progress=False)
    key = hung.removesuffix("?timeout=0.3")  # stored by identity
    assert len(openpi_server.received) == HUNG_AFTER == 3  # today: 8, one timeout per episode
    assert summary.ran == 16 and summary.error_reasons == {"timeout": 8} and summary.hung == {key: 5}
    with ResultStore(tmp_path / "s.db") as store:
        errors = [r.error for r in store.results(policy=key)]
        assert {r.status for r in store.results(policy="random:")} == {"ok"}
    assert sum("no reply from" in e for e in errors) == 3
    not_asked = [e for e in errors if "not asked" in e]
    assert len(not_asked) == 5 and all(e.startswith(f"timeout: PolicyError: policy {hung}: timeout: ") for e in errors)
    assert "timed out on 3 episodes in a row" in not_asked[0] and "--retry-errors" in not_asked[0]
    err = capsys.readouterr().err
    assert f"policy {key} timed out on 3 episodes in a row; 5 more of its episodes were stored" in err
    assert "--retry-errors runs them" in err


def test_world_model_env_has_no_state():
    from wpe.rollout.base import RolloutVectorEnv
    from wpe.rollout.env import WorldModelEnv

    assert WorldModelEnv.state is RolloutVectorEnv.state  # the world model keeps no proprioception
    assert RolloutVectorEnv.state(None, 0) is None


def test_action_dims_pass_on_the_dimensions_the_environment_takes(openpi_server, http_server):
    # A stock LIBERO checkpoint answers 7 values; Meta-World takes xyz and the gripper: 0,1,2,6.
    openpi_server.action_dim = 7
    with make_policy(f"openpi:{openpi_server.url}?action_dims=0,1,2,6", action_dim=4) as policy:
        actions = policy.act(FRAMES, "x", STATE)
    np.testing.assert_allclose(actions, openpi_actions(openpi_server.received[0], 7)[:, [0, 1, 2, 6]], rtol=1e-6)
    with make_policy(f"http:{http_server.url}?action_dims=6,0", action_dim=2) as policy:
        actions = policy.act(FRAMES, "x", STATE)
    np.testing.assert_allclose(actions, openvla_action(http_server.received[0])[None, [6, 0]], rtol=1e-6)
    with make_policy(f"openpi:{openpi_server.url}?action_dims=0,7", action_dim=2) as policy:
        with pytest.raises(PolicyError, match="action_dims picks dim 7, but the server's actions have 7") as err:
            policy.act(FRAMES, "x", STATE)
    assert err.value.reason == WRONG_SHAPE
    with make_policy(f"openpi:{openpi_server.url}?action_dims=0,1", action_dim=4) as policy:
        with pytest.raises(PolicyError, match=r"expected actions of shape \(k, 4\)"):
            policy.act(FRAMES, "x", STATE)
    with pytest.raises(PolicyError, match="action_dims: expected dimension indices such as 0,1,2,6, got 'x,1'"):
        make_policy(f"openpi:{openpi_server.url}?action_dims=x,1")
