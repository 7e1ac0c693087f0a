"""The one torch Dataset of the project: frames of a DQI label file, as model inputs and targets.

Every dataset format (KITTI, BDD100K, nuScenes, the built-in world) ends as the same label Parquet
file (`dqi label`, columns in docs/design.md), so one Dataset serves them all. Each item is read
with OpenCV, converted to RGB and passed through `dqi.inference.preprocess.preprocess`; run inside DataLoader
workers, the superpixels are computed there, in parallel with the training step.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from dqi._util.files import write_csv
from dqi._util.images import read_rgb
from dqi.errors import DataError
from dqi.inference.preprocess import PreprocessConfig, preprocess
from dqi.quality.labels import target_values

__all__ = ["REQUIRED_COLUMNS", "DQIDataset", "FlipSampler", "SPLITS", "read_split", "write_split"]

REQUIRED_COLUMNS = ("frame_id", "image_path", "dqi")


class DQIDataset(torch.utils.data.Dataset):
    """Frames of a label table as model inputs.

    Args:
        labels: table with at least `frame_id`, `image_path`, `dqi` (see `dqi.quality.labels.read_labels`).
        config: the model's preprocessing settings.
        frame_ids: the frames to serve, in this order (a split); all frames when None.
        target: the label column served as "target" (`dqi` by default; `dqi.quality.labels.target_values`).
        extras: more per-frame model inputs, name -> array whose first axis is row for row of `labels`
            (the hybrid's "features" (N, F) and "saliency_term" (N,): `dqi.training.hybrid.hybrid_inputs`).

    Items are dicts of tensors: the keys of `preprocess` ("pixels" (C, S, S), "sp_*"), plus
    "target" (float32 scalar DQI), "index" (int64 position in this dataset) and the `extras` of the frame.
    An index may be a pair (position, flip) (`FlipSampler`): with flip True the frame is mirrored left-right
    before `preprocess`, so its pixels and its superpixels (computed on the mirrored frame) agree.
    """

    def __init__(self, labels: pd.DataFrame, config: PreprocessConfig, frame_ids=None, target: str = "dqi",
                 extras: dict[str, np.ndarray] | None = None) -> None:
        extras = {key: np.asarray(value) for key, value in (extras or {}).items()}
        if any(len(value) != len(labels) for value in extras.values()):
            raise DataError(f"extra inputs of {[len(v) for v in extras.values()]} rows for {len(labels)} labels")
        if frame_ids is not None:
            by_id = labels.set_index("frame_id", drop=False)
            frame_ids = [str(frame_id) for frame_id in frame_ids]
            unknown = [frame_id for frame_id in frame_ids if frame_id not in by_id.index]
            if unknown:
                raise DataError(f"{len(unknown)} frame ids of the split are not in the label file, e.g. "
                                f"{unknown[0]!r}")
            rows = pd.Index(labels["frame_id"].astype(str)).get_indexer(frame_ids)
            extras = {key: value[rows] for key, value in extras.items()}
            labels = by_id.loc[frame_ids].reset_index(drop=True)
        self.extras = extras
        self.frame_ids: list[str] = labels["frame_id"].astype(str).tolist()
        self.image_paths: list[str] = labels["image_path"].astype(str).tolist()
        self.target = target
        self.targets = target_values(labels, target).astype(np.float32)
        self.config = config

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __getitem__(self, index: int | tuple[int, bool]) -> dict[str, torch.Tensor]:
        index, flip = index if isinstance(index, tuple) else (index, False)
        image = read_rgb(self.image_paths[index])
        inputs = preprocess(np.ascontiguousarray(image[:, ::-1]) if flip else image, self.config)
        item = {key: torch.from_numpy(value) for key, value in inputs.items()}
        item["target"] = torch.tensor(self.targets[index])
        item["index"] = torch.tensor(index, dtype=torch.int64)
        for key, value in self.extras.items():
            item[key] = torch.from_numpy(np.array(value[index], np.float32))
        return item


class FlipSampler(torch.utils.data.Sampler):
    """The indices of `sampler` as (index, flip) pairs: flip True for about half, drawn from (seed, epoch) alone.

    The draws depend on the epoch (`set_epoch`, passed on to `sampler`) and the seed only, not on the
    loader's workers or their RNG, so a resumed run flips the same frames as an uninterrupted one.
    """

    def __init__(self, sampler: torch.utils.data.Sampler, seed: int) -> None:
        self.sampler, self.seed, self.epoch = sampler, seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch
        self.sampler.set_epoch(epoch)

    def __iter__(self):
        indices = list(self.sampler)
        flips = np.random.default_rng([self.seed, self.epoch, 0x0F11]).random(len(indices)) < 0.5
        return iter(zip(indices, flips.tolist()))

    def __len__(self) -> int:
        return len(self.sampler)


SPLITS = ("train", "val", "test")


def write_split(path: str | os.PathLike, train_ids, val_ids, test_ids=()) -> None:
    """RUN/split.csv: columns `frame_id`, `split` ("train", "val" or "test"), in that order of parts."""
    parts = {"train": list(map(str, train_ids)), "val": list(map(str, val_ids)), "test": list(map(str, test_ids))}
    table = pd.DataFrame({"frame_id": [frame_id for name in SPLITS for frame_id in parts[name]],
                          "split": [name for name in SPLITS for _ in parts[name]]})
    write_csv(path, table)


def read_split(path: str | os.PathLike) -> dict[str, list[str]]:
    """Inverse of `write_split`: {"train": [...], "val": [...], "test": [...]} in file order.

    A run folder from before the three-way split has train and val rows only: its "test" list is empty.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError("split file not found", path)
    table = pd.read_csv(path, dtype={"frame_id": str, "split": str}, keep_default_na=False)
    if list(table.columns) != ["frame_id", "split"]:
        raise DataError(f"expected columns frame_id,split, got {','.join(map(str, table.columns))}", path)
    bad = ~table["split"].isin(SPLITS)
    if bad.any():
        first = int(np.flatnonzero(bad.to_numpy())[0])
        raise DataError(f"split must be train, val or test, got {table['split'][first]!r}", path, first + 2)
    return {name: table.loc[table["split"] == name, "frame_id"].tolist() for name in SPLITS}
