"""Real policy servers on loopback, each in a thread: an openpi-protocol websocket server and
an OpenVLA-style HTTP /act server.

Their wire encodings are written out here from the reference implementations (openpi's
msgpack_numpy, json_numpy) rather than imported from wpe, so a bug in wpe's encoders
cannot cancel itself out.
"""

from __future__ import annotations

import base64
import http.server
import json
import threading
import time
import traceback
from collections.abc import Iterator
from dataclasses import dataclass, field

import msgpack
import numpy as np
import pytest
from numpy.lib.format import descr_to_dtype, dtype_to_descr
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import serve

ACTION_DIM = 3
HORIZON = 5


# --- openpi's msgpack_numpy, as in openpi_client/msgpack_numpy.py --------------------------


def openpi_pack(obj):
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def openpi_unpack(obj):
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def openpi_actions(obs: dict, action_dim: int = ACTION_DIM) -> np.ndarray:
    """What the test server answers: depends on the image, state and prompt it received."""
    image = obs.get("observation/image", obs.get("img", np.zeros(1, np.uint8)))
    state = obs.get("observation/state", np.zeros(2, np.float32))
    prompt = obs.get("prompt", obs.get("task", ""))
    base = image.astype(np.float64).mean() / 255 + float(np.sum(state)) + 0.001 * len(prompt)
    # every step and every dimension its own value, so a reordered or cut chunk shows
    return (base + 0.01 * np.arange(HORIZON)[:, None] + 0.1 * np.arange(action_dim)[None, :]).astype(np.float32)


def object_dtype_actions(shape: tuple[int, ...] = (HORIZON, ACTION_DIM)) -> dict:
    """A hostile reply array: object dtype over bytes that are no pointers. openpi's own decoder
    (``openpi_unpack`` above) would build it, and copying or freeing it crashes the process."""
    data = b"A" * (8 * int(np.prod(shape)))
    return {b"__ndarray__": True, b"data": data, b"dtype": "|O", b"shape": shape}


# --- what openpi's example policies read (src/openpi/policies/{libero,droid,aloha}_policy.py) ---

# The action dimension each example's output transform returns (LiberoOutputs: 7, DroidOutputs: 8,
# AlohaOutputs: 14), and the image size the example clients send (resize_with_pad to 224x224).
EXAMPLE_ACTION_DIMS = {"libero": 7, "droid": 8, "aloha": 14}
EXAMPLE_IMAGE = (224, 224)
ALOHA_CAMERAS = ("cam_high", "cam_low", "cam_left_wrist", "cam_right_wrist")  # AlohaInputs.EXPECTED_CAMERAS


def _check_image(name: str, image, shape: tuple[int, ...]) -> None:
    assert isinstance(image, np.ndarray), f"{name}: not an array but {type(image).__name__}"
    assert image.dtype == np.uint8, f"{name}: dtype {image.dtype}, not uint8"
    assert image.shape == shape, f"{name}: shape {image.shape}, not {shape}"


def _check_vector(name: str, value, size: int) -> None:
    assert isinstance(value, np.ndarray), f"{name}: not an array but {type(value).__name__}"
    want = f"not float ({size},)"
    assert value.dtype.kind == "f" and value.shape == (size,), f"{name}: {value.dtype} {value.shape}, {want}"


def check_example_input(example: str, obs: dict) -> None:
    """Raise AssertionError unless ``obs`` holds what openpi's example input transform reads, with the
    keys, shapes and dtypes its example client sends (LiberoInputs, DroidInputs, AlohaInputs)."""
    hwc, chw = (*EXAMPLE_IMAGE, 3), (3, *EXAMPLE_IMAGE)
    assert isinstance(obs.get("prompt"), str), f"prompt: {obs.get('prompt')!r} is no string"
    if example == "libero":
        keys = {"observation/image", "observation/wrist_image", "observation/state", "prompt"}
        assert set(obs) == keys, f"keys {sorted(obs)}, not {sorted(keys)}"
        _check_image("observation/image", obs["observation/image"], hwc)
        _check_image("observation/wrist_image", obs["observation/wrist_image"], hwc)
        _check_vector("observation/state", obs["observation/state"], 8)
    elif example == "droid":
        images = ("observation/exterior_image_1_left", "observation/wrist_image_left")
        keys = {*images, "observation/joint_position", "observation/gripper_position", "prompt"}
        assert set(obs) == keys, f"keys {sorted(obs)}, not {sorted(keys)}"
        for k in images:
            _check_image(k, obs[k], hwc)
        _check_vector("observation/joint_position", obs["observation/joint_position"], 7)
        _check_vector("observation/gripper_position", obs["observation/gripper_position"], 1)
    elif example == "aloha":
        assert set(obs) == {"images", "state", "prompt"}, f"keys {sorted(obs)}, not ['images', 'prompt', 'state']"
        images = obs["images"]
        assert isinstance(images, dict) and "cam_high" in images, f"images: {images!r:.80} has no cam_high"
        assert not set(images) - set(ALOHA_CAMERAS), f"images: {sorted(images)} not all in {ALOHA_CAMERAS}"
        for k, image in images.items():
            _check_image(f"images/{k}", image, chw)  # channels first: AlohaInputs rearranges "c h w -> h w c"
        _check_vector("state", obs["state"], 14)
    else:
        raise AssertionError(f"no example {example!r}")


@dataclass
class OpenPIServer:
    # ok, wrong_shape, nan, sleep, error, drop_once, drop_always, object_dtype, or one of openpi's
    # examples (libero, droid, aloha): check the observation as that example's input transform reads
    # it (a traceback reply if it does not hold) and answer with its action dimension (or
    # ``reply_dim``). A connection to the path /BEHAVIOUR gets that behaviour instead, so one
    # server can play several policies.
    behaviour: str = "ok"
    sleep_s: float = 1.0
    action_dim: int = ACTION_DIM
    reply_dim: int | None = None
    metadata: dict | None = field(default_factory=lambda: {"action_dim": ACTION_DIM, "name": "test"})  # None: none sent
    reply_bytes: bytes | None = None  # answer every observation with these bytes instead
    received: list = field(default_factory=list)
    paths: list = field(default_factory=list)  # the path each received observation came by
    replies: list = field(default_factory=list)  # the actions sent
    connections: int = 0
    port: int = 0

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def handler(self, ws) -> None:
        self.connections += 1
        if self.metadata is not None:
            ws.send(msgpack.packb(self.metadata, default=openpi_pack))
        try:
            while True:
                obs = msgpack.unpackb(ws.recv(), object_hook=openpi_unpack)
                self.received.append(obs)
                self.paths.append(ws.request.path)
                if self.reply_bytes is not None:
                    ws.send(self.reply_bytes)
                    continue
                b = ws.request.path.strip("/") or self.behaviour
                if b in EXAMPLE_ACTION_DIMS:
                    try:
                        check_example_input(b, obs)
                    except AssertionError:
                        ws.send(traceback.format_exc())  # as openpi's server answers a failed transform
                        ws.close()
                        return
                    dim = self.reply_dim or EXAMPLE_ACTION_DIMS[b]
                    image = obs.get("observation/image", obs.get("observation/exterior_image_1_left"))
                    obs = {"observation/image": obs["images"]["cam_high"] if image is None else image}
                    actions = openpi_actions(obs, dim)
                    self.replies.append(actions)
                    ws.send(msgpack.packb({"actions": actions}, default=openpi_pack))
                    continue
                if b == "drop_always" or (b == "drop_once" and self.connections == 1):
                    ws.close()
                    return
                if b == "error":
                    try:
                        raise KeyError("observation/state")
                    except KeyError:
                        ws.send(traceback.format_exc())
                    ws.close()
                    return
                if b == "sleep":
                    time.sleep(self.sleep_s)
                actions = openpi_actions(obs, self.action_dim)
                if b == "wrong_shape":
                    actions = np.zeros((HORIZON, self.action_dim + 1), np.float32)
                if b == "nan":
                    actions[2, 1] = np.nan
                if b == "object_dtype":
                    actions = object_dtype_actions((HORIZON, self.action_dim))
                self.replies.append(actions)
                ws.send(msgpack.packb({"actions": actions, "server_timing": {"infer_ms": 1.0}}, default=openpi_pack))
        except ConnectionClosed:
            return


@pytest.fixture
def openpi_server() -> Iterator[OpenPIServer]:
    state = OpenPIServer()
    server = serve(state.handler, "127.0.0.1", 0, compression=None, max_size=None)
    state.port = server.socket.getsockname()[1]
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield state
    server.shutdown()
    thread.join(5)


# --- json_numpy, as in json_numpy.py (used by OpenVLA's deploy.py) ---------------------------


def json_numpy_default(o):
    if isinstance(o, np.ndarray | np.generic):
        return {"__numpy__": base64.b64encode(o.tobytes()).decode(), "dtype": dtype_to_descr(o.dtype), "shape": o.shape}
    raise TypeError(type(o))


def json_numpy_hook(d):
    if "__numpy__" in d:
        a = np.frombuffer(base64.b64decode(d["__numpy__"]), descr_to_dtype(d["dtype"]))
        return a.reshape(d["shape"]) if d["shape"] else a[0]
    return d


def openvla_action(payload: dict) -> np.ndarray:
    image = payload["image"]
    base = image.astype(np.float64).mean() / 255 + 0.001 * len(payload["instruction"])
    return (base + 0.1 * np.arange(7)).astype(np.float32)  # every dimension its own value


@dataclass
class HttpServer:
    # ok, wrapped, error, http500, sleep, nan, wrong_shape, drop_once, drop_always, object_dtype, complex
    behaviour: str = "ok"
    sleep_s: float = 1.0
    received: list = field(default_factory=list)
    port: int = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/act"


@pytest.fixture
def http_server() -> Iterator[HttpServer]:
    state = HttpServer()

    class Handler(http.server.BaseHTTPRequestHandler):
        def log_message(self, *args) -> None:
            pass

        def do_POST(self) -> None:
            body = self.rfile.read(int(self.headers["Content-Length"]))
            payload = json.loads(body, object_hook=json_numpy_hook)
            state.received.append(payload)
            b = state.behaviour
            if b == "drop_always" or (b == "drop_once" and len(state.received) == 1):
                self.close_connection = True
                return  # no response at all: the client sees the connection drop
            if b == "http500":
                self.send_error(500, "model exploded")
                return
            if b == "sleep":
                time.sleep(state.sleep_s)
            action = openvla_action(payload)
            if b == "nan":
                action[3] = np.nan
            if b == "wrong_shape":
                action = np.zeros((2, 2, 2), np.float32)
            if b == "complex":
                action = action.astype(np.complex64)  # json_numpy encodes (and decodes) complex
            reply = {"action": action} if b == "wrapped" else "error" if b == "error" else action
            if b == "object_dtype":
                reply = {"__numpy__": base64.b64encode(b"A" * 8 * 7).decode(), "dtype": "|O", "shape": [7]}
            data = json.dumps(reply, default=json_numpy_default).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            try:
                self.wfile.write(data)
            except (BrokenPipeError, ConnectionResetError):
                pass  # the client timed out and left

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    server.daemon_threads = True
    state.port = server.server_address[1]
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
    thread.start()
    yield state
    server.shutdown()
    server.server_close()
    thread.join(5)
