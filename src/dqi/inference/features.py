"""Per-frame signals a vehicle can compute online, with no ground truth: torch-free.

The paper predicts DQI with a network because "DQI generation requires ground-truth priors and the
fine-grained saliency map generation is time-consuming". The exact saliency is about 10 ms a frame
here, so part of DQI is no longer a prediction at all: its saliency term S (eq. 1) is computed from
the image, exactly as `dqi label` computes it. The object term needs the ground truth only to know
which detections are true positives; counting every detection (`dqi label --mode all`) gives O_all
from the detector's output alone. And the detector's own scores summarise what it saw.

    names = ("saliency_term", "object_term_all")
    row = compute_features(names, bgr, boxes)            # (2,) float64, in `names` order

Names (`FEATURES`): `saliency_term`, `object_term_all`, `mean_score` and the detection summary
(`DETECTION_SUMMARY`: counts above score thresholds, score max/std, a score histogram, a histogram of
box heights relative to the frame's, counts per vocabulary class).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dqi.errors import ConfigError, DataError
from dqi.types import Boxes

__all__ = ["FEATURES", "DETECTION_SUMMARY", "needs_detections", "compute_features", "detection_summary",
           "check_names"]

SCORE_THRESHOLDS = (0.25, 0.5, 0.75)
SCORE_BINS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0 + 1e-9)
# box height / frame height; at 375 rows the edges are 25, 50, 100 and 200 px
HEIGHT_BINS = (0.0, 1 / 15, 2 / 15, 4 / 15, 8 / 15, np.inf)
SUMMARY_CLASSES = ("car", "van", "truck", "bus", "pedestrian", "cyclist")

DETECTION_SUMMARY: tuple[str, ...] = (
    *(f"n_score_ge_{t:g}" for t in SCORE_THRESHOLDS), "n_detections", "score_max", "score_std",
    *(f"score_hist_{i}" for i in range(len(SCORE_BINS) - 1)),
    *(f"height_hist_{i}" for i in range(len(HEIGHT_BINS) - 1)),
    *(f"n_{name}" for name in SUMMARY_CLASSES),
)
FEATURES: dict[str, str] = {
    "saliency_term": "exact saliency term S of eq. 1 (mean of 255 x the fine-grained map, native resolution)",
    "object_term_all": "object term O of eq. 1 over every detection (mode 'all'); needs the detector's output",
    "mean_score": "mean confidence of the frame's detections (0 with none)",
    **{name: "detection summary: " + name.replace("_", " ") for name in DETECTION_SUMMARY},
}
_IMAGE_FREE = {"mean_score", *DETECTION_SUMMARY}


def check_names(names: Sequence[str]) -> tuple[str, ...]:
    """The names as a tuple; ConfigError for an unknown one or none."""
    import difflib

    names = tuple(names)
    if not names:
        raise ConfigError("no online features named")
    for name in names:
        if name not in FEATURES:
            close = difflib.get_close_matches(name, list(FEATURES), n=3)
            hint = f" (did you mean {', '.join(close)}?)" if close else ""
            raise ConfigError(f"unknown online feature {name!r}{hint}")
    return names


def needs_detections(names: Sequence[str]) -> bool:
    """Whether any of the features is computed from the detector's output."""
    return any(name != "saliency_term" for name in names)


def detection_summary(boxes: Boxes, height: int) -> dict[str, float]:
    """The `DETECTION_SUMMARY` features of one frame's detections (an (H, W) frame of `height` rows)."""
    scores = np.asarray(boxes.scores, np.float64)
    heights = (boxes.xyxy[:, 3] - boxes.xyxy[:, 1]).astype(np.float64) / max(1, int(height)) if len(boxes) \
        else np.zeros(0)
    values: dict[str, float] = {f"n_score_ge_{t:g}": float((scores >= t).sum()) for t in SCORE_THRESHOLDS}
    values["n_detections"] = float(len(scores))
    values["score_max"] = float(scores.max()) if len(scores) else 0.0
    values["score_std"] = float(scores.std()) if len(scores) else 0.0
    for i, count in enumerate(np.histogram(scores, bins=SCORE_BINS)[0]):
        values[f"score_hist_{i}"] = float(count)
    for i, count in enumerate(np.histogram(heights, bins=HEIGHT_BINS)[0]):
        values[f"height_hist_{i}"] = float(count)
    for name in SUMMARY_CLASSES:
        values[f"n_{name}"] = float(sum(label == name for label in boxes.labels))
    return values


def compute_features(names: Sequence[str], image_bgr: np.ndarray | None, boxes: Boxes | None = None, *,
                     height: int | None = None, threads: int | None = None) -> np.ndarray:
    """The named features of one frame, (len(names),) float64 in `names` order.

    Args:
        names: keys of `FEATURES`.
        image_bgr: uint8 (H, W, 3) BGR frame; may be None when no feature needs the pixels.
        boxes: the detector's output on the frame, required when `needs_detections(names)`.
        height: the frame's rows, when `image_bgr` is None (box heights are relative to it).
        threads: threads of the saliency map.

    Raises:
        DataError: a feature needs detections or the image and none was given.
    """
    names = check_names(names)
    if needs_detections(names) and boxes is None:
        raise DataError(f"features {', '.join(n for n in names if n != 'saliency_term')} need the frame's "
                        "detections (--detections FILE or --detector SPEC)")
    values: dict[str, float] = {}
    if not set(names) <= _IMAGE_FREE:
        if image_bgr is None:
            raise DataError("the saliency features need the frame's pixels")
        from dqi.quality.index import compute_dqi

        record = compute_dqi(image_bgr, boxes if boxes is not None else _NO_BOXES, None, mode="all",
                             threads=threads)
        values["saliency_term"], values["object_term_all"] = record.saliency_term, record.object_term
    if boxes is not None:
        values["mean_score"] = float(np.mean(boxes.scores)) if len(boxes) else 0.0
    if set(names) & set(DETECTION_SUMMARY):
        rows = image_bgr.shape[0] if image_bgr is not None else height
        if rows is None:
            raise DataError("the detection summary needs the frame's height (pass the image or height=)")
        values.update(detection_summary(boxes, rows))
    return np.array([values[name] for name in names], np.float64)


_NO_BOXES = Boxes(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), ())
