"""`wpe demo` on the shipped metaworld-5 suite (a subset, so it runs in seconds)."""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
from dataclasses import replace

import pytest

from wpe import torch_utils
from wpe.cli.main import main
from wpe.demo import demo_configs
from wpe.evaluation.store import EpisodeResult, ResultStore
from wpe.model.run import read_config
from wpe.policies.suite import SUITE_DIR, SuiteError
from wpe.suite import SHIPPED_TEACHER, Suite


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
    # Its world model is a one-step student; the 10-step teacher it came from is kept beside the suite.
    student, teacher = read_config(suite.world_model), read_config(SHIPPED_TEACHER)
    assert (student.sampling_steps, teacher.sampling_steps) == (1, 10) and student.model == teacher.model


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
    # The shipped classifier finds a third of its reach validation successes, and most button presses.
    blind = "Tasks the reward cannot judge (its own validation):\n\n- reach-v3: the classifier found 15 of its 44"
    assert blind in printed and blind in (out / "agreement.md").read_text() and "- button-press-v3" not in printed
    assert "<li>reach-v3: the classifier found 15 of its 44" in html
    # A user's own evaluation of another checkpoint in the shipped world model, named by the path
    # typed from the checkout where the demo recorded its absolute path, calibrates with the demo's.
    wm, cls = (
        f"{kind}:{os.path.relpath(SUITE_DIR / name)}"
        for kind, name in (("worldmodel", "world_model"), ("classifier", "reward.safetensors"))
    )
    mine = tmp_path / "mine" / "results.db"
    hand = ["evaluate", "--env", wm, "--reward", cls, "--policy", "suite:bc-1000", "--tasks", "reach-v3",
            "--episodes", "1", "--seed", "1000", "--store", str(mine), "--device", "cpu", "--no-videos"]  # fmt: skip
    assert main(hand) == 0
    capsys.readouterr()
    both = ["calibrate", "--store", str(out / "results.db"), "--store", str(mine), "--wpe-env", wm, "--wpe-reward", cls]
    assert main(both) == 0
    printed = capsys.readouterr().out
    assert "suite:bc-3000" in printed and "suite:bc-1000" in printed, printed
    # Resumable: a second run rolls nothing out again. Its report shows its own cells even where the
    # store holds true episodes of a cell it has no world-model episodes of (copied in from elsewhere).
    with ResultStore(out / "results.db") as store:
        row = next(r for r in store.results(env="metaworld") if r.key.task == "reach-v3")
        store.record(EpisodeResult(replace(row.key, policy="bc:elsewhere.safetensors"), 0, "ok", True, 1.0, None))
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "episodes run now: 0" in printed
    precision = torch_utils.resolve_precision("auto", "cpu")  # fp32 on a CPU without bf16
    assert f"sampled in {precision} at 1 denoising step per frame" in printed  # the shipped one-step student
    assert "elsewhere" not in (out / "report.html").read_text()
    # A store the demo of an earlier suite wrote (its world model sampled 10 steps) is refused, saying what to do.
    with sqlite3.connect(out / "results.db") as db:
        env, value = db.execute("SELECT env, value FROM settings WHERE env LIKE 'worldmodel:%'").fetchone()
        db.execute(
            "UPDATE settings SET value = ? WHERE env = ?", (json.dumps({**json.loads(value), "ddim_steps": 10}), env)
        )
    assert main(args) == 2
    assert "'ddim_steps': (10, 1)" in (err := capsys.readouterr().err) and "use a fresh --out" in err


def test_demo_refuses_unknown_names(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--policies", "nope"]) == 2
    assert "unknown policies ['nope']" in capsys.readouterr().err
    assert main(["demo", "--out", str(tmp_path), "--tasks", "sweep-v3"]) == 2
    with pytest.raises(SuiteError, match="no suite description"):
        Suite.load(tmp_path)


def test_the_demo_measures_truth_in_its_world_models_render(tmp_path):
    """--verify-truth renders Meta-World as the suite's world model saw it: the shipped suite's
    goal render (`wpe reproduce --fovy 25 --goal-marker 0.05`), and the evaluation defaults for a
    model whose data recorded no render options."""
    shipped = Suite.load()
    true, _ = demo_configs(shipped, shipped.specs(["random"]), ("reach-v3",))
    assert (true.fovy, true.goal_marker, true.camera, true.frame_skip) == (25.0, 0.05, "corner2", 4)
    (tmp_path / "world_model").mkdir()
    shutil.copyfile(SUITE_DIR / "suite.json", tmp_path / "suite.json")
    config = json.loads((SUITE_DIR / "world_model" / "config.json").read_text())
    config["data"]["render"] = {}
    (tmp_path / "world_model" / "config.json").write_text(json.dumps(config))
    suite = Suite.load(tmp_path)
    true, _ = demo_configs(suite, suite.specs(["random"]), ("reach-v3",))
    assert (true.fovy, true.goal_marker) == (40.0, None)


@pytest.mark.parametrize("native, sampled", [(True, "bf16"), (False, "fp32"), (None, "bf16")])
def test_the_demo_samples_in_fp32_where_bf16_would_be_emulated(monkeypatch, native, sampled):
    monkeypatch.setattr(torch_utils, "native_cpu_bf16", lambda: native)
    suite = Suite.load()
    _, wpe = demo_configs(suite, suite.specs(["random"]), ("reach-v3",), device="cpu")
    assert wpe.sampler.precision == sampled
    _, wpe = demo_configs(suite, suite.specs(["random"]), ("reach-v3",), device="cpu", precision="bf16")
    assert wpe.sampler.precision == "bf16"
