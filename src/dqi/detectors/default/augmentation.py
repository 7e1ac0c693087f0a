"""Training augmentation of the default detector: random scale and crop, flip, photometric jitter.

Every random number comes from the `rng` the caller passes (one per training step, seeded by (seed, step)),
so a resumed run draws exactly what an unbroken one would. Nothing here draws fog, darkness or blur: the
detector must get worse under those artifacts, which is what DQI measures.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_BOX_PX = 2.0  # boxes thinner than this carry no learnable signal at the model's strides
MIN_VISIBLE = 0.3  # a box cut by the crop is kept when at least this fraction of its area stays inside


@dataclass(frozen=True)
class ScaleCrop:
    """The geometry of one training batch: every image of the batch scaled by `scale`, then cropped.

    Attributes:
        scale: factor applied to the scene's pixels (0.5 turns a 1242x375 scene into 621x188).
        crop_width, crop_height: the largest window kept, pixels of the scaled image; a smaller
            scaled image is kept whole.
    """

    scale: float
    crop_width: int
    crop_height: int


def draw_scale(rng: np.random.Generator, low: float, high: float) -> float:
    """A scale factor, uniform in [low, high] (one per batch: equal sizes waste no padding)."""
    return float(low) if high <= low else float(rng.uniform(low, high))


def scale_and_crop(image: np.ndarray, boxes: np.ndarray, labels: np.ndarray, geometry: ScaleCrop,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resize `image` (H, W, 3) uint8 by `geometry.scale` and cut a random window of at most the crop size.

    Args:
        boxes: (N, 4) float32 xyxy pixels of `image`; labels: (N,) int64.
    Returns:
        (image, boxes, labels) of the window: boxes moved, clipped to it, and dropped when less than
        `MIN_VISIBLE` of their area or less than `MIN_BOX_PX` of a side is left.
    """
    import cv2

    height, width = image.shape[:2]
    new_w, new_h = max(round(width * geometry.scale), 1), max(round(height * geometry.scale), 1)
    if (new_w, new_h) != (width, height):
        # INTER_AREA averages when shrinking (what a renderer at the smaller size would show);
        # bilinear when enlarging.
        method = cv2.INTER_AREA if geometry.scale < 1 else cv2.INTER_LINEAR
        image = cv2.resize(image, (new_w, new_h), interpolation=method)
    boxes = boxes.astype(np.float32) * np.float32([new_w / width, new_h / height] * 2)
    crop_w, crop_h = min(geometry.crop_width, new_w), min(geometry.crop_height, new_h)
    x0 = int(rng.integers(0, new_w - crop_w + 1))
    y0 = int(rng.integers(0, new_h - crop_h + 1))
    image = image[y0:y0 + crop_h, x0:x0 + crop_w]
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    boxes = boxes - np.float32([x0, y0, x0, y0])
    clipped = np.clip(boxes, 0, np.float32([crop_w, crop_h, crop_w, crop_h]))
    w, h = clipped[:, 2] - clipped[:, 0], clipped[:, 3] - clipped[:, 1]
    keep = (w >= MIN_BOX_PX) & (h >= MIN_BOX_PX) & (w * h >= MIN_VISIBLE * np.maximum(area, 1e-6))
    return np.ascontiguousarray(image), clipped[keep].reshape(-1, 4), labels[keep]


def augment(image: np.ndarray, boxes: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal flip and photometric jitter (brightness, contrast, saturation, gamma, noise); BGR uint8."""
    out = image.astype(np.float32)
    if rng.random() < 0.5:
        out = out[:, ::-1]
        width = image.shape[1]
        boxes = boxes.copy()
        boxes[:, [0, 2]] = width - boxes[:, [2, 0]]
    gray = out.mean(axis=2, keepdims=True)
    out = gray + (out - gray) * rng.uniform(0.6, 1.4)  # saturation
    out = (out - out.mean()) * rng.uniform(0.7, 1.3) + out.mean()  # contrast
    out = out * rng.uniform(0.7, 1.3) + rng.uniform(-20, 20)  # brightness
    out = 255.0 * (np.clip(out, 0, 255) / 255.0) ** rng.uniform(0.7, 1.4)  # gamma
    if rng.random() < 0.3:
        out = out + rng.normal(0.0, rng.uniform(2, 8), out.shape)
    return np.clip(out, 0, 255).astype(np.uint8), boxes
