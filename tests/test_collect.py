"""Collection from the real simulators: labels, determinism, resume after a kill, bad names."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from wpe.cli.main import main
from wpe.collect import CollectConfig, collect, plan_jobs
from wpe.data import MASK_OBJECT, MASK_ROBOT, open_dataset

MW = dict(env="metaworld", tasks=("reach-v3", "push-v3"), noise=(0.0, 0.5), episodes=2, max_steps=12)


def _arrays(ds):
    return {e.episode_id: (e.actions, e.states, e.masks, e.success) for e in ds}


def test_metaworld_collection_labels_masks_and_determinism(tmp_path):
    a = collect(CollectConfig(**MW, workers=2), tmp_path / "a", progress=False).dataset
    b = collect(CollectConfig(**MW, workers=1), tmp_path / "b", progress=False).dataset
    assert len(a) == 8 and a.info.action_dim == 4 and a.info.fps == 80 and a.info.camera == "corner2"
    ep = a.load("train/push-v3__expert-0.5__0001")
    assert len(ep) == 13 and ep.frames.shape == (13, 64, 64, 3) and ep.states.shape == (13, 39)
    assert ep.instruction == "push the puck to the goal" and ep.task == "push-v3" and ep.seed == 1
    assert isinstance(ep.success, bool)
    assert (ep.masks == MASK_ROBOT).any() and (ep.masks == MASK_OBJECT).any()
    # Same arguments, one or two workers: identical episodes.
    for eid, (acts, states, masks, success) in _arrays(a).items():
        other = b.load(eid)
        np.testing.assert_array_equal(acts, other.actions)
        np.testing.assert_array_equal(states, other.states)
        np.testing.assert_array_equal(masks, other.masks)
        assert success == other.success
    # Noise levels share scenes: the initial state of episode i is the same for both sigmas.
    np.testing.assert_array_equal(
        a.load("train/push-v3__expert-0__0000").states[0], a.load("train/push-v3__expert-0.5__0000").states[0]
    )


def test_test_split_holds_whole_scenes_and_is_stable_as_episodes_grow():
    def test_seeds(n):
        jobs = plan_jobs(CollectConfig(env="gridworld", tasks=("g",), noise=(0, 0.5), episodes=n, test_fraction=0.2))
        return {j.seed for j in jobs if j.episode_id.startswith("test")}

    assert test_seeds(10) == {4, 9}
    assert test_seeds(20) == {4, 9, 14, 19}  # more episodes never move a scene between splits


def test_rerun_with_other_settings_is_refused(tmp_path, capsys):
    args = [
        "collect",
        "--env",
        "gridworld",
        "--episodes",
        "2",
        "--max-steps",
        "5",
        "--workers",
        "1",
        "--out",
        str(tmp_path),
    ]
    assert main(args) == 0
    assert main([*args, "--episodes", "3"]) == 0  # adding episodes resumes
    assert main([*args, "--seed", "1"]) == 2
    assert "'seed': 0" in capsys.readouterr().err


def test_perturbed_experts_are_collected_beside_the_plain_one(tmp_path, capsys):
    out = tmp_path / "mw"
    base = ["collect", "--tasks", "reach-v3", "--noise", "0.1", "--episodes", "1", "--max-steps", "8"]
    assert main([*base, "--workers", "1", "--perturb", "none,stall,explore", "--out", str(out)]) == 0
    ds = open_dataset(out)
    ids = sorted(ds.episode_ids())
    # The plain expert keeps the id it had before perturbations existed.
    assert ids == [f"train/reach-v3__expert{m}-0.1__0000" for m in ("", "-explore", "-stall")]
    plain, explore = ds.load(ids[0]), ds.load(ids[1])
    assert plain.source == "metaworld:expert(noise=0.1)"
    assert explore.source == "metaworld:expert(noise=0.1, perturb=explore)"
    np.testing.assert_array_equal(plain.states[0], explore.states[0])  # one scene, other actions
    assert not np.array_equal(plain.actions, explore.actions)
    # Reproducible per seed: collecting the stall episode alone gives the same episode.
    assert main([*base, "--workers", "1", "--perturb", "stall", "--out", str(tmp_path / "again")]) == 0
    np.testing.assert_array_equal(open_dataset(tmp_path / "again").load(ids[2]).actions, ds.load(ids[2]).actions)
    capsys.readouterr()
    for extra, expected in [
        (["--perturb", "wobble"], "unknown perturbation 'wobble': expected one of none, offset"),
        (["--env", "gridworld", "--perturb", "stall"], "perturbations act on the Meta-World expert"),
        (["--policy", "random", "--perturb", "drop"], "not on env 'metaworld' policy 'random'"),
    ]:
        assert main([*base, *extra, "--out", str(tmp_path / "bad")]) == 2
        assert expected in capsys.readouterr().err
    assert not (tmp_path / "bad" / "meta.json").exists()


def test_gridworld_collection(tmp_path):
    cfg = CollectConfig(
        env="gridworld", tasks=("grid",), noise=(0.0,), episodes=3, max_steps=40, n_squares=3, workers=1
    )
    ds = collect(cfg, tmp_path, progress=False).dataset
    assert ds.info.action_dim == 6 and ds.info.action_names[:2] == ["vx0", "vy0"]
    assert all(r.success for r in ds.records())  # the noiseless expert reaches the target


def _committed(out: Path) -> int:
    try:
        return len(json.loads((out / "meta.json").read_text())["episodes"])
    except (FileNotFoundError, json.JSONDecodeError):
        return 0


@pytest.mark.slow
def test_killed_collection_resumes_to_the_same_dataset(tmp_path):
    args = [
        "collect",
        "--env",
        "metaworld",
        "--tasks",
        "reach-v3",
        "--noise",
        "0,0.3",
        "--episodes",
        "4",
        "--max-steps",
        "10",
        "--no-masks",
        "--workers",
        "1",
    ]
    out = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "wpe.cli.main", *args, "--out", str(out)],
        env={**os.environ, "MUJOCO_GL": "egl"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.time() + 120
    while _committed(out) < 3 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 3 <= _committed(out) < 8, "the kill should land partway through"
    assert main([*args, "--out", str(out)]) == 0
    assert main([*args, "--out", str(tmp_path / "clean")]) == 0
    killed, clean = open_dataset(out), open_dataset(tmp_path / "clean")
    assert killed.episode_ids() == clean.episode_ids() and len(killed) == 8
    for eid in clean.episode_ids():
        np.testing.assert_array_equal(killed.load(eid).actions, clean.load(eid).actions)
    assert not [p for p in out.rglob(".*") if p.is_file()], "temporary files left behind"


@pytest.mark.parametrize(
    ("flag", "value", "expected"),
    [
        ("--tasks", "reach-v3,fly-v3", "unknown Meta-World task 'fly-v3'"),
        ("--camera", "nosecam", "unknown Meta-World camera"),
    ],
)
def test_bad_names_fail_before_any_work(tmp_path, capsys, flag, value, expected):
    out = tmp_path / "out"
    assert main(["collect", "--episodes", "1", "--max-steps", "2", flag, value, "--out", str(out)]) == 2
    assert expected in capsys.readouterr().err
    assert not (out / "meta.json").exists()


def _children(pid: int) -> list[int]:
    """Live (not zombie) processes whose parent is ``pid``."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z" and int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_killed_collection_leaves_no_workers(tmp_path, sig):
    out = tmp_path / "out"
    args = ["collect", "--env", "gridworld", "--episodes", "5000", "--max-steps", "50", "--workers", "2"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "wpe.cli.main", *args, "--out", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    workers: list[int] = []
    try:
        deadline = time.time() + 60
        while _committed(out) < 2 and time.time() < deadline and proc.poll() is None:
            time.sleep(0.05)
        workers = _children(proc.pid)
        assert proc.poll() is None and len(workers) >= 2, "the collection should be running with its workers"
        os.kill(proc.pid, sig)  # the parent only, as `kill PID` or the OOM killer would
        proc.wait(timeout=30)
        deadline = time.time() + 10
        while any(_alive(w) for w in workers) and time.time() < deadline:
            time.sleep(0.1)
        assert not [w for w in workers if _alive(w)], "worker processes outlived the killed collection"
    finally:
        for w in workers:
            if _alive(w):
                os.kill(w, signal.SIGKILL)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
