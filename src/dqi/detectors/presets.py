"""Detector settings of the paper's experiments, by name."""

from __future__ import annotations

import difflib
from dataclasses import dataclass

from dqi.errors import ConfigError


@dataclass(frozen=True)
class Preset:
    """Thresholds a detector applies.

    Attributes:
        score_threshold: detections with a lower confidence are dropped.
        nms_iou: IoU above which a lower-scoring box of the same class is suppressed; None keeps the
            backend's own (DETR-like detectors such as DINO need no NMS).
    """

    name: str
    score_threshold: float
    nms_iou: float | None
    description: str


PRESETS: dict[str, Preset] = {
    "yolov4": Preset("yolov4", 0.4, 0.5, "the paper's YOLOv4 setting: score >= 0.4, NMS IoU 0.5"),
    "dino": Preset("dino", 0.3, None, "the paper's DINO setting: score >= 0.3"),
}


def get_preset(name: str) -> Preset:
    if name not in PRESETS:
        close = difflib.get_close_matches(name, list(PRESETS), n=3)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise ConfigError(f"unknown detector preset {name!r}{hint}; known: {', '.join(PRESETS)}")
    return PRESETS[name]


def resolve_thresholds(preset: str | None, score_threshold: float | None,
                       nms_iou: float | None) -> tuple[float | None, float | None]:
    """Explicit values win over the preset's; None means the backend's default."""
    if preset is not None:
        chosen = get_preset(preset)
        score_threshold = chosen.score_threshold if score_threshold is None else score_threshold
        nms_iou = chosen.nms_iou if nms_iou is None else nms_iou
    for name, value in (("score threshold", score_threshold), ("NMS IoU", nms_iou)):
        if value is not None and not 0.0 <= float(value) <= 1.0:
            raise ConfigError(f"{name} must be in [0, 1], got {value}")
    return score_threshold, nms_iou
