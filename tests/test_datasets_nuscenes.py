"""nuScenes 2D export and nuImages readers on small files written from the devkit's formats."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dqi.datasets import open_dataset
from dqi.errors import ConfigError, DataError
from test_datasets_kitti import write_image

FRONT = "samples/CAM_FRONT/n015-2018-07-24-11-22-45+0800__CAM_FRONT__1532402927612460.jpg"
BACK = "samples/CAM_BACK/n015-2018-07-24-11-22-45+0800__CAM_BACK__1532402927637525.jpg"


def export_record(token, filename, corners, category, visibility):
    """One record as export_2d_annotations_as_json.py writes it."""
    return {"attribute_tokens": [], "bbox_corners": corners, "category_name": category, "filename": filename,
            "instance_token": "i" + token, "next": "", "num_lidar_pts": 3, "num_radar_pts": 0, "prev": "",
            "sample_annotation_token": "a" + token, "sample_data_token": token, "visibility_token": visibility}


RECORDS = [
    export_record("sd1", FRONT, [100.25, 200.5, 300.0, 400.75], "vehicle.car", "4"),
    export_record("sd1", FRONT, [0.0, 10.0, 1600.0, 900.0], "human.pedestrian.adult", "1"),
    export_record("sd1", FRONT, [5.0, 6.0, 7.0, 8.0], "movable_object.barrier", "2"),
    export_record("sd0", BACK, [1.0, 2.0, 3.0, 4.0], "vehicle.bus.rigid", ""),
]


def make_nuscenes(dataroot, records=RECORDS):
    write_image(dataroot / FRONT, 1600, 900)
    write_image(dataroot / BACK, 1600, 900)
    path = dataroot / "v1.0-mini" / "image_annotations.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(records, indent=4, sort_keys=True))
    return path


def test_nuscenes_export(tmp_path):
    path = make_nuscenes(tmp_path / "nus")
    for spec in (tmp_path / "nus", path, f"{path}@{tmp_path / 'nus'}"):
        dataset = open_dataset(f"nuscenes:{spec}")
        assert [frame.frame_id for frame in dataset.frames] == ["sd0", "sd1"]
    assert dataset.name == "nuscenes" and dataset.attribute_names == ("camera",)
    assert dataset.root == (tmp_path / "nus").resolve()
    frame = dataset.frame("sd1")
    assert (frame.width, frame.height, frame.relative_path) == (1600, 900, FRONT)
    assert frame.attributes["camera"] == "CAM_FRONT"
    gt = dataset.ground_truth(frame)
    assert gt.labels == ("car", "pedestrian")
    np.testing.assert_array_equal(gt.xyxy, np.array([[100.25, 200.5, 300, 400.75], [0, 10, 1600, 900]], np.float32))
    np.testing.assert_array_equal(gt.occlusion, np.array([0, 3], np.float32))
    assert np.isnan(gt.truncation).all() and not gt.ignore.any()
    back = dataset.ground_truth("sd0")
    assert back.labels == ("bus",) and np.isnan(back.occlusion[0])


@pytest.mark.parametrize("change, message", [
    ({"bbox_corners": [10.0, 2.0, 3.0, 4.0]}, "entry 1: box has x2 < x1"),
    ({"bbox_corners": [1700.0, 2.0, 1800.0, 4.0]}, "entry 1: box .* wholly outside"),
    ({"bbox_corners": [1.0, 2.0, 3.0]}, "entry 1: bbox_corners must be"),
    ({"bbox_corners": [1.0, None, 3.0, 4.0]}, "entry 1: bbox_corners value is not a number"),
    ({"visibility_token": "7"}, "entry 1: visibility_token must be 1-4"),
])
def test_nuscenes_malformed_boxes(tmp_path, change, message):
    path = make_nuscenes(tmp_path / "nus", [RECORDS[0], {**RECORDS[1], **change}])
    dataset = open_dataset(f"nuscenes:{tmp_path / 'nus'}")
    with pytest.raises(DataError, match=message) as info:
        dataset.ground_truth("sd1")
    assert info.value.path == str(path)


def test_nuscenes_malformed_files(tmp_path):
    make_nuscenes(tmp_path / "nus", [RECORDS[0], {**RECORDS[1], "filename": BACK}])
    with pytest.raises(DataError, match="sd1 has two filenames"):
        open_dataset(f"nuscenes:{tmp_path / 'nus'}")
    make_nuscenes(tmp_path / "nus", [{k: v for k, v in RECORDS[0].items() if k != "filename"}])
    with pytest.raises(DataError, match="entry 0 has no 'filename'"):
        open_dataset(f"nuscenes:{tmp_path / 'nus'}")
    with pytest.raises(ConfigError, match="no v1.0-\\*/image_annotations.json"):
        open_dataset(f"nuscenes:{tmp_path}")


def make_nuimages(dataroot, objects=None):
    tables = dataroot / "v1.0-val"
    tables.mkdir(parents=True)
    write_image(dataroot / FRONT, 1600, 900)
    sample_data = [
        {"token": "k1", "sample_token": "s1", "filename": FRONT, "fileformat": "jpg", "width": 1600, "height": 900,
         "is_key_frame": True, "timestamp": 1, "prev": "", "next": "w1"},
        {"token": "w1", "sample_token": "s1", "filename": "sweeps/CAM_FRONT/x.jpg", "fileformat": "jpg",
         "width": 1600, "height": 900, "is_key_frame": False, "timestamp": 2, "prev": "k1", "next": ""},
        {"token": "k2", "sample_token": "s2", "filename": BACK, "fileformat": "jpg", "width": 1600, "height": 900,
         "is_key_frame": True, "timestamp": 3, "prev": "", "next": ""},
    ]
    category = [{"token": "c-car", "name": "vehicle.car", "description": ""},
                {"token": "c-cone", "name": "movable_object.trafficcone", "description": ""},
                {"token": "c-bike", "name": "vehicle.bicycle", "description": ""}]
    objects = objects if objects is not None else [
        {"token": "o1", "sample_data_token": "k1", "category_token": "c-car", "attribute_tokens": [],
         "bbox": [10, 20, 110, 220], "mask": None},
        {"token": "o2", "sample_data_token": "k1", "category_token": "c-cone", "attribute_tokens": [],
         "bbox": [1, 2, 3, 4], "mask": None},
        {"token": "o3", "sample_data_token": "k1", "category_token": "c-bike", "attribute_tokens": [],
         "bbox": [1500, 800, 1700, 950], "mask": None},
    ]
    for name, records in (("sample_data", sample_data), ("category", category), ("object_ann", objects)):
        (tables / f"{name}.json").write_text(json.dumps(records))
    return tables


def test_nuimages(tmp_path):
    tables = make_nuimages(tmp_path / "nuim")
    for spec in (tmp_path / "nuim", tables, f"{tables}@{tmp_path / 'nuim'}"):
        dataset = open_dataset(f"nuimages:{spec}")
        assert [frame.frame_id for frame in dataset.frames] == ["k1", "k2"]  # the sweep w1 is left out
    frame = dataset.frame("k1")
    assert (frame.width, frame.height, frame.attributes["camera"]) == (1600, 900, "CAM_FRONT")
    assert frame.image_path == str((tmp_path / "nuim" / FRONT).resolve())
    gt = dataset.ground_truth(frame)
    assert gt.labels == ("car", "bicycle")
    np.testing.assert_array_equal(gt.xyxy, np.array([[10, 20, 110, 220], [1500, 800, 1600, 900]], np.float32))
    assert len(dataset.ground_truth("k2")) == 0


@pytest.mark.parametrize("change, message, at_open", [
    ({"sample_data_token": "w1"}, "sample_data_token w1 is no key frame", True),
    ({"sample_data_token": "zz"}, "sample_data_token zz is no key frame", True),
    ({"category_token": "c-x"}, "category_token c-x is not in category.json", True),
    ({"bbox": [5, 1, 4, 2]}, "entry 0: box has x2 < x1", False),
    ({"bbox": [5, 1, 4]}, "entry 0: bbox must be", False),
])
def test_nuimages_malformed(tmp_path, change, message, at_open):
    base = {"token": "o1", "sample_data_token": "k1", "category_token": "c-car", "bbox": [1, 2, 3, 4]}
    tables = make_nuimages(tmp_path / "nuim", [{**base, **change}])
    if at_open:
        with pytest.raises(DataError, match=message) as info:
            open_dataset(f"nuimages:{tables}")
    else:
        dataset = open_dataset(f"nuimages:{tables}")
        with pytest.raises(DataError, match=message) as info:
            dataset.ground_truth("k1")
    assert info.value.path == str(tables / "object_ann.json")


def test_nuimages_missing_table(tmp_path):
    tables = make_nuimages(tmp_path / "nuim")
    (tables / "category.json").unlink()
    with pytest.raises(DataError, match="category.json not found"):
        open_dataset(f"nuimages:{tables}")
