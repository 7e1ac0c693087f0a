"""COCO ground-truth reader and COCO results matched through the dataset's own categories."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dqi.datasets import open_dataset, read_detections, write_coco_results
from dqi.errors import ConfigError, DataError
from dqi.types import Boxes
from tests.helpers import write_image

CATEGORIES = [{"id": 1, "name": "person", "supercategory": "person"},
              {"id": 3, "name": "car", "supercategory": "vehicle"},
              {"id": 25, "name": "giraffe", "supercategory": "animal"},
              {"id": 40, "name": "truck", "supercategory": "vehicle"}]  # a custom id for truck


def annotation(index, image_id, category_id, bbox, crowd=0):
    return {"id": index, "image_id": image_id, "category_id": category_id, "bbox": bbox, "area": bbox[2] * bbox[3],
            "iscrowd": crowd, "segmentation": []}


ANNOTATIONS = [
    annotation(1, 139, 3, [10.5, 20.0, 100.0, 50.25]),
    annotation(2, 139, 1, [600.0, 400.0, 100.0, 100.0], crowd=1),
    annotation(3, 139, 25, [1.0, 2.0, 3.0, 4.0]),
    annotation(4, 285, 40, [0.0, 0.0, 5.0, 5.0]),
]


def make_coco(root, annotations=ANNOTATIONS, images=None):
    images = images or [{"id": 139, "file_name": "000000000139.jpg", "width": 640, "height": 426},
                        {"id": 285, "file_name": "000000000285.jpg", "width": 586, "height": 640},
                        {"id": 632, "file_name": "000000000632.jpg", "width": 640, "height": 483}]
    for image in images:
        write_image(root / "val2017" / image["file_name"], 8, 8)  # pixels unused: sizes come from the JSON
    path = root / "annotations" / "instances_val2017.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"info": {}, "images": images, "annotations": annotations,
                                "categories": CATEGORIES}))
    return path


def test_coco_ground_truth(tmp_path):
    path = make_coco(tmp_path / "coco")
    for spec in (tmp_path / "coco", f"{path}@{tmp_path / 'coco' / 'val2017'}"):
        dataset = open_dataset(f"coco:{spec}")
        assert [frame.frame_id for frame in dataset.frames] == ["139", "285", "632"]
    assert dataset.name == "coco" and dict(dataset.categories) == {c["id"]: c["name"] for c in CATEGORIES}
    frame = dataset.frame("139")
    assert (frame.width, frame.height, frame.relative_path) == (640, 426, "000000000139.jpg")
    gt = dataset.ground_truth(frame)
    assert gt.labels == ("car", "pedestrian")  # the giraffe is no vocabulary class
    np.testing.assert_array_equal(gt.xyxy, np.array([[10.5, 20, 110.5, 70.25], [600, 400, 640, 426]], np.float32))
    assert gt.ignore.tolist() == [False, True]
    assert dataset.ground_truth("285").labels == ("truck",)
    assert len(dataset.ground_truth("632")) == 0


def test_coco_results_use_the_datasets_category_ids(tmp_path):
    dataset = open_dataset(f"coco:{make_coco(tmp_path / 'coco').parent.parent}")
    path = tmp_path / "results.json"
    path.write_text(json.dumps([{"image_id": 285, "category_id": 40, "bbox": [1, 2, 3, 4], "score": 0.5},
                                {"image_id": 139, "category_id": 25, "bbox": [1, 2, 3, 4], "score": 0.5}]))
    dets = read_detections(path, dataset)
    assert dets["285"].labels == ("truck",) and len(dets["139"]) == 0 and len(dets["632"]) == 0
    path.write_text(json.dumps([{"image_id": 285, "category_id": 8, "bbox": [1, 2, 3, 4], "score": 0.5}]))
    with pytest.raises(DataError, match="entry 0: category_id 8 is not in the dataset's categories"):
        read_detections(path, dataset)
    write_coco_results(path, {"285": Boxes(np.array([[1, 2, 4, 6]], np.float32), np.array([0.5], np.float32),
                                           ("truck",))}, dataset)
    assert [(e["image_id"], e["category_id"]) for e in json.loads(path.read_text())] == [(285, 40)]


@pytest.mark.parametrize("change, message", [
    ({"bbox": [1.0, 2.0, -3.0, 4.0]}, "annotation 1: bbox .* negative size"),
    ({"bbox": [700.0, 2.0, 3.0, 4.0]}, "annotation 1: box .* wholly outside"),
    ({"bbox": [1.0, "x", 3.0, 4.0]}, "annotation 1: bbox value is not a number"),
    ({"bbox": [1.0, 2.0, 3.0]}, "annotation 1: bbox must be"),
    ({"iscrowd": 2}, "annotation 1: iscrowd must be 0 or 1"),
])
def test_malformed_annotations(tmp_path, change, message):
    path = make_coco(tmp_path / "coco", [ANNOTATIONS[0], {**ANNOTATIONS[0], **change}])
    dataset = open_dataset(f"coco:{tmp_path / 'coco'}")
    with pytest.raises(DataError, match=message) as info:
        dataset.ground_truth("139")
    assert info.value.path == str(path)


def test_malformed_files(tmp_path):
    make_coco(tmp_path / "coco", [annotation(9, 999, 3, [1, 2, 3, 4])])
    with pytest.raises(DataError, match="annotation 0: image_id 999 has no image"):
        open_dataset(f"coco:{tmp_path / 'coco'}")
    make_coco(tmp_path / "coco", [annotation(9, 139, 7, [1, 2, 3, 4])])
    with pytest.raises(DataError, match="category_id 7 is not in 'categories'"):
        open_dataset(f"coco:{tmp_path / 'coco'}")
    make_coco(tmp_path / "coco", images=[{"id": 139, "file_name": "a.jpg", "width": 640}])
    with pytest.raises(DataError, match="image 0 has no 'height'"):
        open_dataset(f"coco:{tmp_path / 'coco'}")
    path = make_coco(tmp_path / "coco")
    with pytest.raises(ConfigError, match="name the image folder"):
        open_dataset(f"coco:{path}")
    (path.parent / "instances_train2017.json").write_text("{}")
    with pytest.raises(ConfigError, match="2 \\(instances_train2017.json, instances_val2017.json\\)"):
        open_dataset(f"coco:{tmp_path / 'coco'}")



def test_coco_dataset_goes_to_a_worker_process(tmp_path):
    from tests.helpers import in_worker_process

    dataset = open_dataset(f"coco:{make_coco(tmp_path / 'coco').parent.parent}")
    labels, _, categories = in_worker_process(dataset, "139")
    assert labels == ("car", "pedestrian") and categories == dict(dataset.categories)
