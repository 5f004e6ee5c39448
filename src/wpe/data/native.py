"""The native dataset format: a superset of the Open-X mp4+npz layout.

    DIR/meta.json              info, per-dimension action statistics, and the episode list
    DIR/<split>/<stem>.mp4     H.264 video, one frame per action
    DIR/<split>/<stem>.npz     arr_0: float32 (T, A) actions; optional states, masks,
                               instruction, task, success, seed, source

Directories without meta.json (such as the Bridge sample) read as-is: episodes are
paired by file stem and the info is taken from the files. When meta.json exists it is
the commit record: an episode is in the dataset once it is listed there, so files of an
episode cut short by a crash are ignored and rewritten by the next run.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from wpe.data.dataset import SAME_STREAM, Dataset, DatasetInfo, EpisodeRecord, action_stats
from wpe.data.episode import Episode, first_non_finite
from wpe.data.resize import resize_image, resize_masks
from wpe.data.video import read_video, video_info, write_video
from wpe.errors import DatasetError
from wpe.io import atomic_path, write_json

META = "meta.json"
FORMAT = "wpe-native"
ACTIONS_KEY = "arr_0"
UNKNOWN_SUCCESS = -1


def looks_native(path: Path) -> bool:
    if (path / META).is_file():
        return True
    return path.is_dir() and any(_stems(d) for d in [path, *_subdirs(path)])


def _subdirs(path: Path) -> list[Path]:
    return sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith("."))


def _stems(d: Path) -> set[str]:
    return {p.stem for p in d.iterdir() if p.suffix in (".mp4", ".npz") and not p.name.startswith(".")}


def _split_dir(root: Path, split: str) -> Path:
    return root if split == "" else root / split


def episode_paths(root: Path, episode_id: str) -> tuple[Path, Path]:
    split, _, stem = episode_id.rpartition("/")
    d = _split_dir(root, split)
    return d / f"{stem}.mp4", d / f"{stem}.npz"


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise DatasetError(path, "actions file not found (expected an .npz beside the .mp4)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile/ValueError/OSError: all mean a damaged file
        raise DatasetError(path, f"corrupt npz: {e}") from e
    if ACTIONS_KEY not in data:
        raise DatasetError(
            path, f"missing key '{ACTIONS_KEY}' (float (T, A) actions); keys: {sorted(data)}", ACTIONS_KEY
        )
    a = data[ACTIONS_KEY]
    if a.ndim != 2 or not np.issubdtype(a.dtype, np.number):
        raise DatasetError(path, f"expected numeric actions of shape (T, A), got {a.dtype} {a.shape}", ACTIONS_KEY)
    return data


def _scalar(data: dict, key: str, default):
    if key not in data:
        return default
    if data[key].size != 1:
        raise DatasetError(None, f"expected a single value, got shape {data[key].shape}", key)
    return data[key].item()


class NativeDataset(Dataset):
    format_name = "native"

    def __init__(self, path: str | Path):
        super().__init__(path)
        meta_path = self.path / META
        if meta_path.is_file():
            try:
                meta = json.loads(meta_path.read_text())
                self._info = DatasetInfo(**meta["info"])
                self._records = [EpisodeRecord(**r) for r in meta["episodes"]]
                self.complete = bool(meta.get("complete", True))
                self.provenance = meta.get("provenance", {})
            except (json.JSONDecodeError, KeyError, TypeError) as e:
                raise DatasetError(meta_path, f"invalid meta.json: {e}") from e
        else:
            self._records, self._info = self._scan()
            self.complete, self.provenance = True, {}

    @property
    def info(self) -> DatasetInfo:
        return self._info

    def records(self) -> list[EpisodeRecord]:
        return list(self._records)

    def _scan(self) -> tuple[list[EpisodeRecord], DatasetInfo]:
        """Pair mp4 and npz files in the root and its split folders; check they agree."""
        records, actions, dims = [], [], {}
        first_video = None
        for d in [self.path, *_subdirs(self.path)]:
            split = "" if d == self.path else d.name
            for stem in sorted(_stems(d)):
                mp4, npz = d / f"{stem}.mp4", d / f"{stem}.npz"
                if not mp4.is_file():
                    raise DatasetError(mp4, f"video file missing for {npz.name}")
                data = _load_npz(npz)
                a = data[ACTIONS_KEY]
                dims[npz] = a.shape[1]
                actions.append(a)
                first_video = first_video or mp4
                success = int(_scalar(data, "success", UNKNOWN_SUCCESS))
                records.append(
                    EpisodeRecord(
                        episode_id=f"{split}/{stem}" if split else stem,
                        split=split or "all",
                        length=int(a.shape[0]),
                        task=str(_scalar(data, "task", "")),
                        instruction=str(_scalar(data, "instruction", "")),
                        success=None if success == UNKNOWN_SUCCESS else bool(success),
                    )
                )
        if not records:
            raise DatasetError(self.path, "no episodes found (expected NNN.mp4 + NNN.npz pairs)")
        if len(set(dims.values())) > 1:
            first = next(iter(dims.items()))
            odd = next(p for p, v in dims.items() if v != first[1])
            raise DatasetError(odd, f"action dim {dims[odd]} differs from {first[1]} in {first[0]}", ACTIONS_KEY)
        v = video_info(first_video)
        info = DatasetInfo(
            fps=v["fps"],
            height=v["height"],
            width=v["width"],
            action_dim=int(next(iter(dims.values()))),
            source="mp4+npz",
            action_stats=action_stats(actions),
        )
        return records, info

    def load(self, episode_id: str) -> Episode:
        rec = next((r for r in self._records if r.episode_id == episode_id), None)
        if rec is None:
            raise DatasetError(self.path, f"unknown episode id '{episode_id}'")
        mp4, npz = episode_paths(self.path, episode_id)
        data = _load_npz(npz)
        if data[ACTIONS_KEY].shape[1] != self._info.action_dim:
            raise DatasetError(
                npz, f"action dim {data[ACTIONS_KEY].shape[1]}, expected {self._info.action_dim}", ACTIONS_KEY
            )
        frames = read_video(mp4, expect_frames=len(data[ACTIONS_KEY]))
        success = int(_scalar(data, "success", UNKNOWN_SUCCESS))
        seed = int(_scalar(data, "seed", -1))
        return Episode(
            frames=frames,
            actions=data[ACTIONS_KEY].astype(np.float32),
            instruction=str(_scalar(data, "instruction", rec.instruction)),
            success=None if success == UNKNOWN_SUCCESS else bool(success),
            states=data.get("states"),
            masks=data.get("masks"),
            task=str(_scalar(data, "task", rec.task)),
            source=str(_scalar(data, "source", self._info.source)),
            seed=None if seed < 0 else seed,
            episode_id=episode_id,
            path=mp4,
        )

    def quick_check(self, episode_id: str) -> str | None:
        mp4, npz = episode_paths(self.path, episode_id)
        try:
            a = _load_npz(npz)[ACTIONS_KEY]
            if (bad := first_non_finite(a)) is not None:
                t, d = bad
                return f"non-finite action value {a[t, d]} at step {t}, dim {d} ({npz})"
            if a.shape[1] != self._info.action_dim:
                return f"action dim {a.shape[1]}, expected {self._info.action_dim} ({npz})"
            frames = video_info(mp4)["frames"]  # from the container header; 0 if it does not say
        except DatasetError as e:
            return str(e)
        if frames and frames != len(a):
            return f"frame/action count mismatch: video has {frames} frames, {len(a)} actions ({mp4})"
        return None


def write_episode_files(
    root: str | Path, episode_id: str, episode: Episode, fps: float, video: Path | None = None
) -> EpisodeRecord:
    """Write one episode's mp4 and npz atomically; return its record (not yet committed).

    ``video``: an mp4 already holding exactly ``episode.frames``, copied instead of re-encoding.
    """
    root = Path(root)
    mp4, npz = episode_paths(root, episode_id)
    if video is None:
        write_video(mp4, episode.frames, fps)
    else:
        with atomic_path(mp4, suffix=".mp4") as tmp:
            shutil.copyfile(video, tmp)
    arrays: dict[str, np.ndarray] = {
        ACTIONS_KEY: episode.actions.astype(np.float32),
        "instruction": np.array(episode.instruction),
        "task": np.array(episode.task),
        "source": np.array(episode.source),
        "success": np.array(UNKNOWN_SUCCESS if episode.success is None else int(episode.success), dtype=np.int8),
        "seed": np.array(-1 if episode.seed is None else episode.seed, dtype=np.int64),
    }
    if episode.states is not None:
        arrays["states"] = episode.states
    if episode.masks is not None:
        arrays["masks"] = episode.masks
    with atomic_path(npz, suffix=".npz") as tmp:
        np.savez_compressed(tmp, **arrays)
    split = episode_id.rpartition("/")[0] or "all"
    return EpisodeRecord(
        episode_id=episode_id,
        split=split,
        length=len(episode),
        task=episode.task,
        instruction=episode.instruction,
        success=episode.success,
    )


class NativeWriter:
    """Builds a native dataset episode by episode; meta.json is rewritten after each commit.

    Reopening an existing directory resumes: committed episodes are kept and reported by
    ``has``; their info must match.
    """

    def __init__(self, root: str | Path, info: DatasetInfo, provenance: dict | None = None):
        self.root = Path(root)
        self.info = info
        self.provenance = provenance or {}
        self._records: dict[str, EpisodeRecord] = {}
        meta_path = self.root / META
        if meta_path.is_file():
            existing = NativeDataset(self.root)
            if existing.provenance != self.provenance:
                raise DatasetError(
                    meta_path,
                    f"existing dataset was made with {existing.provenance}, this run uses {self.provenance}; "
                    "use another --out directory",
                    "provenance",
                )
            old = existing.info
            for name in SAME_STREAM:
                if getattr(old, name) != getattr(info, name):
                    raise DatasetError(
                        meta_path,
                        f"existing dataset has {name}={getattr(old, name)!r}, this run writes "
                        f"{getattr(info, name)!r}; use another --out directory",
                        name,
                    )
            self._records = {r.episode_id: r for r in existing.records()}

    def has(self, episode_id: str) -> bool:
        return episode_id in self._records

    def add(self, episode_id: str, episode: Episode) -> None:
        self.commit(write_episode_files(self.root, episode_id, episode, self.info.fps))

    def commit(self, record: EpisodeRecord) -> None:
        self._records[record.episode_id] = record
        with self._locked():
            self._write_meta(complete=False)

    def finalize(self) -> NativeDataset:
        """Compute action statistics over all committed episodes and mark the dataset complete."""
        with self._locked():
            if not self._records:
                raise DatasetError(self.root, "no episodes were written")
            actions = [_load_npz(episode_paths(self.root, eid)[1])[ACTIONS_KEY] for eid in self._sorted_ids()]
            self.info.action_stats = action_stats(actions)
            self._write_meta(complete=True)
        return NativeDataset(self.root)

    @contextmanager
    def _locked(self) -> Iterator[None]:
        """Hold the directory's lock and take in what other writers committed meanwhile: writers of
        one dataset in several processes (evaluations of one store share its episodes) keep each
        other's episodes. The lock is on the directory itself, so it leaves no file behind."""
        self.root.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.root, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            if (self.root / META).is_file():
                for r in NativeDataset(self.root).records():
                    self._records.setdefault(r.episode_id, r)
            yield
        finally:
            os.close(fd)  # closing the descriptor releases the lock

    def _sorted_ids(self) -> list[str]:
        return sorted(self._records)

    def _write_meta(self, complete: bool) -> None:
        write_json(
            self.root / META,
            {
                "format": FORMAT,
                "version": 1,
                "complete": complete,
                "provenance": self.provenance,
                "info": self.info.to_json(),
                "episodes": [asdict(self._records[k]) for k in self._sorted_ids()],
            },
        )


def convert(
    src: Dataset,
    dst: str | Path,
    progress: bool = False,
    size: int | None = None,
    skipped: list[tuple[str, str]] | None = None,
) -> NativeDataset:
    """Write any dataset in the native format, keeping ids and splits; re-running resumes.

    ``size`` resizes frames (antialiased) and masks (nearest) to size x size, e.g. 256-pixel
    robot video to the 64 pixels the CPU world-model preset takes; non-square frames are
    refused rather than distorted.

    A bad episode raises DatasetError, unless ``skipped`` is a list: then the episode is left
    out and ``(episode id, reason)`` appended to it. A native source episode whose frames need
    no resize has its video file copied, not re-encoded (each H.264 pass loses detail).
    """
    base = src.info.to_json()
    if size is not None:
        if size < 2 or size % 2:
            raise DatasetError(dst, f"size must be an even number of pixels >= 2 (H.264), got {size}", "size")
        if base["height"] != base["width"]:
            raise DatasetError(
                src.path,
                f"frames are {base['height']}x{base['width']}; resizing to {size}x{size} would distort them",
                "size",
            )
        resize = size != base["height"]
        base.update(height=size, width=size)
    else:
        resize = False
    writer = NativeWriter(dst, DatasetInfo(**{**base, "action_stats": {}}))
    for rec in tqdm(src.records(), desc="convert", unit="ep", disable=not progress):
        eid = rec.episode_id if "/" in rec.episode_id else f"{rec.split}/{rec.episode_id}"
        if writer.has(eid):
            continue
        try:
            episode = src.load(rec.episode_id)
        except DatasetError as e:
            if skipped is None:
                raise
            skipped.append((rec.episode_id, str(e)))
            continue
        video = None
        if resize:
            episode = replace(
                episode,
                frames=resize_image(episode.frames, (size, size)),
                masks=None if episode.masks is None else resize_masks(episode.masks, (size, size)),
            )
        elif isinstance(src.locate(rec.episode_id)[0], NativeDataset) and episode.path is not None:
            video = episode.path  # decoded above (so checked), copied bit for bit below
        writer.commit(write_episode_files(writer.root, eid, episode, writer.info.fps, video=video))
    return writer.finalize()
