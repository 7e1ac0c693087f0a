"""Annotation files are untrusted: an image entry never leads outside the dataset's image folder."""

from __future__ import annotations

import json

import pytest

from dqi.datasets import open_dataset
from dqi.errors import DataError
from tests.datasets.test_bdd100k import make_bdd
from tests.datasets.test_coco import make_coco
from tests.helpers import write_image

ESCAPES = ["../../secret/private.png", "/etc/passwd", "val2017/../../outside.jpg"]


@pytest.mark.parametrize("name", ESCAPES)
def test_coco_file_name_outside_the_image_folder_is_refused(tmp_path, name):
    write_image(tmp_path / "secret" / "private.png", 4, 4)
    path = make_coco(tmp_path / "coco", annotations=[],
                     images=[{"id": 1, "file_name": "a.jpg", "width": 8, "height": 8}])
    data = json.loads(path.read_text())
    data["images"].append({"id": 2, "file_name": name, "width": 8, "height": 8})
    path.write_text(json.dumps(data))
    with pytest.raises(DataError, match=r"image 1: image .* lies outside the image folder") as error:
        open_dataset(f"coco:{tmp_path / 'coco'}")
    assert str(path) in str(error.value)


def test_coco_names_in_subfolders_inside_the_root_are_fine(tmp_path):
    path = make_coco(tmp_path / "coco", annotations=[],
                     images=[{"id": 1, "file_name": "sub/../a.jpg", "width": 8, "height": 8}])
    assert open_dataset(f"coco:{path}@{tmp_path / 'coco' / 'val2017'}").frames[0].relative_path == "sub/../a.jpg"


@pytest.mark.parametrize("name", ESCAPES)
def test_bdd100k_name_outside_the_image_folder_is_refused(tmp_path, name):
    frames = [{"name": name, "attributes": {}, "labels": []}]
    with pytest.raises(DataError, match="lies outside the image folder"):
        open_dataset(f"bdd100k:{make_bdd(tmp_path / 'bdd', frames)}")


def test_nuscenes_filename_outside_the_dataroot_is_refused(tmp_path):
    from tests.datasets.test_nuscenes import RECORDS, make_nuscenes

    records = [dict(record, filename="../../etc/x.jpg") for record in RECORDS]
    root = make_nuscenes(tmp_path / "nus", records=records, tables=False)
    with pytest.raises(DataError, match="lies outside the image folder"):
        open_dataset(f"nuscenes:{root}")
