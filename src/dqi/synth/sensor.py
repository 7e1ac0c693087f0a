"""From the drawn scene to the camera's image: grain, weather, light at dusk and night, exposure,
fog, rain, motion blur and sensor noise, in that order (noise comes after the blur, as in a camera)."""

from __future__ import annotations

import math
from functools import lru_cache

import cv2
import numpy as np

from dqi.synth.canvas import SCALE, SHIFT, Canvas, fixed

_PAD = 64  # frames take windows of the fixed fields below, shifted by up to this many pixels


@lru_cache(maxsize=4)
def _grain(height: int, width: int, horizon: int) -> np.ndarray:
    """(H, W + PAD, 3) float32 surface texture in about [-9, 9], faint above the horizon (sky)."""
    rng = np.random.default_rng(20261214)
    fine = rng.standard_normal((height, width + _PAD)).astype(np.float32)
    coarse = cv2.resize(rng.standard_normal((height // 8 + 1, (width + _PAD) // 8 + 1)).astype(np.float32),
                        (width + _PAD, height), interpolation=cv2.INTER_CUBIC)
    grain = np.clip(0.25 * fine + 0.4 * coarse, -1, 1) * 9.0
    grain[:max(0, horizon)] *= 0.25
    return np.repeat(grain[..., None], 3, axis=2)


@lru_cache(maxsize=4)
def _noise(height: int, width: int) -> np.ndarray:
    """(H + PAD, W + PAD, 3) float32 standard normal field: the sensor noise of every frame."""
    rng = np.random.default_rng(19700101)
    return rng.standard_normal((height + _PAD, width + _PAD, 3), dtype=np.float32)


def _night_light(canvas: Canvas) -> np.ndarray:
    """(H, W, 3) float32 illumination: ambient plus the pools of street lamps and headlights."""
    p = canvas.params
    h, w = p.height, p.width
    small = (max(1, w // 4), max(1, h // 4))
    light = np.full((small[1], small[0]), 0.55 if p.timeofday == "dusk" else 0.16, np.float32)
    for polygon, strength in canvas.pools:
        layer = np.zeros_like(light)
        cv2.fillPoly(layer, [fixed(polygon / 4.0)], strength, cv2.LINE_8, SHIFT)
        light += layer
    light = cv2.GaussianBlur(light, (0, 0), max(1.0, small[1] / 25))
    light = cv2.resize(np.minimum(light, 1.1), (w, h), interpolation=cv2.INTER_LINEAR)
    return cv2.merge([light, light, light])


def _emissive(canvas: Canvas) -> np.ndarray:
    """(H, W, 3) float32 light of the lamps and lit windows whose owner is still visible there."""
    p = canvas.params
    layer = np.zeros((p.height, p.width, 3), np.uint8)
    owners = np.zeros((p.height, p.width), np.uint8)
    for polygons, colour, owner in canvas.lamps:
        cv2.fillPoly(layer, polygons, colour, cv2.LINE_8, SHIFT)
        cv2.fillPoly(owners, polygons, owner, cv2.LINE_8, SHIFT)
    visible = cv2.compare(owners, canvas.ids, cv2.CMP_EQ)
    return cv2.bitwise_and(layer, layer, mask=visible).astype(np.float32)


def _glow(canvas: Canvas) -> np.ndarray:
    p = canvas.params
    small = (max(1, p.width // 4), max(1, p.height // 4))
    glow = np.zeros((small[1], small[0], 3), np.float32)
    for u, v, radius, colour, owner in canvas.glow:
        row, col = int(v), int(u)
        if 0 <= row < p.height and 0 <= col < p.width and canvas.ids[row, col] != owner:
            continue  # hidden behind something nearer
        cv2.circle(glow, (int(round(u / 4 * SCALE)), int(round(v / 4 * SCALE))),
                   max(1, int(round(radius / 4 * SCALE))), colour, -1, cv2.LINE_8, SHIFT)
    glow = cv2.GaussianBlur(glow, (0, 0), max(1.0, small[1] / 40))
    return cv2.resize(glow, (p.width, p.height), interpolation=cv2.INTER_LINEAR) * np.float32(0.9)


def _motion_kernel(length: float, angle_degrees: float) -> np.ndarray:
    size = int(math.ceil(length)) | 1
    kernel = np.zeros((size, size), np.float32)
    angle = math.radians(angle_degrees)
    centre = size // 2
    for t in np.linspace(-0.5, 0.5, 2 * size):
        row, col = centre + t * length * math.sin(angle), centre + t * length * math.cos(angle)
        kernel[int(round(row)), int(round(col))] += 1
    return kernel / kernel.sum()


# Airlight (BGR, before exposure) of fog by time of day: what an infinitely deep fog looks like.
_AIRLIGHT = {"day": (200.0, 200.0, 196.0), "dusk": (120.0, 118.0, 122.0), "night": (26.0, 28.0, 32.0)}
# Koschmieder: the contrast of a black object at the meteorological visibility V is 2 %: exp(-beta V) = 0.02.
_KOSCHMIEDER = -math.log(0.02)


def fog(canvas: Canvas, image: np.ndarray, exposure: float) -> np.ndarray:
    """Attenuate (H, W, 3) float32 `image` by the fog between the camera and each pixel's surface.

    I = J t + A (1 - t) with transmission t = exp(-beta d), d the distance along the ray
    (`Canvas.depth`) and beta = 3.912 / visibility (Koschmieder's law).
    """
    p = canvas.params
    beta = _KOSCHMIEDER / p.fog_visibility
    transmission = np.exp(-beta * canvas.depth()).astype(np.float32)[..., None]
    airlight = np.array(_AIRLIGHT[p.timeofday], np.float32) * np.float32(exposure)
    return image * transmission + airlight * (1.0 - transmission)


def expose(canvas: Canvas, rng: np.random.Generator) -> np.ndarray:
    """The final (H, W, 3) uint8 BGR image of a drawn canvas."""
    p = canvas.params
    h, w = p.height, p.width
    ox, nx, ny = (int(v) for v in rng.integers(0, _PAD, 3))
    image = canvas.image.astype(np.float32)
    cv2.add(image, _grain(h, w, int(round(canvas.camera.cy)))[:, ox:ox + w], dst=image)
    gain = np.ones(3, np.float32)
    offset = np.zeros(3, np.float32)
    if p.weather != "clear":  # flat light: less contrast
        gain *= 0.75
        offset += 0.25 * np.array(cv2.mean(image)[:3], np.float32)
    if p.timeofday == "dusk":
        tint = np.array((0.85, 0.92, 1.08), np.float32)
    elif p.timeofday == "night":
        tint = np.array((1.05, 0.95, 0.85), np.float32)
    else:
        tint = np.ones(3, np.float32)
    exposure = np.float32(2.0 ** p.exposure)
    matrix = np.concatenate([np.diag(gain * tint * exposure), (offset * tint * exposure)[:, None]], 1)
    image = cv2.transform(image, matrix.astype(np.float32))
    if p.timeofday != "day":
        image = cv2.multiply(image, _night_light(canvas))
        if canvas.lamps:
            image = cv2.max(image, _emissive(canvas) * exposure)
        if canvas.glow:
            cv2.scaleAdd(_glow(canvas), float(exposure), image, dst=image)
    if p.fog_visibility > 0:
        image = fog(canvas, image, float(exposure))
    if p.weather == "rain":
        streaks = np.zeros((h, w), np.uint8)
        n = int(0.0012 * w * h)
        x, y = rng.uniform(0, w, n), rng.uniform(0, h, n)
        length = rng.uniform(0.02, 0.06, n) * h
        lines = np.stack([np.stack([x, y], 1), np.stack([x + 0.15 * length, y + length], 1)], 1)
        cv2.polylines(streaks, list(fixed(lines)), False, 255, 1, cv2.LINE_8, SHIFT)
        streaks = cv2.GaussianBlur(streaks, (3, 3), 0).astype(np.float32) * np.float32(0.18)
        image = cv2.add(image, cv2.merge([streaks, streaks, streaks]))
    if p.motion_blur >= 1.5:
        image = cv2.filter2D(image, -1, _motion_kernel(p.motion_blur, p.blur_angle))
    else:
        image = cv2.GaussianBlur(image, (3, 3), 0.6)
    image = cv2.scaleAdd(_noise(h, w)[ny:ny + h, nx:nx + w], float(p.noise), image)
    return cv2.add(image, 0.0, dtype=cv2.CV_8U)  # rounds and saturates to [0, 255]
