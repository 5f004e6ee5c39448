"""Two `wpe evaluate` processes on one store split its work: together they store exactly the plan,
no episode is run by both, and the episodes they record land in one dataset."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

from wpe.data import open_dataset
from wpe.evaluation.store import ResultStore

HERE = Path(__file__).parent


def test_two_evaluations_of_one_store_split_the_work(tmp_path):
    store = tmp_path / "s.db"
    episodes, tasks = 6, ("reach-v3", "push-v3")
    args = [
        "evaluate", "--env", "metaworld", "--policy", "random:", "--tasks", ",".join(tasks),
        "--episodes", str(episodes), "--max-steps", "8", "--batch-size", "1", "--no-videos", "--store", str(store),
        "--record", str(tmp_path / "recorded"),
    ]  # fmt: skip
    path = [str(HERE), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(path), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "wpe.cli.main", *args]
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in "ab"]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err
    ran = [int(re.search(r"^ran (\d+) episodes", out, re.M).group(1)) for out, _ in outs]
    with ResultStore(store, readonly=True) as s:
        planned = {k for k, _ in s.planned("eval")}
        rows = s.results()
    assert len(planned) == episodes * len(tasks)
    assert sorted(r.key for r in rows) == sorted(planned) and all(r.status == "ok" for r in rows)
    # Each episode was run by exactly one of them (today both run all 12 and the second's rows are dropped).
    assert sum(ran) == len(planned), (ran, [err for _, err in outs])
    # Both recorded into one dataset: every planned episode once, none lost to the other's meta.json.
    recorded = open_dataset(tmp_path / "recorded")
    assert recorded.complete and len(recorded.records()) == len(planned)
    assert {tuple(r.episode_id.split("__")[::2]) for r in recorded.records()} == {
        (f"train/{k.task}", f"{k.seed:06d}") for k in planned
    }
    # One that left episodes to the other says so, naming the store and the other process.
    for (_, err), n in zip(outs, ran):
        if n < len(planned) and "were left to another evaluation" in err:
            assert str(store) in err and re.search(r"by pid \d+ on ", err)
