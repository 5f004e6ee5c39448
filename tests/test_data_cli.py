"""`wpe data info` warnings and --check, `wpe data convert --skip-bad`."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from wpe.cli.main import main
from wpe.data import Episode, open_dataset
from wpe.data.native import write_episode_files


def _episode(seed: int, t: int = 8, size: int = 32) -> Episode:
    rng = np.random.default_rng(seed)
    frames = np.zeros((t, size, size, 3), np.uint8)
    for i in range(t):
        frames[i, 4 + i : 12 + i, 8:16] = (200, 60, 30)
    return Episode(frames=frames, actions=rng.standard_normal((t, 3)).astype(np.float32), task="push-v3")


def _npz(path: Path, actions: np.ndarray) -> None:
    np.savez(path, arr_0=actions.astype(np.float32))


def _damaged(root: Path) -> Path:
    """A Bridge-like mp4+npz folder: ep0 fine, ep1 NaN actions, ep2 one action too many, ep3 corrupt video."""
    for i in range(4):
        write_episode_files(root, f"train/ep{i}", _episode(i), fps=10)
    a = np.load(root / "train" / "ep1.npz")["arr_0"]
    a[3, 1] = np.nan
    _npz(root / "train" / "ep1.npz", a)
    _npz(root / "train" / "ep2.npz", np.zeros((9, 3)))
    mp4 = root / "train" / "ep3.mp4"
    mp4.write_bytes(mp4.read_bytes()[: mp4.stat().st_size // 3])
    return root


def _clean(root: Path) -> Path:
    for i in range(2):
        write_episode_files(root, f"train/ep{i}", _episode(i), fps=10)
    return root


def test_info_warns_about_each_bad_episode(tmp_path, capsys):
    root = _damaged(tmp_path / "ds")
    assert main(["data", "info", str(root)]) == 0
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("wpe: warning:")]
    assert len(lines) == 3, err
    assert "train/ep1" in lines[0] and "non-finite" in lines[0]
    assert "train/ep2" in lines[1] and "9 actions" in lines[1] and "8 frames" in lines[1]
    assert "train/ep3" in lines[2] and "video" in lines[2]
    assert "train/ep0" not in err


def test_info_check_decodes_everything_and_fails_on_bad_episodes(tmp_path, capsys):
    root = _damaged(tmp_path / "ds")
    assert main(["data", "info", "--check", str(root)]) == 1
    captured = capsys.readouterr()
    for eid in ("train/ep1", "train/ep2", "train/ep3"):
        assert eid in captured.err
    assert "3 of 4 episodes are bad" in captured.err


def test_info_check_passes_a_clean_dataset(tmp_path, capsys):
    root = _clean(tmp_path / "ds")
    assert main(["data", "info", "--check", str(root)]) == 0
    captured = capsys.readouterr()
    assert "warning" not in captured.err
    assert "checked 2 episodes: all good" in captured.out


def test_info_check_catches_damage_only_decoding_shows(tmp_path, capsys):
    """A video whose header is fine but whose frames are garbage: only the full decode finds it."""
    root = _clean(tmp_path / "ds")
    mp4 = root / "train" / "ep1.mp4"
    data = bytearray(mp4.read_bytes())
    mdat = data.find(b"mdat")
    data[mdat + 8 : mdat + 8 + 2000] = b"\xff" * 2000
    mp4.write_bytes(bytes(data))
    assert main(["data", "info", str(root)]) == 0
    assert main(["data", "info", "--check", str(root)]) == 1
    assert "train/ep1" in capsys.readouterr().err


def test_convert_stops_on_a_bad_episode_without_skip_bad(tmp_path, capsys):
    root = _damaged(tmp_path / "ds")
    assert main(["data", "convert", str(root), str(tmp_path / "out")]) == 2
    assert "wpe: error:" in capsys.readouterr().err


def test_convert_skip_bad_converts_the_rest_and_lists_what_it_skipped(tmp_path, capsys):
    root = _damaged(tmp_path / "ds")
    out = tmp_path / "out"
    assert main(["data", "convert", "--skip-bad", str(root), str(out)]) == 0
    captured = capsys.readouterr()
    skipped = [line for line in captured.out.splitlines() if line.startswith("skipped ")]
    assert len(skipped) == 3, captured.out
    for line, (eid, why) in zip(
        skipped, [("train/ep1", "non-finite"), ("train/ep2", "mismatch"), ("train/ep3", "video")], strict=True
    ):
        assert eid in line and why in line
    ds = open_dataset(out)
    assert ds.episode_ids() == ["train/ep0"] and ds.complete
    assert np.isfinite(ds.info.action_stats["mean"]).all()


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o077])
def test_atomic_files_get_the_mode_open_would_give(tmp_path, umask):
    from wpe.io import write_bytes

    old = os.umask(umask)
    try:
        write_bytes(tmp_path / "new.bin", b"x")
        (tmp_path / "plain.bin").write_bytes(b"x")
    finally:
        os.umask(old)
    assert (tmp_path / "new.bin").stat().st_mode & 0o777 == 0o666 & ~umask
    assert (tmp_path / "new.bin").stat().st_mode & 0o777 == (tmp_path / "plain.bin").stat().st_mode & 0o777


def test_atomic_rewrite_keeps_an_existing_files_mode(tmp_path):
    from wpe.io import write_bytes

    target = tmp_path / "f.bin"
    target.write_bytes(b"old")
    target.chmod(0o640)
    write_bytes(target, b"new")
    assert target.read_bytes() == b"new" and target.stat().st_mode & 0o777 == 0o640
