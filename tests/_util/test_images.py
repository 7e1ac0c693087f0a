"""The one image check, header read, image read and size parser: every bad input one DataError/ConfigError."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest
from PIL import Image

from dqi._util.images import (
    MAX_PIXELS,
    MAX_SIDE,
    MIN_SIDE,
    check_image,
    check_size,
    parse_size,
    read_bgr,
    read_header,
    read_rgb,
)
from dqi.errors import ConfigError, DataError
from tests.helpers import png_claiming


def _picture(height=24, width=40) -> np.ndarray:
    rng = np.random.default_rng(0)
    return cv2.resize(rng.integers(0, 256, (3, 5, 3), dtype=np.uint8), (width, height))


def test_check_image_accepts_the_layouts_asked_for_and_returns_the_same_array():
    bgr = _picture()
    assert check_image(bgr) is bgr
    gray = bgr[:, :, 0]
    for image in (gray, gray[:, :, None], bgr, np.dstack([bgr, gray])):
        assert check_image(image, channels=(1, 3, 4)) is image


@pytest.mark.parametrize("image, fragment", [
    (np.zeros((8, 8), np.uint8), "got shape (8, 8) and dtype uint8"),
    (np.zeros((8, 8, 4), np.uint8), "got shape (8, 8, 4) and dtype uint8"),
    (np.zeros((8, 8, 3), np.float32), "got shape (8, 8, 3) and dtype float32"),
    (np.zeros((8, 8, 3, 1), np.uint8), "got shape (8, 8, 3, 1) and dtype uint8"),
    (np.zeros((0, 8, 3), np.uint8), "empty image of shape (0, 8, 3)"),
    (np.zeros((8, 0, 3), np.uint8), "empty image of shape (8, 0, 3)"),
    ([[1, 2, 3]], "numpy array, got list"),
    (None, "numpy array, got NoneType"),
])
def test_check_image_names_what_the_shape_and_the_dtype(image, fragment):
    with pytest.raises(DataError, match=re.escape("image 3: ") + ".*" + re.escape(fragment)):
        check_image(image, what="image 3")


def test_check_image_message_says_which_layouts_and_channel_order():
    with pytest.raises(DataError, match=re.escape("expected a uint8 (H, W, 3) RGB array")):
        check_image(np.zeros((4, 4), np.uint8), color="RGB")
    with pytest.raises(DataError, match=re.escape("(H, W) or (H, W, 1) gray or (H, W, 3) BGR or (H, W, 4) BGRA")):
        check_image(np.zeros((4, 4, 2), np.uint8), channels=(1, 3, 4))


def test_every_site_raises_the_same_data_error():
    """saliency, the DQI, artifacts, detectors, superpixels, preprocess and the runtime share one check."""
    from dqi.detectors.base import check_images
    from dqi.inference import superpixels
    from dqi.inference.preprocess import PreprocessConfig, preprocess
    from dqi.quality.index import compute_dqi
    from dqi.quality.saliency import fine_grained
    from dqi.synth.artifacts import apply_artifact
    from dqi.types import Boxes

    bad = np.zeros((8, 8, 3), np.float32)
    calls = [lambda: fine_grained(bad), lambda: compute_dqi(bad, Boxes.empty(), None, mode="all"),
             lambda: apply_artifact("fog", bad, 0.5), lambda: check_images([bad]),
             lambda: superpixels.slic(bad, 4), lambda: preprocess(bad, PreprocessConfig(image_size=16))]
    for call in calls:
        with pytest.raises(DataError, match=re.escape("got shape (8, 8, 3) and dtype float32")):
            call()
    with pytest.raises(DataError, match="one array; wrap it in a list"):
        check_images(np.zeros((2, 8, 8, 3), np.uint8))


def test_read_bgr_equals_opencv_and_read_rgb_flips_it(tmp_path):
    image = _picture()
    for name in ("a.png", "b.jpg", "c.bmp"):
        path = tmp_path / name
        cv2.imwrite(str(path), image)
        assert np.array_equal(read_bgr(path), cv2.imread(str(path), cv2.IMREAD_COLOR))
        assert np.array_equal(read_rgb(path), read_bgr(path)[:, :, ::-1])
        assert read_header(path) == (40, 24)
    gray = tmp_path / "gray.png"
    cv2.imwrite(str(gray), image[:, :, 0])
    assert read_bgr(gray).shape == (24, 40, 3)


def test_a_non_ascii_path_is_read(tmp_path):
    path = tmp_path / "frame é 1.png"
    cv2.imwrite(str(tmp_path / "plain.png"), _picture())
    path.write_bytes((tmp_path / "plain.png").read_bytes())
    assert np.array_equal(read_bgr(path), _picture())


@pytest.mark.parametrize("content, fragment", [
    (None, "image file not found"),
    (b"", "not a readable image"),
    (b"not an image at all", "not a readable image (not a known image format)"),
    (b"\x89PNG\r\n\x1a\n truncated", "not a readable image"),
    ("folder", "not a readable image"),
])
def test_unreadable_files_raise_naming_the_file(tmp_path, content, fragment):
    path = tmp_path / "frame.png"
    if content == "folder":
        path.mkdir()
    elif content is not None:
        path.write_bytes(content)
    for read in (read_header, read_bgr):
        with pytest.raises(DataError, match=re.escape(f"{path}: ") + ".*" + re.escape(fragment)) as caught:
            read(path)
        assert caught.value.path == str(path)


def test_pixel_data_that_does_not_decode_is_refused_after_a_good_header(tmp_path):
    path = tmp_path / "cut.png"
    cv2.imwrite(str(path), _picture(200, 300))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    assert read_header(path) == (300, 200)  # the header alone is intact
    with pytest.raises(DataError, match="cut.png: not a readable image"):
        read_bgr(path)


@pytest.mark.parametrize("width, height", [(40000, 40000), (20000, 20000), (MAX_PIXELS + 1, 1)])
def test_a_forged_header_is_refused_before_any_pixel_buffer(tmp_path, width, height):
    """40000 x 40000 is PIL's DecompressionBombError; 20000 x 20000 and a 1-row strip are over MAX_PIXELS."""
    path = tmp_path / "bomb.png"
    path.write_bytes(png_claiming(width, height))
    assert path.stat().st_size < 100
    if width * height > 2 * Image.MAX_IMAGE_PIXELS:  # PIL's own error, which is no OSError: it must be caught
        with pytest.raises(Image.DecompressionBombError):
            Image.open(path)
    for read in (read_header, read_bgr):
        with pytest.raises(DataError, match=re.escape(str(path)) + ".*decompression bomb") as caught:
            read(path)
        assert caught.value.path == str(path)


def test_an_image_at_the_limit_is_read(tmp_path):
    path = tmp_path / "wide.png"
    cv2.imwrite(str(path), np.zeros((2, 3000, 3), np.uint8))
    assert read_header(path) == (3000, 2) and read_bgr(path).shape == (2, 3000, 3)


@pytest.mark.parametrize("text, size", [("1242x375", (1242, 375)), (" 64X32 ", (64, 32)), ("32 x 8192", (32, 8192))])
def test_parse_size(text, size):
    assert parse_size(text) == size


@pytest.mark.parametrize("text, fragment", [
    ("1242by375", "--size must look like WIDTHxHEIGHT"), ("1242x", "must look like"), ("x375", "must look like"),
    ("12x34x56", "must look like"), ("-64x64", "must look like"), ("64.5x64", "must look like"),
    ("\u00b2\u00b2x64", "must look like"), ("9" * 5000 + "x64", "must look like"),
    ("31x64", "between 32x32 and 8192x8192 pixels, got 31x64"), ("64x31", "got 64x31"),
    ("8193x64", "got 8193x64"), ("0x0", "got 0x0"),
])
def test_parse_size_refuses_naming_the_flag(text, fragment):
    with pytest.raises(ConfigError, match=re.escape(fragment)):
        parse_size(text)


def test_one_size_policy_for_every_size_flag_and_for_synth(tmp_path, capsys):
    from dqi.cli import main
    from dqi.synth import generate

    assert check_size(MIN_SIDE, MAX_SIDE) == (MIN_SIDE, MAX_SIDE)
    with pytest.raises(ConfigError, match="size must be between 32x32"):
        generate(tmp_path / "lib", 1, seed=0, size=(64, 16), progress=False)
    for argv in (["synth", "--out", str(tmp_path / "s"), "--n", "1", "--size", "64x16"],
                 ["train-detector", "--out", str(tmp_path / "d"), "--size", "64x16"],
                 ["demo", "--out", str(tmp_path / "demo"), "--size", "64x16"]):
        assert main(argv) == 2, argv
        assert "--size must be between 32x32 and 8192x8192 pixels, got 64x16" in capsys.readouterr().err
    assert not (tmp_path / "s").exists() and not (tmp_path / "demo").exists()
