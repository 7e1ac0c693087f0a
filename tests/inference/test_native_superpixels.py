"""Superpixels on the native frame (`superpixels_at="native"`) and the release's native-frame indices."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from dqi.errors import ConfigError
from dqi.inference import superpixels
from dqi.inference.preprocess import PreprocessConfig, preprocess
from tests.inference.test_superpixels import _scene


def test_native_superpixels_segment_the_frame_itself():
    config = PreprocessConfig(image_size=32, n_superpixels=12, superpixel_image=True, superpixels_at="native")
    image = _scene(72, 120, seed=2)  # not square: "input" would squash it to 32 x 32 first
    out = preprocess(image, config)
    labels = superpixels.slic(image, 12)
    seg = superpixels.segment_features(image, labels, 12)
    np.testing.assert_array_equal(out["sp_features"], seg.features)
    np.testing.assert_allclose(out["sp_size"], seg.size / (72 * 120 / 12))  # relative to the frame's mean segment
    np.testing.assert_array_equal(out["sp_pos"], seg.centroid)
    np.testing.assert_array_equal(out["sp_mask"], seg.mask)
    # the mean-colour image is made at native size and resized with the frame, as the release does
    mean_image = cv2.resize(seg.mean_image, (32, 32), interpolation=cv2.INTER_LINEAR)
    expected = (mean_image - np.array(config.mean)) / np.array(config.std)
    np.testing.assert_allclose(out["pixels"][3:], expected.transpose(2, 0, 1), atol=1e-5)
    # the pixel channels do not depend on where the superpixels were computed
    squashed = preprocess(image, PreprocessConfig(image_size=32, n_superpixels=12, superpixel_image=True))
    np.testing.assert_array_equal(out["pixels"][:3], squashed["pixels"][:3])
    assert not np.array_equal(out["sp_features"], squashed["sp_features"])


def test_native_superpixels_of_big_frames_are_capped():
    image = cv2.resize(_scene(72, 120, seed=4), (400, 240), interpolation=cv2.INTER_LINEAR)
    config = PreprocessConfig(image_size=32, n_superpixels=20, superpixels_at="native", superpixel_max_side=100)
    out = preprocess(image, config)
    shrunk = cv2.resize(image, (100, 60), interpolation=cv2.INTER_AREA)  # longer side 100, aspect kept
    seg = superpixels.segment_features(shrunk, superpixels.slic(shrunk, 20), 20)
    np.testing.assert_array_equal(out["sp_features"], seg.features)
    np.testing.assert_allclose(out["sp_size"], seg.size / (100 * 60 / 20))
    uncapped = preprocess(image, PreprocessConfig(image_size=32, n_superpixels=20, superpixels_at="native",
                                                  superpixel_max_side=0))
    assert not np.array_equal(uncapped["sp_features"], out["sp_features"])


def test_native_superpixels_bgr_equals_rgb():
    image = cv2.resize(_scene(seed=6), (240, 144), interpolation=cv2.INTER_LINEAR)
    for cap in (0, 100):  # BGR converted before and after the cap's resize
        config = PreprocessConfig(image_size=32, n_superpixels=10, superpixel_image=True, superpixels_at="native",
                                  superpixel_max_side=cap, native_frame=(240, 144))
        rgb = preprocess(image, config)
        bgr = preprocess(np.ascontiguousarray(image[..., ::-1]), config, bgr=True)
        for key in rgb:
            np.testing.assert_array_equal(rgb[key], bgr[key])


def _reference_indices(labels: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The release's encoding, per segment by a plain loop: pixel count and int(mean column), int(mean row)."""
    counts, pos = [], []
    for label in range(labels.max() + 1):
        rows, cols = np.nonzero(labels == label)
        counts.append(rows.size)
        pos.append((int(cols.mean()), int(rows.mean())))
    counts, pos = np.array(counts), np.array(pos)
    keep = np.sort(np.argsort(-counts, kind="stable")[:n])
    return counts[keep], pos[keep]


def test_native_frame_indices_are_the_releases_pixel_count_and_coordinates():
    image = _scene(72, 120, seed=8)
    config = PreprocessConfig(image_size=32, n_superpixels=15, superpixels_at="native", native_frame=(120, 72))
    out = preprocess(image, config)
    assert out["sp_size"].dtype == np.int64 and out["sp_pos"].dtype == np.int64
    counts, pos = _reference_indices(superpixels.slic(image, 15), 15)
    real = out["sp_mask"]
    np.testing.assert_array_equal(out["sp_size"][real], counts)
    np.testing.assert_array_equal(out["sp_pos"][real], pos)
    assert (out["sp_size"][~real] == 0).all() and (out["sp_pos"][~real] == 0).all()


def test_native_frame_indices_scale_other_frame_sizes():
    # segmented at 120 x 72 but indexing a 240 x 144 native frame: counts x 4, coordinates x 2, within the tables
    image = _scene(72, 120, seed=9)
    config = PreprocessConfig(image_size=32, n_superpixels=15, superpixels_at="native", native_frame=(240, 144))
    out = preprocess(image, config)
    counts, _ = _reference_indices(superpixels.slic(image, 15), 15)
    real = out["sp_mask"]
    np.testing.assert_array_equal(out["sp_size"][real], 4 * counts)
    seg = superpixels.segment_features(image, superpixels.slic(image, 15), 15)
    np.testing.assert_array_equal(out["sp_pos"][real], np.floor(seg.centroid_px[real] * 2).astype(np.int64))
    assert out["sp_pos"][:, 0].max() < 240 and out["sp_pos"][:, 1].max() < 144
    # on the resized input too (superpixels_at "input"): a 32 x 32 segmentation scaled to the native frame
    square = preprocess(image, PreprocessConfig(image_size=32, n_superpixels=15, native_frame=(240, 144)))
    assert square["sp_size"][square["sp_mask"]].sum() <= 240 * 144 and square["sp_size"].max() < 240 * 144


def test_native_options_are_checked_and_round_trip():
    config = PreprocessConfig(n_superpixels=20, superpixels_at="native", superpixel_max_side=640,
                              native_frame=[1242, 375])
    assert config.native_frame == (1242, 375)
    assert PreprocessConfig.from_dict(config.to_dict()) == config
    old = config.to_dict()
    for key in ("superpixels_at", "superpixel_max_side", "native_frame"):  # saved before these existed
        del old[key]
    assert PreprocessConfig.from_dict(old).superpixels_at == "input"
    with pytest.raises(ConfigError, match="superpixels_at"):
        PreprocessConfig(superpixels_at="native-ish")
    with pytest.raises(ConfigError, match="superpixel_size"):
        PreprocessConfig(image_size=64, superpixel_size=32, superpixels_at="native")
    with pytest.raises(ConfigError, match="superpixel_max_side"):
        PreprocessConfig(superpixels_at="native", superpixel_max_side=4)
    with pytest.raises(ConfigError, match="native_frame"):
        PreprocessConfig(native_frame=(1242,))
    with pytest.raises(ConfigError, match="native_frame"):
        PreprocessConfig(native_frame=(1242, 0))
    with pytest.raises(ConfigError, match="native_frame and size_bins"):
        PreprocessConfig(native_frame=(1242, 375), size_bins=8, position_bins=8)
