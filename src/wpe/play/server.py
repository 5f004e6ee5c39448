"""The `wpe play` web server: the page's three files over HTTP and one websocket at ``/ws``.

Both come from the ``websockets`` server (already a dependency, for openpi clients): its
``process_request`` hook answers plain GETs with the page, so no web framework is needed. One page
drives the session at a time. The world model steps in a worker thread, one session call at a
time, so key events keep arriving while a block is generated.

Messages are JSON. Page -> server: ``keys`` (the action keys held down), ``pause``, ``step`` (one
block while paused), ``mode`` ("keys" or "policy"), ``magnitude`` (steps of `MAGNITUDE_STEP`),
``reset`` (a start), ``sampler`` (context, horizon), ``save``. Server -> page: ``hello`` (key
bindings, starts, limits), ``state``, ``frame`` (PNG data URLs of the world model's and the
simulator's newest frames, the moving-region error, frames/s), ``saved``, ``error``.
"""

from __future__ import annotations

import asyncio
import base64
import io
import ipaddress
import json
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from http import HTTPStatus
from importlib import resources
from typing import Any
from urllib.parse import urlsplit

import numpy as np
from PIL import Image
from websockets.asyncio.server import ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from wpe.errors import WpeError
from wpe.play.config import PlayConfig, step_magnitude
from wpe.play.session import Frame, PlaySession

STATIC = {
    "/": ("index.html", "text/html"),
    "/play.js": ("play.js", "text/javascript"),
    "/play.css": ("play.css", "text/css"),
}
KEYS, POLICY = "keys", "policy"


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve anywhere
        return False


def png_url(frame: np.ndarray | None) -> str | None:
    if frame is None:
        return None
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def frame_message(frame: Frame) -> dict[str, Any]:
    return {
        "type": "frame",
        "t": frame.t,
        "wm": png_url(frame.world_model),
        "sim": png_url(frame.simulator),
        "error": frame.error,
        # One row per raw step would be long: the block's first action, what a key block repeats.
        "action": None if frame.actions is None else frame.actions[0].round(3).tolist(),
        "fps": frame.frames / frame.seconds if frame.seconds else None,
    }


@dataclass
class _Controls:
    """What the page asked for; read by the drive loop before each block."""

    magnitude: float
    down: set[str] = field(default_factory=set)
    paused: bool = True  # a new page waits for P (run) or N (one block)
    steps: int = 0  # single blocks asked for while paused
    mode: str = KEYS


class PlayServer:
    """Serves a `PlaySession` of ``cfg``, built and called in one worker thread of its own: MuJoCo's
    GL context works only in the thread that made it current, and one call at a time means a
    save never meets half a block."""

    def __init__(self, cfg: PlayConfig, host: str = "127.0.0.1", port: int = 8765):
        self.host, self.port = host, port
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="wpe-play")
        self.session: PlaySession = self._worker.submit(PlaySession, cfg).result()
        self._page: ServerConnection | None = None
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    async def run(self, on_ready: Callable[[str], None]) -> None:
        """Serve until `stop`; ``on_ready`` gets the page's URL once the socket listens."""
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        async with serve(self._handle, self.host, self.port, process_request=self._http, max_size=2**16) as server:
            port = server.sockets[0].getsockname()[1]
            host = f"[{self.host}]" if ":" in self.host else self.host
            on_ready(f"http://{host}:{port}/")
            await self._stop.wait()

    def stop(self) -> None:
        """Stop serving; callable from any thread."""
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)

    def _http(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path == "/ws":
            # Any web page the user has open may try ws://127.0.0.1; only ours may drive (and save).
            origin = request.headers.get("Origin")
            if origin is not None and urlsplit(origin).netloc != request.headers.get("Host"):
                return connection.respond(HTTPStatus.FORBIDDEN, f"origin {origin} may not drive this session\n")
            return None
        if request.path not in STATIC:
            return connection.respond(HTTPStatus.NOT_FOUND, f"no page at {request.path}\n")
        name, kind = STATIC[request.path]
        body = (resources.files("wpe.play") / "static" / name).read_bytes()
        headers = Headers(
            [
                ("Content-Type", f"{kind}; charset=utf-8"),
                ("Content-Length", str(len(body))),
                ("Cache-Control", "no-store"),
                ("Connection", "close"),
            ]
        )
        return Response(HTTPStatus.OK, "OK", headers, body)

    async def _handle(self, ws: ServerConnection) -> None:
        if self._page is not None:
            await ws.close(1013, "another page is driving this session")
            return
        self._page = ws
        controls = _Controls(self.session.cfg.magnitude)
        wake = asyncio.Event()
        try:
            await self._send(ws, self._hello())
            await self._send(ws, frame_message(await self._call(self.session.reset, None)))
            await self._send(ws, self._state(controls))
            drive = asyncio.create_task(self._drive(ws, controls, wake))
            try:
                async for text in ws:
                    await self._on_message(ws, controls, wake, json.loads(text))
            finally:
                drive.cancel()
        except ConnectionClosed:
            pass
        finally:
            self._page = None

    async def _call(self, fn: Callable[..., Any], *args: Any) -> Any:
        return await asyncio.get_running_loop().run_in_executor(self._worker, fn, *args)

    def close(self) -> None:
        """Close the session (its simulator and policy) in its thread; call after `run` returns."""
        self._worker.submit(self.session.close).result()
        self._worker.shutdown()

    @staticmethod
    async def _send(ws: ServerConnection, message: dict[str, Any]) -> None:
        await ws.send(json.dumps(message))

    def _hello(self) -> dict[str, Any]:
        s = self.session
        return {
            "type": "hello",
            "run": s.cfg.run,
            "bindings": s.bindings,
            "simulator": s.cfg.task if s.sim is not None else None,
            "starts": s.starts(),
            "policy": s.cfg.policy,
            "window": s.window,
        }

    def _state(self, c: _Controls) -> dict[str, Any]:
        s, p = self.session, self.session.played
        return {
            "type": "state",
            "paused": c.paused,
            "mode": c.mode,
            "magnitude": c.magnitude,
            "context": s.context,
            "horizon": s.horizon,
            "start": None if p is None else p.start,
            "instruction": None if p is None else p.instruction,
        }

    async def _on_message(self, ws: ServerConnection, c: _Controls, wake: asyncio.Event, msg: dict[str, Any]) -> None:
        kind = msg.get("type")
        try:
            if kind == "keys":
                c.down = {str(k) for k in msg.get("down", [])}
                held = any(b["plus"] in c.down or b["minus"] in c.down for b in self.session.bindings)
                if c.mode == POLICY and held:  # taking over from the policy
                    c.mode = KEYS
                    self.session.take_over()
                    await self._send(ws, self._state(c))
            elif kind == "pause":
                c.paused = bool(msg["paused"])
                await self._send(ws, self._state(c))
            elif kind == "step":
                c.steps += 1
            elif kind == "mode":
                if msg["mode"] == POLICY and self.session.policy is None:
                    raise WpeError("no policy to hand control to: start wpe play with --policy SPEC")
                if msg["mode"] not in (KEYS, POLICY):
                    raise WpeError(f"mode must be {KEYS!r} or {POLICY!r}, got {msg['mode']!r}")
                c.mode = msg["mode"]
                await self._send(ws, self._state(c))
            elif kind == "magnitude":
                c.magnitude = step_magnitude(c.magnitude, int(msg["steps"]))
                await self._send(ws, self._state(c))
            elif kind == "reset":
                await self._send(ws, frame_message(await self._call(self.session.reset, msg.get("start"))))
                await self._send(ws, self._state(c))
            elif kind == "sampler":
                frame = await self._call(self.session.set_sampler, int(msg["context"]), int(msg["horizon"]))
                await self._send(ws, frame_message(frame))
                await self._send(ws, self._state(c))
            elif kind == "save":
                episode, dataset, video = await self._call(self.session.save)
                await self._send(
                    ws, {"type": "saved", "episode": episode, "dataset": str(dataset), "video": str(video)}
                )
            else:
                raise WpeError(f"unknown message type {kind!r}")
        except (WpeError, KeyError, TypeError, ValueError) as exc:
            await self._send(ws, {"type": "error", "message": f"{kind}: {exc}"})
        wake.set()

    async def _drive(self, ws: ServerConnection, c: _Controls, wake: asyncio.Event) -> None:
        """Generate blocks while running, or one per step asked for while paused, until the page goes."""
        try:
            await self._drive_blocks(ws, c, wake)
        except ConnectionClosed:
            pass

    async def _drive_blocks(self, ws: ServerConnection, c: _Controls, wake: asyncio.Event) -> None:
        while True:
            if c.paused and not c.steps:
                wake.clear()
                await wake.wait()
                continue
            if c.paused:
                c.steps -= 1
            action = None if c.mode == POLICY else self.session.key_action(c.down, c.magnitude)
            try:
                frame = await self._call(self.session.step, action)
            except Exception as exc:  # the episode's end, a policy that failed in any way: stop, say why
                c.paused, c.steps = True, 0
                message = str(exc) if isinstance(exc, WpeError) else f"{type(exc).__name__}: {exc}"
                await self._send(ws, {"type": "error", "message": message})
                await self._send(ws, self._state(c))
                continue
            await self._send(ws, frame_message(frame))
