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
    image = obs.get("observation/image", obs.get("img"))
    state = obs.get("observation/state", np.zeros(2, np.float32))
    prompt = obs.get("prompt", obs.get("task", ""))
    base = image.astype(np.float64).mean() / 255 + float(np.sum(state)) + 0.001 * len(prompt)
    return (base + 0.01 * np.arange(HORIZON)[:, None] + np.zeros((1, action_dim))).astype(np.float32)


def object_dtype_actions(shape: tuple[int, ...] = (HORIZON, ACTION_DIM)) -> dict:
    """A hostile reply array: object dtype over bytes that are no pointers. openpi's own decoder
    (``openpi_unpack`` above) would build it, and copying or freeing it crashes the process."""
    data = b"A" * (8 * int(np.prod(shape)))
    return {b"__ndarray__": True, b"data": data, b"dtype": "|O", b"shape": shape}


@dataclass
class OpenPIServer:
    # ok, wrong_shape, nan, sleep, error, drop_once, drop_always, object_dtype; a connection to the
    # path /BEHAVIOUR gets that behaviour instead, so one server can play several policies.
    behaviour: str = "ok"
    sleep_s: float = 1.0
    action_dim: int = ACTION_DIM
    metadata: dict = field(default_factory=lambda: {"action_dim": ACTION_DIM, "name": "test"})
    received: list = field(default_factory=list)
    connections: int = 0
    port: int = 0

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def handler(self, ws) -> None:
        self.connections += 1
        ws.send(msgpack.packb(self.metadata, default=openpi_pack))
        try:
            while True:
                obs = msgpack.unpackb(ws.recv(), object_hook=openpi_unpack)
                self.received.append(obs)
                b = ws.request.path.strip("/") or self.behaviour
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
    return np.full(7, image.astype(np.float64).mean() / 255 + 0.001 * len(payload["instruction"]), dtype=np.float32)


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
