"""Temporal evidence of a failing detector: what a tracker over its boxes says about the frame. Torch-free.

A frame's boxes alone cannot show what the detector missed; the frames before can. An object that a
track says is still in view but that no box holds any more, tracks that end, start or come back (flicker),
a jump in the count or the scores, boxes that do not line up with the previous frame's: each is a sign of
a miss (Ramanagopal et al., RA-L 2018: missed objects found from temporal inconsistency on KITTI tracking;
Maag et al. 2021). Everything here reads the current and past frames only (causal), so it runs online:

    temporal = TemporalFeatures()                        # TemporalConfig: window, tracker settings
    row = temporal.update(boxes, width, height, t)       # (len(TEMPORAL_FEATURES),) float64
    rows = sequence_features(frames)                     # a whole sequence: (T, F), for fitting and scoring

The tracker is ByteTrack (`dqi.monitor.tracking`, the optional extra `dqi[track]`).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from dqi.errors import DataError
from dqi.monitor.tracking import ByteTracker, Tracks
from dqi.types import Boxes

__all__ = ["TEMPORAL_FEATURES", "TemporalConfig", "TemporalFeatures", "sequence_features", "matched_iou"]

# one line each; "in view": at least `in_view` of the predicted box's area lies inside the image
TEMPORAL_FEATURES: dict[str, str] = {
    "lost_in_view": "tracks kept by the tracker but matched by no box this frame, predicted in view",
    "lost_share": "lost_in_view / (boxes held by a track + lost_in_view); 0 with neither",
    "lost_new": "tracks with a box in the previous frame and none in this one, predicted in view",
    "lost_window": "mean of lost_in_view over the window",
    "births": "tracks whose first box is in this frame",
    "births_window": "births summed over the window",
    "deaths": "tracks with a box in the previous frame and none in this one, in view or not",
    "deaths_window": "deaths summed over the window",
    "flicker": "tracks with a box in this frame, none in the previous one, and one before (they came back)",
    "flicker_window": "flicker summed over the window",
    "untracked_share": "share of this frame's boxes that no confirmed track holds; 0 with no box",
    "track_age": "mean age of the tracks holding this frame's boxes, frames since their first box + 1, at most "
                 "the window's frames; 0 with none",
    "count_change": "boxes in this frame minus their mean over the window's earlier frames; 0 on the first frame",
    "score_change": "mean score of this frame minus its mean over the window's earlier frames (0 for a frame "
                    "without boxes); 0 on the first frame",
    "prev_iou": "mean IoU of this frame's boxes matched one to one with the previous frame's (IoU >= "
                "match_iou); 0 with no pair or on the first frame, 1 when both frames are empty",
    "prev_matched": "2 x matched pairs / (boxes in this frame + in the previous one); 0 on the first frame, 1 "
                    "when both are empty",
}
_NAMES = tuple(TEMPORAL_FEATURES)


@dataclass(frozen=True)
class TemporalConfig:
    """Settings of the temporal features.

    Attributes:
        window_s: the window, seconds: the frames whose timestamps lie in (t - window_s, t].
        lost_frames: frames the tracker keeps a track that no box matches (ByteTrack's buffer).
        activation: ByteTrack's score for its first association round (`dqi.monitor.tracking.ByteTracker`).
        matching: ByteTrack's first-round matching threshold on 1 - IoU x score.
        in_view: share of a predicted box's area inside the image from which it counts as in view.
        match_iou: IoU from which a box and one of the previous frame's are a pair (`prev_iou`).
    """

    window_s: float = 1.0
    lost_frames: int = 10
    activation: float = 0.25
    matching: float = 0.8
    in_view: float = 0.5
    match_iou: float = 0.3

    def __post_init__(self) -> None:
        if not (math.isfinite(self.window_s) and self.window_s > 0):
            raise ValueError(f"window_s must be > 0 seconds, got {self.window_s}")
        if not 0.0 < self.in_view <= 1.0 or not 0.0 < self.match_iou <= 1.0:
            raise ValueError(f"in_view and match_iou must be in (0, 1], got {self.in_view}, {self.match_iou}")


@dataclass
class _Past:
    """What the window keeps of one earlier frame."""

    timestamp: float
    count: int
    mean_score: float
    lost_in_view: int
    births: int
    deaths: int
    flicker: int


class TemporalFeatures:
    """Per-frame temporal features of one stream, updated frame by frame from its past only.

    Args:
        config: a `TemporalConfig`; keyword arguments override its fields.

    Attributes:
        names: the feature names, the order of `update`'s row (`TEMPORAL_FEATURES`).
        last: the features of the last frame by name (empty before the first).
        last_tracks: the tracker's `Tracks` of the last frame (None before the first).
    """

    names = _NAMES

    def __init__(self, config: TemporalConfig | None = None, **overrides) -> None:
        base = config.__dict__ if config is not None else {}
        self.config = TemporalConfig(**{**base, **overrides})
        self._tracker = ByteTracker(lost_frames=self.config.lost_frames, activation=self.config.activation,
                                    matching=self.config.matching)
        self.reset()

    def reset(self) -> None:
        """Start a new stream: no past frames, no tracks."""
        self._tracker.reset()
        self._window: deque[_Past] = deque()
        self._previous: Boxes | None = None
        self._previous_ids: set[int] = set()
        self._first_seen: dict[int, int] = {}  # track id -> frame of its first box
        self._frame = -1
        self._time: float | None = None
        self.last: dict[str, float] = {}
        self.last_tracks: Tracks | None = None

    def update(self, boxes: Boxes, width: int, height: int, timestamp: float) -> np.ndarray:
        """The features of the next frame of the stream: (len(names),) float64 in `names` order.

        Args:
            boxes: the detector's boxes of the frame, pixels.
            width, height: the frame's size, pixels.
            timestamp: seconds; not earlier than the previous frame's.

        Raises:
            DataError: a non-finite timestamp, or one earlier than the previous frame's.
        """
        timestamp = float(timestamp)
        if not math.isfinite(timestamp) or (self._time is not None and timestamp < self._time):
            raise DataError(f"frame timestamps must be finite and non-decreasing; got {timestamp} after {self._time}")
        if width < 1 or height < 1:
            raise DataError(f"the frame size must be positive, got {width}x{height}")
        self._frame += 1
        self._time = timestamp
        cfg = self.config
        while self._window and self._window[0].timestamp <= timestamp - cfg.window_s + 1e-9:
            self._window.popleft()
        window_frames = len(self._window) + 1

        tracks = self._tracker.update(boxes)
        ids = {int(i) for i in tracks.ids if i >= 0}
        in_view = _in_view(tracks.lost_xyxy, width, height, cfg.in_view)
        lost_in_view = int(in_view.sum())
        lost_view_ids = {int(i) for i in tracks.lost_ids[in_view]}
        ended = self._previous_ids - ids
        births = [i for i in ids if i not in self._first_seen]
        flicker = sum(1 for i in ids - self._previous_ids if i in self._first_seen)
        for i in births:
            self._first_seen[i] = self._frame
        held = int((tracks.ids >= 0).sum())
        count, mean_score = len(boxes), float(np.mean(boxes.scores)) if len(boxes) else 0.0
        ages = [min(window_frames, self._frame - self._first_seen[int(i)] + 1) for i in tracks.ids if i >= 0]
        pairs, iou = matched_iou(boxes.xyxy, self._previous.xyxy if self._previous is not None else None,
                                 cfg.match_iou)
        before = len(self._previous) if self._previous is not None else 0

        now = _Past(timestamp, count, mean_score, lost_in_view, len(births), len(ended), flicker)
        earlier = list(self._window)
        values = {
            "lost_in_view": float(lost_in_view),
            "lost_share": lost_in_view / (held + lost_in_view) if held + lost_in_view else 0.0,
            "lost_new": float(len(ended & lost_view_ids)),
            "lost_window": float(np.mean([p.lost_in_view for p in (*earlier, now)])),
            "births": float(len(births)),
            "births_window": float(sum(p.births for p in (*earlier, now))),
            "deaths": float(len(ended)),
            "deaths_window": float(sum(p.deaths for p in (*earlier, now))),
            "flicker": float(flicker),
            "flicker_window": float(sum(p.flicker for p in (*earlier, now))),
            "untracked_share": (count - held) / count if count else 0.0,
            "track_age": float(np.mean(ages)) if ages else 0.0,
            "count_change": count - float(np.mean([p.count for p in earlier])) if earlier else 0.0,
            "score_change": mean_score - float(np.mean([p.mean_score for p in earlier])) if earlier else 0.0,
            "prev_iou": iou,
            "prev_matched": 2.0 * pairs / (count + before) if count + before else 0.0,
        }
        if self._previous is not None and count + before == 0:
            values["prev_iou"] = values["prev_matched"] = 1.0  # two empty frames agree
        self._window.append(now)
        self._previous, self._previous_ids = boxes, ids
        self.last, self.last_tracks = values, tracks
        return np.array([values[name] for name in _NAMES], np.float64)


def sequence_features(frames: Iterable[tuple[Boxes, int, int, float]], config: TemporalConfig | None = None,
                      **overrides) -> np.ndarray:
    """The temporal features of every frame of one sequence, in order: (T, len(TEMPORAL_FEATURES)) float64.

    Args:
        frames: (boxes, width, height, timestamp) per frame, in stream order; row t reads frames 0..t only.
        config, overrides: as `TemporalFeatures`.
    """
    temporal = TemporalFeatures(config, **overrides)
    rows = [temporal.update(boxes, width, height, timestamp) for boxes, width, height, timestamp in frames]
    return np.array(rows, np.float64).reshape(len(rows), len(_NAMES))


def matched_iou(current: np.ndarray, previous: np.ndarray | None, min_iou: float) -> tuple[int, float]:
    """(pairs, mean IoU of the pairs) of two frames' (N, 4) / (M, 4) boxes matched one to one for the largest
    total IoU, counting pairs with IoU >= min_iou; (0, 0.0) without a pair."""
    from scipy.optimize import linear_sum_assignment

    if previous is None or len(current) == 0 or len(previous) == 0:
        return 0, 0.0
    from dqi.detectors.metrics import box_iou

    overlap = box_iou(current, previous)
    rows, cols = linear_sum_assignment(overlap, maximize=True)
    kept = overlap[rows, cols]
    kept = kept[kept >= min_iou]
    return int(kept.size), float(kept.mean()) if kept.size else 0.0


def _in_view(xyxy: np.ndarray, width: int, height: int, share: float) -> np.ndarray:
    """(M,) bool: at least `share` of each (M, 4) box's area lies inside the width x height image."""
    if len(xyxy) == 0:
        return np.zeros(0, bool)
    xyxy = np.asarray(xyxy, np.float64)
    area = np.clip(xyxy[:, 2] - xyxy[:, 0], 0, None) * np.clip(xyxy[:, 3] - xyxy[:, 1], 0, None)
    inside = (np.clip(np.minimum(xyxy[:, 2], width) - np.maximum(xyxy[:, 0], 0), 0, None)
              * np.clip(np.minimum(xyxy[:, 3], height) - np.maximum(xyxy[:, 1], 0), 0, None))
    return (area > 0) & (inside >= share * area)
