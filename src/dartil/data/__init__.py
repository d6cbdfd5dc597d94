"""The dataset: one home for the aggregate and its files.

- :mod:`~dartil.data.aggregate`: :class:`Dataset`, every supervisor-labelled step
  collected so far (in memory, or its frames on disk), with its saves and converters;
- :mod:`~dartil.data.frames`: the step and episode fields, and the frame files;
- :mod:`~dartil.data.file`: the versioned zip of ``.npy`` arrays (``Dataset.save``);
- :mod:`~dartil.data.interop`: Minari's and imitation's layouts;
- :mod:`~dartil.data.lerobot`: LeRobotDataset v3.0 (parquet, an AV1 video per camera);
- :mod:`~dartil.data.source`: which env a dataset came from (its ``source``).

``from dartil.data import Dataset`` is the usual import (and the name checkpoints
pickled before the package existed refer to).
"""

from dartil.data.aggregate import (
    EPISODE_FIELDS,
    STEP_FIELDS,
    Dataset,
    FrameFile,
    FrameStore,
    moved,
)

__all__ = ["EPISODE_FIELDS", "STEP_FIELDS", "Dataset", "FrameFile", "FrameStore", "moved"]
