"""Synthetic image artifacts with Automold's semantics (the paper's Fig. 15-17), on uint8 RGB images.

Every artifact takes a coefficient c in [0, 1]; c = 0 returns the image unchanged. Random
parameters are drawn apart from applying them (as kornia's augmentations do), so a study can
record what it did and replay it exactly:

    params = sample_params("fog", image.shape, 0.5, np.random.default_rng(7))
    foggy = apply("fog", image, params)        # == fog(image, 0.5, seed=7)

`params` is a JSON-serialisable dict. Automold's own code loops forever for fog(0) and for speed
on images narrower than about 1100 px, and its fog blur fails for small coefficients; here every
size works. Automold measures its fog disc count, motion-blur kernel and strip steps in pixels
of images about 1242 px wide (KITTI); on narrower images those lengths are scaled by
width / 1242 so an artifact looks the same at any resolution, and at 1242 px or wider they are
Automold's.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from dqi._util.images import check_image
from dqi.errors import ConfigError

#: Width (pixels) at which Automold's pixel constants are taken as they are.
REFERENCE_WIDTH = 1242


def _check_coefficient(c: float) -> float:
    try:
        value = float(c)
    except (TypeError, ValueError):
        raise ValueError(f"artifact coefficient must be a number in [0, 1], got {c!r}") from None
    if not (math.isfinite(value) and 0.0 <= value <= 1.0):
        raise ValueError(f"artifact coefficient must be in [0, 1], got {c!r}")
    return value


def _check_shape(image_shape) -> tuple[int, int]:
    shape = tuple(int(v) for v in image_shape)
    if len(shape) != 3 or shape[2] != 3 or shape[0] < 1 or shape[1] < 1:
        raise ValueError(f"an artifact needs an (H, W, 3) image shape, got {tuple(image_shape)}")
    return shape[0], shape[1]


def _odd(n: float, minimum: int = 1) -> int:
    k = max(minimum, int(round(n)))
    return k if k % 2 else k + 1


def _narrow_scale(width: int) -> float:
    """Factor (<= 1) by which Automold's pixel lengths shrink on images narrower than the reference."""
    return min(1.0, width / REFERENCE_WIDTH)


# --- lightness (brighten, darken) ---------------------------------------------------------------


def _scale_lightness(image: np.ndarray, factor: float) -> np.ndarray:
    # Automold converts to 8-bit HLS, scales L, clips and converts back; float HLS gives the same
    # result without the 8-bit round trip's error, so factor 1 is the identity.
    hls = cv2.cvtColor(image.astype(np.float32) / 255.0, cv2.COLOR_RGB2HLS)
    hls[:, :, 1] = np.clip(hls[:, :, 1] * factor, 0.0, 1.0)
    rgb = cv2.cvtColor(hls, cv2.COLOR_HLS2RGB)
    return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)


def _sample_brighten(shape, c, rng) -> dict:
    return {"factor": 1.0 + c}


def _sample_darken(shape, c, rng) -> dict:
    return {"factor": 1.0 - c}


def _apply_lightness(image: np.ndarray, params: dict) -> np.ndarray:
    return _scale_lightness(image, float(params["factor"]))


# --- fog ------------------------------------------------------------------------------------------


def _sample_fog(shape, c, rng) -> dict:
    height, width = shape
    hw = int((width // 3) * c)  # disc diameter, as Automold: imshape[1]//3*coeff
    per_ring = int(hw / _narrow_scale(width)) // 10
    discs: list[list[int]] = []
    if hw >= 1 and per_ring >= 1:
        # Rectangles grow out from the centre ring by ring, each ring with more discs (Automold's
        # generate_random_blur_coordinates); the steps are at least 1 px so the loop always ends.
        mid_x, mid_y = width // 2 - 2 * hw, height // 2 - hw
        step_x = max(1, 3 * hw * width // (width + height + 3))
        step_y = max(1, 3 * hw * height // (width + height + 3))
        ring = 1
        while mid_x > -hw or mid_y > -hw:
            high_x, high_y = max(mid_x + 1, width - mid_x - hw), max(mid_y + 1, height - mid_y - hw)
            xs = rng.integers(mid_x, high_x, size=per_ring * ring)
            ys = rng.integers(mid_y, high_y, size=per_ring * ring)
            discs.extend([int(x) + hw // 2, int(y) + hw // 2] for x, y in zip(xs, ys))
            mid_x -= step_x
            mid_y -= step_y
            ring += 1
    return {"centres": discs, "radius": hw // 2, "alpha": 0.08 * c, "blur": max(1, hw // 10)}


def _apply_fog(image: np.ndarray, params: dict) -> np.ndarray:
    out = image.copy()
    height, width = out.shape[:2]
    radius, alpha = int(params["radius"]), float(params["alpha"])
    for cx, cy in params["centres"]:
        # Blend only the disc's bounding box: outside the disc the overlay equals the image, so
        # this is what Automold's whole-image addWeighted gives, at a fraction of the cost.
        x0, x1 = max(0, cx - radius), min(width, cx + radius + 1)
        y0, y1 = max(0, cy - radius), min(height, cy + radius + 1)
        if x0 >= x1 or y0 >= y1:
            continue
        roi = out[y0:y1, x0:x1]
        overlay = roi.copy()
        cv2.circle(overlay, (int(cx) - x0, int(cy) - y0), radius, (255, 255, 255), -1)
        cv2.addWeighted(overlay, alpha, roi, 1.0 - alpha, 0.0, dst=roi)
    blur = int(params["blur"])
    return cv2.blur(out, (blur, blur)) if blur > 1 else out


# --- speed (horizontal motion blur towards the edges) ---------------------------------------------


def _sample_speed(shape, c, rng) -> dict:
    height, width = shape
    scale = _narrow_scale(width)
    count = int(15 * c)
    # Automold's apply_motion_blur: the strips x >= i and x < W - i are blurred, i starting at
    # 3W/4 - 10*count and stepping by W//25 - count + k towards the edge (k = pass index), so the
    # edges get the most passes. Here lengths are in reference pixels, the step at least 1 px.
    ref_width = width / scale
    position = ref_width * 3 // 4 - 10 * count
    boundaries: list[int] = []
    k = 0
    while position <= ref_width:
        boundary = int(round(position * scale))
        if width / 2 < boundary < width:
            boundaries.append(boundary)
        position += max(1, int(ref_width) // 25 - count - k)
        k += 1
    return {"boundaries": boundaries, "kernel": _odd(15 * scale, minimum=3)}


def _apply_speed(image: np.ndarray, params: dict) -> np.ndarray:
    out = image.copy()
    width = out.shape[1]
    size = int(params["kernel"])
    kernel = np.zeros((size, size), np.float32)
    kernel[(size - 1) // 2, :] = 1.0 / size
    for boundary in params["boundaries"]:
        out[:, boundary:] = cv2.filter2D(out[:, boundary:], -1, kernel)
        out[:, :width - boundary] = cv2.filter2D(out[:, :width - boundary], -1, kernel)
    return out


# --- noise, jpeg, rain, low light -----------------------------------------------------------------


def _noise_seed(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**31 - 1))


def _sample_noise(shape, c, rng) -> dict:
    return {"sigma": 50.0 * c, "noise_seed": _noise_seed(rng)}


def _apply_noise(image: np.ndarray, params: dict) -> np.ndarray:
    noise = np.random.default_rng(int(params["noise_seed"])).standard_normal(image.shape, dtype=np.float32)
    return np.clip(np.rint(image + noise * np.float32(params["sigma"])), 0, 255).astype(np.uint8)


def _sample_jpeg(shape, c, rng) -> dict:
    return {"quality": int(round(100 - 95 * c))}


def _apply_jpeg(image: np.ndarray, params: dict) -> np.ndarray:
    # OpenCV's encoder expects BGR (chroma subsampling is not symmetric in the channels).
    ok, data = cv2.imencode(".jpg", image[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(params["quality"])])
    if not ok:
        raise RuntimeError("OpenCV failed to encode a JPEG")
    return np.ascontiguousarray(cv2.imdecode(data, cv2.IMREAD_COLOR)[:, :, ::-1])


def _sample_rain(shape, c, rng) -> dict:
    height, width = shape
    scale = _narrow_scale(width)
    length = max(1, int(round(20 * scale)))  # Automold: drop_length 20, slant in [-10, 10], area // 600 drops
    slant = int(rng.integers(-10, 11) * scale)
    n_drops = int(c * height * width / 600)
    x_low, x_high = min(0, -slant), max(1, width - max(0, slant))
    xs = rng.integers(x_low, x_high, size=n_drops)
    ys = rng.integers(0, max(1, height - length), size=n_drops)
    return {"drops": [[int(x), int(y)] for x, y in zip(xs, ys)], "slant": slant, "length": length,
            "blur": _odd(1 + 6 * c * scale), "factor": 1.0 - 0.3 * c}


def _apply_rain(image: np.ndarray, params: dict) -> np.ndarray:
    out = image.copy()
    slant, length = int(params["slant"]), int(params["length"])
    for x, y in params["drops"]:
        cv2.line(out, (int(x), int(y)), (int(x) + slant, int(y) + length), (200, 200, 200), 1)
    blur = int(params["blur"])
    if blur > 1:
        out = cv2.blur(out, (blur, blur))  # rainy views are blurry and darker (Automold's add_rain)
    return _scale_lightness(out, float(params["factor"]))


def _sample_low_light(shape, c, rng) -> dict:
    return {"exposure": 1.0 - 0.9 * c, "read_sigma": 6.0 * c, "gain": 1.5 * c, "noise_seed": _noise_seed(rng)}


def _apply_low_light(image: np.ndarray, params: dict) -> np.ndarray:
    # Underexposure, then a sensor's noise: shot noise (variance gain * signal) plus read noise.
    signal = image.astype(np.float32) * np.float32(params["exposure"])
    rng = np.random.default_rng(int(params["noise_seed"]))
    sigma = np.sqrt(np.float32(params["gain"]) * signal + np.float32(params["read_sigma"]) ** 2)
    noise = rng.standard_normal(image.shape, dtype=np.float32)
    return np.clip(np.rint(signal + noise * sigma), 0, 255).astype(np.uint8)


# --- registry and public API ----------------------------------------------------------------------


@dataclass(frozen=True)
class _Kind:
    sample: Callable[[tuple[int, int], float, np.random.Generator], dict]
    apply: Callable[[np.ndarray, dict], np.ndarray]
    description: str


_KINDS: dict[str, _Kind] = {
    "brighten": _Kind(_sample_brighten, _apply_lightness, "HLS lightness x (1 + c), clipped"),
    "darken": _Kind(_sample_darken, _apply_lightness, "HLS lightness x (1 - c)"),
    "fog": _Kind(_sample_fog, _apply_fog, "translucent white discs (diameter W/3*c, alpha 0.08*c) densest "
                                          "at the centre, then a box blur"),
    "speed": _Kind(_sample_speed, _apply_speed, "horizontal motion blur growing towards the left and right edges"),
    "noise": _Kind(_sample_noise, _apply_noise, "additive Gaussian noise, sigma 50*c"),
    "jpeg": _Kind(_sample_jpeg, _apply_jpeg, "JPEG compression, quality 100 - 95*c"),
    "rain": _Kind(_sample_rain, _apply_rain, "slanted rain streaks, blur and 30% darkening at c = 1"),
    "low_light": _Kind(_sample_low_light, _apply_low_light, "exposure x (1 - 0.9c) with shot and read noise"),
}


def _kind(name: str) -> _Kind:
    kind = _KINDS.get(name)
    if kind is None:
        close = difflib.get_close_matches(str(name), list(_KINDS), n=3)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise ConfigError(f"unknown artifact {name!r}{hint}; known: {', '.join(_KINDS)}")
    return kind


def sample_params(name: str, image_shape: tuple[int, ...], c: float, rng: np.random.Generator) -> dict:
    """Draw the random parameters of artifact `name` at coefficient `c` for an (H, W, 3) image.

    Returns a JSON-serialisable dict holding `name` and `c`; `apply` replays it exactly.
    """
    kind = _kind(name)
    height, width = _check_shape(image_shape)
    c = _check_coefficient(c)
    params = {} if c == 0.0 else kind.sample((height, width), c, rng)
    return {"name": name, "c": c, **params}


def apply(name: str, image: np.ndarray, params: dict) -> np.ndarray:
    """Apply artifact `name` with `params` from `sample_params` to a uint8 (H, W, 3) RGB image."""
    kind = _kind(name)
    image = check_image(image, color="RGB", what="artifact image")
    if params.get("name", name) != name:
        raise ValueError(f"parameters of artifact {params.get('name')!r} given to {name!r}")
    if _check_coefficient(params.get("c", 0.0)) == 0.0:
        return image.copy()
    return kind.apply(image, params)


def apply_artifact(name: str, image: np.ndarray, c: float, seed: int | None = None) -> np.ndarray:
    """Artifact `name` at coefficient c in [0, 1] on a uint8 RGB image; the same seed gives the same image."""
    image = check_image(image, color="RGB", what="artifact image")
    return apply(name, image, sample_params(name, image.shape, c, np.random.default_rng(seed)))


def brighten(image: np.ndarray, c: float, seed: int | None = None) -> np.ndarray:
    """HLS lightness multiplied by (1 + c), clipped at 255 (Automold's brighten). RGB uint8 in and out."""
    return apply_artifact("brighten", image, c, seed)


def darken(image: np.ndarray, c: float, seed: int | None = None) -> np.ndarray:
    """HLS lightness multiplied by (1 - c) (Automold's darken). RGB uint8 in and out."""
    return apply_artifact("darken", image, c, seed)


def fog(image: np.ndarray, c: float, seed: int | None = None) -> np.ndarray:
    """Automold's fog: translucent white discs densest at the centre, then a box blur. RGB uint8."""
    return apply_artifact("fog", image, c, seed)


def speed(image: np.ndarray, c: float, seed: int | None = None) -> np.ndarray:
    """Automold's speed: horizontal motion blur in strips towards the edges, the centre untouched. RGB uint8."""
    return apply_artifact("speed", image, c, seed)


def noise(image: np.ndarray, c: float, seed: int | None = None) -> np.ndarray:
    """Additive Gaussian noise with sigma 50*c grey levels. RGB uint8."""
    return apply_artifact("noise", image, c, seed)


def jpeg(image: np.ndarray, c: float, seed: int | None = None) -> np.ndarray:
    """JPEG compression at quality 100 - 95*c. RGB uint8."""
    return apply_artifact("jpeg", image, c, seed)


def rain(image: np.ndarray, c: float, seed: int | None = None) -> np.ndarray:
    """Slanted rain streaks (about c * H*W/600 of them), blurred and darkened. RGB uint8."""
    return apply_artifact("rain", image, c, seed)


def low_light(image: np.ndarray, c: float, seed: int | None = None) -> np.ndarray:
    """Underexposure by (1 - 0.9c) with shot and read noise, as a sensor at night. RGB uint8."""
    return apply_artifact("low_light", image, c, seed)


class _Registry(dict):
    """A dict whose missing names raise ConfigError with the close matches."""

    def __missing__(self, name):
        _kind(name)
        raise KeyError(name)  # a name of _KINDS is always present here


#: Name -> artifact function `f(image_rgb, c, seed=None) -> image_rgb`; an unknown name raises ConfigError.
ARTIFACTS: dict[str, Callable[..., np.ndarray]] = _Registry({
    "brighten": brighten, "darken": darken, "fog": fog, "speed": speed,
    "noise": noise, "jpeg": jpeg, "rain": rain, "low_light": low_light,
})


def describe(name: str) -> str:
    """One line saying what artifact `name` does."""
    return _kind(name).description


def get_artifact(name: str) -> Callable[..., np.ndarray]:
    """The artifact function called `name`; an unknown name raises ConfigError with close matches."""
    _kind(name)
    return ARTIFACTS[name]
