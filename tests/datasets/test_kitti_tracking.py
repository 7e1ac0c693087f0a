"""kitti-tracking: reader on hand-written tracking folders and on `dqi synth --drive`'s, the schedule readers."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dqi.datasets import open_dataset, read_detections, write_coco_results
from dqi.datasets.classmap import DONTCARE
from dqi.datasets.kitti_tracking import iter_drives, read_drives, read_schedule
from dqi.errors import ConfigError, DataError
from dqi.types import Boxes, GroundTruth
from tests.helpers import in_worker_process, write_image

# KITTI tracking's own style: integer truncation levels, DontCare with track id -1, an ignored object (2)
LINES_0000 = [
    "0 -1 DontCare -1 -1 -10.000000 219.310000 188.490000 245.500000 218.560000 -1000.000000 -1000.000000 "
    "-1000.000000 -10.000000 -1.000000 -1.000000 -1.000000",
    "0 0 Van 0 0 -1.793451 296.744956 161.752147 455.226042 292.372804 2.000000 1.823255 4.433886 -4.552284 "
    "1.858523 13.410495 -2.115488",
    "1 0 Van 0 0 -1.796862 294.898777 156.024256 452.199718 284.621269 2.000000 1.823255 4.433886 -4.650955 "
    "1.766774 13.581085 -2.121565",
    "1 1 Cyclist 0 0 -1.935161 745.017137 156.393157 768.759827 232.139849 1.739063 0.824591 1.785241 1.640400 "
    "1.675660 5.776261 -1.675458",
    "1 2 Pedestrian 2 1 0.5 10 20 30 60 1.7 0.6 0.8 2.0 1.65 20.0 0.4",
]


def make_tracking(root, lines=None):
    """ROOT/training: sequence 0000 (frames 0, 1; 1242x375), sequence 0003 (frame 0, 620x188)."""
    training = root / "training"
    for frame in (0, 1):
        write_image(training / "image_02" / "0000" / f"{frame:06d}.png", 1242, 375)
    write_image(training / "image_02" / "0003" / "000000.png", 620, 188)
    (training / "label_02").mkdir(parents=True)
    (training / "label_02" / "0000.txt").write_text("\n".join(LINES_0000 if lines is None else lines) + "\n")
    (training / "label_02" / "0003.txt").write_text("")
    return root


def test_frames_in_time_order_with_unique_ids(tmp_path):
    dataset = open_dataset(f"kitti-tracking:{make_tracking(tmp_path / 't')}")
    assert dataset.name == "kitti-tracking"
    assert [frame.frame_id for frame in dataset.frames] == ["0000_000000", "0000_000001", "0003_000000"]
    frame = dataset.frame("0000_000001")
    assert dict(frame.attributes) == {"sequence": "0000", "frame": "1", "timestamp": "0.100"}
    assert frame.relative_path == "0000/000001.png" and (frame.width, frame.height) == (1242, 375)
    assert dataset.attribute_names == ("sequence", "frame", "timestamp")
    assert [frame.frame_id for frame in open_dataset(f"kitti-tracking:{tmp_path / 't' / 'training'}:3").frames] == \
        ["0003_000000"]
    assert len(open_dataset(f"kitti-tracking:{tmp_path / 't'}:3,0")) == 3
    with pytest.raises(ConfigError, match="no sequence 7"):
        open_dataset(f"kitti-tracking:{tmp_path / 't'}:7")
    with pytest.raises(ConfigError, match="does not exist"):
        open_dataset(f"kitti-tracking:{tmp_path / 'none'}")
    with pytest.raises(ConfigError, match="no image_02"):
        open_dataset(f"kitti-tracking:{tmp_path}")


def test_ground_truth_with_track_ids(tmp_path):
    dataset = open_dataset(f"kitti-tracking:{make_tracking(tmp_path / 't')}")
    first = dataset.ground_truth("0000_000000")
    assert first.labels == (DONTCARE, "van") and first.track_ids.tolist() == [-1, 0]
    assert first.ignore.tolist() == [True, False]
    second = dataset.ground_truth("0000_000001")
    assert second.labels == ("van", "cyclist", "pedestrian")
    assert second.track_ids.tolist() == [0, 1, 2]
    assert second.ignore.tolist() == [False, False, True]  # truncation 2: an object the annotators ignored
    assert second.occlusion.tolist() == [0, 0, 1] and math.isnan(second.truncation[2])
    assert len(dataset.ground_truth("0003_000000")) == 0
    labels, attributes, _ = in_worker_process(dataset, "0000_000001")  # the label cache does not cross processes
    assert labels == ("van", "cyclist", "pedestrian") and attributes["sequence"] == "0000"
    assert GroundTruth.empty().track_ids.shape == (0,)
    assert GroundTruth(np.zeros((1, 4)), ("car",)).track_ids.tolist() == [-1]  # every other reader: no track


@pytest.mark.parametrize("line, message", [
    ("1 0 Van 0 0 -1.79 294.9 156.0 452.2 284.6 2.0 1.8 4.4 -4.6 1.8 13.6", "expected 17 or 18"),
    ("1 x Van 0 0 -1.79 294.9 156.0 452.2 284.6 2.0 1.8 4.4 -4.6 1.8 13.6 -2.1", "field 2 \\(track id\\)"),
    ("1.5 0 Van 0 0 -1.79 294.9 156.0 452.2 284.6 2.0 1.8 4.4 -4.6 1.8 13.6 -2.1", "field 1 \\(frame\\)"),
    ("1 0 Van 0.5 7 -1.79 294.9 156.0 452.2 284.6 2.0 1.8 4.4 -4.6 1.8 13.6 -2.1", "field 5 \\(occluded\\)"),
    ("1 0 Van 0 0 -1.79 294.9 156.0 nan 284.6 2.0 1.8 4.4 -4.6 1.8 13.6 -2.1", "field 9 \\(right\\)"),
])
def test_a_malformed_line_is_one_error_naming_file_and_line(tmp_path, line, message):
    root = make_tracking(tmp_path / "t", [*LINES_0000[:2], line])
    dataset = open_dataset(f"kitti-tracking:{root}")
    with pytest.raises(DataError, match=message) as error:
        dataset.ground_truth("0000_000000")  # the whole file is checked, not only this frame's lines
    assert error.value.path.endswith("label_02/0000.txt") and error.value.line == 3
    assert str(error.value).startswith(f"{root / 'training' / 'label_02' / '0000.txt'}:3: ")


def test_a_missing_label_file_fails_its_frames_only(tmp_path):
    root = make_tracking(tmp_path / "t")
    (root / "training" / "label_02" / "0003.txt").unlink()
    dataset = open_dataset(f"kitti-tracking:{root}")
    assert len(dataset.ground_truth("0000_000000")) == 2
    with pytest.raises(DataError, match="label file of sequence 0003 not found"):
        dataset.ground_truth("0003_000000")


def test_detection_files_key_the_frames_by_their_ids(tmp_path):
    dataset = open_dataset(f"kitti-tracking:{make_tracking(tmp_path / 't')}")
    boxes = Boxes(np.array([[1, 2, 30, 40]], np.float32), np.array([0.9], np.float32), ("car",))
    write_coco_results(tmp_path / "det.json", {"0000_000001": boxes, "0003_000000": Boxes.empty()}, dataset)
    read = read_detections(tmp_path / "det.json", dataset)
    assert set(read) == {"0000_000000", "0000_000001", "0003_000000"}
    assert len(read["0000_000001"]) == 1 and len(read["0000_000000"]) == 0


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    from dqi.synth.drive import DriveSettings, generate_drives

    out = tmp_path_factory.mktemp("drives")
    settings = DriveSettings(seed=2, size=(320, 96), seconds=(2.0, 2.5), clean_share=0.5)
    return out, settings, generate_drives(out, 3, settings, progress=False)


def test_synth_drives_round_trip_through_the_reader(drives):
    from dqi.synth.drive import render_frame

    out, settings, made = drives
    dataset = open_dataset(f"kitti-tracking:{out}")
    assert len(dataset) == sum(drive.frames for drive in made)
    for drive in made:
        for index in (0, drive.frames // 2, drive.frames - 1):
            frame = dataset.frame(f"{drive.sequence}_{index:06d}")
            truth = dataset.ground_truth(frame)
            _, labels = render_frame(drive, index)
            assert len(truth) == len(labels)  # every type maps to the vocabulary
            assert truth.track_ids.tolist() == [tid for tid, _ in labels]
            assert truth.ignore.tolist() == [label.kind == "DontCare" for _, label in labels]
            np.testing.assert_allclose(truth.xyxy, [label.box for _, label in labels], atol=0.006)
            episode = next((e for e in drive.episodes if index in e), None)
            assert frame.attributes["episode"] == (episode.kind if episode else "")
            assert float(frame.attributes["timestamp"]) == pytest.approx(index / 10)


def test_the_schedule_and_drives_read_back(drives):
    out, settings, made = drives
    schedule = read_schedule(out)
    assert schedule == {drive.sequence: drive.episodes for drive in made}
    assert read_schedule(out / "training") == schedule
    rows = read_drives(out)
    assert [(row.sequence, row.frames, row.clean, row.fps) for row in rows] == \
        [(d.sequence, d.frames, d.clean, 10.0) for d in made]
    walked = list(iter_drives(open_dataset(f"kitti-tracking:{out}")))
    assert [w.sequence for w in walked] == [d.sequence for d in made]
    for walk, drive in zip(walked, made):
        assert [int(f.attributes["frame"]) for f in walk.frames] == list(range(drive.frames))
        assert walk.episodes == drive.episodes and walk.fps == 10.0
        for episode in drive.episodes:
            assert walk.episode_at(episode.start_frame) == episode
    with pytest.raises(ConfigError, match="no schedule.csv"):
        read_schedule(out / "training" / "image_02")


def test_a_bad_schedule_row_names_its_line(drives, tmp_path):
    import shutil

    out, _, made = drives
    copy = tmp_path / "copy"
    shutil.copytree(out / "training", copy / "training", ignore=shutil.ignore_patterns("image_02"))
    (copy / "training" / "image_02").mkdir()
    schedule = copy / "training" / "schedule.csv"
    text = schedule.read_text().splitlines()
    text.append("0000,9,fog,5,99999,0.5,9999.9,0.5,1,1")
    schedule.write_text("\n".join(text) + "\n")
    with pytest.raises(DataError, match="past the drive") as error:
        read_schedule(copy)
    assert error.value.line == len(text)
    schedule.write_text("drive,kind\n0000,fog\n")
    with pytest.raises(DataError, match="no episode, start_frame"):
        read_schedule(copy)


def test_track_ids_do_not_change_what_other_readers_give(tmp_path):
    truth = GroundTruth(np.zeros((2, 4)), ("car", "van"), track_ids=[3, 4])
    assert dataclasses.replace(truth, track_ids=None).track_ids.tolist() == [-1, -1]
    with pytest.raises(ValueError, match="track_ids has 1 entries"):
        GroundTruth(np.zeros((2, 4)), ("car", "van"), track_ids=[3])
