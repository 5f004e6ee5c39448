"""`wpe improve` from the command line in a (tiny) world model: its points stored as evaluations
in the world model and in Meta-World, read back by `wpe compare`, and a resume that adds updates."""

from __future__ import annotations

import json

from safetensors import safe_open

from wpe.cli.main import main
from wpe.evaluation.store import ResultStore
from wpe.improve.loop import CURVES, META, STATE
from wpe.policies.bc import BCConfig, BCPolicy, train_bc


def test_improve_in_a_world_model_stores_both_curves(mw_run, tmp_path, capsys):
    train_bc(mw_run["data"], tmp_path / "bc", BCConfig(steps=3, batch_size=4, width=8), progress=False)
    out = tmp_path / "run"
    args = [
        "improve", "--policy", f"bc:{tmp_path / 'bc' / 'final.safetensors'}", "--env", f"worldmodel:{mw_run['run']}",
        "--task", "reach-v3", "--reward", f"classifier:{mw_run['classifier']}", "--out", str(out),
        "--updates", "1", "--starts", "1", "--group", "2", "--eval-every", "1", "--eval-episodes", "2",
        "--calibration-rollouts", "1", "--max-steps", "16", "--batch-size", "2", "--no-progress",
    ]  # fmt: skip
    assert main(args) == 0
    table = capsys.readouterr().out
    assert "| update | episodes | train value | true value | lift | exploitability | calibrated | flagged" in table
    curves = json.loads((out / CURVES).read_text())
    assert [p["update"] for p in curves["points"]] == [0, 1]
    assert all(p["train"]["n"] == 2 and p["true"]["n"] == 2 for p in curves["points"])
    # The trust flags of each point's world-model rollouts, which need no true rollout.
    assert all(set(p["flags"]) == {"margin", "distance"} and 0 <= p["flags"]["margin"] <= 1 for p in curves["points"])
    assert (out / "curves.png").stat().st_size > 0 and any((out / "tensorboard").iterdir())
    # Each point is an evaluation like any other: the world model's and Meta-World's, per checkpoint.
    with ResultStore(out / "results.db", readonly=True) as store:
        envs = {(r.key.env.split(":")[0], r.key.policy.rsplit("/", 1)[-1]) for r in store.results(run_id="improve")}
    assert envs == {(e, f"update-{u:04d}.safetensors") for e in ("worldmodel", "metaworld") for u in (0, 1)}
    assert BCPolicy(out / "policies" / "update-0001.safetensors", "cpu").chunk == 4
    compare = ["compare", "--store", str(out / "results.db"), "--wpe-env", f"worldmodel:{mw_run['run']}",
               "--wpe-reward", f"classifier:{mw_run['classifier']}", "--run-id", "improve"]  # fmt: skip
    assert main(compare) == 0
    # A resume asked for more updates trains on from update 1, and keeps the points it has.
    assert main([*args[: args.index("--updates") + 1], "2", *args[args.index("--updates") + 2 :]]) == 0
    with safe_open(str(out / STATE), framework="pt") as f:
        meta = json.loads(f.metadata()[META])
    assert meta["update"] == 2 and [p["update"] for p in meta["points"]] == [0, 1, 2]
