"""Format detection: open a dataset directory or file with the reader its layout calls for.

Kept apart from `wpe.data.dataset` so the readers depend on the dataset types and this module
on the readers, never the other way round.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from wpe.data.dataset import SAME_STREAM, ConcatDataset, Dataset
from wpe.errors import DatasetError


def open_dataset(path: str | Path, camera: str | None = None) -> Dataset:
    """Open a dataset directory or file, detecting its format.

    ``camera`` picks the video stream of multi-camera formats (LeRobot, HDF5).
    """
    from wpe.data import hdf5, lerobot, native  # on first use: the readers load h5py and pyarrow

    path = Path(path)
    if not path.exists():
        raise DatasetError(path, "dataset path does not exist")
    if path.is_file() and path.suffix.lower() in (".hdf5", ".h5"):
        return hdf5.Hdf5Dataset(path, camera=camera)
    if (path / "meta" / "info.json").is_file():
        return lerobot.LeRobotDataset(path, camera=camera)
    if native.looks_native(path):
        return native.NativeDataset(path)
    raise DatasetError(
        path,
        "unrecognised dataset: expected a native/mp4+npz directory (meta.json or split folders of "
        "NNN.mp4 + NNN.npz), a LeRobot dataset (meta/info.json), or a robomimic/LIBERO .hdf5 file",
    )


def open_datasets(
    paths: str | Path | Sequence[str | Path], camera: str | None = None, match: Sequence[str] = SAME_STREAM
) -> Dataset:
    """One dataset, or several read as a `ConcatDataset` whose parts share the ``match`` fields."""
    if isinstance(paths, (str, Path)):
        return open_dataset(paths, camera)
    parts = [open_dataset(p, camera) for p in paths]
    return parts[0] if len(parts) == 1 else ConcatDataset(parts, match)
