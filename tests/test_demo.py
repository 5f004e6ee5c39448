"""`wpe demo` on the shipped metaworld-5 suite (a subset, so it runs in seconds)."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import pytest

from wpe import torch_utils
from wpe.cli.main import main
from wpe.demo import demo_configs
from wpe.evaluation.store import EpisodeResult, ResultStore
from wpe.policies.suite import SUITE_DIR, SuiteError
from wpe.reproduce import fix_recipe, reproduce
from wpe.suite import Suite


def test_shipped_suite_is_complete_and_small():
    suite = Suite.load()
    assert len(suite.tasks) == 5 and len(suite.policies) >= 6
    files = [p for p in SUITE_DIR.rglob("*") if p.is_file()]
    assert sum(p.stat().st_size for p in files) <= 50e6
    truth = json.loads((SUITE_DIR / "truth.json").read_text())["episodes"]
    cells = {(e["policy"], e["task"]) for e in truth}
    assert cells == {(p, t) for p in suite.policies for t in suite.tasks}
    assert all(sum(1 for e in truth if (e["policy"], e["task"]) == c) == suite.true_episodes for c in cells)
    assert all((SUITE_DIR / "videos" / e["video"]).is_file() for e in truth if e["video"])


@pytest.mark.slow
def test_demo_on_a_subset_writes_the_report(tmp_path, capsys, four_gpus):
    # On a machine with GPUs (this one only says so) --device cpu keeps everything on the CPU.
    out = tmp_path / "demo"
    args = [
        "demo",
        "--out",
        str(out),
        "--tasks",
        "reach-v3,button-press-v3",
        "--policies",
        "bc-3000,random",
        "--episodes",
        "1",
        "--batch-size",
        "2",
        "--device",
        "cpu",
    ]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "| pooled |" in printed and "report:" in printed
    result = json.loads((out / "agreement.json").read_text())
    assert len(result["cells"]) == 4
    html = (out / "report.html").read_text()
    assert "bc-3000" in html and "<video" in html
    # The shipped classifier found none of its reach validation successes, and does find button presses.
    blind = "Tasks the reward cannot judge (its own validation):\n\n- reach-v3: the classifier found 0 of its 12"
    assert blind in printed and blind in (out / "agreement.md").read_text() and "- button-press-v3" not in printed
    assert "<li>reach-v3: the classifier found 0 of its 12" in html
    # Resumable: a second run rolls nothing out again. Its report shows its own cells even where the
    # store holds true episodes of a cell it has no world-model episodes of (copied in from elsewhere).
    with ResultStore(out / "results.db") as store:
        row = next(r for r in store.results(env="metaworld") if r.key.task == "reach-v3")
        store.record(EpisodeResult(replace(row.key, policy="bc:elsewhere.safetensors"), 0, "ok", True, 1.0, None))
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "episodes run now: 0" in printed
    assert f"sampled in {torch_utils.resolve_precision('auto', 'cpu')}" in printed  # fp32 on a CPU without bf16
    assert "elsewhere" not in (out / "report.html").read_text()


def test_demo_refuses_unknown_names(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--policies", "nope"]) == 2
    assert "unknown policies ['nope']" in capsys.readouterr().err
    assert main(["demo", "--out", str(tmp_path), "--tasks", "sweep-v3"]) == 2
    with pytest.raises(SuiteError, match="no suite description"):
        Suite.load(tmp_path)


def test_the_demo_measures_truth_in_its_world_models_render(tmp_path):
    """--verify-truth renders Meta-World as the suite's world model saw it (a suite rebuilt with
    `wpe reproduce --goal-marker`, say), not with the evaluation defaults."""
    (tmp_path / "world_model").mkdir()
    shutil.copyfile(SUITE_DIR / "suite.json", tmp_path / "suite.json")
    config = json.loads((SUITE_DIR / "world_model" / "config.json").read_text())
    config["data"]["render"] = {"fovy": 25.0, "goal_marker": 0.05}
    (tmp_path / "world_model" / "config.json").write_text(json.dumps(config))
    suite = Suite.load(tmp_path)
    true, _ = demo_configs(suite, suite.specs(["random"]), ("reach-v3",))
    assert (true.fovy, true.goal_marker, true.camera, true.frame_skip) == (25.0, 0.05, "corner2", 4)
    shipped = Suite.load()
    true, _ = demo_configs(shipped, shipped.specs(["random"]), ("reach-v3",))
    assert (true.fovy, true.goal_marker) == (40.0, None)


@pytest.mark.parametrize("native, sampled", [(True, "bf16"), (False, "fp32"), (None, "bf16")])
def test_the_demo_samples_in_fp32_where_bf16_would_be_emulated(monkeypatch, native, sampled):
    monkeypatch.setattr(torch_utils, "native_cpu_bf16", lambda: native)
    suite = Suite.load()
    _, wpe = demo_configs(suite, suite.specs(["random"]), ("reach-v3",), device="cpu")
    assert wpe.sampler.precision == sampled
    _, wpe = demo_configs(suite, suite.specs(["random"]), ("reach-v3",), device="cpu", precision="bf16")
    assert wpe.sampler.precision == "bf16"


def test_a_reproduce_work_dir_keeps_the_render_of_its_first_call(tmp_path, monkeypatch):
    import wpe.collect
    import wpe.reproduce

    work = tmp_path / "goal"
    seen = []
    monkeypatch.setattr(wpe.collect, "collect", lambda cfg, out: seen.append(cfg))
    assert reproduce(work, tmp_path / "suite", ["data"], fovy=25.0, goal_marker=0.05) is None
    assert (seen[0].fovy, seen[0].goal_marker) == (25.0, 0.05)  # the stages render as asked
    monkeypatch.setattr(wpe.reproduce, "evaluate", lambda cfg, store: seen.append(cfg))
    reproduce(work, tmp_path / "suite", ["truth"])  # a resume without flags keeps the render
    assert (seen[1].fovy, seen[1].goal_marker) == (25.0, 0.05)
    with pytest.raises(SuiteError, match="not {'goal_marker': 0.05} in"):
        fix_recipe(work, fovy=40.0)


@pytest.mark.parametrize("native, precision", [(True, "bf16"), (False, "fp32"), (None, "bf16")])
def test_reproduce_trains_in_the_precision_its_work_dir_fixed(tmp_path, monkeypatch, native, precision):
    import wpe.reward.classifier
    import wpe.rollout.replay
    import wpe.training.codec
    import wpe.training.world_model

    monkeypatch.setattr(torch_utils, "native_cpu_bf16", lambda: native)
    monkeypatch.setattr(torch_utils, "resolve_device", lambda name: torch_utils.torch.device("cpu"))
    seen = {}
    monkeypatch.setattr(wpe.training.codec, "train_codec", lambda data, out, cfg: seen.setdefault("codec", cfg))
    monkeypatch.setattr(wpe.training.world_model, "train", lambda *a, **k: seen.setdefault(a[2].name, a[3]))
    monkeypatch.setattr(
        wpe.rollout.replay, "replay_dataset", lambda *a, sampler, **k: seen.setdefault("replay", sampler)
    )
    monkeypatch.setattr(
        wpe.reward.classifier, "train_classifier", lambda d, o, cfg, **k: seen.setdefault("reward", cfg)
    )
    stages = ["codec", "world_model", "world_model_tuned", "world_model_failures", "replays", "reward"]
    work = tmp_path / "work"
    reproduce(work, tmp_path / "suite", stages)  # auto: bf16 unless this CPU emulates it
    assert {seen["codec"].precision, seen["replay"].precision} == {precision}
    assert {seen[run].precision for run in ("world_model", "world_model_tuned", "world_model_failures")} == {precision}
    assert seen["reward"].bf16 == (precision == "bf16")
    other = "fp32" if precision == "bf16" else "bf16"
    with pytest.raises(SuiteError, match=f"in {precision}, not the default render in {other}; use another --work"):
        reproduce(work, tmp_path / "suite", stages, precision=other)
    assert fix_recipe(work, precision=precision) == fix_recipe(work) == {"render": {}, "precision": precision}
    cli = tmp_path / "cli"  # the command line asks for a precision
    main(["reproduce", "--work", str(cli), "--stages", "codec", "--precision", other])
    assert json.loads((cli / "recipe.json").read_text()) == {"render": {}, "precision": other}


def test_a_reproduce_work_dir_from_before_recipe_json_keeps_its_render_and_bf16(tmp_path):
    old = tmp_path / "old"
    (old / "data").mkdir(parents=True)
    with pytest.raises(SuiteError, match="with the default render in bf16"):
        fix_recipe(old, goal_marker=0.05)
    with pytest.raises(SuiteError, match="in bf16, not the default render in fp32"):
        fix_recipe(old, precision="fp32")
    assert fix_recipe(old) == fix_recipe(old, fovy=40.0) == {"render": {}, "precision": "bf16"}
    (new := tmp_path / "new").mkdir()
    with pytest.raises(ValueError, match="precision must be 'auto', 'bf16' or 'fp32', got 'fp16'"):
        fix_recipe(new, precision="fp16")
    assert not (new / "recipe.json").exists()
    goal = tmp_path / "goal"  # a work dir of 2026-12-22: its render in render.json
    goal.mkdir()
    (goal / "render.json").write_text(json.dumps({"fovy": 25.0, "goal_marker": 0.05}))
    assert fix_recipe(goal)["render"] == {"fovy": 25.0, "goal_marker": 0.05}
