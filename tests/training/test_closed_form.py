"""Closed-form predictors end to end: dqi train -> eval -> export -> predict, with any target."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dqi.cli import main
from dqi.datasets import open_dataset, read_detections, split_frames
from dqi.inference.runtime import Predictor
from dqi.quality.index import compute_dqi
from dqi.quality.labeling import label_dataset
from tests.helpers import write_dataset


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root, results, _ = write_dataset(tmp_path_factory.mktemp("kitti") / "kitti", n=30, size=(96, 64))
    labels = root.parent / "labels.parquet"
    label_dataset(f"kitti:{root}", results, labels, workers=1, progress=False)
    return {"root": root, "results": results, "labels": labels}


def vary_f1(labels: Path) -> Path:
    """The labels with an F1 that varies: the tiny worlds' detector scores F1 0.8 on every frame, and a
    constant target is refused (`dqi.quality.labels.check_varies`)."""
    table = pd.read_parquet(labels)
    table["f1"] = np.linspace(0.1, 0.9, len(table))
    out = labels.with_name("varied_" + labels.name)
    table.to_parquet(out)
    return out


def test_saliency_line_is_least_squares_on_the_train_frames(world, tmp_path, capsys):
    run = tmp_path / "saliency"
    assert main(["train", "--model", "saliency", "--labels", str(world["labels"]), "--out", str(run)]) == 0
    table = pd.read_parquet(world["labels"])
    train, val, test = split_frames(table["frame_id"], val_fraction=0.2, test_fraction=0.2, seed=0)
    part = table.set_index("frame_id").loc[list(train)]
    slope, intercept = np.polyfit(part["saliency_term"], part["dqi"], 1)
    model = json.loads((run / "linear.json").read_text())
    assert model["coef"] == pytest.approx([slope], rel=1e-9) and model["intercept"] == pytest.approx(intercept)
    assert model["features"] == ["saliency_term"] and "exact saliency term" in model["definitions"]["saliency_term"]
    summary = json.loads((run / "summary.json").read_text())
    assert (summary["n_train"], summary["n_val"], summary["n_test"]) == (len(train), len(val), len(test))
    # eval: the test frames by default, the same numbers as the line on them
    assert main(["eval", "--run", str(run), "--labels", str(world["labels"])]) == 0
    result = json.loads((run / "eval.json").read_text())
    frames = table.set_index("frame_id").loc[list(test)]
    expected = intercept + slope * frames["saliency_term"].to_numpy()
    from dqi.metrics import evaluate

    assert result["split"] == "test" and result["n"] == len(test)
    assert result["metrics"]["rmse"] == pytest.approx(evaluate(expected, frames["dqi"].to_numpy())["rmse"])
    # export: the runtime computes S itself from the pixels, as `dqi label` did
    onnx = tmp_path / "saliency.onnx"
    assert main(["export", "--run", str(run), "--out", str(onnx)]) == 0
    import cv2

    images = [cv2.imread(path) for path in frames["image_path"][:3]]
    assert Predictor(onnx).predict(images) == pytest.approx(expected[:3], rel=1e-5)
    assert not Predictor(onnx).needs_detections


def test_online_dqi_from_the_detections_and_predict_runs_the_detector(world, tmp_path, capsys):
    run = tmp_path / "online"
    base = ["train", "--model", "online-dqi", "--labels", str(world["labels"]), "--out", str(run)]
    assert main(base) == 2
    assert "--detections" in capsys.readouterr().err
    assert main([*base, "--detections", str(world["results"])]) == 0
    features = pd.read_csv(run / "features.csv", dtype={"frame_id": str}).set_index("frame_id")
    dataset = open_dataset(f"kitti:{world['root']}")
    detections = read_detections(world["results"], dataset)
    import cv2

    frame = dataset.frames[4]
    record = compute_dqi(cv2.imread(frame.image_path), detections[frame.frame_id], None, mode="all")
    assert features.loc[frame.frame_id, "object_term_all"] == pytest.approx(record.object_term, rel=1e-7)
    assert features.loc[frame.frame_id, "saliency_term"] == pytest.approx(record.saliency_term, rel=1e-7)
    metrics = pd.read_csv(run / "metrics.csv").set_index("split")
    assert metrics.loc["train", "r2"] > 0.9  # DQI = S + O: the plane of S and O_all explains it
    onnx = tmp_path / "online.onnx"
    assert main(["export", "--run", str(run), "--out", str(onnx)]) == 0
    images = world["root"] / "image_2"
    out = tmp_path / "preds.csv"
    assert main(["predict", "--run", str(onnx), str(images), "--out", str(out)]) == 2
    assert "--detector" in capsys.readouterr().err
    assert main(["predict", "--run", str(onnx), str(images / "00000[0-2].png"), "--out", str(out),
                 "--detector", "default"]) == 0
    with open(out) as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 3 and list(rows[0]) == ["source", "frame", "timestamp", "dqi"]


def test_any_label_column_is_a_target_and_names_the_outputs(world, tmp_path):
    run = tmp_path / "confidence-f1"
    assert main(["train", "--model", "confidence", "--target", "f1", "--labels", str(vary_f1(world["labels"])),
                 "--detections", str(world["results"]), "--out", str(run)]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["target"] == "f1" and summary["features"] == ["mean_score"]
    onnx = tmp_path / "confidence.onnx"
    assert main(["export", "--run", str(run), "--out", str(onnx)]) == 0
    assert Predictor(onnx).target == "f1" and Predictor(run).target == "f1"
    predictions = tmp_path / "f1.csv"
    assert main(["eval", "--run", str(run), "--labels", str(world["labels"]), "--split", "all",
                 "--predictions", str(predictions)]) == 0
    assert list(pd.read_csv(predictions).columns) == ["frame_id", "f1", "pred"]
    assert main(["train", "--model", "saliency", "--target", "nonsense", "--labels", str(world["labels"]),
                 "--out", str(tmp_path / "bad")]) == 2


def test_artifact_study_feeds_its_detections_to_a_closed_form_model(world, tmp_path):
    """The study runs the detector on every altered frame anyway: an online-dqi model gets those boxes."""
    import cv2

    from dqi.detectors import create_detector
    from dqi.studies.artifact_study import artifact_study

    run = tmp_path / "online"
    assert main(["train", "--model", "online-dqi", "--labels", str(world["labels"]), "--out", str(run),
                 "--detections", str(world["results"])]) == 0
    out = tmp_path / "study"
    artifact_study(f"kitti:{world['root']}", out, detector="default", artifacts="fog", levels="0,1", run=str(run),
                   limit=2, device="cpu")
    records = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines() if line.strip()]
    clean = [r for r in records if r.get("level") == 0.0]
    assert clean and all(r["predicted_dqi"] is not None for r in records if "level" in r)
    frame = open_dataset(f"kitti:{world['root']}").frame(clean[0]["frame_id"])
    image = cv2.imread(frame.image_path)
    boxes = create_detector("default").detect([image])
    direct = Predictor(run).predict([image], detections=boxes)[0]
    assert clean[0]["predicted_dqi"] == pytest.approx(float(direct), rel=1e-5)


def test_monitor_runs_the_detector_for_a_model_of_detection_features(world, tmp_path, capsys):
    import cv2

    from dqi.detectors import create_detector
    from dqi.inference.linear import LINEAR_FILE, LinearPredictor

    run = tmp_path / "online"
    run.mkdir()
    model = LinearPredictor("online-dqi", ("saliency_term", "object_term_all"), (1.0, 1.0), 0.0)
    (run / LINEAR_FILE).write_text(json.dumps(model.to_dict()))
    frames = tmp_path / "frames"
    frames.mkdir()
    for name in ("000000.png", "000001.png"):
        (frames / name).write_bytes((world["root"] / "image_2" / name).read_bytes())
    out = tmp_path / "records.jsonl"
    assert main(["monitor", "--run", str(run), str(frames), "--out", str(out)]) == 2
    assert "--detector" in capsys.readouterr().err
    assert main(["monitor", "--run", str(run), str(frames), "--out", str(out), "--detector", "default"]) == 0
    records = [json.loads(line) for line in out.read_text().splitlines()]
    frames_seen = [r for r in records if r.get("type") == "frame"]
    summary = records[-1]
    image = cv2.imread(str(frames / "000000.png"))
    boxes = create_detector("default").detect([image])
    assert frames_seen[0]["raw"] == pytest.approx(float(Predictor(run).predict([image], detections=boxes)[0]),
                                                  rel=1e-5)
    assert "detector" in summary["latency_ms"]


def test_detection_summary_is_the_least_squares_plane_of_its_features(tmp_path):
    """`--model detection-summary`: the mean score and every DETECTION_SUMMARY feature of each frame's boxes,
    fitted by least squares on the train frames; the exported graph computes the same predictions."""
    from dqi.inference.features import DETECTION_SUMMARY, detection_summary
    from dqi.inference.linear import least_squares

    root, results, _ = write_dataset(tmp_path / "kitti", n=60, size=(96, 64))  # 36 train frames: 23 parameters
    world = {"root": root, "results": results, "labels": tmp_path / "labels.parquet"}
    label_dataset(f"kitti:{root}", results, world["labels"], workers=1, progress=False)
    world["labels"] = vary_f1(world["labels"])
    run = tmp_path / "summary-f1"
    assert main(["train", "--model", "detection-summary", "--target", "f1", "--labels", str(world["labels"]),
                 "--detections", str(world["results"]), "--out", str(run)]) == 0
    model = json.loads((run / "linear.json").read_text())
    assert model["features"] == ["mean_score", *DETECTION_SUMMARY]
    table = pd.read_parquet(world["labels"]).set_index("frame_id")
    dataset = open_dataset(f"kitti:{world['root']}")
    detections = read_detections(world["results"], dataset)
    train, _, test = split_frames(table.index, val_fraction=0.2, test_fraction=0.2, seed=0)

    def rows(ids):
        out = []
        for frame_id in ids:
            boxes = detections[frame_id]
            summary = detection_summary(boxes, 64)
            out.append([float(np.mean(boxes.scores)) if len(boxes) else 0.0, *(summary[n] for n in DETECTION_SUMMARY)])
        return np.asarray(out)

    coef, intercept = least_squares(rows(train), table.loc[list(train), "f1"].to_numpy())
    fitted = rows(train) @ np.asarray(model["coef"]) + model["intercept"]
    np.testing.assert_allclose(fitted, rows(train) @ np.asarray(coef) + intercept, atol=1e-9)
    onnx = tmp_path / "summary.onnx"
    assert main(["export", "--run", str(run), "--out", str(onnx)]) == 0
    import cv2

    frames = [frame for frame in dataset.frames if frame.frame_id in set(test)][:3]
    predicted = Predictor(onnx).predict([cv2.imread(f.image_path) for f in frames],
                                        detections=[detections[f.frame_id] for f in frames])
    expected = rows([f.frame_id for f in frames]) @ np.asarray(coef) + intercept
    assert predicted == pytest.approx(expected, rel=1e-4, abs=1e-4)


def test_predict_and_monitor_run_the_detector_at_the_thresholds_given(tmp_path, capsys):
    """A model of the raw output needs the detector run at the cut it was trained on: --detector-score sets it."""
    import cv2

    from dqi.detectors import create_detector
    from dqi.inference.linear import LINEAR_FILE, LinearPredictor
    from dqi.synth import generate

    run = tmp_path / "count"
    run.mkdir()
    model = LinearPredictor("detection-summary", ("n_detections",), (1.0,), 0.0, target="f1")
    (run / LINEAR_FILE).write_text(json.dumps(model.to_dict()))
    onnx = tmp_path / "count.onnx"
    assert main(["export", "--run", str(run), "--out", str(onnx)]) == 0
    generate(tmp_path / "world", 2, 5, size=(621, 188), workers=1, progress=False)
    images = tmp_path / "world" / "image_2"
    counts = {}
    for score in (None, 0.05):
        out = tmp_path / f"preds_{score}.csv"
        extra = [] if score is None else ["--detector-score", str(score)]
        assert main(["predict", "--run", str(onnx), str(images), "--out", str(out), "--detector", "default",
                     *extra]) == 0
        counts[score] = pd.read_csv(out)["f1"].to_numpy()
    frame = cv2.imread(str(sorted(images.iterdir())[0]))
    assert counts[None][0] == len(create_detector("default").detect([frame])[0])
    assert counts[0.05][0] == len(create_detector("default", score_threshold=0.05).detect([frame])[0])
    assert (counts[0.05] > counts[None]).all()
    records = tmp_path / "records.jsonl"
    assert main(["monitor", "--run", str(run), str(images), "--out", str(records), "--detector", "default",
                 "--detector-preset", "yolov4", "--detector-score", "0.05"]) == 0
    seen = [json.loads(line) for line in records.read_text().splitlines()]
    assert [r["raw"] for r in seen if r.get("type") == "frame"] == pytest.approx(counts[0.05].tolist())
    capsys.readouterr()
    assert main(["predict", "--run", str(onnx), str(images), "--out", str(tmp_path / "x.csv"), "--detections",
                 str(tmp_path / "none.json"), "--detector-score", "0.05"]) == 2
    assert "--detector-score" in capsys.readouterr().err
    assert main(["predict", "--run", str(onnx), str(images), "--out", str(tmp_path / "x.csv"), "--detector", "default",
                 "--detector-score", "1.5"]) == 2
    assert "[0, 1]" in capsys.readouterr().err


def test_train_ends_with_a_summary_and_warns_of_overfitting(world, tmp_path, capsys):
    """`dqi train` prints the split sizes, validation metrics and files; a validation SRCC far below the train
    frames' is a warning naming overfitting (issue 38, items 2 and 7)."""
    table = pd.read_parquet(world["labels"])
    train, val, test = split_frames(table["frame_id"], val_fraction=0.2, test_fraction=0.2, seed=0)
    # a target that rises with the saliency term on the train frames and falls with it elsewhere
    sign = np.where(table["frame_id"].isin(train), 1.0, -1.0)
    table["made_up"] = sign * table["saliency_term"]
    labels = tmp_path / "made_up.parquet"
    table.to_parquet(labels)
    run = tmp_path / "run"
    capsys.readouterr()
    assert main(["train", "--model", "saliency", "--labels", str(labels), "--target", "made_up",
                 "--out", str(run)]) == 0
    out, err = capsys.readouterr()
    assert f"trained saliency on made_up: {len(train)} train, {len(val)} validation, {len(test)} test frames" in out
    srcc = pd.read_csv(run / "metrics.csv").set_index("split").loc["val", "srcc"]
    assert "validation: r2" in out and f"srcc {srcc:.3f}" in out and srcc < -0.5
    assert "linear.json" in out and "summary.json" in out
    assert "warning: validation SRCC" in err and "overfits its" in err
    # the same model on a target it fits everywhere: no warning
    assert main(["train", "--model", "saliency", "--labels", str(world["labels"]), "--out", str(tmp_path / "s")]) == 0
    out, err = capsys.readouterr()
    assert "trained saliency on dqi" in out and "warning" not in err
