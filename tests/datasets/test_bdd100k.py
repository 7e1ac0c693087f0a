"""BDD100K det_20 reader on small files written from the Scalabel label format."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dqi.datasets import open_dataset, read_detections
from dqi.datasets.classmap import DONTCARE
from dqi.errors import ConfigError, DataError
from tests.helpers import write_image

FRAMES = [
    {"name": "b1c9c847-3bda4659.jpg", "timestamp": 10000,
     "attributes": {"weather": "rainy", "scene": "city street", "timeofday": "night"},
     "labels": [
         {"id": "1", "category": "car", "attributes": {"occluded": True, "truncated": False},
          "box2d": {"x1": 45.5, "y1": 254.2, "x2": 357.8, "y2": 477.9}},
         {"id": "2", "category": "rider", "attributes": {"occluded": False, "truncated": True},
          "box2d": {"x1": -4.0, "y1": 10.0, "x2": 20.0, "y2": 30.0}},
         {"id": "3", "category": "other vehicle", "attributes": {"occluded": False, "truncated": False},
          "box2d": {"x1": 1.0, "y1": 2.0, "x2": 3.0, "y2": 4.0}},
         {"id": "4", "category": "lane", "poly2d": [{"vertices": [[0, 0], [1, 1]], "types": "LL"}]},
         {"id": "5", "category": "traffic light", "box2d": {"x1": 600.0, "y1": 50.0, "x2": 610.0, "y2": 70.0}},
     ]},
    {"name": "a0000000-00000000.jpg", "attributes": {"weather": "clear", "scene": "highway",
                                                     "timeofday": "daytime"}},
]


def make_bdd(root, frames=FRAMES):
    write_image(root / "images" / "100k" / "val" / "b1c9c847-3bda4659.jpg", 640, 480)
    write_image(root / "images" / "100k" / "val" / "a0000000-00000000.jpg", 640, 480)
    labels = root / "labels" / "det_20" / "det_val.json"
    labels.parent.mkdir(parents=True, exist_ok=True)
    labels.write_text(json.dumps(frames))
    return root


def test_frames_attributes_and_ground_truth(tmp_path):
    root = make_bdd(tmp_path / "bdd")
    dataset = open_dataset(f"bdd100k:{root}")
    assert dataset.name == "bdd100k"
    assert [frame.frame_id for frame in dataset.frames] == ["a0000000-00000000", "b1c9c847-3bda4659"]
    assert dataset.attribute_names == ("weather", "scene", "timeofday")
    frame = dataset.frame("b1c9c847-3bda4659")
    assert dict(frame.attributes) == {"weather": "rainy", "scene": "city street", "timeofday": "night"}
    assert (frame.width, frame.height, frame.relative_path) == (640, 480, "b1c9c847-3bda4659.jpg")
    assert dataset.root == (root / "images" / "100k" / "val").resolve()
    gt = dataset.ground_truth(frame)
    assert gt.labels == ("car", "cyclist", "car", "traffic light")  # "other vehicle": an ignore region of cars
    np.testing.assert_array_equal(gt.xyxy, np.array([[45.5, 254.2, 357.8, 477.9], [0, 10, 20, 30], [1, 2, 3, 4],
                                                     [600, 50, 610, 70]], np.float32))
    assert gt.ignore.tolist() == [False, False, True, False]
    np.testing.assert_array_equal(gt.occlusion, np.array([1, 0, 0, np.nan], np.float32))
    np.testing.assert_array_equal(gt.truncation, np.array([0, 1, 0, np.nan], np.float32))
    assert len(dataset.ground_truth("a0000000-00000000")) == 0


def test_explicit_labels_and_images(tmp_path):
    root = make_bdd(tmp_path / "bdd")
    labels, images = root / "labels" / "det_20" / "det_val.json", root / "images" / "100k" / "val"
    dataset = open_dataset(f"bdd100k:{labels}@{images}")
    assert len(dataset) == 2
    with pytest.raises(ConfigError, match="name the image folder"):
        open_dataset(f"bdd100k:{labels}")
    with pytest.raises(ConfigError, match="det_val.json not found"):
        open_dataset(f"bdd100k:{tmp_path}")


def test_bdd_results_match_frames(tmp_path):
    dataset = open_dataset(f"bdd100k:{make_bdd(tmp_path / 'bdd')}")
    path = tmp_path / "preds.json"
    path.write_text(json.dumps([{"name": "b1c9c847-3bda4659.jpg", "labels": [
        {"category": "bus", "box2d": {"x1": 600, "y1": 2, "x2": 700, "y2": 40}, "score": 0.5}]}]))
    dets = read_detections(path, dataset)
    np.testing.assert_array_equal(dets["b1c9c847-3bda4659"].xyxy, np.array([[600, 2, 640, 40]], np.float32))
    assert len(dets["a0000000-00000000"]) == 0
    path.write_text(json.dumps([{"name": "zzz.jpg", "labels": []}]))
    with pytest.raises(DataError, match="'zzz.jpg' matches no frame"):
        read_detections(path, dataset)


def bad_label(tmp_path, label):
    frames = [{**FRAMES[0], "labels": [FRAMES[0]["labels"][0], label]}]
    dataset = open_dataset(f"bdd100k:{make_bdd(tmp_path / 'bdd', frames)}")
    with pytest.raises(DataError) as info:
        dataset.ground_truth("b1c9c847-3bda4659")
    assert info.value.path == str(tmp_path / "bdd" / "labels" / "det_20" / "det_val.json")
    return str(info.value)


@pytest.mark.parametrize("label, message", [
    ({"category": "car", "box2d": {"x1": 5, "y1": 1, "x2": 4, "y2": 2}}, "label 1: box has x2 < x1"),
    ({"category": "car", "box2d": {"x1": 700, "y1": 1, "x2": 800, "y2": 2}}, "label 1: box .* wholly outside"),
    ({"category": "car", "box2d": {"x1": "a", "y1": 1, "x2": 4, "y2": 2}}, "label 1: x1 is not a number"),
    ({"category": "car", "box2d": {"x1": 1, "y1": 1, "x2": 4}}, "label 1: box2d must be"),
    ({"box2d": {"x1": 1, "y1": 1, "x2": 4, "y2": 2}}, "label 1 has no 'category'"),
    ({"category": "car", "attributes": {"occluded": "yes"}, "box2d": {"x1": 1, "y1": 1, "x2": 4, "y2": 2}},
     "attribute .occluded. must be true or false"),
    ({"category": "car", "attributes": {"crowd": 1}, "box2d": {"x1": 1, "y1": 1, "x2": 4, "y2": 2}},
     "attribute .crowd. must be true or false"),
])
def test_malformed_labels_name_the_frame_and_label(tmp_path, label, message):
    import re

    text = bad_label(tmp_path, label)
    assert re.search(message, text) and "frame 0 (b1c9c847-3bda4659.jpg)" in text


def test_malformed_files(tmp_path):
    root = make_bdd(tmp_path / "bdd", frames=[FRAMES[1], FRAMES[1]])
    with pytest.raises(DataError, match="appears twice"):
        open_dataset(f"bdd100k:{root}")
    make_bdd(root, frames=[{"labels": []}])
    with pytest.raises(DataError, match="frame 0 has no 'name'"):
        open_dataset(f"bdd100k:{root}")
    make_bdd(root, frames={"name": "x"})
    with pytest.raises(DataError, match="JSON list of frames"):
        open_dataset(f"bdd100k:{root}")


# ---------------------------------------------------------------- the toolkit's rules (bdd100k/configs/det.toml)

def toolkit_det_config() -> dict:
    """det.toml of the installed bdd100k wheel, found and read without importing the package."""
    import importlib.metadata
    import importlib.util
    from pathlib import Path

    tomllib = pytest.importorskip("tomllib", reason="tomllib is in the standard library from Python 3.11")

    spec = importlib.util.find_spec("bdd100k")  # locates a top-level package without running it
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("bdd100k is not installed: pip install --no-deps bdd100k==1.0.1 (make test does)")
    assert importlib.metadata.version("bdd100k") == "1.0.1", "the pin in pyproject.toml / Makefile"
    path = Path(next(iter(spec.submodule_search_locations))) / "configs" / "det.toml"
    return tomllib.loads(path.read_text(encoding="utf-8"))


def leaf_categories(categories: list[dict]) -> list[str]:
    names = []
    for category in categories:
        names.extend(leaf_categories(category["subcategories"]) if "subcategories" in category else [category["name"]])
    return names


def test_our_rules_equal_the_toolkit_det_config():
    import sys

    from dqi.datasets.bdd100k import CROWD_ATTRIBUTES, IGNORED_MAPPING
    from dqi.datasets.classmap import ClassMap

    config = toolkit_det_config()
    assert "bdd100k" not in sys.modules
    class_map = ClassMap.default()
    classes = leaf_categories(config["scalabel"]["categories"])
    assert len(classes) == 10
    # every evaluated category is a vocabulary class of its own
    assert all(class_map.map("bdd100k", name) is not None for name in classes)
    assert len({class_map.map("bdd100k", name) for name in classes}) == len(classes)
    # [name_mapping]: each old name reads as the category it is renamed to
    assert config["name_mapping"] == {"bike": "bicycle", "caravan": "car", "motor": "motorcycle",
                                      "person": "pedestrian", "van": "car"}
    for name, target in config["name_mapping"].items():
        assert class_map.map("bdd100k", name) == class_map.map("bdd100k", target), name
    # [ignored_mapping]: ignore regions of the class they map to, and no object class of their own
    assert IGNORED_MAPPING == config["ignored_mapping"]
    assert all(class_map.map("bdd100k", name) is None for name in IGNORED_MAPPING)
    assert all(target in classes for target in IGNORED_MAPPING.values())
    # ignored boxes are kept as (crowd) ignore regions, not removed, not a class of their own
    assert config["remove_ignored"] is False and config["ignored_as_class"] is False
    assert "crowd" in {attribute["name"] for attribute in config["scalabel"]["attributes"]}
    assert "crowd" in CROWD_ATTRIBUTES


def test_ignore_regions_keep_their_class_and_crowd_boxes_are_ignored(tmp_path):
    from dqi.detectors.metrics import FALSE_POSITIVE, IGNORED, TRUE_POSITIVE, match_detections
    from dqi.types import Boxes

    def label(category, box, **attributes):
        return {"category": category, "attributes": attributes,
                "box2d": dict(zip(("x1", "y1", "x2", "y2"), box))}

    frames = [{"name": "b1c9c847-3bda4659.jpg", "labels": [
        label("van", (0, 0, 50, 40)), label("caravan", (60, 0, 110, 40)),
        label("other person", (200, 0, 220, 60)), label("trailer", (300, 0, 380, 50)),
        label("pedestrian", (400, 0, 420, 60), crowd=True), label("car", (500, 0, 560, 40), ignored=True),
        label("bus", (0, 100, 100, 200), crowd=False)]}, FRAMES[1]]
    dataset = open_dataset(f"bdd100k:{make_bdd(tmp_path / 'bdd', frames)}")
    truth = dataset.ground_truth("b1c9c847-3bda4659")
    assert truth.labels == ("car", "car", "pedestrian", "truck", "pedestrian", "car", "bus")
    assert truth.ignore.tolist() == [False, False, True, True, True, True, False]
    assert truth.source_labels == ("van", "caravan", "other person", "trailer", "pedestrian", "car", "bus")
    assert DONTCARE not in truth.labels
    # a region absorbs detections of its own class only: a car on "other person" is a false positive
    detections = Boxes(np.array([[0, 0, 50, 40], [202, 2, 218, 58], [202, 2, 218, 58], [305, 5, 375, 45],
                                 [401, 1, 419, 59], [400, 0, 420, 60]], np.float32),
                       np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4], np.float32),
                       ("car", "pedestrian", "car", "truck", "pedestrian", "pedestrian"))
    outcome = match_detections(detections, truth).outcome.tolist()
    assert outcome == [TRUE_POSITIVE, IGNORED, FALSE_POSITIVE, IGNORED, IGNORED, IGNORED]
    assert match_detections(detections, truth).n_gt == 3  # van, caravan, bus
