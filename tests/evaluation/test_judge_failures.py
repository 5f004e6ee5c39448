"""A VLM judge that fails inside `wpe evaluate` / `rescore`, against a real chat-completions server
on loopback: no verdict is an error row with its reason, counted and retried by judging the stored
video again (never by rolling the episode out again); and no credential of a reward spec or of
the judge's API key reaches any file a run writes or its output."""

from __future__ import annotations

import base64
import json
import logging
import sqlite3
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "reward"))
from reward_helpers import FakeVLM, jpeg95, serve  # noqa: E402

from wpe.cli.main import main  # noqa: E402
from wpe.evaluation.evaluate import EvalConfig, Evaluator, evaluate  # noqa: E402
from wpe.evaluation.store import ResultStore  # noqa: E402

EPISODES = 2


def _evaluate(store: Path, reward: str, *extra: str) -> list[str]:
    return ["evaluate", "--env", "metaworld", "--tasks", "reach-v3", "--policy", "random:", "--episodes",
            str(EPISODES), "--max-steps", "8", "--batch-size", "2", "--reward", reward, "--store", str(store),
            *extra]  # fmt: skip


def _files(root: Path) -> dict[Path, tuple[bytes, int, int]]:
    """Every file under root: its bytes, mtime and inode."""
    return {p: (p.read_bytes(), p.stat().st_mtime_ns, p.stat().st_ino) for p in sorted(root.rglob("*")) if p.is_file()}


def _no_rollouts(monkeypatch) -> None:
    def refuse(*args, **kwargs):
        raise AssertionError("an episode was rolled out again")

    monkeypatch.setattr(Evaluator, "run_batch", refuse)
    monkeypatch.setattr(Evaluator, "_start", refuse)


def test_failing_judge_is_an_error_that_is_judged_again_from_the_video(tmp_path, monkeypatch, capsys):
    store = tmp_path / "s.db"
    with serve(FakeVLM(fail_status=500)) as fake:
        args = _evaluate(store, f"vlm:test-vlm@{fake.url}")
        code = main(args)
        out = capsys.readouterr()
        with ResultStore(store) as s:
            rows = s.results()
        assert len(rows) == EPISODES and len(fake.requests) == EPISODES * 4  # the default 4 attempts each
        for r in rows:  # errors with their reason, and the video of the finished rollout
            assert (r.status, r.success, r.score) == ("error", None, None)
            assert r.error.startswith("reward_error: no verdict: ")
            assert "gave up after 4 attempt(s): HTTP 500" in r.error
            assert (store.parent / r.video).is_file() and {"policy_s", "env_s", "reward_s"} <= set(r.timings)
        # Counted as errors; every episode errored, so the run says so and exits non-zero.
        assert "ran 2 episodes" in out.out and "errors 2 ({'reward_error': 2})" in out.out
        assert "| random: | reach-v3 | 0 | nan ± nan [nan, nan] | 2 |" in out.out  # n 0, 2 errors or no verdict
        assert code == 1 and "all 2 episodes of this run are errors" in out.err
        videos = _files(store.parent / "videos")
        assert len(videos) == EPISODES

        # A plain rerun has nothing to do (exit 0); the rows stay errors.
        assert main(args) == 0 and "ran 0 episodes" in capsys.readouterr().out

        # The server answers now. --retry-errors judges the stored videos: nothing is rolled out.
        fake.fail_status = None
        _no_rollouts(monkeypatch)
        assert main([*args, "--retry-errors"]) == 0
        out = capsys.readouterr().out
        assert "ran 2 episodes" in out and "(2 re-judged from their stored videos); errors 0" in out
        assert len(fake.requests) == EPISODES * 4 + EPISODES  # one request (n=5) per video
        assert all(len(q["body"]["messages"][0]["content"]) == 1 + 3 for q in fake.requests[-EPISODES:])  # 3 frames
    with ResultStore(store) as s:
        again = s.results()
    assert [(r.key, r.episode_index, r.video) for r in again] == [(r.key, r.episode_index, r.video) for r in rows]
    for old, new in zip(rows, again):
        assert (new.status, new.error, new.success, new.score) == ("ok", None, False, 0.0)  # not green: "No"
        assert new.timings["policy_s"] == old.timings["policy_s"]  # the rollout's own timings are kept
    assert _files(store.parent / "videos") == videos  # the very same files, untouched


def test_rescore_judges_reward_errors_again(tmp_path, capsys):
    store = tmp_path / "s.db"
    common = dict(policies=("random:",), tasks=("reach-v3",), episodes=EPISODES, max_steps=8, batch_size=2)
    with serve(FakeVLM(fail_status=503)) as fake:
        vlm = f"vlm:test-vlm@{fake.url}"
        cfg = EvalConfig(**common, run_id="judged", reward=vlm, reward_options={"attempts": 1})
        summary = evaluate(cfg, store, progress=False)
        assert (summary.ran, summary.errors, summary.error_reasons) == (EPISODES, EPISODES, {"reward_error": EPISODES})
        assert summary.estimates["random:", "reach-v3"].n_errors == EPISODES
        evaluate(EvalConfig(**common), store, progress=False)  # run "eval": the simulator's verdicts, with videos
        from_sim = ["rescore", "--store", str(store), "--reward", vlm, "--from-reward", "sim", "--judge-attempts", "1"]
        assert main(from_sim) == 0  # the judge still fails: error rows under the new reward
        assert f"{EPISODES} episodes judged" in capsys.readouterr().out
        with ResultStore(store) as s:
            rows = sorted((r.key.run_id, r.status) for r in s.results(reward=vlm))
        assert rows == [("eval", "error")] * EPISODES + [("judged", "error")] * EPISODES
        failing = len(fake.requests)
        assert failing == 2 * EPISODES + EPISODES  # the evaluation's and the new rows', and the first ones again
        fake.fail_status = None
        # The same reward: only its reward errors, each judged again from its own video.
        same = ["rescore", "--store", str(store), "--reward", vlm, "--from-reward", vlm]
        assert main([*same, "--run-id", "judged"]) == 0 and len(fake.requests) == failing + EPISODES
        with ResultStore(store) as s:
            assert [r.status for r in s.results(reward=vlm, run_id="judged")] == ["ok"] * EPISODES
        assert main(from_sim) == 0  # and those of the earlier re-score from the simulator's videos
        assert len(fake.requests) == failing + 2 * EPISODES
        assert main(same) == 0 and main(from_sim) == 0 and len(fake.requests) == failing + 2 * EPISODES  # all done
    with ResultStore(store) as s:
        rows = s.results(reward=vlm)
        sim = {(r.key.seed): r.video for r in s.results(reward="sim")}
    assert [(r.status, r.success) for r in rows] == [("ok", False)] * 2 * EPISODES
    assert {r.video for r in rows if r.key.run_id == "eval"} == set(sim.values())


def test_judge_timeout_and_options(tmp_path, capsys):
    store = tmp_path / "s.db"
    with serve(FakeVLM(script=[("sleep", 1.0)] * 4)) as fake:
        args = _evaluate(store, f"vlm:test-vlm@{fake.url}", "--judge-timeout", "0.2", "--judge-attempts", "1")
        assert main([*args[:-2], "--episodes", "1", *args[-2:]]) == 1
    with ResultStore(store) as s:
        (row,) = s.results()
    assert row.reward_error and "gave up after 1 attempt(s): no response within 0.2 s" in row.error
    assert main([*_evaluate(tmp_path / "t.db", "sim"), "--judge-attempts", "2"]) == 2
    assert "reward 'sim' takes no options" in capsys.readouterr().err
    assert main([*_evaluate(tmp_path / "t.db", "classifier:x.safetensors"), "--judge-timeout", "2"]) == 2
    assert "takes no options" in capsys.readouterr().err


def test_no_credential_reaches_any_file_or_the_output(tmp_path, monkeypatch, capsys):
    env_key, password, query_key = "sk-envkey-SECRET-0123456789", "pw-SECRET-4242", "qk-SECRET-7777"
    basic = base64.b64encode(f"wpe:{password}".encode()).decode()  # what httpx sends for user:password@
    secrets = [env_key, password, query_key, basic]
    monkeypatch.setenv("WPE_TEST_KEY", env_key)
    work = tmp_path / "work"
    store, cache = work / "results" / "s.db", work / "cache" / "verdicts.sqlite"
    log_file = work / "run.log"
    log_file.parent.mkdir(parents=True)
    handler = logging.FileHandler(log_file)
    root = logging.getLogger()
    old_level = root.level
    root.addHandler(handler)
    root.setLevel(logging.DEBUG)  # every library's debug output, httpx's and httpcore's included
    fake = FakeVLM(echo=True)
    try:
        with serve(fake):
            port = fake.url.split(":")[2].split("/")[0]
            in_url = f"vlm:test-vlm@http://wpe:{password}@127.0.0.1:{port}/v1"
            in_query = f"vlm:test-vlm@http://127.0.0.1:{port}/v1?api_key={query_key}"
            # URL credentials go as HTTP Basic auth, a key as a Bearer token: one or the other per judge.
            basic_judge = ["--judge-cache", str(cache), "--judge-attempts", "2"]
            judge = ["--judge-api-key-env", "WPE_TEST_KEY", *basic_judge]
            assert main(_evaluate(store, "sim")) == 0
            # A first answer refused (an error row that quotes the URL), then a retried 500 (a warning).
            fake.script = [("status", 400, {}), ("status", 500, {"Retry-After": "0"})]
            assert main(_evaluate(store, in_url, *basic_judge)) == 0
            with ResultStore(store) as s:
                (refused,) = [r.error for r in s.results() if r.error]
            assert "reward_error: no verdict: http://***@127.0.0.1:" in refused and "HTTP 400" in refused
            assert main([*_evaluate(store, in_url, *basic_judge), "--retry-errors"]) == 0
            assert main(_evaluate(store, in_query, *judge)) == 0
            rescore = ["rescore", "--store", str(store), "--reward", in_query, "--from-reward", "sim"]
            assert main([*rescore, "--run-id", "eval", *judge]) == 0
            for spec in (in_url, in_query):
                agree = ["--store", str(store), "--wpe-env", "metaworld", "--wpe-reward", spec, "--n-boot", "20"]
                assert main(["compare", *agree, "--out", str(work / "agreement")]) == 0
                assert main(["report", *agree, "--out", str(work / "report")]) == 0
            wrong = f"vlm:gpt-nope@http://wpe:{password}@127.0.0.1:{port}/v1?api_key={query_key}"
            assert main([*_evaluate(work / "wrong" / "s.db", wrong, *basic_judge)]) == 1  # every episode: reward_error
            assert main([*_evaluate(work / "both" / "s.db", in_url, *judge)]) == 2  # a key and URL credentials
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
        handler.close()
    out = capsys.readouterr()

    # The credentials were really sent, and the server really echoed them back into its answers.
    sent = {(q["headers"].get("Authorization"), q["path"]) for q in fake.requests}
    assert (f"Basic {basic}", "/v1/chat/completions") in sent
    assert (f"Bearer {env_key}", f"/v1/chat/completions?api_key={query_key}") in sent
    with sqlite3.connect(cache) as db:
        answers = [json.loads(v)["detail"]["answers"] for (v,) in db.execute("SELECT verdict FROM verdicts")]
    assert len(answers) == 2 * EPISODES and all(a[0].startswith("You sent '") and "***" in a[0] for a in answers)
    with ResultStore(store) as s:
        rows = s.results()
    assert {r.key.reward for r in rows} == {
        "sim",
        f"vlm:test-vlm@http://***@127.0.0.1:{port}/v1",
        f"vlm:test-vlm@http://127.0.0.1:{port}/v1?api_key=***",
    }
    assert all(r.status == "ok" for r in rows)
    log = log_file.read_text()
    assert "retry 1/1" in log and "HTTP Request: POST http://***@127.0.0.1:" in log and "api_key=***" in log

    written = _files(work)
    assert store in written and log_file in written and sum("report" in p.parts for p in written) > 3
    assert (
        cache in written and sum(p.suffix == ".mp4" for p in written) == 2 * EPISODES
    )  # videos are per env, not reward
    assert any("wrong" in p.parts for p in written) and any("agreement" in p.parts for p in written)
    for path, (data, _, _) in written.items():
        for secret in secrets:
            assert secret.encode() not in data, f"{secret} in {path}"
    with ResultStore(work / "wrong" / "s.db") as s:
        wrong_errors = [r.error for r in s.results()]
    assert len(wrong_errors) == EPISODES and all("model 'gpt-nope' not found" in e for e in wrong_errors)
    assert all("http://***@127.0.0.1:" in e and "api_key=***" in e for e in wrong_errors)
    assert "reward vlm:test-vlm@http://***@127.0.0.1:" in out.out and "all 2 episodes of this run are errors" in out.err
    for text in (out.out, out.err):
        assert not any(secret in text for secret in secrets), text


def test_paper_judge_in_evaluate_sees_the_stored_mp4(tmp_path):
    # The authors' judge read their saved (H.264) videos: the first judgement inside `wpe evaluate`
    # sends the decoded frames of the mp4 it just wrote, not the raw rendered ones.
    from wpe.data.video import read_video

    store = tmp_path / "s.db"
    with serve(FakeVLM()) as fake:
        assert main(_evaluate(store, f"vlm[paper]:test-vlm@{fake.url}")) == 0
        sent = [fake.images(i) for i in range(len(fake.requests))]
    with ResultStore(store) as s:
        rows = s.results()
    assert len(rows) == EPISODES and all(r.status == "ok" for r in rows)

    # 8 steps at frame skip 4: frames 0-2, of which the paper rule sends frame 0.
    decoded = {jpeg95(read_video(store.parent / r.video)[0]) for r in rows}
    assert {images[0] for images in sent} == decoded and all(len(images) == 1 for images in sent)
