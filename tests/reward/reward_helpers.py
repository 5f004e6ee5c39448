"""Helpers for the reward tests: a loopback chat-completions server and small labelled datasets."""

from __future__ import annotations

import argparse
import base64
import contextlib
import io
import json
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
from PIL import Image

from wpe.cli import reward as reward_cli
from wpe.data import Episode
from wpe.data.dataset import DatasetInfo
from wpe.data.native import NativeWriter

GREEN, RED, GREY = (30, 200, 40), (210, 30, 30), (90, 90, 90)


def is_mostly_green(jpeg: bytes) -> bool:
    a = np.asarray(Image.open(io.BytesIO(jpeg)).convert("RGB")).astype(int)
    green = (a[..., 1] > 150) & (a[..., 0] < 100) & (a[..., 2] < 100)
    return bool(green.mean() > 0.5)


def image_parts(body: dict[str, Any]) -> list[bytes]:
    parts = body["messages"][0]["content"]
    return [base64.b64decode(p["image_url"]["url"].split(",", 1)[1]) for p in parts if p["type"] == "image_url"]


@dataclass
class FakeVLM:
    """What the server does. ``script`` holds actions for the next requests, one per request:
    ("status", code, headers) | ("sleep", seconds) | ("answers", [texts]) | ("garbage",).
    ``fail_status``: answer every request with this status (Retry-After 0) while set.
    ``echo``: every answer also repeats the Authorization header and the path and query it got,
    as a careless or hostile server might. ``reported``: the model name a response reports for the
    one asked for (an alias resolved to a dated snapshot); by default the name asked for.
    Unscripted answers say 'Final Score: 1/0' to a prompt asking for one, else 'Answer: Yes/No'."""

    models: set[str] = field(default_factory=lambda: {"gpt-4o", "test-vlm"})
    api_key: str | None = None
    ignore_n: bool = False
    fail_status: int | None = None
    echo: bool = False
    reported: dict[str, str] = field(default_factory=dict)
    script: list[tuple] = field(default_factory=list)
    requests: list[dict[str, Any]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    url: str = ""

    def images(self, i: int = -1) -> list[bytes]:
        """JPEG bytes of the images in request i."""
        return image_parts(self.requests[i]["body"])

    def prompt(self, i: int = -1) -> str:
        """The text part of request i (the judges send one, before the images)."""
        return self.requests[i]["body"]["messages"][0]["content"][0]["text"]


class _Handler(BaseHTTPRequestHandler):
    server: _Server

    def log_message(self, *args: Any) -> None:  # keep pytest output clean
        pass

    def _reply(self, code: int, obj: Any, headers: dict[str, str] | None = None) -> None:
        data = json.dumps(obj).encode()
        self.send_response(code)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(data)

    def do_POST(self) -> None:
        fake = self.server.fake
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        with fake.lock:
            fake.requests.append({"path": self.path, "headers": dict(self.headers), "body": body})
            action = fake.script.pop(0) if fake.script else ("ok",)
        if urlsplit(self.path).path != "/v1/chat/completions":  # a query (?api-version=...) is allowed
            return self._reply(404, {"error": {"message": f"no route {self.path}"}})
        if fake.api_key and self.headers.get("Authorization") != f"Bearer {fake.api_key}":
            return self._reply(401, {"error": {"message": "Incorrect API key provided", "code": "invalid_api_key"}})
        if fake.fail_status is not None:
            return self._reply(fake.fail_status, {"error": {"message": "always failing"}}, {"Retry-After": "0"})
        if action[0] == "status":
            return self._reply(action[1], {"error": {"message": f"scripted {action[1]}"}}, action[2])
        if action[0] == "sleep":
            time.sleep(action[1])
        if body["model"] not in fake.models:
            msg = f"The model `{body['model']}` does not exist or you do not have access to it."
            return self._reply(404, {"error": {"message": msg, "code": "model_not_found"}})
        n = 1 if fake.ignore_n else int(body.get("n", 1))
        if action[0] == "answers":
            texts = action[1]
        elif action[0] == "garbage":
            texts = ["I am not sure what is happening in these images."] * n
        else:
            green = is_mostly_green(image_parts(body)[-1])
            asks_score = "Final Score: X" in body["messages"][0]["content"][0]["text"]
            answer = f"Final Score: {int(green)}" if asks_score else f"Answer: {'Yes' if green else 'No'}"
            texts = [f"The last frame shows the result. {answer}"] * n
        if fake.echo:
            heard = f"You sent {self.headers.get('Authorization')!r} to {self.path!r}. "
            texts = [heard + t for t in texts]
        choices = [{"index": i, "message": {"role": "assistant", "content": t}} for i, t in enumerate(texts)]
        usage = {"prompt_tokens": 100, "completion_tokens": 10 * len(texts), "total_tokens": 100 + 10 * len(texts)}
        model = fake.reported.get(body["model"], body["model"])
        self._reply(200, {"id": "x", "object": "chat.completion", "model": model, "choices": choices, "usage": usage})


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    fake: FakeVLM

    def handle_error(self, request: Any, client_address: Any) -> None:  # a client that timed out hung up
        pass


@contextlib.contextmanager
def serve(fake: FakeVLM) -> Iterator[FakeVLM]:
    server = _Server(("127.0.0.1", 0), _Handler)
    server.fake = fake
    fake.url = f"http://127.0.0.1:{server.server_address[1]}/v1"
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    try:
        yield fake
    finally:
        server.shutdown()
        server.server_close()


def colour_video(last: tuple[int, int, int], t: int = 12, size: int = 64) -> np.ndarray:
    """Grey frames whose last frame is filled with ``last``; a small moving square in between."""
    f = np.full((t, size, size, 3), GREY, np.uint8)
    for i in range(t - 1):
        f[i, 8 : 8 + size // 8, 2 * i : 2 * i + size // 8] = RED
    f[-1] = last
    return f


def write_dataset(root: Path, episodes: list[tuple[str, Episode]], size: int = 64) -> Path:
    w = NativeWriter(root, DatasetInfo(fps=10, height=size, width=size, action_dim=2))
    for eid, ep in episodes:
        w.add(eid, ep)
    w.finalize()
    return root


def episode(frames: np.ndarray, success: bool | None, task: str = "paint", instruction: str = "") -> Episode:
    return Episode(
        frames=frames,
        actions=np.zeros((len(frames), 2), np.float32),
        instruction=instruction or f"make the last frame green ({task})",
        task=task,
        success=success,
    )


# --- the classifier's task: a red square moved to the left or right edge -------------------------------

TASKS = {"reach-left": "move the red square to the left edge", "reach-right": "move the red square to the right edge"}


def reach_video(rng: np.random.Generator, end_x: int, size: int = 64, t: int = 10, sq: int = 8) -> np.ndarray:
    frames = np.full((t, size, size, 3), 40, np.uint8)
    x0, y0 = int(rng.integers(24, 33)), int(rng.integers(8, size - sq - 8))
    y1 = int(np.clip(y0 + rng.integers(-8, 9), 0, size - sq))
    for i in range(t):
        a = i / (t - 1)
        x, y = round(x0 + a * (end_x - x0)), round(y0 + a * (y1 - y0))
        frames[i, y : y + sq, x : x + sq] = (220, 30, 30)
    return frames


def reach_dataset(root: Path, n_train: int, n_test: int, seed: int = 0) -> Path:
    """Success iff the square ends at the edge its task names: the task embedding is needed to tell."""
    rng = np.random.default_rng(seed)
    eps = []
    for split, n in (("train", n_train), ("test", n_test)):
        for i in range(n):
            task = list(TASKS)[i % 2]
            zone = rng.choice(["goal", "goal", "middle", "other"])
            if zone == "middle":
                end_x = int(rng.integers(22, 35))
            elif (zone == "goal") == (task == "reach-left"):
                end_x = int(rng.integers(0, 8))
            else:
                end_x = int(rng.integers(48, 57))
            ep = episode(reach_video(rng, end_x), bool(zone == "goal"), task=task, instruction=TASKS[task])
            eps.append((f"{split}/{i:04d}", ep))
    return write_dataset(root, eps)


def run_cli(argv: list[str]) -> int:
    """Run a reward command as `wpe` would once main.py registers the module."""
    parser = argparse.ArgumentParser(prog="wpe")
    reward_cli.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


def jpeg95(frame: np.ndarray) -> bytes:
    """A frame as the authors' judge encoded it (OpenCV's default JPEG quality, 95)."""
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="JPEG", quality=95)
    return buf.getvalue()
