"""`dqi monitor` and `dqi predict` with a flagger: no `--run` (the package's) or `--run DIR` of an exported one.

The real default detector runs on a few 310x94 frames (seconds each on a shared 2-core machine): two synthetic
scenes, then two black frames it finds nothing in. The flagger of the fixture (tests/inference/flagger_fixture.py)
predicts the mean detection score, so the black frames score 0 and raise the alarm at its threshold.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from dqi.cli import main
from dqi.errors import DataError
from dqi.inference import shipped
from dqi.monitor import Monitor
from dqi.synth import synthesize
from tests.inference.flagger_fixture import THRESHOLD, make_flagger

pytestmark = pytest.mark.slow
SIZE = (310, 94)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("flagged")
    flagger = make_flagger(root / "flagger")
    frames = root / "frames"
    frames.mkdir()
    for i in range(4):
        image = synthesize(i, 5, SIZE)[0] if i < 2 else np.zeros((SIZE[1], SIZE[0], 3), np.uint8)
        cv2.imwrite(str(frames / f"{i:06d}.png"), image)
    return root, flagger, frames


def test_monitor_without_run_uses_the_package_flagger_its_detector_and_threshold(setup, monkeypatch, capsys):
    root, flagger, frames = setup
    monkeypatch.setattr(shipped, "ASSETS", flagger)  # the package's assets folder is where the loader looks
    out, video = root / "records.jsonl", root / "annotated.avi"
    assert main(["monitor", str(frames), "--out", str(out), "--video-out", str(video), "--k", "1",
                 "--release-k", "1", "--ema", "1"]) == 0
    err = capsys.readouterr().err
    assert "the package's flagger (detection_summary_f1, predicted F1) on the default detector's boxes, preset " \
           "yolov4; alarm when it stays under 0.300, its 5 % false-alarm point" in err
    records = [json.loads(line) for line in out.read_text().splitlines()]
    frames_seen = [r for r in records if r["type"] == "frame"]
    assert [r["alarm"] for r in frames_seen] == [False, False, True, True]
    assert frames_seen[0]["raw"] > THRESHOLD and frames_seen[2]["raw"] == pytest.approx(0.0, abs=1e-6)
    summary = records[-1]
    assert summary["type"] == "summary" and summary["threshold"] == THRESHOLD and summary["flagger"] is not None
    assert summary["alarm_events"] == 1 and summary["alarmed_s"] == pytest.approx(0.2)
    assert summary["latency_ms"]["detector"]["frames"] == 4
    line = err.strip().splitlines()[-1]
    assert line.startswith("dqi monitor: 4 frames (0 dropped), 1 alarm, 0.2 s alarmed (50 % of 0.4 s), ")
    assert "frames/s, slowest stage detector " in line
    # the annotated video: boxes drawn on the scenes (pixels changed above the panel), none on the black frames
    capture = cv2.VideoCapture(str(video))
    decoded = [capture.read()[1] for _ in range(4)]
    capture.release()
    originals = [cv2.imread(str(p)) for p in sorted(frames.glob("*.png"))]
    body = (slice(30, 50), slice(4, -4))  # under the state text, above the panel and its caption, inside the border
    changed = [(np.abs(d[body].astype(int) - o[body].astype(int)).max(axis=2) > 60).mean()
               for d, o in zip(decoded, originals)]
    assert changed[0] > 0.01 and changed[2] < 0.002, changed
    assert decoded[2][0, 50:250, 2].mean() > 180  # the red border of the alarm


def test_monitor_temporal_adds_the_temporal_features_of_the_boxes_to_each_frame_record(setup, monkeypatch):
    from dqi.detectors import create_detector
    from dqi.monitor.temporal import TEMPORAL_FEATURES, TemporalFeatures

    root, flagger, frames = setup
    monkeypatch.setattr(shipped, "ASSETS", flagger)
    out = root / "temporal.jsonl"
    assert main(["monitor", str(frames), "--out", str(out), "--temporal"]) == 0
    records = [r for r in map(json.loads, out.read_text().splitlines()) if r["type"] == "frame"]
    detector, reference = create_detector("default", preset="yolov4"), TemporalFeatures()
    for index, (record, path) in enumerate(zip(records, sorted(frames.glob("*.png")), strict=True)):
        image = cv2.imread(str(path))
        reference.update(detector.detect([image])[0], image.shape[1], image.shape[0], index / 10)  # a folder: 10/s
        assert list(record["temporal"]) == list(TEMPORAL_FEATURES)
        assert record["temporal"] == pytest.approx(reference.last)
    assert records[2]["temporal"]["count_change"] < 0  # the scene's boxes are gone on the first black frame


def test_predict_with_a_flagger_folder_and_a_detector_it_was_not_fitted_on(setup, capsys):
    root, flagger, frames = setup
    out = root / "preds.csv"
    assert main(["predict", "--run", str(flagger), str(frames), "--out", str(out)]) == 0
    printed = capsys.readouterr()
    assert f"the flagger of {flagger}" in printed.err
    lines = out.read_text().splitlines()
    assert lines[0] == "source,frame,timestamp,f1" and len(lines) == 5
    scores = [float(line.split(",")[-1]) for line in lines[1:]]
    assert scores[0] > THRESHOLD and scores[2:] == [0.0, 0.0]
    assert "2 of 4 frames flagged: predicted F1 under 0.300, its 5 % false-alarm point on validation frames" \
        in printed.out
    assert main(["predict", "--run", str(flagger), str(frames), "--out", str(root / "p2.csv"),
                 "--detector", "torchvision:fcos"]) == 2
    assert "fitted on the boxes of --detector default" in capsys.readouterr().err
    # the int8 ONNX export of the same weights: near the same boxes, so near the same scores, torch-free
    assert main(["predict", "--run", str(flagger), str(frames), "--out", str(root / "fast.csv"),
                 "--detector", "default-fast"]) == 0
    assert "on the default-fast detector's boxes, preset yolov4 (it was fitted on default's)" in capsys.readouterr().err
    fast = [float(line.split(",")[-1]) for line in (root / "fast.csv").read_text().splitlines()[1:]]
    assert fast[2:] == [0.0, 0.0] and fast[0] == pytest.approx(scores[0], abs=0.05)


def test_monitor_from_flagger_in_python(setup):
    _, flagger, frames = setup
    monitor = Monitor.from_flagger(flagger, device="cpu", threads=1, k=1, release_k=1, ema=1.0)
    assert monitor.config.threshold == THRESHOLD and monitor.flagger.name == "detection_summary_f1"
    image = cv2.imread(str(sorted(frames.glob("*.png"))[0]))
    record = monitor.update(image, 0.0)
    assert len(monitor.last_detections) > 0 and record.raw == pytest.approx(
        float(np.mean(monitor.last_detections.scores)), abs=1e-5)
    assert set(monitor.last_stages) >= {"detector", "features", "network", "smoothing"}


def test_no_flagger_in_the_package_is_one_error_naming_the_file(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(shipped, "ASSETS", tmp_path)
    assert main(["monitor", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "this package has no shipped flagger" in err and str(tmp_path / "flagger.json") in err
    with pytest.raises(DataError, match="give --run MODEL"):
        shipped.load_flagger()
