"""The one image check, image-header read, image read and size parser of the project.

Every image that enters dqi, as an array or as a file, passes through here, so a bad one gets the same
`DataError` wherever it comes in: an array naming its shape and dtype, a file naming its path.
Torch-free; OpenCV and PIL are imported where they are needed.
"""

from __future__ import annotations

import os
import re
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dqi.errors import ConfigError, DataError

__all__ = ["MAX_PIXELS", "MIN_SIDE", "MAX_SIDE", "check_image", "read_header", "read_bgr", "read_rgb",
           "parse_size", "check_size"]

#: The most pixels an image file may claim in its header: PIL's own decompression-bomb warning level
#: (about 9459 x 9459). Larger claims are refused before any pixel buffer is allocated; a forged PNG
#: header costs a few bytes but would make OpenCV allocate gigabytes.
MAX_PIXELS = 89_478_485
#: Bounds of each side of a `--size WxH` (pixels): small enough images stay meaningful for a detector,
#: large ones stay within memory.
MIN_SIDE, MAX_SIDE = 32, 8192

_LAYOUTS = {1: "(H, W) or (H, W, 1) gray", 3: "(H, W, 3) {color}", 4: "(H, W, 4) {color}A"}


def check_image(image, *, channels: Sequence[int] = (3,), color: str = "BGR", what: str = "image") -> np.ndarray:
    """Return `image` unchanged when it is a non-empty uint8 array of an allowed layout, else raise.

    Args:
        image: the array to check, (H, W) or (H, W, C).
        channels: allowed channel counts C; 1 also allows a 2-D (H, W) array.
        color: channel order the caller expects ("BGR" from OpenCV, "RGB"), for the message only.
        what: what the image is, for the message ("image 3", "an artifact's image").

    Raises:
        DataError: not a numpy array, not uint8, another layout, or zero height or width; the message
            names `what`, the shape and the dtype.
    """
    layouts = " or ".join(_LAYOUTS[c].format(color=color) for c in channels)
    if not isinstance(image, np.ndarray):
        raise DataError(f"{what}: expected a uint8 {layouts} numpy array, got {type(image).__name__}")
    layout_ok = (image.ndim == 3 and image.shape[2] in channels) or (image.ndim == 2 and 1 in channels)
    if image.dtype != np.uint8 or not layout_ok:
        raise DataError(f"{what}: expected a uint8 {layouts} array, got shape {image.shape} and dtype {image.dtype}")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise DataError(f"{what}: empty image of shape {image.shape} and dtype {image.dtype}")
    return image


def read_header(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) in pixels from an image file's header, without decoding its pixels.

    Raises:
        DataError naming the file: missing, not an image PIL can identify, a header that fails to parse,
        or a size of zero or over `MAX_PIXELS` (a decompression bomb; PIL's own error included).
    """
    from PIL import Image

    path = Path(path)
    if not path.exists():
        raise DataError("image file not found", path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # refused below, with the file named
            with Image.open(path) as image:
                width, height = (int(v) for v in image.size)
    except Image.DecompressionBombError as error:
        raise DataError(f"image header claims too many pixels, refused as a possible decompression bomb "
                        f"({error})", path) from None
    except Image.UnidentifiedImageError:
        raise DataError("not a readable image (not a known image format)", path) from None
    except Exception as error:  # PIL's format plugins raise OSError, SyntaxError, struct.error, ... on bad headers
        raise DataError(f"not a readable image ({type(error).__name__}: {error})", path) from None
    if width < 1 or height < 1:
        raise DataError(f"not a readable image (its header claims {width}x{height} pixels)", path)
    if width * height > MAX_PIXELS:
        raise DataError(f"image header claims {width}x{height} = {width * height} pixels, over the limit of "
                        f"{MAX_PIXELS}; refused as a possible decompression bomb", path)
    return width, height


def read_bgr(path: str | os.PathLike) -> np.ndarray:
    """Decode an image file to uint8 (H, W, 3) BGR, as `cv2.imread(path, cv2.IMREAD_COLOR)` would.

    The header is checked first (`read_header`), so a bomb is refused before OpenCV allocates its
    pixels. The bytes are decoded from memory, which also reads paths OpenCV's own file API cannot.

    Raises:
        DataError naming the file: whatever `read_header` refuses, or pixel data OpenCV cannot decode.
    """
    import cv2

    path = Path(path)
    read_header(path)
    try:
        data = np.fromfile(path, np.uint8)
    except OSError as error:
        raise DataError(f"not a readable image ({error.strerror or error})", path) from None
    try:
        image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    except cv2.error as error:  # most decoders return None on bad data; some raise
        raise DataError(f"not a readable image (OpenCV: {str(error).strip().splitlines()[-1]})", path) from None
    if image is None:
        raise DataError("not a readable image (its pixel data cannot be decoded: corrupt or truncated)", path)
    return image


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """`read_bgr` with the channels in RGB order: uint8 (H, W, 3)."""
    return np.ascontiguousarray(read_bgr(path)[:, :, ::-1])


def check_size(width: int, height: int, what: str = "size") -> tuple[int, int]:
    """(width, height) when each side is within [MIN_SIDE, MAX_SIDE] pixels, else ConfigError."""
    if not (MIN_SIDE <= width <= MAX_SIDE and MIN_SIDE <= height <= MAX_SIDE):
        raise ConfigError(f"{what} must be between {MIN_SIDE}x{MIN_SIDE} and {MAX_SIDE}x{MAX_SIDE} pixels, "
                          f"got {width}x{height}")
    return width, height


def parse_size(text: str, flag: str = "--size") -> tuple[int, int]:
    """`"1242x375"` -> (1242, 375): a WIDTHxHEIGHT flag value, each side in [MIN_SIDE, MAX_SIDE] pixels.

    Raises:
        ConfigError naming the flag: not two decimal integers joined by "x", or a side out of bounds.
    """
    match = re.fullmatch(r"\s*(\d{1,9})\s*[xX]\s*(\d{1,9})\s*", str(text), re.ASCII)
    if match is None:
        raise ConfigError(f"{flag} must look like WIDTHxHEIGHT, e.g. 1242x375, got {text!r}")
    return check_size(int(match[1]), int(match[2]), flag)
