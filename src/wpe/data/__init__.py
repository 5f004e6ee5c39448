"""Episodes, datasets and their on-disk formats."""

from wpe.data.dataset import Dataset, DatasetInfo
from wpe.data.episode import MASK_BACKGROUND, MASK_OBJECT, MASK_ROBOT, Episode
from wpe.data.formats import open_dataset

__all__ = ["Episode", "Dataset", "DatasetInfo", "open_dataset", "MASK_BACKGROUND", "MASK_ROBOT", "MASK_OBJECT"]
