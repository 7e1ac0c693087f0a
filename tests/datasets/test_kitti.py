"""KITTI reader on small files written from the devkit's label format."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dqi.datasets import open_dataset
from dqi.datasets.classmap import DONTCARE
from dqi.errors import ConfigError, DataError
from tests.helpers import LINES_000001, in_worker_process, make_kitti


def test_frames_sizes_and_paths(tmp_path):
    make_kitti(tmp_path / "kitti")
    dataset = open_dataset(f"kitti:{tmp_path / 'kitti'}")
    assert dataset.name == "kitti"
    assert len(dataset) == 2
    assert [frame.frame_id for frame in dataset.frames] == ["000000", "000001"]
    frame = dataset.frame("000001")
    assert (frame.width, frame.height) == (640, 300)
    assert frame.image_path == str((tmp_path / "kitti" / "image_2" / "000001.png").resolve())
    assert frame.relative_path == "000001.png"
    assert dataset.root == (tmp_path / "kitti" / "image_2").resolve()
    assert dataset.attribute_names == ()


def test_ground_truth_values(tmp_path):
    dataset = open_dataset(f"kitti:{make_kitti(tmp_path / 'kitti')}")
    gt = dataset.ground_truth(dataset.frame("000001"))
    # Misc maps to no vocabulary class and is dropped; the pedestrian's left edge is clipped to 0
    assert gt.labels == ("car", "pedestrian", DONTCARE, "pedestrian")
    np.testing.assert_array_equal(gt.xyxy, np.array([[587.01, 173.33, 614.12, 200.12], [0.0, 120.0, 30.25, 250.75],
                                                     [503.89, 169.71, 590.61, 190.13], [100, 150, 120, 170]],
                                                    np.float32))
    assert gt.ignore.tolist() == [False, False, True, False]
    np.testing.assert_array_equal(gt.truncation, np.array([0.0, 0.3, np.nan, 0.0], np.float32))
    np.testing.assert_array_equal(gt.occlusion, np.array([0, 2, np.nan, 1], np.float32))
    assert len(dataset.ground_truth("000000")) == 0
    # the types as written, for KITTI's evaluation rules (Person_sitting is neutral at every difficulty)
    assert gt.source_labels == ("Car", "Pedestrian", "DontCare", "Person_sitting")


def test_training_folder_and_attributes(tmp_path):
    make_kitti(tmp_path / "kitti" / "training", attributes="\ufeffframe_id,weather,fog\r\n000001,rain,0.5\r\n")
    dataset = open_dataset(f"kitti:{tmp_path / 'kitti'}")
    assert dataset.attribute_names == ("weather", "fog")
    assert dict(dataset.frame("000001").attributes) == {"weather": "rain", "fog": "0.5"}
    assert dict(dataset.frame("000000").attributes) == {}


def bad_label(tmp_path, line):
    root = make_kitti(tmp_path / "kitti", labels={"000000": "", "000001": LINES_000001[0] + "\n" + line + "\n"})
    dataset = open_dataset(f"kitti:{root}")
    with pytest.raises(DataError) as info:
        dataset.ground_truth("000001")
    assert info.value.path == str(root / "label_2" / "000001.txt")
    assert info.value.line == 2
    return str(info.value)


@pytest.mark.parametrize("line, message", [
    ("Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70", "got 14"),
    ("Car 0.00 0 -1.58 587.01 abc 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59", "top.*not a number"),
    ("Car 0.00 0 -1.58 587.01 173.33 500.00 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59", "x2 < x1"),
    ("Car 0.00 0 -1.58 650.00 173.33 700.00 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59", "wholly outside"),
    ("Car 0.00 0 -1.58 nan 173.33 700.00 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59", "not finite"),
    # issue 16: truncation outside [0, 1] and occlusion outside 0-3 (-1 only for DontCare)
    ("Car 5.0 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59", r"truncated.*\[0, 1\].*5.0"),
    ("Car -0.2 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59", "truncated.*-0.2"),
    ("Car 0.00 7 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59", "occluded.*0, 1, 2 or 3.*7"),
    ("Car 0.00 1.5 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59", "occluded.*1.5"),
    ("Car -1 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59", "-1 is for DontCare"),
])
def test_malformed_label_lines_name_file_and_line(tmp_path, line, message):
    import re

    assert re.search(message, bad_label(tmp_path, line))


def test_missing_label_file_raises_naming_it(tmp_path):
    root = make_kitti(tmp_path / "kitti", labels={"000000": ""})
    dataset = open_dataset(f"kitti:{root}")
    with pytest.raises(DataError, match="000001.txt: label file of frame '000001' not found"):
        dataset.ground_truth("000001")


@pytest.mark.parametrize("text, message, line", [
    ("weather\nrain\n", "no frame_id column", 1),
    ("frame_id,weather\n000009,rain\n", "'000009' has no image", 2),
    ("frame_id,weather\n000001,rain\n000001,fog\n", "appears twice", 3),
    ("frame_id,weather\n000001\n", "expected 2 columns", 2),
])
def test_bad_attributes_csv(tmp_path, text, message, line):
    root = make_kitti(tmp_path / "kitti", attributes=text)
    with pytest.raises(DataError, match=message) as info:
        open_dataset(f"kitti:{root}")
    assert info.value.line == line and info.value.path.endswith("attributes.csv")


def test_bad_specs(tmp_path):
    with pytest.raises(ConfigError, match="did you mean kitti"):
        open_dataset(f"kiti:{tmp_path}")
    with pytest.raises(ConfigError, match="FORMAT:PATH"):
        open_dataset(str(tmp_path))
    with pytest.raises(ConfigError, match="does not exist"):
        open_dataset(f"kitti:{tmp_path / 'nothing'}")
    with pytest.raises(ConfigError, match="no image_2 folder"):
        open_dataset(f"kitti:{tmp_path}")


def test_unreadable_image_gives_zero_size_and_no_clipping(tmp_path):
    root = make_kitti(tmp_path / "kitti")
    (root / "image_2" / "000001.png").write_bytes(b"not a png")
    dataset = open_dataset(f"kitti:{root}")
    frame = dataset.frame("000001")
    assert (frame.width, frame.height) == (0, 0)
    assert math.isclose(float(dataset.ground_truth(frame).xyxy[1, 0]), -5.5)



def test_dataset_goes_to_a_worker_process(tmp_path):
    root = make_kitti(tmp_path / "kitti", attributes="frame_id,fog\n000001,0.5\n")
    dataset = open_dataset(f"kitti:{root}")
    labels, attributes, _ = in_worker_process(dataset, "000001")
    assert labels == dataset.ground_truth("000001").labels and attributes == {"fog": "0.5"}


def test_a_link_out_of_the_dataset_is_one_error_not_a_read(tmp_path):
    """Issue 40, row 4: an image or label file linked to a file outside the root is refused, naming the link."""
    root = make_kitti(tmp_path / "kitti")
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    image = next((root / "image_2").glob("*.png"))
    (outside / "x.png").write_bytes(image.read_bytes())
    (root / "image_2" / "000009.png").symlink_to(outside / "x.png")
    with pytest.raises(DataError, match=r"000009.png.*outside the dataset root|link to .*x.png, outside"):
        open_dataset(f"kitti:{root}")
    (root / "image_2" / "000009.png").unlink()
    (root / "image_2" / "000009.png").symlink_to(image)  # a link inside the root is read as usual
    label = root / "label_2" / f"{image.stem}.txt"
    (outside / "secret.txt").write_text(label.read_text())
    label.unlink()
    label.symlink_to(outside / "secret.txt")
    dataset = open_dataset(f"kitti:{root}")
    with pytest.raises(DataError, match="label file is a link to .*secret.txt, outside the dataset root"):
        dataset.ground_truth(dataset.frame(image.stem))
