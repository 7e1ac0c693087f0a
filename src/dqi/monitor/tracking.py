"""A multi-object tracker over the detector's boxes: supervision's ByteTrack behind `Boxes`. Torch-free.

    tracker = ByteTracker(lost_frames=10)
    tracks = tracker.update(boxes)     # boxes: dqi.types.Boxes of one frame
    tracks.ids                         # (N,) the track id of each box, -1 where no confirmed track holds it
    tracks.lost_xyxy                   # (M, 4) where the tracks missed this frame are predicted to be

ByteTrack (Zhang et al., ECCV 2022) associates boxes to Kalman-predicted tracks by IoU, high scores first,
then the low ones (0.1 up to `activation`) to the tracks still unmatched; a new track is confirmed on its
second frame; a track missed for more than `lost_frames` frames is dropped, and one found again before that
keeps its id. It comes from the optional extra `pip install 'dqi[track]'` (supervision, MIT), imported only
here: supervision 0.30.3 is its last release with ByteTrack (0.31 moved it to the `trackers` package, which
requires opencv-python, the wheel that hides cv2.saliency). The tracker is class-agnostic: labels ride along.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from dqi.types import Boxes

__all__ = ["INSTALL_HINT", "ByteTracker", "Tracks", "import_supervision"]

INSTALL_HINT = "the tracker needs the optional extra: pip install 'dqi[track]' (supervision==0.30.3, MIT)"


def import_supervision():
    """The supervision module; ImportError naming the extra when it is not installed."""
    try:
        import supervision
        from supervision.tracker.byte_tracker.core import ByteTrack  # noqa: F401  (gone from supervision 0.31)
    except ImportError as error:
        raise ImportError(INSTALL_HINT) from error
    return supervision


@dataclass(frozen=True)
class Tracks:
    """The tracker's view of one frame.

    Attributes:
        boxes: the frame's boxes as given.
        ids: (N,) int64, the track id of each box; -1 where no confirmed track holds it (a track's first
            frame, or a box the tracker left out).
        lost_ids: (M,) int64, the tracks the tracker keeps although no box matched them this frame.
        lost_xyxy: (M, 4) float32, pixels, where each lost track is predicted to be in this frame.
    """

    boxes: Boxes
    ids: np.ndarray
    lost_ids: np.ndarray
    lost_xyxy: np.ndarray


class ByteTracker:
    """supervision's ByteTrack fed `Boxes` frame by frame.

    Args:
        lost_frames: frames a track missed in a row is kept (predicted) before it is dropped.
        activation: score from which a box is associated in ByteTrack's first round; a new track needs
            `activation + 0.1`.
        matching: ByteTrack's first-round threshold on 1 - IoU x score (higher: looser matches).

    Raises:
        ImportError naming the extra when supervision is not installed.
    """

    def __init__(self, *, lost_frames: int = 10, activation: float = 0.25, matching: float = 0.8) -> None:
        if lost_frames < 0:
            raise ValueError(f"lost_frames must be >= 0, got {lost_frames}")
        if not 0.0 < activation < 1.0 or not 0.0 < matching <= 1.0:
            raise ValueError(f"activation must be in (0, 1) and matching in (0, 1], got {activation}, {matching}")
        self._supervision = import_supervision()
        self.lost_frames = int(lost_frames)
        self._settings = {"track_activation_threshold": float(activation), "minimum_matching_threshold":
                          float(matching), "lost_track_buffer": self.lost_frames, "frame_rate": 30.0}
        self.reset()

    def reset(self) -> None:
        """Forget every track (a new stream)."""
        with warnings.catch_warnings():
            # deprecated in supervision in favour of the `trackers` package (see the module docstring)
            warnings.filterwarnings("ignore", message=r"The `ByteTrack` was deprecated", category=FutureWarning)
            # ByteTrack keeps a track int(frame_rate / 30 * lost_track_buffer) frames: at 30, exactly lost_frames
            self._tracker = self._supervision.ByteTrack(**self._settings)

    def update(self, boxes: Boxes) -> Tracks:
        """Associate one frame's boxes with the tracks; returns their ids and the tracks this frame missed."""
        n = len(boxes)
        detections = self._supervision.Detections(
            xyxy=np.asarray(boxes.xyxy, np.float64).reshape(n, 4), confidence=np.asarray(boxes.scores, np.float64),
            class_id=np.zeros(n, int), data={"index": np.arange(n)})
        tracked = self._tracker.update_with_detections(detections)
        ids = np.full(n, -1, np.int64)
        if len(tracked):
            ids[np.asarray(tracked.data["index"], int)] = np.asarray(tracked.tracker_id, np.int64)
        # the tracks kept though unmatched; their Kalman state was predicted to this frame in the update. A track
        # dropped this frame stays in `lost_tracks` until the next update, marked Removed: left out here
        lost = [track for track in self._tracker.lost_tracks
                if track.state.name == "Lost" and track.external_track_id >= 0]
        lost_ids = np.array([track.external_track_id for track in lost], np.int64)
        lost_xyxy = np.array([track.tlbr for track in lost], np.float32).reshape(len(lost), 4)
        return Tracks(boxes, ids, lost_ids, lost_xyxy)
