"""Native / mp4+npz datasets: the real Bridge sample, round trips, resume, and bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from wpe.cli.main import main
from wpe.data import Episode, open_dataset
from wpe.data.dataset import DatasetInfo, action_stats
from wpe.data.native import NativeDataset, NativeWriter, convert, write_episode_files
from wpe.errors import DatasetError

BRIDGE = Path(__file__).resolve().parents[2] / "shared" / "data" / "bridge_sample"


def test_bridge_sample_reads_as_is():
    ds = open_dataset(BRIDGE)
    assert ds.format_name == "native"
    splits = ds.splits()
    assert len(splits["train"]) == 7 and splits["test"] == ["test/000000008"]
    assert ds.info.fps == 20 and (ds.info.height, ds.info.width) == (256, 256) and ds.info.action_dim == 10
    ep = ds.load("train/000000000")
    raw = np.load(BRIDGE / "train" / "000000000.npz")["arr_0"]
    assert ep.frames.shape == (raw.shape[0], 256, 256, 3) and ep.frames.dtype == np.uint8
    np.testing.assert_array_equal(ep.actions, raw)
    assert ep.success is None and ep.episode_id == "train/000000000"
    # the 3 unused action dims are zero, gripper is in [-1, 1]
    stats = ds.info.action_stats
    assert stats["max"][7:] == [0.0, 0.0, 0.0] and -1.0 <= stats["min"][6] <= stats["max"][6] <= 1.0


def test_split_folder_reads_alone():
    ds = open_dataset(BRIDGE / "train")
    assert len(ds) == 7 and ds.episode_ids()[0] == "000000000"
    assert ds.load("000000003").frames.shape[1:] == (256, 256, 3)


def _episode(rng: np.random.Generator, t: int = 12, size: int = 32, a: int = 4, success=True) -> Episode:
    frames = np.zeros((t, size, size, 3), np.uint8)
    for i in range(t):  # a moving bright square: smooth content that codecs keep well
        frames[i, 4 + i : 12 + i, 8:16] = (200, 60, 30)
    masks = (frames[..., 0] > 100).astype(np.uint8)
    return Episode(
        frames=frames,
        actions=rng.standard_normal((t, a)).astype(np.float32),
        instruction="push the puck",
        success=success,
        states=rng.standard_normal((t, 7)).astype(np.float32),
        masks=masks,
        task="push-v3",
        source="test",
        seed=7,
    )


def _info(size: int = 32, a: int = 4) -> DatasetInfo:
    return DatasetInfo(fps=10, height=size, width=size, action_dim=a, action_names=list("xyzg"), source="test")


def test_round_trip_keeps_everything(tmp_path):
    rng = np.random.default_rng(0)
    eps = [_episode(rng, success=s) for s in (True, False, None)]
    writer = NativeWriter(tmp_path, _info())
    for i, ep in enumerate(eps):
        writer.add(f"{'test' if i == 2 else 'train'}/ep{i}", ep)
    ds = writer.finalize()
    assert json.loads((tmp_path / "meta.json").read_text())["complete"] is True
    assert ds.splits() == {"test": ["test/ep2"], "train": ["train/ep0", "train/ep1"]}
    for i, ep in enumerate(eps):
        got = ds.load(f"{'test' if i == 2 else 'train'}/ep{i}")
        np.testing.assert_array_equal(got.actions, ep.actions)
        np.testing.assert_array_equal(got.states, ep.states)
        np.testing.assert_array_equal(got.masks, ep.masks)
        assert np.abs(got.frames.astype(int) - ep.frames).mean() < 3.0
        assert (got.instruction, got.task, got.success, got.seed) == (ep.instruction, ep.task, ep.success, ep.seed)
    s = ds.summary()
    assert s["episodes"] == 3 and s["frames"] == 36 and s["success_rate"] == 0.5
    all_actions = np.concatenate([e.actions for e in eps])
    np.testing.assert_allclose(ds.info.action_stats["mean"], all_actions.mean(0), rtol=1e-5, atol=1e-6)


def test_uncommitted_files_are_ignored_and_resume_rewrites_them(tmp_path):
    rng = np.random.default_rng(1)
    writer = NativeWriter(tmp_path, _info())
    writer.add("train/a", _episode(rng))
    # a crash after writing files but before the commit to meta.json
    write_episode_files(tmp_path, "train/b", _episode(rng), fps=10)
    assert NativeDataset(tmp_path).episode_ids() == ["train/a"]
    resumed = NativeWriter(tmp_path, _info())
    assert resumed.has("train/a") and not resumed.has("train/b")
    resumed.add("train/b", _episode(rng))
    assert resumed.finalize().episode_ids() == ["train/a", "train/b"]
    assert not [p for p in tmp_path.rglob(".*") if p.is_file()], "temporary files left behind"


def test_resume_refuses_a_different_resolution(tmp_path):
    NativeWriter(tmp_path, _info()).add("train/a", _episode(np.random.default_rng(2)))
    with pytest.raises(DatasetError, match="height=32"):
        NativeWriter(tmp_path, _info(size=64))


def test_convert_bridge_and_cli(tmp_path, capsys):
    out = tmp_path / "native"
    assert main(["data", "convert", str(BRIDGE / "test"), str(out)]) == 0
    ds = open_dataset(out)
    assert ds.episode_ids() == ["all/000000008"] and ds.info.fps == 20
    capsys.readouterr()
    assert main(["data", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "episodes    1" in text and "256x256 @ 20 fps" in text and "unlabelled" in text
    assert main(["data", "info", "--json", str(BRIDGE)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 8 and summary["frames"] == 284


def test_convert_resizes_bridge_frames(tmp_path):
    out = tmp_path / "small"
    assert main(["data", "convert", str(BRIDGE / "test"), str(out), "--size", "64"]) == 0
    ds, src = open_dataset(out), open_dataset(BRIDGE / "test")
    assert (ds.info.height, ds.info.width) == (64, 64)
    small, big = ds.load("all/000000008"), src.load("000000008")
    assert small.frames.shape == (len(big), 64, 64, 3)
    np.testing.assert_array_equal(small.actions, big.actions)
    # each output pixel is close to the mean of the 4x4 block it came from (up to H.264 loss)
    pooled = big.frames.reshape(len(big), 64, 4, 64, 4, 3).mean((2, 4))
    assert np.abs(small.frames.astype(float) - pooled).mean() < 6
    with pytest.raises(DatasetError, match="height=64"):  # a resumed conversion must not mix sizes
        convert(open_dataset(BRIDGE / "test"), out, size=32)


def test_convert_resizes_masks_by_nearest_label(tmp_path):
    src = tmp_path / "src"
    writer = NativeWriter(src, _info())
    writer.add("train/a", _episode(np.random.default_rng(0)))
    writer.finalize()
    ep = convert(open_dataset(src), tmp_path / "dst", size=16).load("train/a")
    assert ep.masks.shape == (12, 16, 16) and set(np.unique(ep.masks)) == {0, 1}
    assert ep.masks[0, 2:6, 4:8].all() and not ep.masks[0, 8:].any()  # the square, halved
    with pytest.raises(DatasetError, match="even"):
        convert(open_dataset(src), tmp_path / "odd", size=15)


# --- bad input: each error names the file and the field ---------------------------------


@pytest.fixture
def bridge_copy(tmp_path) -> Path:
    d = tmp_path / "bridge"
    shutil.copytree(BRIDGE / "train", d / "train")
    return d


def test_missing_npz(bridge_copy):
    (bridge_copy / "train" / "000000003.npz").unlink()
    with pytest.raises(DatasetError, match=r"000000003\.npz.*actions file not found"):
        open_dataset(bridge_copy)


def test_missing_mp4(bridge_copy):
    (bridge_copy / "train" / "000000003.mp4").unlink()
    with pytest.raises(DatasetError, match=r"000000003\.mp4.*video file missing"):
        open_dataset(bridge_copy)


def test_truncated_and_corrupt_mp4(bridge_copy):
    mp4 = bridge_copy / "train" / "000000004.mp4"
    mp4.write_bytes(mp4.read_bytes()[: mp4.stat().st_size // 2])
    ds = open_dataset(bridge_copy)
    with pytest.raises(DatasetError, match=r"000000004\.mp4"):
        ds.load("train/000000004")
    mp4.write_bytes(b"\x00not a video" * 100)
    with pytest.raises(DatasetError, match=r"000000004\.mp4.*(corrupt|cannot)"):
        ds.load("train/000000004")


def test_frame_action_count_mismatch(bridge_copy):
    npz = bridge_copy / "train" / "000000005.npz"
    a = np.load(npz)["arr_0"]
    np.savez(npz, arr_0=a[:-3])
    with pytest.raises(
        DatasetError, match=r"000000005\.mp4 \[frames\]: frame/action count mismatch: decoded 31 frames, expected 28"
    ):
        open_dataset(bridge_copy).load("train/000000005")


def test_action_dims_differ(bridge_copy):
    npz = bridge_copy / "train" / "000000006.npz"
    np.savez(npz, arr_0=np.load(npz)["arr_0"][:, :7])
    with pytest.raises(DatasetError, match=r"000000006\.npz \[arr_0\].*action dim 7 differs from 10"):
        open_dataset(bridge_copy)


def test_nan_actions(bridge_copy):
    npz = bridge_copy / "train" / "000000007.npz"
    a = np.load(npz)["arr_0"]
    a[5, 2] = np.nan
    np.savez(npz, arr_0=a)
    with pytest.raises(DatasetError, match=r"\[actions\].*non-finite.*step 5, dim 2"):
        open_dataset(bridge_copy).load("train/000000007")


def test_npz_without_actions_key(bridge_copy):
    np.savez(bridge_copy / "train" / "000000001.npz", actions=np.zeros((3, 10)))
    with pytest.raises(DatasetError, match=r"000000001\.npz \[arr_0\].*missing key"):
        open_dataset(bridge_copy)


def test_cli_reports_bad_input_without_traceback(tmp_path, capsys):
    assert main(["data", "info", str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_concat_dataset_prefixes_ids_and_checks_shapes(tmp_path):
    from wpe.data.dataset import ConcatDataset
    from wpe.data.formats import open_datasets

    rng = np.random.default_rng(0)
    for name, n in (("a", 2), ("b", 1)):
        w = NativeWriter(tmp_path / name, _info())
        for i in range(n):
            w.add(f"train/ep{i}", _episode(rng))
        w.finalize()
    w = NativeWriter(tmp_path / "big", _info(size=64))
    w.add("train/ep0", _episode(rng, size=64))
    w.finalize()
    a, b = tmp_path / "a", tmp_path / "b"
    ds = open_datasets([a, b])
    assert isinstance(ds, ConcatDataset)
    ids = [r.episode_id for r in ds.records()]
    assert len(ids) == 3 and ids[-1].startswith("1:")
    assert ds.load(ids[-1]).frames.shape == open_datasets(b).load(ids[-1][2:]).frames.shape
    with pytest.raises(DatasetError, match="names no part"):
        ds.load("7:x")
    # Pooled action statistics equal those of all the episodes together.
    from wpe.data.dataset import action_stats

    every = [ds.load(r.episode_id).actions for r in ds.records()]
    for name in ("mean", "std", "min", "max"):
        assert np.allclose(ds.info.action_stats[name], action_stats(every)[name], atol=1e-6), name
    with pytest.raises(DatasetError, match="height=64 differs"):
        open_datasets([a, tmp_path / "big"])
    # Parts of other streams (a replay's frame rate and action size) join where nothing must match,
    # with no pooled action statistics.
    w = NativeWriter(tmp_path / "replay", _info(a=8))
    w.add("train/ep0", _episode(rng, a=8))
    w.finalize()
    with pytest.raises(DatasetError, match="action_dim=8 differs"):
        open_datasets([a, tmp_path / "replay"])
    mixed = open_datasets([a, tmp_path / "replay", tmp_path / "big"], match=())
    assert len(mixed.records()) == 4 and mixed.info.action_stats == {}


def test_writers_of_one_dataset_keep_each_others_episodes(tmp_path):
    """Two writers of one directory (two processes recording one evaluation) interleave commits:
    each meta.json write keeps the other's episodes, and the last finalize covers them all."""
    rng = np.random.default_rng(4)
    a, b = NativeWriter(tmp_path, _info()), NativeWriter(tmp_path, _info())
    for i in range(3):
        a.add(f"train/a{i}", _episode(rng))
        b.add(f"train/b{i}", _episode(rng))
    a.finalize()
    b.add("train/b3", _episode(rng))
    assert NativeDataset(tmp_path).complete is False  # b is still writing
    ds = b.finalize()
    assert ds.complete and sorted(ds.episode_ids()) == sorted([*(f"train/a{i}" for i in range(3)), "train/b0",
                                                               "train/b1", "train/b2", "train/b3"])  # fmt: skip
    every = [ds.load(e).actions for e in ds.episode_ids()]
    assert np.allclose(ds.info.action_stats["mean"], action_stats(every)["mean"], atol=1e-6)
    assert not [p for p in tmp_path.rglob(".*") if p.is_file()]  # the lock leaves no file


def test_native_to_native_convert_copies_video_bit_for_bit(tmp_path):
    rng = np.random.default_rng(3)
    writer = NativeWriter(tmp_path / "a", _info())
    for i in range(2):
        ep = _episode(rng)
        ep.frames[:] = rng.integers(0, 256, ep.frames.shape, dtype=np.uint8)  # detail a re-encode would lose
        writer.add(f"train/ep{i}", ep)
    a = writer.finalize()
    b = convert(a, tmp_path / "b")
    c = convert(b, tmp_path / "c", size=32)  # a "resize" to the same size is no resize
    for eid in a.episode_ids():
        np.testing.assert_array_equal(c.load(eid).frames, a.load(eid).frames)
        assert (tmp_path / "c" / f"{eid}.mp4").read_bytes() == (tmp_path / "a" / f"{eid}.mp4").read_bytes()
    assert not [p for p in (tmp_path / "c").rglob(".*") if p.is_file()], "temporary files left behind"
