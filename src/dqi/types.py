"""Plain frozen records that flow through the pipeline.

A reader gives `Frame` + `GroundTruth`, a detector gives `Boxes`, `dqi.compute_dqi` gives a
`DQIRecord`. Arrays inside the records are made read-only so a record cannot change under a
consumer's feet.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np


def _frozen_array(value, dtype, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    array = np.array(value, dtype=dtype, copy=True)
    if array.size == 0:
        array = array.reshape((0, *shape_tail))
    if array.ndim != 1 + len(shape_tail) or tuple(array.shape[1:]) != shape_tail:
        raise ValueError(f"{name} must have shape (N, {', '.join(map(str, shape_tail))}), got {array.shape}"
                         if shape_tail else f"{name} must have shape (N,), got {array.shape}")
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class Frame:
    """One camera image of a dataset.

    Attributes:
        frame_id: unique id within its dataset (KITTI: file stem; COCO: str(image id)).
        image_path: absolute path of the image file.
        width, height: image size in pixels, as the annotation states it (0 when unknown).
        relative_path: path relative to the dataset's image root (the authors' label format).
        attributes: dataset-specific frame attributes (BDD100K weather/scene/timeofday, ...).
    """

    frame_id: str
    image_path: str
    width: int = 0
    height: int = 0
    relative_path: str = ""
    attributes: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "attributes", MappingProxyType(dict(self.attributes)))

    def __reduce__(self):
        # a mappingproxy cannot be pickled, and worker processes receive frames
        return (Frame, (self.frame_id, self.image_path, self.width, self.height, self.relative_path,
                        dict(self.attributes)))


@dataclass(frozen=True)
class Boxes:
    """Detections of one image.

    Attributes:
        xyxy: (N, 4) float32 boxes, pixels, x1 y1 x2 y2.
        scores: (N,) float32 confidences in [0, 1] (ground truth: ones).
        labels: (N,) class names in the project vocabulary (see `dqi.datasets.classmap`).
    """

    xyxy: np.ndarray
    scores: np.ndarray
    labels: tuple[str, ...]

    def __post_init__(self) -> None:
        xyxy = _frozen_array(self.xyxy, np.float32, (4,), "xyxy")
        scores = _frozen_array(self.scores, np.float32, (), "scores")
        labels = tuple(str(label) for label in self.labels)
        if not (len(xyxy) == len(scores) == len(labels)):
            raise ValueError(f"xyxy, scores and labels differ in length: {len(xyxy)}, {len(scores)}, {len(labels)}")
        object.__setattr__(self, "xyxy", xyxy)
        object.__setattr__(self, "scores", scores)
        object.__setattr__(self, "labels", labels)

    def __len__(self) -> int:
        return len(self.labels)

    @classmethod
    def empty(cls) -> Boxes:
        return cls(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), ())


@dataclass(frozen=True)
class GroundTruth:
    """Annotated objects of one image.

    Attributes:
        xyxy: (N, 4) float32 boxes, pixels.
        labels: (N,) class names in the project vocabulary.
        ignore: (N,) bool; True for ignore regions (KITTI `DontCare`, COCO crowd).
        truncation: (N,) float32 in [0, 1], NaN where the format has none.
        occlusion: (N,) float32 (KITTI 0-3, BDD100K 0/1, nuScenes visibility), NaN where none.
        source_labels: (N,) the class names as the annotation writes them (KITTI "Person_sitting"), which
            evaluation rules may need (`dqi.detectors.metrics.MatchRules`); "" where the reader keeps none.
        track_ids: (N,) int64 identities of the objects over a sequence (KITTI tracking), -1 where the
            format has none (every still-image format) and for ignore regions.
    """

    xyxy: np.ndarray
    labels: tuple[str, ...]
    ignore: np.ndarray | None = None
    truncation: np.ndarray | None = None
    occlusion: np.ndarray | None = None
    source_labels: tuple[str, ...] | None = None
    track_ids: np.ndarray | None = None

    def __post_init__(self) -> None:
        xyxy = _frozen_array(self.xyxy, np.float32, (4,), "xyxy")
        n = len(xyxy)
        labels = tuple(str(label) for label in self.labels)
        if len(labels) != n:
            raise ValueError(f"xyxy and labels differ in length: {n}, {len(labels)}")
        defaults = {"ignore": (np.zeros(n, bool), bool),
                    "truncation": (np.full(n, np.nan, np.float32), np.float32),
                    "occlusion": (np.full(n, np.nan, np.float32), np.float32),
                    "track_ids": (np.full(n, -1, np.int64), np.int64)}
        for name, (default, dtype) in defaults.items():
            value = getattr(self, name)
            array = _frozen_array(default if value is None else value, dtype, (), name)
            if len(array) != n:
                raise ValueError(f"{name} has {len(array)} entries for {n} boxes")
            object.__setattr__(self, name, array)
        source_labels = ("",) * n if self.source_labels is None else tuple(str(name) for name in self.source_labels)
        if len(source_labels) != n:
            raise ValueError(f"source_labels has {len(source_labels)} entries for {n} boxes")
        object.__setattr__(self, "xyxy", xyxy)
        object.__setattr__(self, "labels", labels)
        object.__setattr__(self, "source_labels", source_labels)

    def __len__(self) -> int:
        return len(self.labels)

    @classmethod
    def empty(cls) -> GroundTruth:
        return cls(np.zeros((0, 4), np.float32), ())


@dataclass(frozen=True)
class DetectionStats:
    """Per-frame detection accuracy at one IoU threshold (ignore regions excluded)."""

    n_gt: int
    n_det: int
    tp: int
    fp: int
    fn: int
    precision: float
    recall: float
    f1: float
    ap50: float


@dataclass(frozen=True)
class DQIRecord:
    """The DQI of one frame (paper eq. 1) with both of its terms.

    Attributes:
        dqi: mean over the H x W pixels of S + O, on the [0, 255] saliency scale.
        saliency_term: mean of S = 255 * fine_grained(image).
        object_term: mean of O, the confidence-weighted saliency of the counted detections.
        n_counted: detections that contributed to O.
        stats: detection accuracy of the frame; None in mode "all" without ground truth.
    """

    dqi: float
    saliency_term: float
    object_term: float
    n_counted: int
    stats: DetectionStats | None = None
