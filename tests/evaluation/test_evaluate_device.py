"""`wpe evaluate --device`: the shared device rule (`wpe.torch_utils.resolve_device`), the world
model, BC policies and the reward classifier on that device, and the device type in the run's
stored settings, which a resume must match (stores from before it was recorded ran on the CPU)."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest
import torch

from wpe.cli.main import build_parser, main
from wpe.evaluation.evaluate import EvalConfig, Evaluator, evaluate
from wpe.evaluation.store import ResultStore, StoreError
from wpe.identity import canonical, relative_to
from wpe.policies.suite import SUITE_DIR
from wpe.rollout.config import SamplerConfig

BC = SUITE_DIR / "policies" / "bc-3000.safetensors"
QUICK = dict(policies=("random:",), tasks=("reach-v3",), episodes=2, max_steps=8, batch_size=2, save_videos=False)


def _settings(store, env: str = "metaworld") -> dict:
    with sqlite3.connect(store) as db:
        stored = relative_to(canonical(env), Path(store).parent)  # as the store writes it
        return json.loads(db.execute("SELECT value FROM settings WHERE env = ?", (stored,)).fetchone()[0])


def _set_settings(store, value: dict, env: str = "metaworld") -> None:
    with sqlite3.connect(store) as db:
        db.execute("UPDATE settings SET value = ? WHERE env = ?", (json.dumps(value), env))


def test_the_device_is_stored_and_a_resume_on_another_is_refused(tmp_path):
    store = tmp_path / "s.db"
    assert evaluate(EvalConfig(**QUICK), store, progress=False).ran == 2  # auto, no GPU here: the CPU
    recorded = _settings(store)
    assert recorded["device"] == "cpu"
    assert evaluate(EvalConfig(**QUICK, device="cpu"), store, progress=False).ran == 0  # the same device
    _set_settings(store, {**recorded, "device": "cuda"})  # as a run started on a GPU records it
    with pytest.raises(StoreError, match=r"other settings .*'device': \('cuda', 'cpu'\)"):
        evaluate(EvalConfig(**QUICK), store, progress=False)
    # A store from before the device was recorded ran on the CPU: it resumes there.
    _set_settings(store, {k: v for k, v in recorded.items() if k != "device"})
    assert evaluate(EvalConfig(**{**QUICK, "episodes": 3}), store, progress=False).ran == 1


def test_auto_under_a_torchrun_rank_without_a_gpu_is_the_cpu(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setenv("LOCAL_RANK", "1")  # torchrun's second process on this node
    argv = ["evaluate", "--env", "metaworld", "--tasks", "reach-v3", "--policy", "random:", "--episodes", "1"]
    argv += ["--max-steps", "8", "--no-videos", "--store", str(tmp_path / "s.db")]
    assert build_parser().parse_args(argv).device == "auto"
    assert main(argv) == 0
    assert _settings(tmp_path / "s.db")["device"] == "cpu"
    # Asking for a GPU that is not there is a clear error, not a silent CPU run.
    assert main([*argv, "--device", "cuda", "--run-id", "gpu"]) == 2
    assert "CUDA is not available" in capsys.readouterr().err
    with ResultStore(tmp_path / "s.db", readonly=True) as s:
        assert not s.results(run_id="gpu")


def test_world_model_bc_policies_and_classifier_load_on_the_device_asked_for(mw_run, four_gpus, tmp_path):
    # On a GPU machine --device cpu keeps everything on the CPU (auto would put it on the GPU).
    policies = ("suite:bc-3000", f"noise(0.3):bc:{BC}")
    cfg = EvalConfig(
        policies=policies,
        tasks=("reach-v3",),
        env=f"worldmodel:{mw_run['run']}",
        reward=f"classifier:{mw_run['classifier']}",
        episodes=1,
        max_steps=8,
        sampler=SamplerConfig(precision="fp32", ddim_steps=2),
        device="cpu",
        save_videos=False,
    )
    with ResultStore(tmp_path / "s.db") as store:
        ev = Evaluator(cfg, store, progress=False)
        cpu = torch.device("cpu")
        assert ev.device == cpu and next(ev._wm.model.parameters()).device == cpu
        assert next(ev._reward.net.parameters()).device == cpu
        built = [ev._make_policy(spec, 0) for spec in ev._specs.values()]
        assert [getattr(p, "inner", p).device for p in built] == [cpu, cpu]  # suite: and a wrapped bc:
        summary = ev.run()
        ev.close()
    assert summary.ran == 2 and summary.errors == 0, summary.error_reasons
    assert _settings(tmp_path / "s.db", cfg.env)["device"] == "cpu"
