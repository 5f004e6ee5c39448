"""benchmarks/network_vs_revision.py on the shipped world model: against HEAD's own dit.py the two
networks are the same code with the same weights and seeds, so their rollouts agree bit for bit."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_against_head_the_two_networks_roll_out_the_same_latents(tmp_path):
    out = tmp_path / "n.json"
    args = ["--rev", "HEAD", "--batches", "1,2", "--precisions", "fp32", "--rounds", "2", "--blocks", "2"]
    subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "network_vs_revision.py"), *args, "--out", str(out)],
        check=True,
        cwd=tmp_path,
    )
    result = json.loads(out.read_text())
    assert (
        result["revision"]
        == subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    )
    assert [(r["precision"], r["batch"]) for r in result["rows"]] == [("fp32", 1), ("fp32", 2)]
    for row in result["rows"]:
        assert row["max_abs_difference"] == 0.0
        assert all(len(v) == 2 and min(v) > 0 for v in row["rounds"].values())
        assert row["ratio"] == row["frames_per_s"]["tree"] / row["frames_per_s"]["revision"]
