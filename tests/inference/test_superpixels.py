"""Superpixels and preprocessing: SLIC backends, segment features against a plain per-segment loop."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from dqi.errors import ConfigError, DataError
from dqi.inference import superpixels
from dqi.inference.preprocess import PreprocessConfig, preprocess, stack


def _scene(height: int = 72, width: int = 120, seed: int = 0) -> np.ndarray:
    """Flat colour regions (a sky, a road, a box) plus mild noise: uint8 RGB."""
    rng = np.random.default_rng(seed)
    image = np.zeros((height, width, 3), np.float64)
    image[: height // 3] = (120, 170, 230)
    image[height // 3:] = (90, 90, 95)
    image[height // 2: height - 8, width // 4: width // 2] = (200, 40, 30)
    image += rng.normal(0, 4, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


BACKENDS = [pytest.param(True, id="fast-slic"), pytest.param(False, id="cv2")]


@pytest.mark.parametrize("use_fast_slic", BACKENDS)
def test_slic_gives_a_valid_connected_labelling(use_fast_slic):
    if use_fast_slic and superpixels.backend() == "cv2.ximgproc":
        pytest.skip("fast-slic is not installed")
    image = _scene()
    labels = superpixels.slic(image, 40, use_fast_slic=use_fast_slic)
    assert labels.dtype == np.int32 and labels.shape == image.shape[:2]
    k = labels.max() + 1
    assert labels.min() == 0 and np.all(np.bincount(labels.ravel()) > 0)  # consecutive 0..K-1
    assert 10 <= k <= 80, k
    for label in range(k):  # a plain loop is fine in a test: each segment is one 8-connected piece
        _, pieces = ndimage.label(labels == label, structure=np.ones((3, 3)))
        assert pieces == 1, (label, pieces)


@pytest.mark.parametrize("use_fast_slic", BACKENDS)
def test_slic_follows_a_strong_edge(use_fast_slic):
    if use_fast_slic and superpixels.backend() == "cv2.ximgproc":
        pytest.skip("fast-slic is not installed")
    image = np.zeros((64, 96, 3), np.uint8)
    image[:, 48:] = (255, 255, 0)
    labels = superpixels.slic(image, 24, use_fast_slic=use_fast_slic)
    left, right = set(np.unique(labels[:, :48])), set(np.unique(labels[:, 48:]))
    assert not left & right  # no segment straddles the colour edge


def test_relabelling_makes_labels_consecutive():
    labels = np.array([[5, 5, 9], [2, 2, 9]], np.int32)
    np.testing.assert_array_equal(superpixels._consecutive(labels), [[1, 1, 2], [0, 0, 2]])


def _loop_features(image, labels):
    """Reference: one segment at a time."""
    rows = []
    pixels = image.astype(np.float64) / 255.0
    for label in range(labels.max() + 1):
        ys, xs = np.nonzero(labels == label)
        values = pixels[ys, xs]
        rows.append((values.mean(0), values.std(0), len(ys), (xs.mean() + 0.5) / labels.shape[1],
                     (ys.mean() + 0.5) / labels.shape[0]))
    return rows


def test_segment_features_match_a_plain_loop():
    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, (30, 50, 3), dtype=np.uint8)
    labels = rng.integers(0, 25, (30, 50)).astype(np.int32)
    labels = superpixels._consecutive(labels)
    k = labels.max() + 1
    seg = superpixels.segment_features(image, labels, max_segments=40)
    reference = _loop_features(image, labels)
    assert seg.n_segments == k
    np.testing.assert_allclose(seg.features[:k, :3], [r[0] for r in reference], atol=1e-6)
    np.testing.assert_allclose(seg.features[:k, 3:], [r[1] for r in reference], atol=1e-5)
    np.testing.assert_array_equal(seg.size[:k], [r[2] for r in reference])
    np.testing.assert_allclose(seg.centroid[:k, 0], [r[3] for r in reference], atol=1e-6)
    np.testing.assert_allclose(seg.centroid[:k, 1], [r[4] for r in reference], atol=1e-6)
    assert seg.mask[:k].all() and not seg.mask[k:].any()
    assert not seg.features[k:].any() and not seg.size[k:].any()  # padding is zero
    means = np.array([r[0] for r in reference], np.float32)
    np.testing.assert_allclose(seg.mean_image, means[labels], atol=1e-6)


def test_segment_features_keep_the_largest_segments_in_label_order():
    labels = np.zeros((10, 10), np.int32)
    labels[:, 5:] = 1  # 50 pixels
    labels[0, :3] = 2  # 3 pixels
    labels[9, :5] = 3  # 5 pixels
    image = np.full((10, 10, 3), 100, np.uint8)
    seg = superpixels.segment_features(image, labels, max_segments=3)
    assert seg.n_segments == 4 and seg.mask.all()
    np.testing.assert_array_equal(seg.size, [42, 50, 5])  # label 2 (smallest) dropped, order kept


def test_bad_inputs_raise_data_errors():
    with pytest.raises(DataError, match=r"uint8 \(H, W, 3\) RGB array, got shape \(8, 8, 3\) and dtype float32"):
        superpixels.slic(np.zeros((8, 8, 3), np.float32), 4)
    with pytest.raises(DataError, match=r"uint8 \(H, W, 3\) RGB array, got shape \(8, 8\) and dtype uint8"):
        superpixels.slic(np.zeros((8, 8), np.uint8), 4)
    with pytest.raises(DataError, match="do not fit"):
        superpixels.segment_features(np.zeros((8, 8, 3), np.uint8), np.zeros((8, 7), np.int32), 4)


# -- preprocess --------------------------------------------------------------------------------

def test_preprocess_keys_shapes_and_normalisation():
    import cv2

    config = PreprocessConfig(image_size=32, n_superpixels=12)
    image = _scene()
    out = preprocess(image, config)
    assert set(out) == {"pixels", "sp_features", "sp_size", "sp_pos", "sp_mask"}
    assert out["pixels"].shape == (3, 32, 32) and out["pixels"].dtype == np.float32
    assert out["sp_features"].shape == (12, 6) and out["sp_size"].shape == (12,) and out["sp_pos"].shape == (12, 2)
    assert out["sp_mask"].dtype == bool and out["sp_mask"].any()
    resized = cv2.resize(image, (32, 32), interpolation=cv2.INTER_LINEAR).astype(np.float64) / 255.0
    expected = (resized - np.array(config.mean)) / np.array(config.std)
    np.testing.assert_allclose(out["pixels"], expected.transpose(2, 0, 1), atol=1e-5)
    real = out["sp_mask"]
    # sizes are pixels / (S * S / N) of the segments SLIC makes on the resized image, largest N kept
    counts = np.bincount(superpixels.slic(cv2.resize(image, (32, 32), interpolation=cv2.INTER_LINEAR), 12).ravel())
    np.testing.assert_allclose(np.sort(out["sp_size"][real]), np.sort(counts)[::-1][:12][::-1] / (32 * 32 / 12))
    assert ((out["sp_pos"][real] > 0) & (out["sp_pos"][real] < 1)).all()


def test_preprocess_bgr_equals_rgb():
    config = PreprocessConfig(image_size=32, n_superpixels=10)
    image = _scene(seed=3)
    rgb = preprocess(image, config)
    bgr = preprocess(np.ascontiguousarray(image[..., ::-1]), config, bgr=True)
    for key in rgb:
        np.testing.assert_array_equal(rgb[key], bgr[key])


def test_preprocess_official_bins_and_mean_colour_channels():
    config = PreprocessConfig(image_size=32, n_superpixels=10, superpixel_image=True, size_bins=8, position_bins=16)
    out = preprocess(_scene(), config)
    assert out["pixels"].shape == (6, 32, 32)
    assert out["sp_size"].dtype == np.int64 and out["sp_pos"].dtype == np.int64
    assert out["sp_size"].min() >= 0 and out["sp_size"].max() < 8
    assert out["sp_pos"].min() >= 0 and out["sp_pos"].max() < 16
    # the mean-colour channels are constant within a segment: far fewer distinct values than pixels
    assert len(np.unique(out["pixels"][3])) <= 10 < len(np.unique(out["pixels"][0]))


def test_preprocess_without_superpixels_and_stacking():
    config = PreprocessConfig(image_size=16, n_superpixels=0)
    batch = stack([preprocess(_scene(seed=s), config) for s in range(3)])
    assert list(batch) == ["pixels"] and batch["pixels"].shape == (3, 3, 16, 16)


def test_preprocess_config_round_trip_and_unknown_keys():
    config = PreprocessConfig(image_size=64, n_superpixels=20, size_bins=4, position_bins=4)
    assert PreprocessConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ConfigError, match="did you mean n_superpixels"):
        PreprocessConfig.from_dict({"n_superpixel": 3})
    with pytest.raises(ConfigError):
        PreprocessConfig(n_superpixels=0, superpixel_image=True)


def test_superpixels_on_a_smaller_image():
    import cv2

    config = PreprocessConfig(image_size=32, n_superpixels=8, superpixel_size=16, superpixel_image=True)
    image = _scene(seed=5)
    out = preprocess(image, config)
    small = cv2.resize(cv2.resize(image, (32, 32), interpolation=cv2.INTER_LINEAR), (16, 16),
                       interpolation=cv2.INTER_AREA)
    seg = superpixels.segment_features(small, superpixels.slic(small, 8), 8)
    np.testing.assert_array_equal(out["sp_features"], seg.features)
    np.testing.assert_allclose(out["sp_size"], seg.size / (16 * 16 / 8))
    np.testing.assert_array_equal(out["sp_pos"], seg.centroid)
    upsampled = (np.repeat(np.repeat(seg.mean_image, 2, axis=0), 2, axis=1) - config.mean) / config.std
    np.testing.assert_allclose(out["pixels"][3:], upsampled.transpose(2, 0, 1), atol=1e-5)
    with pytest.raises(ConfigError, match="superpixel_size"):
        PreprocessConfig(image_size=32, superpixel_size=64)
