"""Fine-grained saliency (Montabone & Soto 2010), bit for bit as OpenCV's StaticSaliencyFineGrained computes it.

OpenCV loops over every pixel in C++ at each of six scales; here each step is a whole-array numpy
operation on blocks of rows that fit in cache, spread over threads. The float32 steps follow OpenCV's
order of operations exactly, because the integral image is float32 and loses precision on large images:
a different order (or a float64 integral) changes the result. See docs/saliency.md.

Algorithm (OpenCV contrib, `modules/saliency/src/staticSaliencyFineGrained.cpp`):
  1. gray = BGR2GRAY(image), blurred twice by a 3x3 Gaussian; I = float32 integral image of gray.
  2. For n in (12, 24, 48, 28, 56, 112): the box [x-n+1, x+n] x [y-n+1, y+n], clipped to the image,
     has sum S = ((I[P2] + I[P1]) - I[P2y, P1x]) - I[P1y, P2x] (float32, in that order); the surround
     mean is v = (S - g) / (area - 1); on = trunc(g - v) where positive, off = trunc(v - g) where positive.
  3. On and off are summed over the scales (uint16), each sum scaled by 255 / its own maximum and
     truncated to uint8; the map is uint8(255 * (on + off) / max(on, off)) / 255 as float32.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache

import cv2
import numpy as np

from dqi._util.images import check_image
from dqi._util.opencv import require_contrib

NEIGHBOURHOODS = (12, 24, 48, 28, 56, 112)
_PAD = max(NEIGHBOURHOODS)  # edge padding of the integral image turns OpenCV's clipped corners into slices
_BLOCK_PIXELS = 40_000  # rows per block: about 160 kB per float32 buffer, so a block's work stays in L2
_MIN_PIXELS_PER_THREAD = 60_000

_pool_lock = threading.Lock()
_pool_owner: tuple[int, ThreadPoolExecutor] | None = None  # (pid, pool): a forked child makes its own


def _as_gray_or_bgr(image: np.ndarray) -> np.ndarray:
    """Validate an image and return it as contiguous (H, W) gray or (H, W, 3) BGR uint8."""
    image = check_image(image, channels=(1, 3, 4), what="fine_grained image")
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_BGRA2BGR)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    return np.ascontiguousarray(image)


def _smoothed_gray(image: np.ndarray) -> np.ndarray:
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    gray = cv2.GaussianBlur(gray, (3, 3), 0, 0)
    return cv2.GaussianBlur(gray, (3, 3), 0, 0)


def _box_widths(length: int, n: int) -> np.ndarray:
    """Width of OpenCV's clipped box [i-n+1, i+n] along one axis of `length` pixels, as float32."""
    i = np.arange(length)
    return (np.minimum(i + n + 1, length) - np.maximum(i - n + 1, 0)).astype(np.float32)


def _scale_sums(padded: np.ndarray, gray: np.ndarray, scales: tuple[_Scale, ...], sums: np.ndarray,
                y0: int, y1: int) -> tuple[int, int]:
    """On and off sums over the six scales for rows [y0, y1), written to sums[y0:y1, :, 0] and [..., 1].

    The float32 steps are OpenCV's getMean and getIntensityScaled, in the same order. With t = g - v,
    OpenCV's on is trunc(t) where t > 0 and its off is trunc(-t) where -t > 0, so both come from one
    truncated t: summed over scales, sum(|t|) and sum(t) give on = (|t| + t) / 2 and off = (|t| - t) / 2.

    Returns:
        The largest on sum and the largest off sum over these rows.
    """
    rows, width = y1 - y0, gray.shape[1]
    g = gray[y0:y1].astype(np.float32)
    value = np.empty((rows, width), np.float32)
    den = np.empty((rows, width), np.float32)
    signed = np.zeros((rows, width), np.int16)
    absolute = np.zeros((rows, width), np.int16)
    for scale in scales:
        lo, hi = _PAD - scale.n + 1, _PAD + scale.n + 1  # padded index of P1 = i-n+1 and P2 = i+n+1 at i = 0
        r1, r2 = padded[lo + y0:lo + y1], padded[hi + y0:hi + y1]
        np.add(r2[:, hi:hi + width], r1[:, lo:lo + width], out=value)
        np.subtract(value, r2[:, lo:lo + width], out=value)
        np.subtract(value, r1[:, hi:hi + width], out=value)
        np.subtract(value, g, out=value)
        if scale.inner_rows[0] <= y0 and y1 <= scale.inner_rows[1]:
            np.divide(value, scale.inner_den[:rows], out=value)
        else:
            np.multiply.outer(scale.box_h[y0:y1], scale.box_w, out=den)  # exact: areas are small integers
            np.subtract(den, 1, out=den)
            np.divide(value, den, out=value)
        np.subtract(g, value, out=value)
        trunc = value.astype(np.int16)  # float to int truncates toward zero, like OpenCV's (uchar)
        np.add(signed, trunc, out=signed)
        np.abs(trunc, out=trunc)
        np.add(absolute, trunc, out=absolute)
    on, off = sums[y0:y1, :, 0], sums[y0:y1, :, 1]
    np.add(absolute, signed, out=on)
    np.right_shift(on, 1, out=on)
    np.subtract(absolute, signed, out=off)
    np.right_shift(off, 1, out=off)
    return int(on.max()), int(off.max())


class _Scale:
    """Box geometry of one neighbourhood n on an (H, W) image, shared by all row blocks."""

    def __init__(self, n: int, height: int, width: int, block_rows: int) -> None:
        self.n = n
        self.box_w = _box_widths(width, n)
        self.box_h = _box_widths(height, n)
        # Rows whose box is not clipped vertically all have height 2n: their divisor is one row, tiled.
        self.inner_rows = (n - 1, height - n)
        self.inner_den = np.tile(np.float32(2 * n) * self.box_w - np.float32(1), (block_rows, 1))
        for array in (self.box_w, self.box_h, self.inner_den):
            array.flags.writeable = False


@lru_cache(maxsize=8)
def _scales(height: int, width: int, block_rows: int) -> tuple[_Scale, ...]:
    """The six scales' geometry, cached: frames of a dataset or a video mostly share one size."""
    return tuple(_Scale(n, height, width, block_rows) for n in NEIGHBOURHOODS)


def _normalising_table(maximum: int) -> np.ndarray:
    """uint8(255. * float32(s / float32(maximum))) for s in [0, maximum], as OpenCV's mixScales casts it."""
    if maximum == 0:  # OpenCV divides 0 by 0 here; its NaN converts to 0 on x86
        return np.zeros(1, np.uint8)
    ratio = np.arange(maximum + 1, dtype=np.float32) / np.float32(maximum)
    return np.floor(255.0 * ratio.astype(np.float64)).astype(np.uint8)


def _to_float_table() -> np.ndarray:
    """OpenCV's final convertTo(CV_32F, 1.0f / 255.0f): a float32 product, one value per uint8."""
    return np.arange(256, dtype=np.float32) * np.float32(1.0 / 255.0)


def _pool() -> ThreadPoolExecutor:
    """One pool per process, created on first use. A child forked by a process pool inherits the
    parent's pool object but not its threads, so it would wait forever on it: it makes a new one."""
    global _pool_owner
    with _pool_lock:
        if _pool_owner is None or _pool_owner[0] != os.getpid():
            _pool_owner = (os.getpid(), ThreadPoolExecutor(os.cpu_count() or 1, thread_name_prefix="dqi-saliency"))
        return _pool_owner[1]


def fine_grained(image: np.ndarray, *, exact: bool = True, threads: int | None = None) -> np.ndarray:
    """Fine-grained saliency map, equal bit for bit to OpenCV's StaticSaliencyFineGrained.

    Args:
        image: uint8 (H, W, 3) BGR as `cv2.imread` returns it, (H, W) or (H, W, 1) gray, or (H, W, 4)
            BGRA (its alpha is dropped; OpenCV itself returns garbage for it).
        exact: True reproduces OpenCV, including its final 8-bit cast that does not saturate: where the
            normalised on and off maps add up past 255 the value wraps around (256 -> 0, 300 -> 44), so
            a few of the most salient pixels come out dark. False saturates them at 1.0 instead.
        threads: threads to use, at least 1 (default: the CPU count; small images use fewer).
            Pass 1 inside a process pool.

    Returns:
        float32 (H, W) in [0, 1]. Images whose smoothed gray is constant, and 1x1 ones, give zeros
        (OpenCV divides 0 by 0 there, or returns float32 rounding noise on large constant images).

    Raises:
        DataError: not a numpy array, the dtype is not uint8, the channel count is not 1, 3 or 4, or the
            image is empty (`dqi._util.images.check_image`).
        ValueError: threads is not a positive integer.
    """
    if threads is None:
        threads = os.cpu_count() or 1
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
        raise ValueError(f"fine_grained needs threads >= 1, got {threads!r}")
    image = _as_gray_or_bgr(image)
    height, width = image.shape[:2]
    gray = _smoothed_gray(image)
    if height * width == 1 or gray.min() == gray.max():
        return np.zeros((height, width), np.float32)
    integral = cv2.integral(gray, sdepth=cv2.CV_32F)
    padded = cv2.copyMakeBorder(integral, _PAD, _PAD, _PAD, _PAD, cv2.BORDER_REPLICATE)
    block_rows = max(1, _BLOCK_PIXELS // width)
    blocks = [(y, min(y + block_rows, height)) for y in range(0, height, block_rows)]
    scales = _scales(height, width, block_rows)
    sums = np.empty((height, width, 2), np.int16)  # on, off: also the (x, y) map that cv2.remap reads

    def work(group: list[tuple[int, int]]) -> list[tuple[int, int]]:
        return [_scale_sums(padded, gray, scales, sums, y0, y1) for y0, y1 in group]

    threads = max(1, min(int(threads), height * width // _MIN_PIXELS_PER_THREAD, len(blocks)))
    groups = [blocks[i::threads] for i in range(threads)]  # interleaved, so border and inner rows mix
    others = [_pool().submit(work, group) for group in groups[1:]]
    maxima = work(groups[0]) + [m for future in others for m in future.result()]
    on_table = _normalising_table(max(m[0] for m in maxima))
    off_table = _normalising_table(max(m[1] for m in maxima))
    # mixOnOff divides by max(on, off), which is 255 whenever either sum is nonzero: the identity on the
    # integer on + off, so its unsaturated uint8 cast is uint8 addition, which wraps.
    if exact:
        table = np.add.outer(off_table, on_table)
    else:
        table = np.minimum(np.add.outer(off_table.astype(np.int16), on_table), 255).astype(np.uint8)
    # A lookup of table[off, on] for every pixel: cv2.remap with an integer map does it on all cores.
    total = cv2.remap(table, sums, None, cv2.INTER_NEAREST)
    return cv2.LUT(total, _to_float_table())


def reference(image: np.ndarray) -> np.ndarray:
    """OpenCV's own StaticSaliencyFineGrained map, after the same input checks: float32 (H, W) in [0, 1]."""
    image = _as_gray_or_bgr(image)
    ok, saliency_map = require_contrib("saliency").StaticSaliencyFineGrained_create().computeSaliency(image)
    if not ok:
        raise RuntimeError("OpenCV StaticSaliencyFineGrained failed")
    return np.asarray(saliency_map, dtype=np.float32)
