"""Precomputed detections (`file:<detections>`): KITTI result files, COCO or BDD100K results JSON.

This is how results of detectors the project does not run come in (DINO from detrex, mmdetection or
the original code). The file is read once through `dqi.datasets.read_detections` against the dataset,
so frame ids and boxes are checked; `detect` then looks frames up by id.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dqi.detectors.base import Detector, batched_nms, make_boxes
from dqi.errors import ConfigError
from dqi.types import Boxes, Frame


class FileDetector(Detector):
    """Detections read from a file; `detect` needs the frames, not the images."""

    needs_images = False

    def __init__(self, path: str | Path, dataset, *, score_threshold: float | None = None,
                 nms_iou: float | None = None) -> None:
        from dqi.datasets import read_detections

        if dataset is None:
            raise ConfigError(f"file:{path} needs the dataset its frame ids refer to "
                              "(create_detector(spec, dataset=open_dataset(...)))")
        self.detections = read_detections(path, dataset)
        # Results files are final: no threshold and no NMS unless asked for (e.g. by the dino preset).
        self.score_threshold = 0.0 if score_threshold is None else float(score_threshold)
        self.nms_iou = nms_iou
        self.name = f"file:{Path(path).name}"
        self.spec = f"file:{path}"

    def detect(self, images: Sequence[np.ndarray] | None = None,
               frames: Sequence[Frame] | None = None) -> list[Boxes]:
        if frames is None:
            raise ConfigError(f"{self.spec} looks detections up by frame: call detect(images, frames=...)")
        results = []
        for frame in frames:
            boxes = self.detections.get(frame.frame_id, Boxes.empty())
            # through the same filter as every backend's output (a frame of unknown size is not clipped)
            shape = (frame.height, frame.width) if frame.width > 0 and frame.height > 0 else None
            boxes = make_boxes(boxes.xyxy, boxes.scores, boxes.labels, score_threshold=self.score_threshold,
                               image_shape=shape)
            if self.nms_iou is not None and len(boxes):
                classes = np.unique(np.array(boxes.labels), return_inverse=True)[1]
                keep = np.sort(batched_nms(boxes.xyxy, boxes.scores, classes, self.nms_iou))
                if len(keep) != len(boxes):
                    boxes = Boxes(boxes.xyxy[keep], boxes.scores[keep], tuple(boxes.labels[i] for i in keep))
            results.append(boxes)
        return results
