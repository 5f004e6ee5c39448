"""`wpe play`: the server on loopback, its page in headless Chromium driven by key presses (over the
DevTools protocol), the shipped world model beside the Meta-World simulator, and the saved episode."""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import io
import json
import queue
import shutil
import subprocess
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from websockets.sync.client import connect

from wpe.cli.play import register
from wpe.collect import CollectConfig, collect
from wpe.data import open_dataset
from wpe.data.native import NativeDataset
from wpe.data.video import read_video
from wpe.play.config import PlayConfig, PlayError
from wpe.play.server import PlayServer, is_loopback
from wpe.play.session import PlaySession
from wpe.rollout.config import SamplerConfig
from wpe.sim.metaworld import MetaWorldConfig, MetaWorldSim

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
SHIPPED = Path(__file__).parents[1] / "artifacts" / "metaworld-5" / "world_model"
# One DDIM step: the shipped model's frames, fast enough for a test on 2 shared cores.
FAST = SamplerConfig(horizon=1, ddim_steps=1)
# DevTools key codes of the keys the test presses.
KEY_CODES = {"[": ("BracketLeft", 219), "]": ("BracketRight", 221)}


class Page:
    """A headless Chromium showing ``url``, spoken to over the Chrome DevTools Protocol."""

    def __init__(self, url: str, profile: Path, timeout: float = 60.0):
        self.timeout = timeout
        cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--remote-debugging-port=0",
               f"--user-data-dir={profile}", url]  # fmt: skip
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = profile / "DevToolsActivePort"
        port = self._until(lambda: port_file.is_file() and port_file.read_text().split("\n")[0], "DevTools port")
        targets = self._until(
            lambda: [t for t in json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list"))
                     if t["type"] == "page" and t["url"].startswith(url)],
            f"a page at {url}",
        )  # fmt: skip
        self._stack = contextlib.ExitStack()
        self.ws = self._stack.enter_context(connect(targets[0]["webSocketDebuggerUrl"], max_size=2**26))
        self._id = 0

    def _until(self, probe, what: str):
        end = time.monotonic() + self.timeout
        while time.monotonic() < end:
            try:
                if value := probe():
                    return value
            except (OSError, ValueError):  # not up yet
                pass
            time.sleep(0.1)
        raise TimeoutError(f"no {what} after {self.timeout} s")

    def call(self, method: str, **params: Any) -> dict:
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            reply = json.loads(self.ws.recv(timeout=self.timeout))
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply["result"]

    def eval(self, expression: str) -> Any:
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def wait(self, condition: str) -> None:
        """Until ``condition`` holds; while the page loads it may not even evaluate."""
        check = f"(() => {{ try {{ return !!({condition}); }} catch (e) {{ return false; }} }})()"
        self._until(lambda: self.eval(check), f"`{condition}` on the page")

    def key(self, key: str, kind: str) -> None:
        """``kind`` "keyDown" or "keyUp" of a printable key."""
        code, vk = KEY_CODES.get(key, (f"Key{key.upper()}", ord(key.upper())))
        text = {"text": key} if kind == "keyDown" else {}
        self.call("Input.dispatchKeyEvent", type=kind, key=key, code=code, windowsVirtualKeyCode=vk, **text)

    def press(self, key: str) -> None:
        self.key(key, "keyDown")
        self.key(key, "keyUp")

    def image(self, element: str) -> np.ndarray:
        """The pixels of an ``<img>`` of the page (a PNG data URL)."""
        src = self.eval(f"document.getElementById('{element}').src")
        return np.asarray(Image.open(io.BytesIO(base64.b64decode(src.split(",", 1)[1]))).convert("RGB"))

    def screenshot(self, path: Path) -> None:
        path.write_bytes(base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"]))

    def close(self) -> None:
        self._stack.close()
        self.proc.terminate()
        self.proc.wait(30)


class Served:
    """A session of ``cfg`` served on loopback from a thread, for the length of a ``with``."""

    def __init__(self, cfg: PlayConfig):
        self.server = PlayServer(cfg, "127.0.0.1", 0)
        urls: queue.Queue[str] = queue.Queue()
        self.thread = threading.Thread(target=lambda: asyncio.run(self.server.run(urls.put)), daemon=True)
        self.thread.start()
        self.url = urls.get(timeout=30)

    def __enter__(self) -> Served:
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.stop()
        self.thread.join(30)
        self.server.close()


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium binary (CI installs Debian's `chromium`)")
def test_keys_on_the_page_drive_the_world_model_beside_the_simulator_and_are_saved(tmp_path):
    out, seed = tmp_path / "out", 7
    cfg = PlayConfig(run=str(SHIPPED), env="metaworld", task="reach-v3", policy="random:", seed=seed, sampler=FAST,
                     max_steps=200, device="cpu", out=str(out))  # fmt: skip
    render = json.loads((SHIPPED / "config.json").read_text())["data"]["render"]  # the model's fovy, goal marker
    truth = MetaWorldSim(MetaWorldConfig("reach-v3", masks=False, **render)).reset(seed).frame  # scene 7, independently
    with Served(cfg) as served:
        k = served.server.session.frame_skip
        page = Page(served.url, tmp_path / "profile")
        try:
            page.wait("playState.frames >= 1 && playState.start === 7")
            assert page.eval("document.getElementById('sim-seed').textContent") == str(seed)
            np.testing.assert_array_equal(page.image("sim"), truth)
            np.testing.assert_array_equal(page.image("wm"), truth)  # the world model starts from it
            first = page.image("wm")

            page.key("d", "keyDown")  # +dx at the initial magnitude 0.5, one block
            page.press("n")
            page.wait("playState.t === 1")
            page.key("d", "keyUp")
            page.press("]")
            page.wait("playState.magnitude === 0.6")
            page.key("w", "keyDown")  # +dy and -dz together
            page.key("q", "keyDown")
            page.press("n")
            page.wait("playState.t === 2")
            page.key("w", "keyUp")
            page.key("q", "keyUp")
            page.press("t")  # hand control to the policy for a block, then take over with a key
            page.wait("playState.mode === 'policy'")
            page.press("n")
            page.wait("playState.t === 3")
            page.key("a", "keyDown")
            page.wait("playState.mode === 'keys'")
            page.press("n")
            page.wait("playState.t === 4")
            page.key("a", "keyUp")
            assert not np.array_equal(page.image("wm"), first)  # new frames arrived
            assert page.eval("document.getElementById('sim-seed').textContent") == str(seed)
            errors = page.eval("playState.errors")
            page.eval("document.getElementById('save').click()")
            page.wait("playState.saved !== null")
            saved = page.eval("playState.saved")
            page.screenshot(tmp_path / "page.png")
        finally:
            page.close()

    assert [t for t, _ in errors] == [0, 1, 2, 3, 4] and all(e >= 0 for _, e in errors)  # the plot's series
    assert Image.open(tmp_path / "page.png").format == "PNG"
    episode = NativeDataset(out / "episodes").load(saved["episode"])
    assert (episode.task, episode.seed, len(episode)) == ("reach-v3", seed, 5)
    actions = episode.actions.reshape(5, k, 4)
    f32 = np.float32
    np.testing.assert_array_equal(actions[0], np.tile(f32([0.5, 0, 0, 0]), (k, 1)))
    np.testing.assert_array_equal(actions[1], np.tile(f32([0, 0.6, -0.6, 0]), (k, 1)))
    assert np.abs(actions[2]).max() <= 1 and len(np.unique(actions[2], axis=0)) > 1  # the random policy's
    np.testing.assert_array_equal(actions[3], np.tile(f32([-0.6, 0, 0, 0]), (k, 1)))
    assert read_video(saved["video"]).shape == (5, 64, 128, 3)  # world model | simulator


def test_dataset_starts_sampler_changes_and_clear_errors(tmp_path):
    data = tmp_path / "mw"
    collect(CollectConfig(env="metaworld", tasks=("reach-v3",), episodes=1, max_steps=8, workers=1, masks=False),
            data, progress=False)  # fmt: skip
    ds = open_dataset(data)
    (eid,) = ds.episode_ids()
    session = PlaySession(PlayConfig(run=str(SHIPPED), data=str(data), sampler=FAST, device="cpu", out=str(tmp_path)))
    try:
        assert session.starts() == [eid] and session.sim is None
        frame = session.reset()
        np.testing.assert_array_equal(frame.world_model, ds.load(eid).frames[0])
        assert frame.error is None and frame.simulator is None
        with pytest.raises(PlayError, match="nothing to save yet"):
            session.save()
        with pytest.raises(PlayError, match="unknown start episode 'nope'"):
            session.reset("nope")
        with pytest.raises(PlayError, match="context 7 \\+ horizon 4 = 11 exceeds the model's trained window of 8"):
            session.set_sampler(7, 4)
        assert session.set_sampler(3, 2).t == 0 and (session.context, session.horizon) == (3, 2)
        assert session.step(session.key_action({"f"}, 1.0)).t == 2  # one block of 2 frames, gripper closing
        episode_id, dataset, video = session.save()
        episode = NativeDataset(dataset).load(episode_id)
        assert episode.task == "reach-v3" and episode.instruction == ds.load(eid).instruction
        np.testing.assert_array_equal(episode.actions.reshape(-1, 4)[: 2 * session.frame_skip], [[0, 0, 0, 1]] * 8)
        assert read_video(video).shape == (3, 64, 64, 3)
    finally:
        session.close()


def test_cli_and_config_refuse_what_cannot_run():
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["play", "--run", "R", "--env", "metaworld", "--task", "push-v3", "--ddim-steps", "2"])
    assert (args.host, args.env, args.task, args.threads) == ("127.0.0.1", "metaworld", "push-v3", 1)
    assert is_loopback("127.0.0.1") and is_loopback("::1") and not is_loopback("0.0.0.0")  # 0.0.0.0 warns
    with pytest.raises(SystemExit):  # a dataset or a simulator, not both
        parser.parse_args(["play", "--run", "R", "--data", "D", "--env", "metaworld"])
    with pytest.raises(PlayError, match="a simulator needs a task"):
        PlayConfig(run="R", env="metaworld")
    with pytest.raises(PlayError, match="env must be one of \\('metaworld',\\), got 'gym'"):
        PlayConfig(run="R", env="gym", task="x")
    with pytest.raises(PlayError, match="magnitude must be in \\(0, 1\\], got 1.5"):
        PlayConfig(run="R", magnitude=1.5)
    with pytest.raises(PlayError, match="horizon must be a number"):
        PlayConfig(run="R", sampler=SamplerConfig())
