"""Fine-grained saliency (Montabone & Soto 2010), as OpenCV's StaticSaliencyFineGrained computes it.

PLACEHOLDER until the exact vectorised port lands: validates input as specified and calls OpenCV.
"""

from __future__ import annotations

import numpy as np

from dqi._cv2 import require_contrib


def _as_gray_or_bgr(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"fine_grained needs a uint8 image, got dtype {image.dtype} and shape {image.shape}")
    if image.ndim == 3 and image.shape[2] == 4:
        import cv2

        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (1, 3))):
        raise ValueError(f"fine_grained needs a (H, W) gray or (H, W, 3) BGR image, got shape {image.shape} "
                         f"and dtype {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.size == 0:
        raise ValueError(f"fine_grained got an empty image of shape {image.shape}")
    return np.ascontiguousarray(image)


def fine_grained(image: np.ndarray) -> np.ndarray:
    """Saliency map of a BGR (H, W, 3) or gray (H, W) uint8 image: float32 (H, W) in [0, 1]."""
    return reference(image)


def reference(image: np.ndarray) -> np.ndarray:
    """OpenCV's own StaticSaliencyFineGrained map, after the same input checks."""
    image = _as_gray_or_bgr(image)
    ok, saliency_map = require_contrib("saliency").StaticSaliencyFineGrained_create().computeSaliency(image)
    if not ok:
        raise RuntimeError("OpenCV StaticSaliencyFineGrained failed")
    return np.nan_to_num(saliency_map.astype(np.float32), nan=0.0)
