"""dqi.saliency.fine_grained against OpenCV's own StaticSaliencyFineGrained, bit for bit (np.array_equal)."""

from __future__ import annotations

import multiprocessing
import re

import cv2
import numpy as np
import pytest
import skimage.data

from dqi.errors import DataError
from dqi.quality.saliency import NEIGHBOURHOODS, fine_grained, reference


def _bgr(rgb: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(rgb[:, :, ::-1])


def _road_scene(height: int, width: int, seed: int) -> np.ndarray:
    """A generated dash-camera-like frame: sky gradient, road, lane marks, cars, poles, sensor noise."""
    rng = np.random.default_rng(seed)
    image = np.zeros((height, width, 3), np.uint8)
    sky = np.linspace(230, 120, height // 2, dtype=np.float32)[:, None, None] * np.array([1.0, 0.9, 0.7])
    image[: height // 2] = sky.astype(np.uint8)
    image[height // 2:] = (70, 72, 75)
    for k in range(8):
        x = int(width * (k + 0.5) / 8)
        cv2.line(image, (width // 2, height // 2), (x, height - 1), (235, 235, 235), 3)
    for _ in range(6):
        x, y = int(rng.integers(0, width - 60)), int(rng.integers(height // 2, height - 30))
        color = tuple(int(c) for c in rng.integers(0, 256, 3))
        cv2.rectangle(image, (x, y), (x + int(rng.integers(30, 120)), y + int(rng.integers(15, 60))), color, -1)
        cv2.circle(image, (x + 10, y + 5), 6, (20, 20, 230), -1)
    cv2.rectangle(image, (width // 7, height // 5), (width // 7 + 8, height // 2), (40, 40, 40), -1)
    noise = rng.normal(0, 6, image.shape)
    return np.clip(image + noise, 0, 255).astype(np.uint8)


def _disk(radius: int, spot: int, value: int) -> np.ndarray:
    """A bright spot in a dark disk on white: strong on at small scales and off at large ones, so on + off > 255."""
    image = np.full((300, 300), 255, np.uint8)
    cv2.circle(image, (150, 150), radius, 0, -1)
    cv2.circle(image, (150, 150), spot, value, -1)
    return image


def _noise(shape: tuple[int, ...], seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def _gradient(height: int, width: int, axis: int) -> np.ndarray:
    ramp = np.linspace(0, 255, width if axis == 1 else height)
    image = np.broadcast_to(ramp[None, :] if axis == 1 else ramp[:, None], (height, width))
    return image.astype(np.uint8)


def _checker(height: int, width: int, cell: int) -> np.ndarray:
    y, x = np.indices((height, width))
    return (((y // cell + x // cell) % 2) * 200 + 30).astype(np.uint8)


CASES = {
    "astronaut": lambda: _bgr(skimage.data.astronaut()),
    "coffee": lambda: _bgr(skimage.data.coffee()),
    "chelsea": lambda: _bgr(skimage.data.chelsea()),
    "rocket": lambda: _bgr(skimage.data.rocket()),
    "colorwheel": lambda: _bgr(skimage.data.colorwheel()),
    "immunohistochemistry": lambda: _bgr(skimage.data.immunohistochemistry()),
    "hubble_crop": lambda: _bgr(skimage.data.hubble_deep_field()[:400, :700]),
    "camera": skimage.data.camera,
    "coins": skimage.data.coins,
    "moon": skimage.data.moon,
    "page": skimage.data.page,
    "text": skimage.data.text,
    "brick": skimage.data.brick,
    "grass": skimage.data.grass,
    "clock": skimage.data.clock,
    "microaneurysms": skimage.data.microaneurysms,
    "road_kitti_size": lambda: _road_scene(375, 1242, seed=1),
    "road_small": lambda: _road_scene(120, 333, seed=2),
    "noise_bgr": lambda: _noise((240, 320, 3), seed=3),
    "noise_gray_odd": lambda: _noise((211, 157), seed=4),
    "blurred_noise": lambda: cv2.GaussianBlur(_noise((256, 384, 3), seed=5), (15, 15), 0),
    "gaussian_noise": lambda: np.clip(np.random.default_rng(6).normal(128, 40, (200, 260)), 0, 255).astype(np.uint8),
    "gradient_x": lambda: _gradient(150, 400, axis=1),
    "gradient_y": lambda: _gradient(400, 150, axis=0),
    "checker": lambda: _checker(180, 240, cell=9),
    "disk_wraps": lambda: _disk(30, 8, 180),
    "gray_hw1": lambda: skimage.data.camera()[:200, :300, None],
    "strided_view": lambda: _bgr(skimage.data.astronaut())[::2, 1::3],
    "tall_thin": lambda: _noise((1000, 13), seed=7),
    "wide_thin": lambda: _noise((13, 1000, 3), seed=8),
    "just_under_2n": lambda: _noise((223, 225), seed=9),
    "row": lambda: _noise((1, 50), seed=10),
    "column": lambda: _noise((50, 1), seed=11),
    "tiny_2x7": lambda: _noise((2, 7), seed=12),
    "tiny_3x300": lambda: _noise((3, 300, 3), seed=13),
    "tiny_2x2": lambda: _noise((2, 2), seed=14),
    "tiny_5x5": lambda: _noise((5, 5), seed=15),
}


def _opencv(image: np.ndarray) -> np.ndarray:
    """OpenCV's StaticSaliencyFineGrained, called here directly on the array it takes (2-D gray or BGR, contiguous)."""
    plain = np.ascontiguousarray(image[:, :, 0] if image.ndim == 3 and image.shape[2] == 1 else image)
    ok, saliency = cv2.saliency.StaticSaliencyFineGrained_create().computeSaliency(plain)
    assert ok
    return np.asarray(saliency, np.float32)


@pytest.mark.parametrize("name", sorted(CASES))
def test_equals_opencv_bit_for_bit(name):
    image = CASES[name]()
    ours, theirs = fine_grained(image), _opencv(image)
    assert ours.dtype == np.float32 and ours.shape == image.shape[:2]
    assert np.isfinite(ours).all() and ours.min() >= 0.0 and ours.max() <= 1.0
    assert np.array_equal(ours, theirs), f"{name}: {np.count_nonzero(ours != theirs)} pixels differ"
    assert np.array_equal(reference(image), theirs)  # dqi's `reference` is OpenCV itself, as the other tests assume
    # Not two blank maps agreeing: OpenCV finds structure in every case but the 2x2 one (its map is all 0).
    if name != "tiny_2x2":
        assert theirs.max() == 1.0 and np.count_nonzero(theirs) > 0.5 * theirs.size, name


def test_threads_do_not_change_the_result():
    image = _road_scene(300, 700, seed=20)
    assert np.array_equal(fine_grained(image, threads=1), fine_grained(image, threads=2))


@pytest.mark.parametrize("threads", [0, -1, 1.5, True])
def test_bad_thread_counts_raise(threads):
    with pytest.raises(ValueError, match="threads"):
        fine_grained(np.zeros((8, 8), np.uint8), threads=threads)


def _saliency_sum_in_child(image: np.ndarray, queue) -> None:
    queue.put(float(fine_grained(image, threads=2).sum()))


def test_a_forked_child_makes_its_own_thread_pool():
    # The parent's pool threads do not survive fork(); a child reusing the pool would wait forever.
    image = _road_scene(400, 700, seed=23)
    expected = float(fine_grained(image, threads=2).sum())
    context = multiprocessing.get_context("fork")
    queue = context.Queue()
    child = context.Process(target=_saliency_sum_in_child, args=(image, queue))
    child.start()
    child.join(timeout=20)
    if child.is_alive():
        child.kill()
        pytest.fail("fine_grained hung in a forked child")
    assert queue.get(timeout=5) == expected


def test_exact_mode_wraps_like_opencv_and_saturating_mode_clips():
    image = _disk(30, 8, 180)
    exact, saturated = fine_grained(image), fine_grained(image, exact=False)
    differ = exact != saturated
    assert differ.any(), "this scene should push on + off past 255"
    assert np.array_equal(exact, reference(image))
    assert (saturated[differ] == 1.0).all()
    # Where OpenCV wraps, 255 * map + 256 is the unwrapped on + off: more than 255, and at most 510.
    unwrapped = np.rint(exact[differ] * 255) + 256
    assert (unwrapped > 255).all() and (unwrapped <= 510).all()


def test_saturating_mode_equals_exact_where_nothing_wraps():
    image = _bgr(skimage.data.chelsea())
    assert np.array_equal(fine_grained(image, exact=False), reference(image))


def test_bgra_is_converted_from_bgra():
    bgr = _road_scene(150, 260, seed=21)
    alpha = _noise(bgr.shape[:2] + (1,), seed=22)
    bgra = np.concatenate([bgr, alpha], axis=2)
    assert np.array_equal(fine_grained(bgra), reference(bgr))
    assert np.array_equal(reference(bgra), reference(bgr))


@pytest.mark.parametrize("shape", [(20, 30, 2), (20, 30, 5), (20, 30, 3, 1), (20,)])
def test_other_channel_counts_raise_naming_shape_and_dtype(shape):
    with pytest.raises(DataError, match=re.escape(f"shape {shape} and dtype uint8")):
        fine_grained(np.zeros(shape, np.uint8))


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.uint16, np.int8, bool])
def test_non_uint8_dtypes_raise_naming_dtype_and_shape(dtype):
    with pytest.raises(DataError, match=re.escape(f"shape (20, 30, 3) and dtype {np.dtype(dtype)}")):
        fine_grained(np.zeros((20, 30, 3), dtype))


@pytest.mark.parametrize("shape", [(0, 5), (5, 0), (0, 0, 3)])
def test_empty_images_raise(shape):
    with pytest.raises(DataError, match=re.escape(f"empty image of shape {shape}")):
        fine_grained(np.zeros(shape, np.uint8))
    with pytest.raises(DataError, match=re.escape(f"empty image of shape {shape}")):
        reference(np.zeros(shape, np.uint8))


@pytest.mark.parametrize("shape", [(1, 1), (2, 7), (3, 300), (40, 60, 3), (375, 1242, 3)])
@pytest.mark.parametrize("value", [0, 37, 255])
def test_constant_images_give_zeros(shape, value):
    result = fine_grained(np.full(shape, value, np.uint8))
    assert result.dtype == np.float32 and result.shape == shape[:2]
    assert not result.any()


def test_large_constant_image_gives_zeros_where_opencv_returns_rounding_noise():
    # OpenCV's float32 integral image is inexact at this size, so its surround mean differs from the
    # centre by a pixel value here and there, and normalising by that max blows the noise up to 1.0.
    image = np.full((900, 1600), 255, np.uint8)
    assert not fine_grained(image).any()
    assert reference(image).max() == 1.0  # the garbage the rule replaces; if OpenCV fixes it this will tell


def test_one_pixel_and_blurred_away_detail_give_zeros():
    assert not fine_grained(np.array([[200]], np.uint8)).any()
    dot = np.zeros((30, 30), np.uint8)
    dot[15, 15] = 1  # two 3x3 Gaussian blurs round it away: the smoothed gray is constant
    assert not fine_grained(dot).any() and np.array_equal(fine_grained(dot), reference(dot))


def test_values_are_multiples_of_one_255th():
    result = fine_grained(_bgr(skimage.data.coffee()))
    assert np.array_equal(result, (np.rint(result * 255).astype(np.float32) * np.float32(1 / 255)))


def test_neighbourhoods_are_the_papers():
    assert NEIGHBOURHOODS == (12, 24, 48, 28, 56, 112)


def test_real_drive_frames_equal_opencv(real_drive_frames):
    for path in real_drive_frames[:2]:
        image = cv2.imread(str(path))
        assert image is not None, path
        assert np.array_equal(fine_grained(image), reference(image)), path
