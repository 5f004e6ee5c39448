"""Image behaviour cloning: sample timing, training, checkpoints, the bc: policy in Meta-World, bad input."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import safe_open, save_file

from wpe.cli.main import main
from wpe.collect import CollectConfig, collect
from wpe.data import Episode, open_dataset
from wpe.data.actions import ActionNormalizer
from wpe.data.dataset import DatasetInfo
from wpe.data.native import NativeWriter
from wpe.errors import DatasetError, WpeError
from wpe.policies.base import BAD_SPEC, WRONG_SHAPE, PolicyError
from wpe.policies.bc import BCConfig, BCNet, BCPolicy, load_samples, select_episodes, train_bc
from wpe.policies.factory import make_policy
from wpe.sim.vector import MetaWorldVectorEnv

# 2 tasks x noise {0, 0.5} x 2 scenes of 25 frames; scene 1 is the test split.
MW = dict(
    env="metaworld",
    tasks=("reach-v3", "push-v3"),
    noise=(0.0, 0.5),
    episodes=2,
    max_steps=24,
    workers=1,
    test_fraction=0.5,
    masks=False,
)
TINY = dict(width=8, batch_size=8, threads=1)


@pytest.fixture(scope="session")
def mw_data(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bc") / "mw"
    collect(CollectConfig(**MW), out, progress=False)
    return out


@pytest.fixture(scope="session")
def bc_run(mw_data, tmp_path_factory) -> tuple[Path, list[dict]]:
    out = tmp_path_factory.mktemp("bc-run")
    return out, train_bc(mw_data, out, BCConfig(steps=4, save_at=(2,), max_noise=0.1, **TINY), progress=False)


def _frames(n: int = 1, size: int = 64, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)


def test_samples_pair_strided_history_with_the_next_chunk(mw_data):
    ds = open_dataset(mw_data)
    cfg = BCConfig(history=3, frame_stride=4, chunk=4)
    rec = select_episodes(ds, "train", cfg, training=True)[0]
    norm = ActionNormalizer.from_stats(ds.info.action_stats)
    samples = load_samples(ds, [rec], {rec.task: 0}, norm, cfg)
    ep = ds.load(rec.episode_id)
    assert len(samples) == len(ep) - 3  # start steps whose 4-action chunk fits in the 25 steps
    for t, rows in [(0, [0, 0, 0]), (5, [0, 1, 5]), (9, [1, 5, 9]), (21, [13, 17, 21])]:
        frames, task, actions = samples.get(torch.tensor([t]))
        np.testing.assert_array_equal(frames[0].permute(0, 2, 3, 1).numpy(), ep.frames[rows])
        np.testing.assert_allclose(actions[0].numpy(), norm(ep.actions[t : t + 4]), rtol=1e-6)
        assert task.tolist() == [0]


def test_overfits_a_fixed_batch(mw_data):
    ds = open_dataset(mw_data)
    cfg = BCConfig()
    recs = select_episodes(ds, "train", cfg, training=True)
    vocab = {"push-v3": 0, "reach-v3": 1}
    samples = load_samples(ds, recs, vocab, ActionNormalizer.from_stats(ds.info.action_stats), cfg)
    torch.manual_seed(0)
    net = BCNet(len(vocab), cfg.history, cfg.chunk, 4, width=8)
    opt = torch.optim.AdamW(net.parameters(), lr=3e-3)
    frames, tasks, target = samples.get(torch.arange(0, len(samples), len(samples) // 16)[:16])
    losses = []
    for _ in range(30):
        loss = torch.nn.functional.mse_loss(net(frames, tasks), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.3 * losses[0], losses


def test_checkpoints_and_their_config(bc_run, mw_data):
    out, saved = bc_run
    assert [m["name"] for m in saved] == ["step-000002", "final"]
    assert sorted(p.name for p in out.iterdir()) == [
        "final.json",
        "final.safetensors",
        "step-000002.json",
        "step-000002.safetensors",
    ]  # no temporary files
    for m in saved:
        path = out / f"{m['name']}.safetensors"
        assert path.read_bytes()[8:9] == b"{"  # safetensors: a length, then a JSON header; no pickle
        with safe_open(str(path), framework="pt") as f:
            assert json.loads(f.metadata()["wpe_config"]) == m == json.loads(path.with_suffix(".json").read_text())
    m = saved[-1]
    assert m["format"] == "wpe-bc-policy" and m["step"] == 4 and m["data"] == str(mw_data)
    assert m["tasks"] == ["push-v3", "reach-v3"] and m["instructions"]["reach the goal position"] == "reach-v3"
    # max_noise=0.1 keeps the noise-0 episodes: one training scene and one test scene per task.
    assert m["demos"] == 2 and m["demos_per_task"] == {"push-v3": 1, "reach-v3": 1} and m["test_episodes"] == 2
    assert m["resolution"] == [64, 64] and m["action_dim"] == 4 and m["samples"] == {"train": 44, "test": 44}
    assert np.isfinite(m["train_loss"]) and np.isfinite(m["test_loss"])
    assert (m["config"]["history"], m["config"]["chunk"], m["config"]["frame_stride"]) == (2, 4, 4)


def test_cli_caps_demos_per_task_and_prints_losses(mw_data, tmp_path, capsys):
    args = [
        "train-policy",
        "--data",
        str(mw_data),
        "--out",
        str(tmp_path),
        "--steps",
        "2",
        "--save-at",
        "1",
        "--demos-per-task",
        "1",
        "--width",
        "8",
        "--batch-size",
        "4",
    ]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "step-000001.safetensors" in printed and "final.safetensors" in printed and "test -" not in printed
    meta = json.loads((tmp_path / "final.json").read_text())
    assert meta["demos_per_task"] == {"push-v3": 1, "reach-v3": 1}  # of 2 training episodes per task
    assert main([*args, "--save-at", "3"]) == 2  # a save point after the last step
    assert "save_at" in capsys.readouterr().err


def test_act_shapes_range_and_make_policy(bc_run):
    out, _ = bc_run
    p = make_policy(f"bc:{out}")  # a directory means its final checkpoint
    assert isinstance(p, BCPolicy) and (p.history, p.chunk, p.frame_stride) == (2, 4, 4)
    p.reset("reach-v3", seed=0)
    a = p.act(_frames(), "reach-v3")
    assert a.shape == (4, 4) and a.dtype == np.float32 and np.abs(a).max() <= 1.0
    np.testing.assert_array_equal(p.act(_frames(), "reach the goal position"), a)  # instruction or task name
    assert not np.array_equal(p.act(_frames(), "push-v3"), a)
    # longer histories use the last two frames; other resolutions are resized
    assert p.act(_frames(5, size=96), "reach-v3").shape == (4, 4)
    # one network per checkpoint per process, however many policies use it
    q = make_policy(f"noise(0.1):bc:{out}/step-000002.safetensors?device=cpu", seed=3)
    assert make_policy(f"bc:{out}/step-000002.safetensors").net is q.inner.net is not p.net
    assert q.act(_frames(), "push-v3").shape == (4, 4)


def test_drives_metaworld_for_a_full_episode(bc_run):
    out, _ = bc_run
    env = MetaWorldVectorEnv(num_envs=2, task="reach-v3", frame_skip=4, max_steps=16)
    try:
        obs, info = env.reset(seed=0)
        policies = [make_policy(f"bc:{out}") for _ in range(2)]
        seen = [[o] for o in obs]  # each rollout's observations, one per 4 raw steps
        for i, p in enumerate(policies):
            p.reset(info["instruction"][i], seed=int(info["seed"][i]))
        done, calls = np.zeros(2, bool), 0
        while not done.all():
            chunks = np.stack([p.act(np.stack(s), text) for p, s, text in zip(policies, seen, info["instruction"])])
            obs, _, terminated, truncated, info = env.step(chunks)  # 4 raw actions = one world-model frame
            for s, o in zip(seen, obs):
                s.append(o)
            done, calls = terminated | truncated, calls + 1
        assert calls == 4 and info["step"].tolist() == [16, 16] and env.video(0).shape == (5, 64, 64, 3)
    finally:
        env.close()


def _dataset(root: Path, episode_id: str, source: str) -> Path:
    writer = NativeWriter(root, DatasetInfo(fps=10.0, height=16, width=16, action_dim=2))
    writer.add(
        episode_id, Episode(frames=_frames(6, size=16), actions=np.zeros((6, 2), np.float32), task="t", source=source)
    )
    writer.finalize()
    return root


def test_noise_filter_errors_name_the_dataset(tmp_path):
    noisy = _dataset(tmp_path / "noisy", "train/t__expert-0.5__0000", "metaworld:expert(noise=0.5)")
    with pytest.raises(DatasetError, match=r"noisy.*max_noise=0.1; noise levels there: \[0.5\]"):
        train_bc(noisy, tmp_path / "out", BCConfig(steps=1, max_noise=0.1, **TINY), progress=False)
    unknown = _dataset(tmp_path / "unknown", "train/0000", "")
    with pytest.raises(DatasetError, match=r"unknown \[source\]: cannot tell the behaviour noise of episode train/00"):
        train_bc(unknown, tmp_path / "out", BCConfig(steps=1, max_noise=0.1, **TINY), progress=False)
    assert not (tmp_path / "out").exists()
    with pytest.raises(WpeError, match=r"invalid width=12, demos_per_task=0"):
        BCConfig(width=12, demos_per_task=0)


def test_bad_policy_input(bc_run, tmp_path):
    out, _ = bc_run
    p = make_policy(f"bc:{out}")
    for call in (lambda: p.reset("fly to the moon"), lambda: p.act(_frames(), "fly to the moon")):
        with pytest.raises(PolicyError, match=r"unknown task or instruction 'fly to the moon'.*push the puck") as e:
            call()
        assert e.value.reason == BAD_SPEC
    with pytest.raises(PolicyError, match="expected uint8 frames") as e:
        p.act(_frames().astype(np.float32), "reach-v3")
    assert e.value.reason == WRONG_SHAPE
    with pytest.raises(PolicyError, match="checkpoint not found"):
        make_policy(f"bc:{tmp_path}/missing.safetensors")
    with pytest.raises(PolicyError, match="final.safetensors: checkpoint not found"):
        make_policy(f"bc:{tmp_path}")
    with pytest.raises(PolicyError, match=r"unknown option\(s\) \['temperature'\]; valid: \['device'\]"):
        make_policy(f"bc:{out}?temperature=0")
    with pytest.raises(PolicyError, match="4-dim actions; the environment wants 7"):
        make_policy(f"bc:{out}", action_dim=7)
    pickled, bare = tmp_path / "pickled.safetensors", tmp_path / "bare.safetensors"
    pickled.write_bytes(pickle.dumps({"weights": [1.0, 2.0]}))
    save_file({"w": torch.zeros(2)}, str(bare))  # safetensors, but not ours
    for path in (pickled, bare):
        with pytest.raises(PolicyError, match=f"{path.name}: not a wpe-bc-policy checkpoint") as e:
            make_policy(f"bc:{path}")
        assert e.value.reason == BAD_SPEC
