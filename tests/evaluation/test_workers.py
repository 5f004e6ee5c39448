"""`EvalConfig.workers` / `--workers`: spawned processes that run one evaluation together, batch by
batch, into one store, with the results one process would store."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from wpe import processes
from wpe.cli.main import main
from wpe.data import open_dataset
from wpe.data.video import read_video
from wpe.errors import WpeError
from wpe.evaluation.evaluate import EvalConfig, evaluate
from wpe.evaluation.store import ResultStore
from wpe.processes import MAX_AUTO_WORKERS, resolve_workers
from wpe.rollout.config import SamplerConfig
from wpe.torch_utils import torch_threads


def _stored(path):
    with ResultStore(path) as store:
        return {(r.key.policy, r.key.task, r.key.seed): r for r in store.results()}


def test_world_model_evaluation_in_two_workers_stores_what_one_process_does(mw_run, tmp_path, capsys):
    common = dict(
        policies=("eval_policies:slow", "noise(0.5):random:"),
        tasks=("reach-v3", "push-v3"),
        episodes=2,
        max_steps=24,
        batch_size=2,  # 4 batches
        sampler=SamplerConfig(precision="fp32"),
        env=f"worldmodel:{mw_run['run']}",
        reward=f"classifier:{mw_run['classifier']}",
    )
    one = evaluate(EvalConfig(**common), tmp_path / "one" / "s.db", progress=False)
    two = evaluate(EvalConfig(**common, workers=2), tmp_path / "two" / "s.db", progress=False)
    assert one.ran == two.ran == 8 and one.errors == two.errors == 0
    assert (one.workers, two.workers) == (1, 2)  # both workers ran batches
    assert "left to another evaluation" not in capsys.readouterr().err  # a sibling's claims are not news
    a, b = _stored(tmp_path / "one" / "s.db"), _stored(tmp_path / "two" / "s.db")
    assert a.keys() == b.keys() and len(a) == 8
    for key, r in a.items():
        assert (b[key].status, b[key].success) == (r.status, r.success), key
        assert b[key].score == pytest.approx(r.score, abs=1e-4)
        va, vb = (read_video(tmp_path / d / r.video) for d in ("one", "two"))
        assert va.shape == vb.shape and np.abs(va.astype(int) - vb).max() <= 2  # codec rounding only
    assert {c: e.mean for c, e in two.estimates.items()} == {c: e.mean for c, e in one.estimates.items()}


def test_a_worker_that_fails_ends_the_others_at_once(tmp_path):
    # The worker that builds the policy first would take 4 batches x 10 calls x 1 s; the other one
    # fails to build it as it starts, which must end the evaluation then, not after those 40 s.
    cfg = EvalConfig(
        policies=(f"eval_policies:first_process_only?marker={tmp_path / 'first'}",),
        tasks=("reach-v3",),
        episodes=4,
        max_steps=40,
        batch_size=1,
        save_videos=False,
        workers=2,
    )
    start = time.perf_counter()
    with pytest.raises(Exception, match="another process holds this policy"):
        evaluate(cfg, tmp_path / "s.db", progress=False)
    assert time.perf_counter() - start < 30


def test_no_more_workers_than_batches_left(tmp_path, monkeypatch):
    cfg = EvalConfig(
        policies=("random:",), tasks=("reach-v3",), episodes=2, max_steps=8, batch_size=2, save_videos=False, workers=2
    )

    def no_pool(workers):
        raise AssertionError(f"spawned {workers} workers for one batch")

    monkeypatch.setattr(processes, "worker_pool", no_pool)
    summary = evaluate(cfg, tmp_path / "s.db", progress=False)  # one batch: this process, every thread
    assert (summary.ran, summary.workers) == (2, 1)
    summary = evaluate(cfg, tmp_path / "s.db", progress=False)  # none left
    assert (summary.ran, summary.workers) == (0, 0)


def test_simulator_evaluation_in_workers_records_one_dataset(tmp_path):
    common = dict(
        policies=("random:", "noise(0.5):random:"),
        tasks=("reach-v3",),
        episodes=3,
        max_steps=8,
        batch_size=1,
        save_videos=False,
    )
    evaluate(EvalConfig(**common), tmp_path / "one.db", progress=False)
    two = evaluate(EvalConfig(**common, workers=2, record=str(tmp_path / "rec")), tmp_path / "two.db", progress=False)
    assert two.ran == 6 and two.errors == 0
    a, b = _stored(tmp_path / "one.db"), _stored(tmp_path / "two.db")
    assert {k: r.success for k, r in a.items()} == {k: r.success for k, r in b.items()} and len(a) == 6
    recorded = open_dataset(tmp_path / "rec")
    assert recorded.complete and len(recorded.records()) == 6


def test_a_failing_worker_fails_the_evaluation_with_its_reason(tmp_path):
    cfg = EvalConfig(
        policies=(f"bc:{tmp_path / 'missing.safetensors'}", "random:"),
        tasks=("reach-v3",),
        episodes=4,
        max_steps=8,
        batch_size=2,
        save_videos=False,
        workers=2,
    )
    with pytest.raises(WpeError, match="missing.safetensors"):
        evaluate(cfg, tmp_path / "s.db", progress=False)
    with ResultStore(tmp_path / "s.db") as store:
        assert store.results() == []  # each worker checks every policy before it runs any


def test_auto_workers_follow_the_thread_pool_and_the_device():
    assert resolve_workers(3, "cpu") == 3
    for threads, expected in ((1, 1), (2, 2), (32, MAX_AUTO_WORKERS)):
        with torch_threads(threads):
            assert resolve_workers(None, "cpu") == expected
    if torch.cuda.is_available():
        assert resolve_workers(None, "cuda") == 1


@pytest.mark.parametrize("value", ["0", "-1", "two"])
def test_bad_worker_counts_are_refused(value, tmp_path, capsys):
    args = ["evaluate", "--env", "metaworld", "--tasks", "reach-v3", "--policy", "random:", "--store"]
    with pytest.raises(SystemExit):
        main([*args, str(tmp_path / "s.db"), "--workers", value])
    assert f"expected a count >= 1 or 'auto', got '{value}'" in capsys.readouterr().err
    with pytest.raises(WpeError, match="workers must be >= 1"):
        EvalConfig(policies=("random:",), tasks=("reach-v3",), workers=0)
