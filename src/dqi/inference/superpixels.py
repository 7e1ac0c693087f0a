"""SLIC superpixels and per-segment features for SPA-NET's superpixel branch (numpy only).

The paper segments each image with fast-slic (Kim et al.) into 500 segments and describes each
segment by the mean and standard deviation of its RGB values, its size and its centroid. fast-slic
is used when installed (its AVX2 class when the CPU has AVX2, one thread: its default thread count
is 10-20x slower on a small machine); otherwise OpenCV's `cv2.ximgproc` SLIC.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from dqi._util.images import check_image
from dqi.errors import DataError

__all__ = ["SegmentFeatures", "slic", "segment_features", "backend"]


@functools.cache
def _fast_slic_class():
    """The fast-slic class for this CPU, or None when fast-slic is not installed."""
    try:
        import fast_slic
    except ImportError:
        return None
    if _cpu_has_avx2():
        try:
            from fast_slic.avx2 import SlicAvx2

            return SlicAvx2
        except ImportError:  # built without the AVX2 kernel
            pass
    return fast_slic.Slic


def _cpu_has_avx2() -> bool:
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as cpuinfo:
            return any(line.startswith("flags") and " avx2" in line for line in cpuinfo)
    except OSError:  # not Linux: let fast-slic's import decide
        return True


def backend() -> str:
    """Which SLIC implementation `slic` uses here: "fast-slic/avx2", "fast-slic" or "cv2.ximgproc"."""
    cls = _fast_slic_class()
    if cls is None:
        return "cv2.ximgproc"
    return "fast-slic/avx2" if cls.__name__ == "SlicAvx2" else "fast-slic"


def slic(image_rgb: np.ndarray, n_segments: int, compactness: float = 10.0, *,
         use_fast_slic: bool | None = None) -> np.ndarray:
    """Segment an image into about `n_segments` SLIC superpixels.

    Args:
        image_rgb: uint8 (H, W, 3) RGB image.
        n_segments: wanted number of segments (fast-slic may merge small ones and give fewer,
            OpenCV's grid may give a few more).
        compactness: colour versus space weight (higher: squarer segments).
        use_fast_slic: None picks fast-slic when installed; False forces the cv2.ximgproc fallback;
            True requires fast-slic.

    Returns:
        int32 (H, W) labels, consecutive from 0 to K - 1 (every value in that range occurs).
    """
    check_image(image_rgb, color="RGB")
    if n_segments < 1:
        raise DataError(f"n_segments must be >= 1, got {n_segments}")
    cls = _fast_slic_class() if use_fast_slic is not False else None
    if use_fast_slic and cls is None:
        raise DataError("fast-slic is not installed: pip install cython==3.3.2 && "
                        "pip install --no-build-isolation fast-slic==0.4.0")
    if cls is not None:
        engine = cls(num_components=int(n_segments), compactness=float(compactness), num_threads=1)
        labels = engine.iterate(np.ascontiguousarray(image_rgb)).astype(np.int32, copy=False)
    else:
        labels = _slic_cv2(image_rgb, int(n_segments), float(compactness))
    return _consecutive(labels)


def _slic_cv2(image_rgb: np.ndarray, n_segments: int, compactness: float) -> np.ndarray:
    import cv2

    from dqi._util.opencv import require_contrib

    ximgproc = require_contrib("ximgproc")
    height, width = image_rgb.shape[:2]
    region = max(1, int(round(np.sqrt(height * width / n_segments))))
    lab = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2LAB)
    engine = ximgproc.createSuperpixelSLIC(lab, algorithm=ximgproc.SLIC, region_size=region, ruler=compactness)
    engine.iterate(10)
    engine.enforceLabelConnectivity(25)
    return engine.getLabels().astype(np.int32, copy=False)


def _consecutive(labels: np.ndarray) -> np.ndarray:
    """Relabel so that the labels present are exactly 0..K-1, keeping their order."""
    present = np.bincount(labels.ravel()) > 0
    if present.all():
        return labels
    lookup = (np.cumsum(present) - 1).astype(np.int32)
    return lookup[labels]


@dataclass(frozen=True)
class SegmentFeatures:
    """Per-segment descriptors, padded or truncated to `max_segments` rows (N below).

    Attributes:
        features: float32 (N, 6): mean R, G, B then standard deviation R, G, B, in [0, 1].
        size: float32 (N,): pixel count of each segment (0 for padding).
        centroid: float32 (N, 2): centroid x / width and y / height, pixel centres, in (0, 1).
        mask: bool (N,): True for real segments, False for padding.
        mean_image: float32 (H, W, 3) in [0, 1]: each pixel replaced by its segment's mean colour
            (all segments, also those dropped by truncation); None when not asked for.
        n_segments: number of segments in the labelling before padding/truncation.
        centroid_px: float64 (N, 2): mean column and row index of each segment's pixels (0 for
            padding), unrounded, for the released code's integer pixel-coordinate encoding.
    """

    features: np.ndarray
    size: np.ndarray
    centroid: np.ndarray
    mask: np.ndarray
    mean_image: np.ndarray
    n_segments: int
    centroid_px: np.ndarray | None = None


@functools.lru_cache(maxsize=8)
def _pixel_coordinates(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Column and row index of every pixel in raster order, float64 (H*W,) each (cached per size)."""
    cols = np.tile(np.arange(width, dtype=np.float64), height)
    rows = np.repeat(np.arange(height, dtype=np.float64), width)
    cols.flags.writeable = rows.flags.writeable = False
    return cols, rows


_POWERS = np.stack([np.arange(256.0), np.arange(256.0) ** 2], axis=1)  # 256 x 2: v, v^2


def segment_features(image_rgb: np.ndarray, labels: np.ndarray, max_segments: int, *,
                     with_mean_image: bool = True) -> SegmentFeatures:
    """Mean/std colour, size and centroid of every segment, vectorised with np.bincount.

    Segments are kept in label order (SLIC numbers them in raster order of their seeds). When there
    are more than `max_segments`, the smallest ones are dropped; when fewer, rows are zero-padded
    and masked out.

    Args:
        image_rgb: uint8 (H, W, 3) RGB image.
        labels: integer (H, W) labels with values 0..K-1 (as `slic` returns).
        max_segments: N, the number of rows of the result.
        with_mean_image: also build the (H, W, 3) mean-colour image (else `mean_image` is None).

    Returns:
        SegmentFeatures with (N, ...) arrays and the (H, W, 3) mean-colour image.
    """
    check_image(image_rgb, color="RGB")
    height, width = image_rgb.shape[:2]
    if labels.shape != (height, width) or not np.issubdtype(labels.dtype, np.integer):
        raise DataError(f"labels of shape {labels.shape} dtype {labels.dtype} do not fit an image of "
                        f"shape {image_rgb.shape}")
    if labels.min() < 0:
        raise DataError(f"labels must be >= 0, got minimum {labels.min()}")
    flat = labels.ravel()
    count = np.bincount(flat)
    k = count.size
    if k > 1 << 16:  # the (K, 256) histograms below would not fit comfortably in memory
        raise DataError(f"labels go up to {k - 1}: at most 65536 segments are supported")
    safe = np.maximum(count, 1).astype(np.float64)
    pixels = image_rgb.reshape(-1, 3)
    mean = np.empty((k, 3))
    std = np.empty((k, 3))
    base = flat.astype(np.int64) * 256
    for channel in range(3):  # three channels, not a per-segment loop
        # a (K, 256) histogram of each segment's values: sums of v and v^2 exactly, and an
        # unweighted bincount is about twice as fast as two weighted ones
        histogram = np.bincount(base + pixels[:, channel], minlength=k * 256).reshape(k, 256)
        sums = histogram @ _POWERS  # K x 2: sum v, sum v^2 in [0, 255] units
        mean[:, channel] = sums[:, 0] / safe
        std[:, channel] = np.sqrt(np.maximum(sums[:, 1] / safe - mean[:, channel] ** 2, 0.0))
    mean /= 255.0
    std /= 255.0
    cols, rows = _pixel_coordinates(height, width)
    mean_col = np.bincount(flat, weights=cols, minlength=k) / safe
    mean_row = np.bincount(flat, weights=rows, minlength=k) / safe
    cx = (mean_col + 0.5) / width
    cy = (mean_row + 0.5) / height
    mean_image = None
    if with_mean_image:
        mean_image = np.take(mean.astype(np.float32), flat, axis=0).reshape(height, width, 3)

    keep = np.arange(k)
    if k > max_segments:  # drop the smallest, keep label order
        keep = np.sort(np.argsort(-count, kind="stable")[:max_segments])
    n = keep.size
    features = np.zeros((max_segments, 6), np.float32)
    features[:n, :3] = mean[keep]
    features[:n, 3:] = std[keep]
    size = np.zeros(max_segments, np.float32)
    size[:n] = count[keep]
    centroid = np.zeros((max_segments, 2), np.float32)
    centroid[:n, 0] = cx[keep]
    centroid[:n, 1] = cy[keep]
    centroid_px = np.zeros((max_segments, 2))
    centroid_px[:n, 0] = mean_col[keep]
    centroid_px[:n, 1] = mean_row[keep]
    mask = np.zeros(max_segments, bool)
    mask[:n] = count[keep] > 0
    return SegmentFeatures(features, size, centroid, mask, mean_image, int((count > 0).sum()), centroid_px)
