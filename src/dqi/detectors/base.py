"""The one interface every detector backend implements, and the checks and box helpers they share."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence

import numpy as np

from dqi._util.images import check_image
from dqi.errors import DataError
from dqi.types import Boxes, Frame

DEFAULT_SCORE_THRESHOLD = 0.25
DEFAULT_NMS_IOU = 0.5


class Detector(ABC):
    """A detector: BGR uint8 images in, `Boxes` (labels in the project vocabulary) out.

    Attributes:
        name: short human-readable name, e.g. "torchvision:fcos_resnet50_fpn".
        spec: the spec string it was created from.
        needs_images: False for backends that look results up by frame id (`file:`), so callers can
            skip decoding images.
        score_threshold, nms_iou: what the detector applies (nms_iou None: no NMS by the project).
    """

    name: str
    spec: str
    needs_images: bool = True
    score_threshold: float = DEFAULT_SCORE_THRESHOLD
    nms_iou: float | None = DEFAULT_NMS_IOU

    @abstractmethod
    def detect(self, images: Sequence[np.ndarray], frames: Sequence[Frame] | None = None) -> list[Boxes]:
        """Detect objects in each image.

        Args:
            images: BGR uint8 arrays (H, W, 3), as `cv2.imread` returns them.
            frames: the frames the images belong to; only backends with `needs_images = False` use them.
        Returns:
            one `Boxes` per image, xyxy pixels of that image.
        """

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.spec!r})"


def check_images(images: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Validate a batch of BGR uint8 (H, W, 3) images; DataError naming the index, shape and dtype."""
    if isinstance(images, np.ndarray):
        raise DataError("detect() takes a list of images, got one array; wrap it in a list")
    return [check_image(image, what=f"image {i}") for i, image in enumerate(images)]


def nms(xyxy: np.ndarray, scores: np.ndarray, iou: float) -> np.ndarray:
    """Greedy non-maximum suppression as torchvision.ops.nms: indices kept, by decreasing score.

    A box is dropped when its IoU with a kept, higher-scoring box is greater than `iou`.
    """
    from dqi.detectors.metrics import box_iou

    xyxy = np.asarray(xyxy, np.float32).reshape(-1, 4)
    order = np.argsort(-np.asarray(scores, np.float32), kind="stable")
    keep = []
    while order.size:
        best = order[0]
        keep.append(best)
        rest = order[1:]
        order = rest[box_iou(xyxy[best:best + 1], xyxy[rest])[0] <= iou]
    return np.asarray(keep, np.int64)


def batched_nms(xyxy: np.ndarray, scores: np.ndarray, classes: np.ndarray, iou: float) -> np.ndarray:
    """NMS within each class (boxes of different classes never suppress each other)."""
    xyxy = np.asarray(xyxy, np.float32).reshape(-1, 4)
    if len(xyxy) == 0:
        return np.zeros(0, np.int64)
    # Offsetting each class far apart is what torchvision and ultralytics do; same result, one pass.
    offset = (np.asarray(classes, np.float32) * (float(xyxy.max()) + 1.0))[:, None]
    return nms(xyxy + offset, scores, iou)


def suppress_across_classes(boxes: Boxes, iou: float) -> Boxes:
    """Class-agnostic NMS on one image's boxes: of boxes overlapping by IoU > `iou`, whatever their classes,
    only the highest-scoring stays (one label per object). Kept boxes stay in their original order."""
    if len(boxes) < 2:
        return boxes
    keep = np.sort(nms(boxes.xyxy, boxes.scores, iou))
    return Boxes(boxes.xyxy[keep], boxes.scores[keep], tuple(boxes.labels[i] for i in keep))


def make_boxes(xyxy: np.ndarray, scores: np.ndarray, names: Sequence[str | None], *,
               score_threshold: float, image_shape: tuple[int, ...] | None = None) -> Boxes:
    """The boxes a detector returns: every backend's output passes through here.

    Kept: score >= `score_threshold`, a class in the vocabulary (name not None) and, after clipping to
    the image (when `image_shape` (H, W, ...) is given), a width and a height above zero. A detector
    may return boxes wholly outside a tiny image, which clip to zero size; they cover no pixel, so
    they are dropped here rather than refused later by `dqi label`. NaN coordinates are dropped too.
    """
    xyxy = np.asarray(xyxy, np.float32).reshape(-1, 4)
    scores = np.asarray(scores, np.float32).reshape(-1)
    keep = np.array([name is not None for name in names], bool).reshape(-1) & (scores >= score_threshold)
    if image_shape is not None and len(xyxy):
        height, width = image_shape[:2]
        xyxy = np.clip(xyxy, 0, [width, height, width, height]).astype(np.float32)
    keep &= (xyxy[:, 2] - xyxy[:, 0] > 0) & (xyxy[:, 3] - xyxy[:, 1] > 0)
    return Boxes(xyxy[keep], scores[keep], tuple(name for name, k in zip(names, keep) if k))
