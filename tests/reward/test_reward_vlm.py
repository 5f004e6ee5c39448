"""The VLM judge's real HTTP client against a loopback chat-completions server."""

from __future__ import annotations

import io
import json
import logging
import socket
import sqlite3
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from reward_helpers import GREEN, RED, FakeVLM, colour_video, episode, is_mostly_green, run_cli, write_dataset

from wpe.data import Episode
from wpe.reward import RewardError
from wpe.reward.factory import make_reward
from wpe.reward.protocols import frame_indices, parse_answer
from wpe.reward.vlm import OPENAI_URL, VLMConfig, VLMReward
from wpe.secrets import scrub_spec

FAST = {"backoff_s": 0.01, "max_backoff_s": 0.02, "timeout_s": 5.0}


def judge(fake: FakeVLM, **cfg) -> VLMReward:
    return VLMReward(VLMConfig(**{"base_url": fake.url, "model": "test-vlm", "n": 1, **FAST, **cfg}))


def test_answers_follow_the_frames_sent(fake_vlm):
    with judge(fake_vlm, n=3) as r:
        yes = r.judge(colour_video(GREEN, t=20), "make the last frame green")
        no = r.judge(colour_video(RED, t=20), "make the last frame green")
    assert (yes.success, yes.score) == (True, 1.0) and (no.success, no.score) == (False, 0.0)
    assert yes.detail["votes"] == {"yes": 3, "no": 0, "unparsed": 0} and yes.detail["frames"][::7] == [0, 19]
    req = fake_vlm.requests[0]
    assert len(fake_vlm.requests) == 2 and req["body"]["n"] == 3 and req["body"]["model"] == "test-vlm"
    text = req["body"]["messages"][0]["content"][0]["text"]
    assert "Task: make the last frame green" in text and "Answer: Yes" in text and "low resolution" in text
    jpegs = fake_vlm.images(0)
    assert len(jpegs) == 8 and Image.open(io.BytesIO(jpegs[0])).size == (256, 256)  # 64 px frames, resized
    assert is_mostly_green(jpegs[-1]) and not is_mostly_green(jpegs[0])  # the last frame is sent
    assert r.stats()["total_tokens"] == 2 * (100 + 30) and r.stats()["requests"] == 2


def test_majority_vote_and_ties(fake_vlm):
    fake_vlm.script = [
        ("answers", ["Answer: Yes", "It did not. Answer: No", "Looks done.\n**Answer: Yes**"]),
        ("answers", ["Answer: Yes", "Answer: No"]),
    ]
    with judge(fake_vlm, n=3) as r:
        v = r.judge(colour_video(RED), "paint it")
    assert v.success is True and v.score == pytest.approx(2 / 3) and v.detail["votes"]["no"] == 1
    with judge(fake_vlm, n=2) as r:
        tie = r.judge(colour_video(RED), "paint it")
    assert tie.success is None and tie.score == 0.5 and tie.error is None  # a verdict that decides nothing


def test_server_that_ignores_n_gets_repeated_requests(fake_vlm, caplog):
    fake_vlm.ignore_n = True
    with caplog.at_level(logging.WARNING), judge(fake_vlm, n=3) as r:
        v = r.judge(colour_video(GREEN), "paint it")
        r.judge(colour_video(RED), "paint it")
    assert v.success is True and v.detail["votes"]["yes"] == 3 and len(fake_vlm.requests) == 6
    assert [q["body"].get("n") for q in fake_vlm.requests] == [3, 2, None] * 2
    # said once per judge (a run), with what it does about it
    (said,) = [m for m in caplog.messages if "choice(s) where n=" in m]
    assert "returned 1 choice(s) where n=3 asked for more" in said and "topping up" in said


def test_garbage_answers_are_counted_and_unknown(fake_vlm):
    fake_vlm.script = [("garbage",)]
    with judge(fake_vlm, n=3) as r:
        v = r.judge(colour_video(GREEN), "paint it")
        assert v.success is None and v.score is None and v.detail["votes"]["unparsed"] == 3
        assert r.stats()["unparsed_answers"] == 3 and r.stats()["unknown"] == 1


def test_500_then_success_is_retried(fake_vlm):
    fake_vlm.script = [("status", 500, {}), ("status", 503, {})]
    with judge(fake_vlm) as r:
        v = r.judge(colour_video(GREEN), "paint it")
        assert v.success is True and v.detail["requests"] == 3 and r.stats()["retries"] == 2


def test_429_honours_retry_after(fake_vlm):
    fake_vlm.script = [("status", 429, {"Retry-After": "0.4"})]
    with judge(fake_vlm, backoff_s=0.0) as r:
        t0 = time.monotonic()
        v = r.judge(colour_video(RED), "paint it")
    assert time.monotonic() - t0 >= 0.4 and v.success is False and len(fake_vlm.requests) == 2


def test_persistent_errors_give_unknown_never_success(fake_vlm):
    fake_vlm.script = [("status", 500, {})] * 3
    with judge(fake_vlm, attempts=3) as r:
        v = r.judge(colour_video(GREEN), "paint it")
        assert v.success is None and "gave up after 3 attempt(s): HTTP 500" in v.detail["error"]
        assert v.error == v.detail["error"]  # no judgement at all, told apart from a tie
        assert r.stats()["errors"] == 1 and len(fake_vlm.requests) == 3
    fake_vlm.script = [("status", 400, {})]  # a request the server will not take is not retried
    with judge(fake_vlm) as r:
        v = r.judge(colour_video(GREEN), "paint it")
    assert v.success is None and "HTTP 400" in v.detail["error"] and len(fake_vlm.requests) == 4


def test_slow_server_times_out_then_unknown(fake_vlm):
    fake_vlm.script = [("sleep", 1.0)] * 2
    with judge(fake_vlm, attempts=2, timeout_s=0.2) as r:
        v = r.judge(colour_video(GREEN), "paint it")
    assert v.success is None and "no response within 0.2 s" in v.detail["error"] and len(fake_vlm.requests) == 2
    fake_vlm.script = [("sleep", 1.0)]  # one slow reply, then a prompt one: the retry succeeds
    with judge(fake_vlm, attempts=2, timeout_s=0.5) as r:
        assert r.judge(colour_video(GREEN), "paint it").success is True


def test_unreachable_server_is_unknown():
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with VLMReward(VLMConfig(model="m", base_url=f"http://127.0.0.1:{port}/v1", attempts=2, **FAST)) as r:
        v = r.judge(colour_video(GREEN), "paint it")
        assert v.success is None and "cannot reach the server" in v.detail["error"] and r.stats()["requests"] == 2


def test_wrong_model_name_is_a_clear_error(fake_vlm):
    with judge(fake_vlm, model="gpt-nope") as r, pytest.raises(RewardError, match="model 'gpt-nope' not found"):
        r.judge(colour_video(GREEN), "paint it")
    assert len(fake_vlm.requests) == 1  # not retried


def test_cache_makes_rescoring_free(fake_vlm, tmp_path):
    cache = tmp_path / "verdicts.sqlite"
    video = colour_video(GREEN)
    with judge(fake_vlm, n=3, cache=str(cache)) as r:
        first = r.judge(video, "paint it")
        again = r.judge(video, "paint it")
    assert first.detail["cached"] is False and again.detail["cached"] is True and len(fake_vlm.requests) == 1
    with judge(fake_vlm, n=3, cache=str(cache)) as r:  # a new process reads the same file
        v = r.judge(video.copy(), "paint it")
        assert (v.success, v.score, v.detail["requests"]) == (True, 1.0, 0) and r.stats()["cache_hits"] == 1
    assert len(fake_vlm.requests) == 1
    with judge(fake_vlm, n=1, cache=str(cache)) as r:  # n, prompt and frames are part of the key
        r.judge(video, "paint it")
        r.judge(video, "paint it blue")
        r.judge(colour_video(RED), "paint it")
    assert len(fake_vlm.requests) == 4
    fake_vlm.script = [("status", 500, {})] * 2  # errors are not cached: the next call asks again
    with judge(fake_vlm, attempts=2, cache=str(cache)) as r:
        assert r.judge(video, "paint it green").success is None
        assert r.judge(video, "paint it green").success is True


def test_api_key_is_sent_but_never_written(fake_vlm, tmp_path, monkeypatch):
    secret = "sk-test-SECRET-0123456789"
    monkeypatch.setenv("WPE_TEST_KEY", secret)
    fake_vlm.api_key = secret
    fake_vlm.echo = True  # a server that repeats the key it was sent in its answers
    fake_vlm.script = [("status", 500, {"Retry-After": "0"})]  # so a retry warning is logged too
    data = write_dataset(
        tmp_path / "real",
        [(f"test/{i}", episode(colour_video(GREEN if i % 2 else RED), bool(i % 2))) for i in range(4)],
    )
    log_file = tmp_path / "run.log"
    handler = logging.FileHandler(log_file)
    root = logging.getLogger()
    old_level = root.level
    root.addHandler(handler)
    root.setLevel(logging.DEBUG)  # every library's debug output, httpx's and httpcore's included
    try:
        out, cache = tmp_path / "res.json", tmp_path / "cache.sqlite"
        reward = f"vlm:test-vlm@{fake_vlm.url}"
        argv = ["validate-reward", "--reward", reward, "--data", str(data), "--n", "1", "--api-key-env", "WPE_TEST_KEY"]
        assert run_cli([*argv, "--cache", str(cache), "--out", str(out)]) == 0
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
        handler.close()
    assert fake_vlm.requests[-1]["headers"]["Authorization"] == f"Bearer {secret}"
    assert "retry 1/3" in log_file.read_text()
    with sqlite3.connect(cache) as db:  # the echoed key was scrubbed before it was cached
        cached = [json.loads(v)["detail"]["answers"][0] for (v,) in db.execute("SELECT verdict FROM verdicts")]
    assert len(cached) == 2 and all(a.startswith("You sent 'Bearer ***'") for a in cached)  # 2 distinct videos
    written = [out, log_file, *tmp_path.glob("cache.sqlite*")]
    assert len(written) >= 3
    for f in written:
        assert secret.encode() not in f.read_bytes(), f
    monkeypatch.setenv("WPE_TEST_KEY", "sk-wrong-key")  # a refused key is a clear error that does not echo it
    with pytest.raises(RewardError, match=r"API key from WPE_TEST_KEY \(a Bearer token\) was refused") as e:
        judge(fake_vlm, api_key_env="WPE_TEST_KEY").judge(colour_video(GREEN), "x")
    assert "sk-wrong-key" not in str(e.value)


def test_missing_key_for_openai_is_a_clear_error(monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    with pytest.raises(RewardError, match="set the environment variable OPENAI_API_KEY"):
        make_reward("vlm")
    monkeypatch.setenv("OPENAI_API_KEY", "sk-x")
    r = make_reward("vlm")
    assert r.config.model == "gpt-4o" and r.config.base_url == OPENAI_URL
    r.close()


def test_bad_input_is_a_clear_error(fake_vlm):
    with judge(fake_vlm) as r:
        with pytest.raises(RewardError, match="has 0 frame"):
            r.judge(np.zeros((0, 64, 64, 3), np.uint8), "paint it")
        with pytest.raises(RewardError, match="has 1 frame"):
            r.judge(colour_video(GREEN)[:1], "paint it")
        with pytest.raises(RewardError, match="expected uint8"):
            r.judge(colour_video(GREEN).astype(np.float32), "paint it")
        with pytest.raises(RewardError, match="missing task text"):
            r.judge(colour_video(GREEN), "  ")
        with pytest.raises(RewardError, match="missing task text"):
            frames = colour_video(GREEN)
            r.judge_episodes([Episode(frames=frames, actions=np.zeros((len(frames), 2), np.float32), episode_id="e7")])
    assert fake_vlm.requests == []


def test_specs_and_config():
    r = make_reward("vlm:llava:13b@http://127.0.0.1:9/v1", n=3)
    assert (r.config.model, r.config.base_url, r.config.n) == ("llava:13b", "http://127.0.0.1:9/v1", 3)
    r.close()
    for bad in ("vlm-ish", "classifier:", "oracle:x"):
        with pytest.raises(RewardError, match="spec"):
            make_reward(bad)
    with pytest.raises(RewardError, match="prompt must contain"):
        VLMConfig(prompt="no placeholder")
    with pytest.raises(RewardError, match="takes no options"):
        make_reward("oracle", n=3)


def test_parse_answer_and_frame_choice():
    assert parse_answer("blah\n**Answer: Yes**") is True and parse_answer("answer:no") is False
    assert parse_answer("Answer: No ... on reflection, Answer: Yes") is True
    assert parse_answer("Answer: maybe") is None and parse_answer(None) is None
    assert frame_indices(20, 8) == [0, 3, 5, 8, 11, 14, 16, 19]
    assert frame_indices(3, 8) == [0, 1, 2] and frame_indices(12, 8, stride=5) == [0, 5, 10, 11]


def test_judge_many_runs_in_parallel_and_keeps_order(fake_vlm):
    videos = [colour_video(GREEN if i % 3 else RED) for i in range(6)]
    with judge(fake_vlm, concurrency=3) as r:
        verdicts = r.judge_many(videos, ["paint it"] * 6)
    assert [v.success for v in verdicts] == [bool(i % 3) for i in range(6)]


def test_corrupt_cache_is_a_clear_error(tmp_path: Path, fake_vlm):
    bad = tmp_path / "bad.sqlite"
    bad.write_bytes(b"not a database" * 100)
    with pytest.raises(RewardError, match="not a usable verdict cache"):
        judge(fake_vlm, cache=str(bad))


def test_openai_key_is_not_sent_to_another_server(fake_vlm, monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-must-stay-home")
    judge(fake_vlm).judge(colour_video(GREEN), "x")
    assert "Authorization" not in fake_vlm.requests[-1]["headers"]


def test_no_key_over_plain_http_to_a_remote_host(monkeypatch):
    monkeypatch.setenv("WPE_TEST_KEY", "sk-secret")
    with pytest.raises(RewardError, match="plain http"):
        make_reward("vlm:m@http://gpu-box.example:8000/v1", api_key_env="WPE_TEST_KEY")


def test_credentials_in_the_url_are_used_but_never_shown(fake_vlm, caplog):
    fake_vlm.echo = True
    spec = f"vlm:test-vlm@{fake_vlm.url}?api-version=2024-06-01&api_key=qk-s3cr3t-77"
    fake_vlm.script = [("status", 500, {"Retry-After": "0"})]
    with caplog.at_level(logging.DEBUG), make_reward(spec, n=1, attempts=2) as r:
        v = r.judge(colour_video(GREEN), "paint it")
        assert r.spec == f"vlm:test-vlm@{fake_vlm.url}?api-version=2024-06-01&api_key=***"
    # The query stays on the endpoint's URL, after the path.
    assert fake_vlm.requests[-1]["path"] == "/v1/chat/completions?api-version=2024-06-01&api_key=qk-s3cr3t-77"
    assert v.success is True and "api_key=***" in v.detail["answers"][0] and "s3cr3t" not in str(v.detail)
    assert "retry 1/1" in caplog.text and "HTTP Request: POST" in caplog.text and "s3cr3t" not in caplog.text
    user = fake_vlm.url.replace("http://", "http://wpe:pa55-word@")
    with make_reward(f"vlm:test-vlm@{user}", n=1) as r:  # user-info: HTTP Basic auth, echoed back
        v = r.judge(colour_video(GREEN), "paint it")
        assert r.spec == f"vlm:test-vlm@{fake_vlm.url.replace('http://', 'http://***@')}"
    assert fake_vlm.requests[-1]["headers"]["Authorization"].startswith("Basic ")
    assert v.success is True and v.detail["answers"][0].startswith("You sent 'Basic ***'")
    fake_vlm.script = [("status", 400, {})]
    with make_reward(f"vlm:test-vlm@{user}", n=1) as r:
        v = r.judge(colour_video(GREEN), "paint it")
    assert "HTTP 400" in v.error and "http://***@127.0.0.1" in v.error and "pa55" not in v.error


def test_a_401_says_whether_a_key_was_sent(fake_vlm, monkeypatch):
    fake_vlm.api_key = "sk-right-key-0123"
    monkeypatch.delenv("WPE_TEST_KEY", raising=False)
    # No key sent: the server wants one, and the message says where it is read from.
    with pytest.raises(
        RewardError, match="requires an API key and none was sent: set the environment variable WPE_TEST_KEY"
    ):
        judge(fake_vlm, api_key_env="WPE_TEST_KEY").judge(colour_video(GREEN), "x")
    with pytest.raises(RewardError, match="none was sent: put it in an environment variable .*api_key_env") as e:
        judge(fake_vlm).judge(colour_video(GREEN), "x")
    assert "refused" not in str(e.value) and "HTTP 401" in str(e.value)
    assert all("Authorization" not in r["headers"] for r in fake_vlm.requests)
    # A key sent and refused keeps its message.
    monkeypatch.setenv("WPE_TEST_KEY", "sk-wrong-key-4567")
    with pytest.raises(RewardError, match=r"the API key from WPE_TEST_KEY \(a Bearer token\) was refused") as e:
        judge(fake_vlm, api_key_env="WPE_TEST_KEY").judge(colour_video(GREEN), "x")
    assert "none was sent" not in str(e.value) and "sk-wrong-key-4567" not in str(e.value)


def test_credentials_in_the_url_are_what_is_sent_and_what_a_401_names(fake_vlm, monkeypatch):
    fake_vlm.api_key = "sk-right-key-0123"
    user = fake_vlm.url.replace("http://", "http://wpe:pa55-word@")
    with pytest.raises(RewardError, match=r"credentials in the URL \(HTTP Basic auth\) were refused") as e:
        judge(fake_vlm, base_url=user).judge(colour_video(GREEN), "x")
    assert "Bearer" not in str(e.value) and "pa55" not in str(e.value)
    assert fake_vlm.requests[-1]["headers"]["Authorization"].startswith("Basic ")
    # Both a key and URL credentials: httpx would send only the URL's, so the key would never go.
    monkeypatch.setenv("WPE_TEST_KEY", "sk-right-key-0123")
    sent = len(fake_vlm.requests)
    with pytest.raises(RewardError, match="credentials in the URL .* and an API key from WPE_TEST_KEY .* give one"):
        judge(fake_vlm, base_url=user, api_key_env="WPE_TEST_KEY")
    assert len(fake_vlm.requests) == sent
    with judge(fake_vlm, api_key_env="WPE_TEST_KEY") as r:  # the key alone is sent, as a Bearer token
        assert r.judge(colour_video(GREEN), "x").success is True


def test_a_scrubbed_url_keeps_the_colon_after_it():
    assert scrub_spec("http://h/v1/chat/completions?api_key=qk-77: gave up") == (
        "http://h/v1/chat/completions?api_key=***: gave up"
    )
    assert scrub_spec("token=a:b c") == "token=*** c" and scrub_spec("x?key=abc") == "x?key=***"
