"""Model inputs from one image (numpy only): shared by training (torch) and `dqi.inference.runtime` (onnxruntime).

`preprocess(image_rgb, config)` gives a dict of arrays; a batch is these stacked on a new axis 0.
Keys (N = config.n_superpixels, S = config.image_size, C = 6 when config.superpixel_image else 3):

- "pixels": float32 (C, S, S), the resized image normalised by mean/std; with `superpixel_image`
  channels 3-5 are the mean-colour image (each pixel its superpixel's mean), normalised the same way.
- only when N > 0:
  - "sp_features": float32 (N, 6), per-segment RGB mean and std in [0, 1];
  - "sp_size": float32 (N,) segment size relative to the mean segment size (pixels / (P*P/N), P the
    side SLIC runs on: `superpixel_size`, or S when it is 0), or
    int64 (N,) bin index in [0, size_bins) when `size_bins` > 0;
  - "sp_pos": float32 (N, 2) centroid x/W, y/H in (0, 1), or int64 (N, 2) bin indices in
    [0, position_bins) when `position_bins` > 0;
  - "sp_mask": bool (N,), True for real segments (padding rows are zero and False).
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import time
from dataclasses import dataclass

import numpy as np

from dqi._util.images import check_image
from dqi.errors import ConfigError, DataError
from dqi.inference import superpixels

__all__ = ["PreprocessConfig", "preprocess", "stack", "SIZE_RANGE"]

# Relative segment sizes (pixels / mean segment size) map linearly onto size bins over [0, SIZE_RANGE);
# larger segments fall into the last bin.
SIZE_RANGE = 4.0


@dataclass(frozen=True)
class PreprocessConfig:
    """How an image becomes model inputs; stored with every checkpoint and ONNX export.

    Attributes:
        image_size: S, side of the square the image is resized to (pixels).
        n_superpixels: N, SLIC segments and rows of the superpixel inputs; 0 = no superpixel branch.
        superpixel_size: side of the square image SLIC and the segment features are computed on
            (0 = image_size); smaller is faster (sizes and centroids are relative, so they keep
            their meaning), the mean-colour image is then upsampled (nearest).
        superpixel_image: add the mean-colour image as 3 more pixel channels (the released code).
        compactness: SLIC compactness.
        size_bins: > 0: "sp_size" is a bin index for a learned lookup table; 0: a float.
        position_bins: > 0: "sp_pos" holds x and y bin indices; 0: floats in (0, 1).
        mean, std: per-channel RGB normalisation of pixels in [0, 1] (ImageNet's by default).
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

    @property
    def channels(self) -> int:
        """Channels of "pixels": 6 with the mean-colour image, else 3."""
        return 6 if self.superpixel_image else 3

    def to_dict(self) -> dict:
        """Plain dict (lists for tuples) for YAML, JSON and checkpoints."""
        out = dataclasses.asdict(self)
        out["mean"], out["std"] = list(self.mean), list(self.std)
        return out

    @classmethod
    def from_dict(cls, data: dict) -> PreprocessConfig:
        """Inverse of `to_dict`; unknown keys raise ConfigError naming the close matches."""
        check_keys(cls, data, "preprocess config")
        return cls(**data)


def check_keys(cls, data: dict, what: str) -> None:
    """Raise ConfigError unless `data` is a dict whose keys are all fields of dataclass `cls`."""
    if not isinstance(data, dict):
        raise ConfigError(f"{what} must be a mapping, got {type(data).__name__}")
    names = [field.name for field in dataclasses.fields(cls)]
    for key in data:
        if key not in names:
            close = difflib.get_close_matches(str(key), names, n=3)
            hint = f" (did you mean {', '.join(close)}?)" if close else f" (known: {', '.join(names)})"
            raise ConfigError(f"unknown key {key!r} in {what}{hint}")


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
        bgr: the image is BGR; it is converted after resizing (cheaper than before).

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
        side = config.superpixel_size or size
        small = resized if side == size else cv2.resize(resized, (side, side), interpolation=cv2.INTER_AREA)
        labels = superpixels.slic(small, n, config.compactness)
        after_slic = time.perf_counter()
        seg = superpixels.segment_features(small, labels, n, with_mean_image=config.superpixel_image)
        out["sp_features"] = seg.features
        relative = seg.size / (side * side / n)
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
        if config.superpixel_image:
            mean_image = seg.mean_image
            if side != size:  # the same as upsampling the labels (nearest)
                mean_image = cv2.resize(mean_image, (size, size), interpolation=cv2.INTER_NEAREST)
            extra = ((mean_image - np.asarray(config.mean, np.float32)) /
                     np.asarray(config.std, np.float32)).transpose(2, 0, 1)
            out["pixels"] = np.concatenate([out["pixels"], extra.astype(np.float32)], axis=0)
    if timings is not None:
        end = time.perf_counter()
        timings["resize"] = timings.get("resize", 0.0) + (after_resize - start)
        timings["superpixels"] = timings.get("superpixels", 0.0) + (after_slic - after_resize)
        timings["features"] = timings.get("features", 0.0) + (end - after_slic)
    return out


def stack(samples: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stack per-image inputs into a batch (new axis 0); all samples must share keys and shapes."""
    if not samples:
        raise DataError("cannot stack an empty list of samples")
    keys = samples[0].keys()
    return {key: np.stack([sample[key] for sample in samples]) for key in keys}
