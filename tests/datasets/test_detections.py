"""Detection files: KITTI result folders, COCO and BDD100K results JSON, and the two writers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dqi.datasets import open_dataset, read_detections, write_coco_results, write_kitti_results
from dqi.errors import DataError
from dqi.types import Boxes
from tests.helpers import make_kitti


@pytest.fixture
def kitti(tmp_path):
    return open_dataset(f"kitti:{make_kitti(tmp_path / 'kitti')}")


def write_results(folder, files):
    folder.mkdir(parents=True, exist_ok=True)
    for name, lines in files.items():
        (folder / name).write_text("".join(line + "\n" for line in lines))
    return folder


def test_kitti_result_folder(tmp_path, kitti):
    folder = write_results(tmp_path / "dets", {"000001.txt": [
        "Car -1 -1 -10 600.5 100.0 700.0 150.25 -1 -1 -1 -1000 -1000 -1000 -10 0.875",
        "Pedestrian -1 -1 -10 10 20 30 40 -1 -1 -1 -1000 -1000 -1000 -10 1",
        "Misc -1 -1 -10 10 20 30 40 -1 -1 -1 -1000 -1000 -1000 -10 0.5",
    ]})
    dets = read_detections(folder, kitti)
    assert sorted(dets) == ["000000", "000001"]
    assert len(dets["000000"]) == 0
    boxes = dets["000001"]
    assert boxes.labels == ("car", "pedestrian")  # Misc is no vocabulary class: dropped
    np.testing.assert_array_equal(boxes.xyxy, np.array([[600.5, 100, 640, 150.25], [10, 20, 30, 40]], np.float32))
    np.testing.assert_array_equal(boxes.scores, np.array([0.875, 1.0], np.float32))


def test_kitti_result_folder_without_dataset_keeps_boxes(tmp_path):
    folder = write_results(tmp_path / "dets", {"a.txt": [
        "Car -1 -1 -10 600.5 100.0 700.0 150.25 -1 -1 -1 -1000 -1000 -1000 -10 0.875"], "b.txt": []})
    dets = read_detections(folder)
    assert sorted(dets) == ["a", "b"]
    np.testing.assert_array_equal(dets["a"].xyxy, np.array([[600.5, 100, 700, 150.25]], np.float32))


@pytest.mark.parametrize("line, message", [
    ("Car -1 -1 -10 600.5 100.0 700.0 150.25 -1 -1 -1 -1000 -1000 -1000 -10", "expected 16 .* got 15"),
    ("Car -1 -1 -10 600.5 100.0 700.0 150.25 -1 -1 -1 -1000 -1000 -1000 -10 nan", "score.*not finite"),
    ("Car -1 -1 -10 600.5 100.0 700.0 150.25 -1 -1 -1 -1000 -1000 -1000 -10 1.5", "outside \\[0, 1\\]"),
    ("Car -1 -1 -10 600.5 100.0 500.0 150.25 -1 -1 -1 -1000 -1000 -1000 -10 0.5", "x2 < x1"),
    ("Car -1 -1 -10 641 100.0 700.0 150.25 -1 -1 -1 -1000 -1000 -1000 -10 0.5", "wholly outside the 640x300"),
    ("Car -1 -1 -10 600 x 700.0 150.25 -1 -1 -1 -1000 -1000 -1000 -10 0.5", "top.*not a number"),
])
def test_bad_kitti_result_lines(tmp_path, kitti, line, message):
    ok = "Car -1 -1 -10 1 1 2 2 -1 -1 -1 -1000 -1000 -1000 -10 0.5"
    folder = write_results(tmp_path / "dets", {"000001.txt": [ok, line]})
    with pytest.raises(DataError, match=message) as info:
        read_detections(folder, kitti)
    assert info.value.path == str(folder / "000001.txt") and info.value.line == 2


def test_kitti_result_file_of_unknown_frame(tmp_path, kitti):
    folder = write_results(tmp_path / "dets", {"000007.txt": []})
    with pytest.raises(DataError, match="'000007' matches no frame"):
        read_detections(folder, kitti)


def test_coco_results_match_numeric_kitti_ids(tmp_path, kitti):
    path = tmp_path / "dets.json"
    path.write_text(json.dumps([
        {"image_id": 1, "category_id": 3, "bbox": [600.0, 10.0, 100.0, 20.0], "score": 0.9},
        {"image_id": 1, "category_id": 1, "bbox": [1.0, 2.0, 3.0, 4.0], "score": 0.25},
        {"image_id": "000001", "category_id": 25, "bbox": [1.0, 2.0, 3.0, 4.0], "score": 0.3},  # giraffe
        {"image_id": 0, "category_id": 999, "category_name": "bus", "bbox": [0, 0, 4, 4], "score": 0.5},
    ]))
    dets = read_detections(path, kitti)
    assert dets["000001"].labels == ("car", "pedestrian")
    np.testing.assert_array_equal(dets["000001"].xyxy, np.array([[600, 10, 640, 30], [1, 2, 4, 6]], np.float32))
    np.testing.assert_array_equal(dets["000001"].scores, np.array([0.9, 0.25], np.float32))
    assert dets["000000"].labels == ("bus",)


def entry_error(tmp_path, dataset, entries):
    path = tmp_path / "dets.json"
    path.write_text(json.dumps(entries).replace('"NaN"', "NaN"))
    with pytest.raises(DataError) as info:
        read_detections(path, dataset)
    assert info.value.path == str(path)
    return str(info.value)


GOOD = {"image_id": 1, "category_id": 3, "bbox": [1, 2, 3, 4], "score": 0.5}


@pytest.mark.parametrize("bad, message", [
    ({"score": "NaN"}, "entry 1: score is not finite"),
    ({"score": 1.01}, "entry 1: score 1.01 is outside"),
    ({"score": "0.5"}, "entry 1: 'score' has the wrong type"),
    ({"image_id": 17}, "entry 1: image id 17 matches no frame"),
    ({"image_id": "1.5"}, "entry 1: image id '1.5' matches no frame"),
    ({"image_id": 1.0}, "entry 1: 'image_id' has the wrong type"),
    ({"bbox": [1, 2, -3, 4]}, "entry 1: bbox .* negative size"),
    ({"bbox": [1, 2, 3]}, "entry 1: bbox must be a list of 4"),
    ({"bbox": [1, "a", 3, 4]}, "entry 1: bbox value is not a number"),
    ({"bbox": [700, 2, 3, 4]}, "entry 1: box .* wholly outside"),
    ({"category_id": 12}, "entry 1: category_id 12 is not a COCO category"),
])
def test_bad_coco_entries(tmp_path, kitti, bad, message):
    import re

    assert re.search(message, entry_error(tmp_path, kitti, [GOOD, {**GOOD, **bad}]))


def test_missing_key_and_bad_json(tmp_path, kitti):
    assert "entry 1 has no 'score'" in entry_error(tmp_path, kitti, [GOOD, {k: v for k, v in GOOD.items()
                                                                          if k != "score"}])
    path = tmp_path / "broken.json"
    path.write_text('[\n{"image_id": 1,\n')
    with pytest.raises(DataError, match="not valid JSON") as info:
        read_detections(path, kitti)
    assert info.value.line == 3
    with pytest.raises(DataError, match="detections not found"):
        read_detections(tmp_path / "none.json", kitti)


def test_bdd_results_frames_and_flat_list(tmp_path):
    frames = [{"name": "a.jpg", "labels": [
        {"id": "1", "category": "car", "box2d": {"x1": 1.5, "y1": 2, "x2": 30, "y2": 40}, "score": 0.75},
        {"id": "2", "category": "rider", "box2d": {"x1": 5, "y1": 6, "x2": 7, "y2": 8}, "score": 0.5},
        {"id": "3", "category": "drivable area", "poly2d": []}]},
        {"name": "b.jpg"}]
    path = tmp_path / "bdd.json"
    path.write_text(json.dumps(frames))
    dets = read_detections(path)
    assert sorted(dets) == ["a.jpg", "b.jpg"]
    assert dets["a.jpg"].labels == ("car", "cyclist")
    np.testing.assert_array_equal(dets["a.jpg"].xyxy, np.array([[1.5, 2, 30, 40], [5, 6, 7, 8]], np.float32))
    assert len(dets["b.jpg"]) == 0
    flat = [{"name": "a.jpg", "timestamp": 1000, "category": "traffic light", "bbox": [1, 2, 3, 4], "score": 0.5}]
    path.write_text(json.dumps(flat))
    dets = read_detections(path)
    assert dets["a.jpg"].labels == ("traffic light",)
    np.testing.assert_array_equal(dets["a.jpg"].xyxy, np.array([[1, 2, 3, 4]], np.float32))
    path.write_text(json.dumps([{**flat[0], "bbox": [5, 2, 3, 4]}]))
    with pytest.raises(DataError, match="entry 0: box has x2 < x1"):
        read_detections(path)
    path.write_text(json.dumps([{"name": "a.jpg", "labels": [
        {"category": "car", "box2d": {"x1": 1, "y1": 2, "x2": 3, "y2": 4}, "score": math.nan}]}]))
    with pytest.raises(DataError, match=r"frame 0 \(a.jpg\) label 0: score is not finite"):
        read_detections(path)


def test_empty_results_give_empty_boxes_for_every_frame(tmp_path, kitti):
    path = tmp_path / "dets.json"
    path.write_text("[]")
    dets = read_detections(path, kitti)
    assert {key: len(value) for key, value in dets.items()} == {"000000": 0, "000001": 0}


def sample_detections():
    return {"000000": Boxes.empty(),
            "000001": Boxes(np.array([[600.5, 100, 640, 150.25], [10, 20, 30.125, 40], [1, 2, 3, 4]], np.float32),
                            np.array([0.875, 0.5, 0.125], np.float32), ("car", "van", "traffic light"))}


def test_coco_writer_round_trip(tmp_path, kitti):
    path = tmp_path / "out" / "dets.json"
    write_coco_results(path, sample_detections(), kitti)
    entries = json.loads(path.read_text())
    assert [(e["image_id"], e["category_id"], e["category_name"]) for e in entries] == [
        (1, 3, "car"), (1, 0, "van"), (1, 10, "traffic light")]
    assert entries[1]["bbox"] == [10.0, 20.0, 20.125, 20.0]
    back = read_detections(path, kitti)
    expected = sample_detections()
    for frame_id in expected:
        assert back[frame_id].labels == expected[frame_id].labels
        np.testing.assert_allclose(back[frame_id].xyxy, expected[frame_id].xyxy, atol=1e-3)
        np.testing.assert_allclose(back[frame_id].scores, expected[frame_id].scores, atol=1e-6)
    assert [p.name for p in path.parent.iterdir()] == ["dets.json"]  # no temp file left


def test_kitti_writer_round_trip(tmp_path, kitti):
    folder = tmp_path / "kitti_out"
    write_kitti_results(folder, sample_detections())
    assert (folder / "000000.txt").read_text() == ""
    lines = (folder / "000001.txt").read_text().splitlines()
    assert lines[0] == "Car -1 -1 -10 600.50 100.00 640.00 150.25 -1 -1 -1 -1000 -1000 -1000 -10 0.875000"
    assert lines[2].startswith("traffic_light ")
    back = read_detections(folder, kitti)
    assert back["000001"].labels == ("car", "van", "traffic light")
    np.testing.assert_allclose(back["000001"].xyxy, sample_detections()["000001"].xyxy, atol=0.005)
    with pytest.raises(DataError, match="cannot be a KITTI result file name"):
        write_kitti_results(folder, {"../x": Boxes.empty()})


def test_coco_writer_rejects_unknown_frames(tmp_path, kitti):
    with pytest.raises(DataError, match="'000009'"):
        write_coco_results(tmp_path / "d.json", {"000009": Boxes.empty()}, kitti)


def test_frame_errors_fail_the_frame_of_a_bad_entry_in_every_format(tmp_path, kitti):
    """With `frame_errors`, a bad entry of a known frame fails that frame; the others are read as usual."""
    ok = "Car -1 -1 -10 1 1 2 2 -1 -1 -1 -1000 -1000 -1000 -10 0.5"
    folder = write_results(tmp_path / "dets", {"000000.txt": [ok], "000001.txt": [ok, ok.replace("0.5", "7")]})
    errors: dict = {}
    dets = read_detections(folder, kitti, frame_errors=errors)
    assert sorted(dets) == ["000000"] and len(dets["000000"]) == 1
    assert list(errors) == ["000001"] and errors["000001"].line == 2 and "outside [0, 1]" in errors["000001"].message

    coco = tmp_path / "coco.json"
    coco.write_text(json.dumps([GOOD, {**GOOD, "bbox": [700, 2, 3, 4]}, {**GOOD, "bbox": [1, 2, -3, 4]},
                                {**GOOD, "image_id": 0}]))
    errors = {}
    dets = read_detections(coco, kitti, frame_errors=errors)
    assert sorted(dets) == ["000000"] and list(errors) == ["000001"]
    assert "entry 1: box" in str(errors["000001"]) and "wholly outside" in str(errors["000001"])  # the first kept
    bdd = [{"name": "a.jpg", "labels": [{"category": "car", "box2d": {"x1": 1, "y1": 2, "x2": 3, "y2": 4},
                                         "score": 2.0}]},
           {"name": "b.jpg", "labels": [{"category": "car", "box2d": {"x1": 1, "y1": 2, "x2": 3, "y2": 4},
                                         "score": 0.5}]}]
    flat = [{"name": "a.jpg", "category": "car", "bbox": [5, 2, 3, 4], "score": 0.5},
            {"name": "b.jpg", "category": "car", "bbox": [1, 2, 3, 4], "score": 0.5}]
    for entries, fragment in ((bdd, "frame 0 (a.jpg) label 0: score 2 is outside"), (flat, "entry 0: box has x2 < x1")):
        path = tmp_path / "bdd.json"
        path.write_text(json.dumps(entries))
        errors = {}
        dets = read_detections(path, frame_errors=errors)
        assert sorted(dets) == ["b.jpg"] and list(errors) == ["a.jpg"] and fragment in str(errors["a.jpg"])
    # What cannot be tied to a frame still fails the file.
    coco.write_text(json.dumps([GOOD, {**GOOD, "image_id": 17}]))
    with pytest.raises(DataError, match="image id 17 matches no frame"):
        read_detections(coco, kitti, frame_errors={})
