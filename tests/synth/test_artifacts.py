from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from dqi.errors import ConfigError
from dqi.synth import artifacts

NAMES = list(artifacts.ARTIFACTS)


def scene(height: int = 120, width: int = 400, seed: int = 0) -> np.ndarray:
    """A textured RGB test image: a vertical gradient, coloured rectangles and fine noise."""
    rng = np.random.default_rng(seed)
    rows = np.linspace(40, 200, height)[:, None, None]
    image = np.broadcast_to(rows, (height, width, 3)).astype(np.float64).copy()
    for _ in range(25):
        x, y = rng.integers(0, width), rng.integers(0, height)
        w, h = rng.integers(4, max(5, width // 6)), rng.integers(4, max(5, height // 3))
        image[y:y + h, x:x + w] = rng.integers(0, 256, 3)
    image += rng.normal(0, 12, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


def lightness(image: np.ndarray) -> float:
    return float(cv2.cvtColor(image, cv2.COLOR_RGB2HLS)[:, :, 1].mean())


@pytest.mark.parametrize("name", NAMES)
def test_zero_is_identity_and_seed_is_deterministic(name):
    image = scene()
    assert np.array_equal(artifacts.ARTIFACTS[name](image, 0.0, seed=3), image)
    a = artifacts.ARTIFACTS[name](image, 0.6, seed=3)
    b = artifacts.ARTIFACTS[name](image, 0.6, seed=3)
    assert a.dtype == np.uint8 and a.shape == image.shape
    assert np.array_equal(a, b)
    assert not np.array_equal(a, image)
    # Recorded parameters replay the same image, and survive a JSON round trip.
    params = artifacts.sample_params(name, image.shape, 0.6, np.random.default_rng(3))
    replayed = artifacts.apply(name, image, json.loads(json.dumps(params)))
    assert np.array_equal(replayed, a)


@pytest.mark.parametrize("name", ["fog", "noise", "rain", "low_light"])
def test_random_artifacts_differ_between_seeds(name):
    image = scene()
    function = artifacts.ARTIFACTS[name]
    assert not np.array_equal(function(image, 0.7, seed=1), function(image, 0.7, seed=2))


def test_darken_and_brighten_change_lightness_monotonically():
    image = scene()
    levels = np.linspace(0, 1, 11)
    dark = [lightness(artifacts.darken(image, c)) for c in levels]
    bright = [lightness(artifacts.brighten(image, c)) for c in levels]
    assert np.all(np.diff(dark) < 0) and dark[-1] < 1.0
    assert np.all(np.diff(bright) > 0) and bright[-1] < 255.0
    # Against the definition: HLS lightness x (1 -/+ c), Automold's 8-bit HLS conversion (up to its rounding).
    for c in (0.3, 0.8):
        for factor, out in ((1 - c, artifacts.darken(image, c)), (1 + c, artifacts.brighten(image, c))):
            hls = cv2.cvtColor(image, cv2.COLOR_RGB2HLS).astype(np.float64)
            hls[:, :, 1] = np.clip(hls[:, :, 1] * factor, 0, 255)
            automold = cv2.cvtColor(hls.astype(np.uint8), cv2.COLOR_HLS2RGB)
            diff = np.abs(out.astype(int) - automold.astype(int))
            assert diff.mean() < 1.5 and np.percentile(diff, 99) <= 6


def test_fog_matches_automold_disc_blending():
    image = scene(90, 300)
    params = artifacts.sample_params("fog", image.shape, 0.5, np.random.default_rng(5))
    assert len(params["centres"]) > 10
    # Automold's add_blur: the whole image blended with a copy that has one white disc, per disc.
    expected = image.copy()
    for cx, cy in params["centres"]:
        overlay = expected.copy()
        cv2.circle(overlay, (cx, cy), params["radius"], (255, 255, 255), -1)
        expected = cv2.addWeighted(overlay, params["alpha"], expected, 1 - params["alpha"], 0)
    expected = cv2.blur(expected, (params["blur"], params["blur"]))
    assert np.array_equal(artifacts.apply("fog", image, params), expected)


def test_fog_brightens_and_flattens_the_centre_more_than_the_corners():
    image = scene(150, 480, seed=4)
    foggy = artifacts.fog(image, 0.8, seed=0)
    h, w = image.shape[:2]
    centre = (slice(h // 3, 2 * h // 3), slice(w // 3, 2 * w // 3))
    corner = (slice(0, h // 5), slice(0, w // 8))

    def region_change(sl):
        before, after = image[sl].astype(float), foggy[sl].astype(float)
        return after.mean() - before.mean(), after.std() / before.std()

    centre_gain, centre_contrast = region_change(centre)
    corner_gain, corner_contrast = region_change(corner)
    assert centre_gain > 10 and centre_gain > corner_gain + 5
    assert centre_contrast < 0.8 and centre_contrast < corner_contrast
    means = [artifacts.fog(image, c, seed=0).mean() for c in (0.0, 0.3, 0.6, 1.0)]
    assert np.all(np.diff(means) > 0)


def automold_speed(image: np.ndarray, count: int) -> np.ndarray:
    """Automold's apply_motion_blur, literally (it terminates at 1242 px wide)."""
    out = image.copy()
    size = 15
    kernel = np.zeros((size, size))
    kernel[(size - 1) // 2, :] = np.ones(size) / size
    width = out.shape[1]
    i = width * 3 // 4 - 10 * count
    while i <= width:
        out[:, i:, :] = cv2.filter2D(out[:, i:, :], -1, kernel)
        out[:, :width - i, :] = cv2.filter2D(out[:, :width - i, :], -1, kernel)
        i += width // 25 - count
        count += 1
    return out


@pytest.mark.parametrize("c", [0.1, 0.5, 1.0])
def test_speed_matches_automold_at_kitti_width(c):
    image = scene(12, 1242, seed=1)
    ours = artifacts.speed(image, c)
    reference = automold_speed(image, int(15 * c))
    # Automold's last pass at i == W blurs an empty strip on the right and the whole image on the left
    # is untouched (slice :0); both are no-ops, so the two agree exactly.
    assert np.array_equal(ours, reference)


def test_speed_keeps_the_centre_and_blurs_the_edges():
    image = scene(100, 400, seed=2)
    fast = artifacts.speed(image, 1.0)
    w = image.shape[1]
    centre = slice(int(0.4 * w), int(0.6 * w))
    assert np.array_equal(fast[:, centre], image[:, centre])

    def horizontal_energy(img, sl):
        return np.abs(np.diff(img[:, sl].astype(float), axis=1)).mean()

    for edge in (slice(0, w // 10), slice(w - w // 10, w)):
        assert horizontal_energy(fast, edge) < 0.5 * horizontal_energy(image, edge)
    blur = [horizontal_energy(artifacts.speed(image, c), slice(0, w // 10)) for c in (0.0, 0.3, 1.0)]
    assert blur[0] > blur[1] > blur[2]


@pytest.mark.parametrize("shape", [(1, 1), (2, 7), (3, 300), (300, 3), (20, 33), (64, 90)])
def test_every_size_works(shape):
    image = scene(*shape, seed=6)
    for name in NAMES:
        for c in (0.01, 0.5, 1.0):
            out = artifacts.ARTIFACTS[name](image, c, seed=0)
            assert out.shape == image.shape and out.dtype == np.uint8


@pytest.mark.parametrize("bad_c", [-0.1, 1.01, float("nan"), float("inf"), "x", None])
def test_bad_coefficient_raises(bad_c):
    with pytest.raises(ValueError, match="coefficient"):
        artifacts.fog(scene(), bad_c)


@pytest.mark.parametrize("bad", [np.zeros((10, 10), np.uint8), np.zeros((10, 10, 4), np.uint8),
                                 np.zeros((10, 10, 3), np.float32), np.zeros((0, 10, 3), np.uint8), [[1, 2, 3]]])
def test_bad_image_raises(bad):
    with pytest.raises(ValueError, match="uint8"):
        artifacts.darken(bad, 0.5)


def test_unknown_artifact_names_close_matches():
    with pytest.raises(ConfigError, match="did you mean fog"):
        artifacts.get_artifact("fgo")
    with pytest.raises(ConfigError, match="did you mean darken"):
        artifacts.ARTIFACTS["darkne"]
    with pytest.raises(ConfigError, match="unknown artifact"):
        artifacts.sample_params("blur", (10, 10, 3), 0.5, np.random.default_rng(0))
