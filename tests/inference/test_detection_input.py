"""The boxes of a model's detection features in `dqi predict` and `dqi monitor` (`dqi.inference.detection_input`).

The property (issue 40, item 4): over the formats `dqi detect` writes (COCO results JSON, a KITTI result folder),
predict and monitor read the same boxes for the same frames as train, eval and label do. The readers each
command calls are compared on boxes drawn by hypothesis (boxes reaching past the image border, which the
readers clip, integer COCO image ids against zero-padded file names); the commands themselves are compared
end to end on one world (`test_predict_monitor_and_eval_score_the_same_frames_alike`).
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dqi.cli import main
from dqi.datasets import open_dataset, read_detections, write_coco_results, write_kitti_results
from dqi.errors import ConfigError, DataError
from dqi.inference.detection_input import boxes_of_images, resolve_detection_input
from dqi.training.closed_form import _read_detections as training_read
from dqi.types import Boxes
from tests.helpers import write_dataset, write_image

WIDTH, HEIGHT, FRAMES = 64, 48, 4


class _Model:
    """A stand-in for a predictor: whether it reads boxes is all the rule looks at."""

    def __init__(self, needs: bool) -> None:
        self.needs_detections, self.model_name = needs, "online-dqi" if needs else "saliency"


@pytest.fixture(scope="module")
def kitti(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("kitti")
    for i in range(FRAMES):
        write_image(root / "image_2" / f"{i:06d}.png", WIDTH, HEIGHT)
        (root / "label_2").mkdir(exist_ok=True)
        (root / "label_2" / f"{i:06d}.txt").write_text("")
    return root


def test_the_rule_of_detector_detections_and_dataset(kitti, tmp_path):
    images = sorted((kitti / "image_2").glob("*.png"))
    results = tmp_path / "d.json"
    results.write_text(json.dumps([{"image_id": 3, "category_id": 3, "bbox": [10, 20, 30, 40], "score": 0.9}]))
    online, saliency = _Model(True), _Model(False)
    assert resolve_detection_input(saliency).boxes is None and resolve_detection_input(saliency).detector is None
    assert resolve_detection_input(saliency, detector="default").detector is None  # a model without boxes: ignored
    ran = resolve_detection_input(online, detector="default", preset="yolov4", names=None)
    assert ran.detector == "default" and ran.options == {"preset": "yolov4", "score_threshold": None, "names": None}
    read = resolve_detection_input(online, detections=results, images=images, input_spec=str(kitti / "image_2"))
    # the integer image id 3 is the frame 000003.png; its box clipped to the 64x48 image, as train reads it
    assert read.boxes_of(images[3]).xyxy.tolist() == [[10.0, 20.0, 40.0, 48.0]] and len(read.boxes_of(images[0])) == 0
    with pytest.raises(ConfigError, match="not both"):
        resolve_detection_input(online, detector="default", detections=results, images=images)
    with pytest.raises(ConfigError, match="needs the detector's boxes.*--detector SPEC or --detections PATH"):
        resolve_detection_input(online)
    with pytest.raises(ConfigError, match="no detector runs here"):
        resolve_detection_input(online, detections=results, images=images, score=0.5)
    with pytest.raises(ConfigError, match="no detections file is read here"):
        resolve_detection_input(online, detector="default", dataset=f"kitti:{kitti}")
    with pytest.raises(ConfigError, match="for a video or camera give --detector"):
        resolve_detection_input(online, detections=results, images=None)


def test_a_file_that_names_none_of_the_frames_is_an_error_naming_the_count(kitti, tmp_path, capsys):
    images = sorted((kitti / "image_2").glob("*.png"))
    folder = str(kitti / "image_2")
    empty = tmp_path / "empty.json"
    empty.write_text("[]")
    with pytest.raises(DataError, match=r"0 of 4 frames matched; it names no image at all"):
        boxes_of_images(empty, images, input_spec=folder)
    elsewhere = tmp_path / "elsewhere.json"
    elsewhere.write_text(json.dumps([{"image_id": "n015-token", "category_id": 3, "bbox": [1, 1, 5, 5],
                                      "score": 0.5}]))
    with pytest.raises(DataError, match=r"0 of 4 frames matched; it names 1 other images.*--dataset SPEC"):
        boxes_of_images(elsewhere, images, input_spec=folder)
    some = tmp_path / "some.json"
    some.write_text(json.dumps([{"image_id": i, "category_id": 3, "bbox": [1, 1, 5, 5], "score": 0.5}
                                for i in (0, 1, 7)]))
    found = boxes_of_images(some, images[:3], input_spec=str(kitti / "image_2" / "00000[0-2].png"))
    assert [len(found[str(path)]) for path in images[:3]] == [1, 1, 0]
    err = capsys.readouterr().err
    assert "2 of the 3 frames" in err and "the other 1 have none there" in err and "entries of 1 images" in err
    # with the dataset the file was written for, it is read as train reads it: an id of no frame fails it
    with pytest.raises(DataError, match="image id 7 matches no frame"):
        boxes_of_images(some, images, dataset=f"kitti:{kitti}", input_spec=folder)
    stranger = tmp_path / "stranger.png"
    write_image(stranger, WIDTH, HEIGHT)
    with pytest.raises(DataError, match="1 of the 2 images of INPUT are not frames of the kitti dataset"):
        boxes_of_images(some, [images[0], stranger], dataset=f"kitti:{kitti}")


# -- the property: every command reads the same boxes ------------------------------------------------------------
coordinate = st.floats(-20, WIDTH + 20, allow_nan=False, width=32)
detection = st.tuples(coordinate, coordinate, st.floats(1, 40, width=32), st.floats(1, 40, width=32),
                      st.floats(0, 1, width=32), st.sampled_from(["car", "pedestrian", "cyclist", "truck"]))


def _boxes(rows) -> Boxes:
    kept = [(x, y, w, h, s, label) for x, y, w, h, s, label in rows
            if x + w > 1 and y + h > 1 and x < WIDTH - 1 and y < HEIGHT - 1]  # one wholly outside is a bad entry
    return Boxes(np.array([[x, y, x + w, y + h] for x, y, w, h, _, _ in kept], np.float32).reshape(-1, 4),
                 np.array([s for *_, s, _ in kept], np.float32), tuple(label for *_, label in kept))


def _same(a: dict, b: dict, frames) -> None:
    for frame_id in frames:
        assert a[frame_id].labels == b[frame_id].labels, frame_id
        assert np.array_equal(a[frame_id].xyxy, b[frame_id].xyxy), frame_id
        assert np.array_equal(a[frame_id].scores, b[frame_id].scores), frame_id


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frames=st.lists(st.lists(detection, max_size=4), min_size=FRAMES, max_size=FRAMES),
       kind=st.sampled_from(["coco", "kitti"]))
def test_predict_monitor_train_eval_and_label_read_the_same_boxes(kitti, frames, kind):
    spec = f"kitti:{kitti}"
    dataset = open_dataset(spec)
    drawn = {f"{i:06d}": _boxes(rows) for i, rows in enumerate(frames)}
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / ("d.json" if kind == "coco" else "results")
        if kind == "coco":
            write_coco_results(path, drawn, dataset)  # what `dqi detect --out` writes
        else:
            write_kitti_results(path, drawn)  # what `dqi detect --kitti-out` writes
        if kind == "coco" and not any(len(boxes) for boxes in drawn.values()):
            with pytest.raises(DataError, match="0 of 4 frames matched"):
                boxes_of_images(path, [frame.image_path for frame in dataset.frames], input_spec=str(kitti / "image_2"))
            return
        label = read_detections(path, dataset, frame_errors={})  # `dqi label`
        train, _ = training_read(str(path), spec)  # `dqi train` and `dqi eval` of a closed-form or hybrid model
        images = [Path(frame.image_path) for frame in dataset.frames]
        for given_dataset in (None, spec):  # `dqi predict` and `dqi monitor`, with and without --dataset
            online = boxes_of_images(path, images, dataset=given_dataset, input_spec=str(kitti / "image_2"))
            _same(label, {frame.frame_id: online[str(image)] for frame, image in zip(dataset.frames, images)},
                  drawn)
        _same(label, train, drawn)
        for frame_id, boxes in label.items():  # clipped to the image, as the readers promise
            assert (boxes.xyxy[:, [0, 2]] <= WIDTH).all() and (boxes.xyxy[:, [1, 3]] <= HEIGHT).all(), frame_id
            assert (boxes.xyxy >= 0).all(), frame_id


# -- the commands, end to end -----------------------------------------------------------------------------------
def test_predict_monitor_and_eval_score_the_same_frames_alike(tmp_path):
    root, kitti_results, _ = write_dataset(tmp_path / "w", n=8)
    spec = f"kitti:{root}"
    coco = tmp_path / "d.json"
    assert main(["detect", "--dataset", spec, "--detector", f"file:{kitti_results}", "--out", str(coco),
                 "--kitti-out", str(tmp_path / "dk"), "--workers", "1"]) == 0
    labels = tmp_path / "labels.parquet"
    assert main(["label", "--dataset", spec, "--detections", str(coco), "--out", str(labels), "--workers", "1",
                 "--no-progress"]) == 0
    run = tmp_path / "run"
    assert main(["train", "--labels", str(labels), "--model", "online-dqi", "--detections", str(coco),
                 "--dataset", spec, "--out", str(run)]) == 0
    onnx = tmp_path / "flag.onnx"
    assert main(["export", "--run", str(run), "--out", str(onnx)]) == 0
    folder = root / "image_2"
    for name, detections in (("coco", coco), ("kitti", tmp_path / "dk")):
        evaluated = tmp_path / f"eval_{name}.csv"
        assert main(["eval", "--run", str(run), "--labels", str(labels), "--split", "all", "--detections",
                     str(detections), "--dataset", spec, "--out", str(tmp_path / f"eval_{name}.json"),
                     "--predictions", str(evaluated)]) == 0
        expected = pd.read_csv(evaluated, dtype={"frame_id": str}).set_index("frame_id")["pred"]
        predicted = tmp_path / f"p_{name}.csv"
        assert main(["predict", "--run", str(onnx), str(folder), "--detections", str(detections), "--out",
                     str(predicted)]) == 0
        rows = pd.read_csv(predicted)
        ids = [Path(source).stem for source in rows["source"]]
        assert rows["dqi"].to_numpy() == pytest.approx(expected.loc[ids].to_numpy(), abs=1e-4), name
        records = tmp_path / f"m_{name}.jsonl"
        assert main(["monitor", "--run", str(onnx), str(folder), "--detections", str(detections), "--out",
                     str(records)]) == 0
        raw = [json.loads(line)["raw"] for line in records.read_text().splitlines() if '"frame"' in line]
        assert raw == pytest.approx(rows["dqi"].to_numpy(), abs=1e-4), name
    # the same frames as `images:` of a copy, keyed by the same stems: the same scores
    copy = shutil.copytree(folder, tmp_path / "copy")
    again = tmp_path / "p_copy.csv"
    assert main(["predict", "--run", str(onnx), f"images:{copy}", "--detections", str(coco), "--out",
                 str(again)]) == 0
    assert pd.read_csv(again)["dqi"].tolist() == pd.read_csv(tmp_path / "p_coco.csv")["dqi"].tolist()
