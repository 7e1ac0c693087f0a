"""Model inputs from one image (numpy only): shared by training (torch) and `dqi.inference.runtime` (onnxruntime).

`preprocess(image_rgb, config)` gives a dict of arrays; a batch is these stacked on a new axis 0.
Keys (N = config.n_superpixels, S = config.image_size, C = 6 when config.superpixel_image else 3):

- "pixels": float32 (C, S, S), the resized image normalised by mean/std; with `superpixel_image`
  channels 3-5 are the mean-colour image (each pixel its superpixel's mean), normalised the same way;
  with `contrast` the last channel is the centre-surround contrast map (`contrast_map`); C = 3 + 3
  `superpixel_image` + `contrast`.
- only when N > 0:
  - "sp_features": float32 (N, 6), per-segment RGB mean and std in [0, 1];
  - "sp_size": float32 (N,) segment size relative to the mean segment size (pixels / (h*w/N), h x w
    the image SLIC runs on: see `superpixels_at`), or
    int64 (N,) bin index in [0, size_bins) when `size_bins` > 0, or
    int64 (N,) pixel count in the `native_frame` W x H, in [0, W*H), when it is set;
  - "sp_pos": float32 (N, 2) centroid x/w, y/h in (0, 1), or int64 (N, 2) bin indices in
    [0, position_bins) when `position_bins` > 0, or int64 (N, 2) centroid pixel column in [0, W)
    and row in [0, H) of the `native_frame` when it is set;
  - "sp_mask": bool (N,), True for real segments (padding rows are zero and False).

SLIC and the segment features run on the resized S x S image (`superpixels_at="input"`, optionally
shrunk to `superpixel_size`) or on the frame as given (`"native"`, as the released code does; frames
whose longer side exceeds `superpixel_max_side` are shrunk first, aspect kept).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import numpy as np

from dqi._util.config import config_from_dict, config_to_dict
from dqi._util.images import check_image
from dqi.errors import ConfigError, DataError
from dqi.inference import superpixels
from dqi.quality.saliency import NEIGHBOURHOODS

__all__ = ["PreprocessConfig", "preprocess", "contrast_map", "stack", "SIZE_RANGE", "SUPERPIXELS_AT",
           "CONTRAST_NEIGHBOURHOODS"]

# Relative segment sizes (pixels / mean segment size) map linearly onto size bins over [0, SIZE_RANGE);
# larger segments fall into the last bin.
SIZE_RANGE = 4.0

SUPERPIXELS_AT = ("input", "native")  # where SLIC runs: the resized S x S input or the frame as given

# Half-sides in native pixels of the surround boxes of the contrast channel: the saliency term's (OpenCV's
# fine-grained saliency), ascending: the order the channel sums its scales in.
CONTRAST_NEIGHBOURHOODS = tuple(sorted(NEIGHBOURHOODS))


@dataclass(frozen=True)
class PreprocessConfig:
    """How an image becomes model inputs; stored with every checkpoint and ONNX export.

    Attributes:
        image_size: S, side of the square the image is resized to (pixels).
        n_superpixels: N, SLIC segments and rows of the superpixel inputs; 0 = no superpixel branch.
        superpixel_size: with superpixels_at "input": side of the square image SLIC and the segment
            features are computed on (0 = image_size); smaller is faster (sizes and centroids are
            relative, so they keep their meaning), the mean-colour image is then upsampled (nearest).
        superpixel_image: add the mean-colour image as 3 more pixel channels (the released code).
        compactness: SLIC compactness.
        size_bins: > 0: "sp_size" is a bin index for a learned lookup table; 0: a float.
        position_bins: > 0: "sp_pos" holds x and y bin indices; 0: floats in (0, 1).
        mean, std: per-channel RGB normalisation of pixels in [0, 1] (ImageNet's by default).
        superpixels_at: "input" (SLIC on the resized S x S image) or "native" (on the frame as given,
            as the released code does; its mean-colour image is then resized like the pixels).
        superpixel_max_side: with "native": a frame whose longer side exceeds this many pixels is
            shrunk to it (INTER_AREA, aspect kept) before SLIC, to bound its cost; 0 = never.
        contrast: add the centre-surround contrast map as one more pixel channel (`contrast_map`).
        native_frame: (width, height) in pixels of the frame that indexes the released code's
            learned size, x and y tables (its `original_width`, `original_height`): "sp_size" is
            then the segment's pixel count and "sp_pos" its centroid's integer pixel column and row
            in that frame (a segmented image of another size is scaled to it). (0, 0): not used.
    """

    image_size: int = 512
    n_superpixels: int = 500
    superpixel_size: int = 0
    superpixel_image: bool = False
    compactness: float = 10.0
    size_bins: int = 0
    position_bins: int = 0
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    superpixels_at: str = "input"
    superpixel_max_side: int = 1280
    native_frame: tuple[int, int] = (0, 0)
    contrast: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "mean", tuple(float(v) for v in self.mean))
        object.__setattr__(self, "std", tuple(float(v) for v in self.std))
        if self.image_size < 8:
            raise ConfigError(f"image_size must be >= 8, got {self.image_size}")
        if self.n_superpixels < 0:
            raise ConfigError(f"n_superpixels must be >= 0, got {self.n_superpixels}")
        if not 0 <= self.superpixel_size <= self.image_size:
            raise ConfigError(f"superpixel_size must be in [0, image_size={self.image_size}], "
                              f"got {self.superpixel_size}")
        if self.superpixel_image and self.n_superpixels == 0:
            raise ConfigError("superpixel_image needs n_superpixels > 0")
        if self.size_bins < 0 or self.position_bins < 0:
            raise ConfigError(f"size_bins and position_bins must be >= 0, got {self.size_bins}, "
                              f"{self.position_bins}")
        if len(self.mean) != 3 or len(self.std) != 3 or min(self.std) <= 0:
            raise ConfigError(f"mean and std need 3 values, std > 0; got {self.mean}, {self.std}")
        self._check_superpixel_options()

    def _check_superpixel_options(self) -> None:
        """`superpixels_at`, `superpixel_max_side` and `native_frame` (a tuple of two ints afterwards)."""
        if self.superpixels_at not in SUPERPIXELS_AT:
            raise ConfigError(f"superpixels_at must be one of {', '.join(SUPERPIXELS_AT)}, "
                              f"got {self.superpixels_at!r}")
        if self.superpixels_at == "native" and self.superpixel_size:
            raise ConfigError("superpixel_size is the square SLIC side of superpixels_at='input'; with "
                              "'native' bound the segmented size with superpixel_max_side")
        if isinstance(self.superpixel_max_side, bool) or not isinstance(self.superpixel_max_side, int) \
                or not (self.superpixel_max_side == 0 or self.superpixel_max_side >= 8):
            raise ConfigError(f"superpixel_max_side must be 0 (no limit) or an integer >= 8, "
                              f"got {self.superpixel_max_side!r}")
        frame = self.native_frame
        if isinstance(frame, (str, bytes)) or not hasattr(frame, "__len__") or len(frame) != 2 \
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in frame) \
                or not (tuple(frame) == (0, 0) or min(frame) >= 1):
            raise ConfigError(f"native_frame must be (width, height) in pixels, >= 1 each, or (0, 0); got {frame!r}")
        object.__setattr__(self, "native_frame", tuple(frame))
        if self.native_frame != (0, 0) and (self.size_bins or self.position_bins):
            raise ConfigError("native_frame and size_bins/position_bins are two encodings of sp_size and sp_pos: "
                              f"set one, got native_frame {self.native_frame}, size_bins {self.size_bins}, "
                              f"position_bins {self.position_bins}")

    @property
    def channels(self) -> int:
        """Channels of "pixels": 3, plus 3 with the mean-colour image, plus 1 with the contrast map."""
        return 3 + 3 * self.superpixel_image + self.contrast

    def to_dict(self) -> dict:
        """Plain dict (lists for tuples) for YAML, JSON and checkpoints."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict) -> PreprocessConfig:
        """Inverse of `to_dict`; unknown keys raise ConfigError naming the close matches."""
        return config_from_dict(cls, data, where="preprocess config")


@functools.lru_cache(maxsize=16)
def _normalisation_table(mean: tuple[float, ...], std: tuple[float, ...]) -> np.ndarray:
    values = np.arange(256, dtype=np.float32)[None, :]
    scale = 1.0 / (np.asarray(std, np.float32)[:, None] * 255.0)
    table = np.ascontiguousarray((values - np.asarray(mean, np.float32)[:, None] * 255.0) * scale)
    table.flags.writeable = False
    return table


def preprocess(image_rgb: np.ndarray, config: PreprocessConfig, timings: dict[str, float] | None = None, *,
               bgr: bool = False) -> dict[str, np.ndarray]:
    """Model inputs of one image (see the module docstring for keys and shapes).

    Args:
        image_rgb: uint8 (H, W, 3) RGB image (BGR, as cv2.imread gives, with `bgr=True`).
        config: the model's preprocessing settings.
        timings: when given, seconds spent per stage are added to its keys "resize",
            "superpixels" and "features".
        bgr: the image is BGR; it is converted after resizing (cheaper than before; for native
            superpixels, the frame after `superpixel_max_side`).

    Returns:
        dict of numpy arrays without a batch axis.
    """
    import cv2

    check_image(image_rgb, color="BGR" if bgr else "RGB")
    start = time.perf_counter()
    size = config.image_size
    # Bilinear: OpenCV's INTER_AREA is 10-50x slower when both sides shrink by a non-integer factor.
    resized = cv2.resize(image_rgb, (size, size), interpolation=cv2.INTER_LINEAR)
    if bgr:
        resized = cv2.cvtColor(resized, cv2.COLOR_BGR2RGB)
    planes = np.ascontiguousarray(resized.transpose(2, 0, 1))  # 3 S S, uint8
    table = _normalisation_table(config.mean, config.std)  # 3 x 256: (v / 255 - mean) / std
    pixels = np.empty((3, size, size), np.float32)
    for channel in range(3):  # a table look-up: 5-10x faster than float arithmetic or np.take
        cv2.LUT(planes[channel], table[channel], dst=pixels[channel])
    out = {"pixels": pixels}
    after_resize = time.perf_counter()
    after_slic = after_resize
    n = config.n_superpixels
    if n > 0:
        segmented = _image_to_segment(image_rgb, resized, config, bgr)
        labels = superpixels.slic(segmented, n, config.compactness)
        after_slic = time.perf_counter()
        seg = superpixels.segment_features(segmented, labels, n, with_mean_image=config.superpixel_image)
        out.update(_segment_inputs(seg, segmented.shape[:2], config))
        if config.superpixel_image:
            mean_image = seg.mean_image
            if mean_image.shape[:2] != (size, size):
                # "input": upsampling the mean image (nearest) is upsampling the labels; "native": the
                # released code resizes it with the frame (bilinear)
                like_pixels = config.superpixels_at == "native"
                mean_image = cv2.resize(mean_image, (size, size),
                                        interpolation=cv2.INTER_LINEAR if like_pixels else cv2.INTER_NEAREST)
            extra = ((mean_image - np.asarray(config.mean, np.float32)) /
                     np.asarray(config.std, np.float32)).transpose(2, 0, 1)
            out["pixels"] = np.concatenate([out["pixels"], extra.astype(np.float32)], axis=0)
    if config.contrast:
        gray = cv2.cvtColor(resized, cv2.COLOR_RGB2GRAY)
        contrast = contrast_map(gray, image_rgb.shape[1], image_rgb.shape[0])
        out["pixels"] = np.concatenate([out["pixels"], contrast[None]], axis=0)
    if timings is not None:
        end = time.perf_counter()
        timings["resize"] = timings.get("resize", 0.0) + (after_resize - start)
        timings["superpixels"] = timings.get("superpixels", 0.0) + (after_slic - after_resize)
        timings["features"] = timings.get("features", 0.0) + (end - after_slic)
    return out


def contrast_map(gray: np.ndarray, native_width: int, native_height: int) -> np.ndarray:
    """Multi-scale centre-surround contrast of a resized frame, at the saliency term's scales.

    The fine-grained saliency of the DQI (`dqi.quality.saliency`) compares each native pixel with the
    mean of boxes of half-side n in `CONTRAST_NEIGHBOURHOODS`; here the same boxes, scaled to the
    resize (n * S / W across, n * S / H down, at least 1 pixel), are box filters (`cv2.blur`, edges
    mirrored) of the twice 3x3-Gaussian-blurred gray image. Per scale the pixel minus its surround mean
    is split into its positive (on) and negative (off) parts; on and off summed over the scales are each
    divided by their maximum over the frame (as the saliency map is), added, and divided by the largest
    value of the sum, so the map lies in [0, 1] and its mean follows the saliency term.

    Args:
        gray: uint8 (S, S') gray resized frame.
        native_width, native_height: the frame's size before the resize (pixels).

    Returns:
        float32 (S, S') map in [0, 1]; all 0 on a flat frame.
    """
    import cv2

    height, width = gray.shape
    smooth = cv2.GaussianBlur(cv2.GaussianBlur(gray, (3, 3), 0), (3, 3), 0).astype(np.float32)
    on = np.zeros_like(smooth)
    off = np.zeros_like(smooth)
    for n in CONTRAST_NEIGHBOURHOODS:
        box = (max(1, round(2 * n * width / native_width)), max(1, round(2 * n * height / native_height)))
        difference = smooth - cv2.blur(smooth, box, borderType=cv2.BORDER_REFLECT_101)
        on += np.maximum(difference, 0.0)
        off += np.maximum(-difference, 0.0)
    total = on / max(float(on.max()), 1e-6) + off / max(float(off.max()), 1e-6)
    return (total / max(float(total.max()), 1e-6)).astype(np.float32)


def _image_to_segment(image: np.ndarray, resized_rgb: np.ndarray, config: PreprocessConfig, bgr: bool) -> np.ndarray:
    """The uint8 RGB (h, w, 3) image SLIC runs on: the resized input (or its `superpixel_size` copy), or the
    frame itself (`superpixels_at="native"`), shrunk to `superpixel_max_side` when it is longer."""
    import cv2

    if config.superpixels_at == "input":
        side = config.superpixel_size or config.image_size
        if side == config.image_size:
            return resized_rgb
        return cv2.resize(resized_rgb, (side, side), interpolation=cv2.INTER_AREA)
    height, width = image.shape[:2]
    cap = config.superpixel_max_side
    if cap and max(height, width) > cap:
        scale = cap / max(height, width)
        target = (max(1, round(width * scale)), max(1, round(height * scale)))
        # INTER_AREA: averaging, no aliasing in the segments' colour statistics (about 4 ms on a 1600 x 900 frame)
        image = cv2.resize(image, target, interpolation=cv2.INTER_AREA)
    if bgr:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(image)


def _segment_inputs(seg: superpixels.SegmentFeatures, shape: tuple[int, int],
                    config: PreprocessConfig) -> dict[str, np.ndarray]:
    """"sp_features", "sp_size", "sp_pos", "sp_mask" of segments found on an image of `shape` (h, w)."""
    n = config.n_superpixels
    height, width = shape
    out = {"sp_features": seg.features}
    if config.native_frame != (0, 0):  # the released code: pixel count and integer centroid of the native frame
        frame_w, frame_h = config.native_frame
        counts = seg.size.astype(np.int64) * (frame_w * frame_h) // (height * width)  # integers: exact at native size
        out["sp_size"] = np.clip(counts, 0, frame_w * frame_h - 1)
        scale = np.array([frame_w / width, frame_h / height])
        pixel = np.floor(seg.centroid_px * scale).astype(np.int64)  # the release's `.int()` of the mean index
        out["sp_pos"] = np.clip(pixel, 0, np.array([frame_w - 1, frame_h - 1]))
        out["sp_mask"] = seg.mask
        return out
    relative = seg.size / (height * width / n)
    if config.size_bins > 0:
        bins = np.floor(relative * (config.size_bins / SIZE_RANGE))
        out["sp_size"] = np.clip(bins, 0, config.size_bins - 1).astype(np.int64)
    else:
        out["sp_size"] = relative.astype(np.float32)
    if config.position_bins > 0:
        bins = np.floor(seg.centroid * config.position_bins)
        out["sp_pos"] = np.clip(bins, 0, config.position_bins - 1).astype(np.int64)
    else:
        out["sp_pos"] = seg.centroid
    out["sp_mask"] = seg.mask
    return out


def stack(samples: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stack per-image inputs into a batch (new axis 0); all samples must share keys and shapes."""
    if not samples:
        raise DataError("cannot stack an empty list of samples")
    keys = samples[0].keys()
    return {key: np.stack([sample[key] for sample in samples]) for key in keys}
