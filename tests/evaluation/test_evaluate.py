"""`wpe evaluate` / `compare` / `rescore` / `merge-results` on the real simulator and a tiny
trained world model."""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from wpe.cli.main import main
from wpe.data import open_dataset
from wpe.data.video import read_video
from wpe.evaluation.evaluate import EvalConfig, EvaluationError, evaluate, rescore
from wpe.evaluation.store import ResultStore, StoreError
from wpe.identity import canonical, relative_to
from wpe.rollout.config import SamplerConfig

HERE = Path(__file__).parent
NOISY = "noise(0.5):random:"


def _rows(path: Path) -> list[tuple]:
    with ResultStore(path) as store:
        return sorted(
            (r.key.policy, r.key.task, r.key.seed, r.status, r.success, (r.error or "").split(":")[0])
            for r in store.results()
        )


def test_failing_policies_are_errors_and_the_run_goes_on(tmp_path):
    policies = (
        "random:",
        "eval_policies:faulty?mode=nonfinite",
        "eval_policies:faulty?mode=shape",
        "eval_policies:faulty?mode=raise",
    )
    cfg = EvalConfig(
        policies=policies,
        tasks=("reach-v3",),
        episodes=2,
        max_steps=16,
        batch_size=4,
        save_videos=False,
        record=str(tmp_path / "data"),
    )
    summary = evaluate(cfg, tmp_path / "s.db", progress=False)
    rows = _rows(tmp_path / "s.db")
    assert len(rows) == 8 and summary.ran == 8 and summary.errors == 6
    reasons = {p: {r[5] for r in rows if r[0] == p} for p in policies}
    assert reasons == {
        "random:": {""},
        policies[1]: {"non_finite"},
        policies[2]: {"wrong_shape"},
        policies[3]: {"raised"},
    }
    assert all(r[4] is None for r in rows if r[3] == "error")  # neither success nor failure
    est = summary.estimates
    assert est["random:", "reach-v3"].n == 2 and est["random:", "reach-v3"].mean == 0.0
    assert est[policies[1], "reach-v3"].n == 0 and est[policies[1], "reach-v3"].n_errors == 2
    assert summary.error_reasons == {"non_finite": 2, "wrong_shape": 2, "raised": 2}
    # Only the finished episodes are recorded as data: every raw frame, one action per frame.
    ds = open_dataset(tmp_path / "data")
    assert [(r.task, r.success, r.length) for r in ds.records()] == [("reach-v3", False, 17)] * 2
    ep = ds.load(ds.records()[0].episode_id)
    assert ep.frames.shape == (17, 64, 64, 3) and ep.actions.shape == (17, 4) and np.abs(ep.actions).max() <= 1
    # With the simulator's state at every frame: the recorded actions replayed from the scene's seed give them.
    from wpe.sim.metaworld import MetaWorldConfig, MetaWorldSim

    with MetaWorldSim(MetaWorldConfig("reach-v3", masks=False)) as sim:
        states = [sim.reset(ep.seed).state] + [sim.step(a)[0].state for a in ep.actions[:-1]]
    assert ep.states.shape == (17, 39) and np.array_equal(ep.states, np.stack(states))


def test_a_rerun_says_how_many_stored_errors_it_left_and_how_to_run_them(tmp_path, capsys):
    args = ["evaluate", "--env", "metaworld", "--tasks", "reach-v3", "--policy", "random:", "--policy",
            "eval_policies:faulty?mode=raise", "--episodes", "2", "--max-steps", "8", "--no-videos",
            "--store", str(tmp_path / "s.db")]  # fmt: skip
    assert main(args) == 0
    assert "earlier run" not in capsys.readouterr().out
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "ran 0 episodes" in out and "errors 0" in out  # today that is all it says
    assert "; 2 episodes stored as errors by an earlier run were not run again (--retry-errors runs them)" in out
    assert main([*args, "--retry-errors"]) == 1  # they fail again
    out = capsys.readouterr().out
    assert "ran 2 episodes" in out and "errors 2" in out and "earlier run" not in out


def test_a_video_whose_row_failed_to_commit_is_not_left_behind(tmp_path):
    """The policy takes the store's write lock, so storing its episode fails (as on a full disk): the
    run stops with the store's error and deletes the video it wrote for no row; run again, it stores both."""
    from eval_policies import STORE_LOCKS

    from wpe.evaluation.evaluate import Evaluator

    path = tmp_path / "s.db"
    cfg = EvalConfig(policies=(f"eval_policies:locks_store?store={path}",), tasks=("reach-v3",), episodes=1,
                     max_steps=8)  # fmt: skip
    with ResultStore(path) as store:
        store._db.execute("PRAGMA busy_timeout = 50")
        evaluator = Evaluator(cfg, store, progress=False)
        try:
            with pytest.raises(StoreError, match=r"s\.db: database is locked$"):
                evaluator.run()
        finally:
            evaluator.close(finished=False)
            STORE_LOCKS[str(path)].close()  # kept: the policy takes no lock again
        assert not store.results()
    assert not list(tmp_path.rglob("*.mp4"))  # today the video stays, of no row
    assert evaluate(cfg, path, progress=False).ran == 1
    with ResultStore(path) as store:
        (row,) = store.results()
    assert row.status == "ok" and (tmp_path / row.video).is_file()


def test_killed_run_resumes_to_the_same_results(tmp_path):
    # Outcomes that hang on the seeds, so that a resume that rolled an episode out from another scene
    # seed, or reset its policy with another seed, stores other outcomes. On handle-press-v3, seeds
    # 990-993, "press" succeeds by the scene (1, 0, 1, 0, and scene 994 succeeds): a scene seed off by
    # one flips every one of its episodes. "press?even_only" pushes only when reset with an even seed:
    # a policy seed (or a scene seed) off by one flips its seed-990 and seed-992 episodes.
    press, even_only = "eval_policies:press", "eval_policies:press?even_only=true"
    args = [
        "evaluate",
        "--env",
        "metaworld",
        "--tasks",
        "handle-press-v3",
        "--policy",
        press,
        "--policy",
        even_only,
        "--policy",
        NOISY,
        "--seed",
        "990",
        "--episodes",
        "4",
        "--max-steps",
        "24",
        "--batch-size",
        "2",
        "--no-videos",
    ]
    assert main([*args, "--store", str(tmp_path / "whole.db")]) == 0
    whole = _rows(tmp_path / "whole.db")
    outcomes = {p: [r[4] for r in whole if r[0] == p] for p in (press, even_only)}
    assert outcomes == {press: [True, False, True, False], even_only: [True, False, True, False]}
    # The child imports wpe as this process does (a PYTHONPATH of ours comes first, then the policies).
    path = [str(HERE), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(path), "OMP_NUM_THREADS": "1"}
    killed = tmp_path / "killed.db"
    cmd = [sys.executable, "-m", "wpe.cli.main", *args, "--store", str(killed)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if killed.exists():
            try:
                with sqlite3.connect(killed) as db:
                    if db.execute("SELECT count(*) FROM episodes").fetchone()[0] >= 2:
                        break
            except sqlite3.OperationalError:  # tables not created yet
                pass
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = _rows(killed)
    assert 2 <= len(partial) < 12 and set(partial) <= set(whole)
    resumed = {(r[0], r[2]) for r in set(whole) - set(partial)}
    assert resumed & {(even_only, 990), (even_only, 992)}, "killed too late: no resumed episode tells wrong seeds"
    assert main([*args, "--store", str(killed)]) == 0
    assert _rows(killed) == whole
    assert len(whole) == 12


def test_a_student_does_not_resume_its_teachers_store(mw_run, tmp_path):
    """A distilled run at the path, step and steps its teacher was evaluated with is another model."""
    run = tmp_path / "run"
    shutil.copytree(mw_run["run"], run)
    sampler = SamplerConfig(ddim_steps=2, precision="fp32")
    reward = f"classifier:{mw_run['classifier']}"
    cfg = EvalConfig(
        policies=(NOISY,), tasks=("reach-v3",), episodes=1, max_steps=8, env=f"worldmodel:{run}", reward=reward,
        sampler=sampler,
    )  # fmt: skip
    store = tmp_path / "s.db"
    assert evaluate(cfg, store, progress=False).ran == 1
    config = json.loads((run / "config.json").read_text())
    config["train"] = {"distill": {"steps": 2}, "teacher_train": config["train"]}  # as wpe distill writes it
    (run / "config.json").write_text(json.dumps(config))
    with pytest.raises(StoreError, match=r"'distilled_steps': \(None, 2\)"):
        evaluate(cfg, store, progress=False)


def test_world_model_rollouts_start_from_the_simulator_frames(mw_run, tmp_path):
    store = tmp_path / "s.db"
    policies = ["eval_policies:brightness", NOISY]
    common = dict(
        policies=tuple(policies),
        tasks=("reach-v3", "push-v3"),
        episodes=2,
        max_steps=24,
        batch_size=3,
        sampler=SamplerConfig(precision="fp32"),
    )
    true = evaluate(EvalConfig(**common), store, progress=False)
    wm_env = f"worldmodel:{mw_run['run']}"
    reward = f"classifier:{mw_run['classifier']}"
    wpe = evaluate(EvalConfig(**common, env=wm_env, reward=reward), store, progress=False)
    assert true.ran == wpe.ran == 8 and true.errors == wpe.errors == 0
    with ResultStore(store) as s:
        sim_rows = {(r.key.policy, r.key.task, r.key.seed): r for r in s.results(env="metaworld")}
        wm_rows = {(r.key.policy, r.key.task, r.key.seed): r for r in s.results(env=wm_env)}
    assert sim_rows.keys() == wm_rows.keys()
    for key, r in wm_rows.items():
        assert r.success is not None and 0.0 <= r.score <= 1.0 and "reward_s" in r.timings
        sim_video, wm_video = read_video(store.parent / sim_rows[key].video), read_video(store.parent / r.video)
        # 24 raw steps at frame skip 4: the first frame and 6 more, in both.
        assert sim_video.shape == wm_video.shape == (7, 64, 64, 3)
        assert np.abs(sim_video[0].astype(int) - wm_video[0]).max() <= 2
    # Re-running a finished evaluation runs nothing.
    assert evaluate(EvalConfig(**common, env=wm_env, reward=reward), store, progress=False).ran == 0
    # A store written before every sampler setting was recorded resumes (missing ones are at their
    # defaults); one started with other sampler settings is refused.
    with sqlite3.connect(store) as db:
        stored_env = relative_to(canonical(wm_env), store.parent)  # as the store writes it
        (value,) = db.execute("SELECT value FROM settings WHERE env = ?", (stored_env,)).fetchone()
        recorded = json.loads(value)
        assert recorded["device"] == "cpu"  # auto, on this CPU-only machine
        assert recorded["ddim_steps"] == 10  # none asked: the model's own, recorded as stores always had it
        old = {
            k: recorded[k]
            for k in (
                "max_steps",
                "history",
                "max_calls",
                "fovy",
                "context",
                "horizon",
                "ddim_steps",
                "precision",
                "weights",
                "world_model_step",
            )
        }
        db.execute("UPDATE settings SET value = ? WHERE env = ?", (json.dumps(old), stored_env))
    assert evaluate(EvalConfig(**common, env=wm_env, reward=reward), store, progress=False).ran == 0
    other = {**common, "sampler": SamplerConfig(precision="fp32", ddim_steps=3)}
    with pytest.raises(StoreError, match="ddim_steps"):
        evaluate(EvalConfig(**other, env=wm_env, reward=reward), store, progress=False)

    out = tmp_path / "agreement"
    assert (
        main(
            [
                "compare",
                "--store",
                str(store),
                "--wpe-env",
                wm_env,
                "--wpe-reward",
                reward,
                "--out",
                str(out),
                "--n-boot",
                "50",
            ]
        )
        == 0
    )
    result = json.loads((out / "agreement.json").read_text())
    assert len(result["cells"]) == 4 and set(result["pooled"]) >= {"spearman", "mmrv", "mae", "bias"}
    assert (out / "scatter.png").stat().st_size > 1000 and "| pooled |" in (out / "agreement.md").read_text()

    # The true videos judged by the classifier, without re-rolling; a second pass adds nothing.
    assert rescore(store, reward, "sim", env="metaworld") == 8
    assert rescore(store, reward, "sim", env="metaworld") == 0


def test_shards_partition_the_plan_and_merge(tmp_path):
    common = dict(
        policies=("random:", NOISY), tasks=("reach-v3",), episodes=4, max_steps=8, batch_size=4, save_videos=False
    )
    for i in range(2):
        evaluate(EvalConfig(**common, shard=f"{i}/2"), tmp_path / f"shard{i}.db", progress=False)
    shards = [_rows(tmp_path / f"shard{i}.db") for i in range(2)]
    assert shards[0] and shards[1] and not set(shards[0]) & set(shards[1])
    assert main(["merge-results", "--into", str(tmp_path / "all.db"), *map(str, tmp_path.glob("shard*.db"))]) == 0
    assert _rows(tmp_path / "all.db") == sorted(shards[0] + shards[1]) and len(shards[0] + shards[1]) == 8
    evaluate(EvalConfig(**common), tmp_path / "whole.db", progress=False)
    assert _rows(tmp_path / "whole.db") == _rows(tmp_path / "all.db")


def test_bad_configuration_is_refused(tmp_path, capsys):
    with pytest.raises(EvaluationError, match="reward 'sim'"):
        EvalConfig(policies=("random:",), tasks=("reach-v3",), env="worldmodel:runs/x")
    with pytest.raises(EvaluationError, match="env must be"):
        EvalConfig(policies=("random:",), tasks=("reach-v3",), env="mujoco")
    assert (
        main(
            [
                "evaluate",
                "--env",
                "metaworld",
                "--tasks",
                "reach-v3",
                "--policy",
                "nonsense",
                "--store",
                str(tmp_path / "s.db"),
            ]
        )
        == 2
    )
    assert "nonsense" in capsys.readouterr().err
    assert (
        main(
            ["compare", "--store", str(tmp_path / "missing.db"), "--wpe-env", "worldmodel:x", "--wpe-reward", "oracle"]
        )
        == 2
    )
