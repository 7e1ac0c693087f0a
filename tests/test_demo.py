from __future__ import annotations

import json
import re
import shlex

import pandas as pd
import pytest

from dqi.cli import build_parser, main
from dqi.detectors.default.runtime import DEFAULT_ONNX

TINY = ["--scenes", "12", "--size", "160x64", "--epochs", "1", "--batch-size", "4", "--image-size", "64",
        "--artifact-frames", "2", "--artifacts", "fog,darken", "--levels", "0,1", "--workers", "1",
        "--loader-workers", "1", "--drive-seconds", "2"]


def test_demo_stops_at_once_when_the_detector_weights_are_missing(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--detector", f"default:{tmp_path / 'missing.pt'}", *TINY]) == 2
    error = capsys.readouterr().err
    assert "missing.pt" in error and "dqi train-detector" in error
    assert not (out / "world").exists()  # it failed before doing any work


@pytest.fixture
def detector_spec(tmp_path) -> str:
    """The demo's detector, `default-fast` (the int8 ONNX export of the trained default detector) when the
    checkout has it, else the same FCOS model untrained (written here), so the pipeline runs end to end either
    way."""
    if DEFAULT_ONNX.is_file():
        return "default-fast"
    from dqi.detectors.default.model import DefaultDetectorConfig, build_detector_model, save_detector_checkpoint

    config = DefaultDetectorConfig()
    path = tmp_path / "untrained_detector.pt"
    save_detector_checkpoint(path, build_detector_model(config), config)
    return f"default:{path}"


@pytest.mark.slow
def test_demo_runs_end_to_end_and_resumes(tmp_path, capsys, detector_spec):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--detector", detector_spec, *TINY]) == 0
    printed = capsys.readouterr().out
    assert f"report: {out / 'report.html'}" in printed and "spanet_small" in printed and "vit_small" in printed
    # 12 scenes give 7 train frames: too few for the detection summary's 24 parameters, said and skipped
    assert "detection_summary_f1: not fitted, 7 train frames cannot fit its 24 parameters" in printed
    for name in ("spanet_small", "vit_small", "hybrid_small", "detections_f1", "spanet_small_aug"):
        result = json.loads((out / "runs" / name / "eval.json").read_text())
        assert set(result["metrics"]) >= {"r2", "srcc", "plcc"} and result["n"] >= 2
    levels = pd.read_csv(out / "studies" / "artifacts" / "levels.csv")
    assert set(levels.artifact) == {"fog", "darken"} and set(levels.level) == {0.0, 1.0}
    assert levels.pred_mean.notna().all()  # SPA-NET's prediction under each artifact
    # The artifact study's SPA-NET trained on the augmented world, on the same split; it used held-out frames only.
    assert json.loads((out / "runs" / "spanet_small_aug" / "eval.json").read_text())["labels"] == \
        str(out / "labels.parquet")  # scored on the clean frames
    augmented = pd.read_csv(out / "augmented" / "attributes.csv", dtype={"frame_id": str})
    assert set(augmented.artifact) <= {"none", "fog", "darken", "brighten"} and len(augmented) == 12
    split = pd.read_csv(out / "runs" / "spanet_small" / "split.csv", dtype=str)
    assert split.equals(pd.read_csv(out / "runs" / "spanet_small_aug" / "split.csv", dtype=str))
    frames = pd.read_csv(out / "studies" / "artifacts" / "frames.csv", dtype={"frame_id": str})
    assert set(frames.frame_id) <= set(split[split.split == "val"].frame_id)
    page = (out / "report.html").read_text()
    assert not re.search(r"(?:src|href)\s*=\s*['\"](?:https?:)?//", page)
    for text in ("spanet_small", "vit_small", "artifacts study", "stats study", "validate study", "show study",
                 "Pipeline: demo", "dqi train --labels", "Monitored streams", "<h3>monitor/drive.jsonl</h3>",
                 "The annotated video: <a href='monitor/drive.mp4'>", "frames of monitor/drive.mp4"):
        assert text in page
    # the monitored drive: 2 s at 10 frames/s, the package's flagger on default-fast's boxes
    records = [json.loads(line) for line in (out / "monitor" / "drive.jsonl").read_text().splitlines()]
    assert records[-1]["type"] == "summary" and records[-1]["frames_processed"] == 20
    assert records[-1]["flagger"] == "detection_summary_f1" and "monitored drive" in printed
    commands = (out / "commands.txt").read_text().splitlines()
    assert [c.split()[1] for c in commands] == ["synth", "detect", "label", *["train", "eval"] * 7,
                                                "augment", "detect", "label", "train", "eval",
                                                *["predict"] * (detector_spec == "default-fast"), "operating-points",
                                                "stats", "validate", "show", "artifacts", "synth", "monitor", "report"]
    # every line replays its step by hand: it parses under today's grammar, with no old spelling
    for line in commands:
        words = shlex.split(line)
        args = build_parser(words[1]).parse_args(words[1:])
        assert words[0] == "dqi" and args._run is not None
    assert "deprecated" not in capsys.readouterr().err
    detect = [build_parser("detect").parse_args(shlex.split(c)[1:]) for c in commands if c.split()[1] == "detect"]
    assert [args.preset for args in detect] == ["yolov4", "yolov4"]  # the thresholds failing frames are defined at
    train = build_parser("train").parse_args(shlex.split(commands[3])[1:])
    assert (train.model, train.preset, train.epochs, train.image_size) == ("spanet", "small", 1, 64)
    # A second run finds every step done and only rewrites the report.
    assert main(["demo", "--out", str(out), "--detector", detector_spec, *TINY]) == 0
    skipped = capsys.readouterr().out.count("done before, skipped")
    assert printed.count("skipped") == 0 and skipped == 30 + (detector_spec == "default-fast")
    # the flagging step: a ROC of every model's test predictions, or (12 frames) why there is none
    flagging = out / "studies" / "flagging"
    if (flagging / "comparison.csv").is_file():
        table = pd.read_csv(flagging / "comparison.csv")
        assert set(table.name) == {"spanet_small", "vit_small", "hybrid_small", "saliency", "online_dqi",
                                   "confidence_f1", "detections_f1", "spanet_small_aug", "dqi_label",
                                   *["shipped_flagger"] * (detector_spec == "default-fast")}
    else:
        assert "nothing to compare" in (flagging / "not_scored.txt").read_text()
    # Other settings in the same folder would mix stale steps with new ones: refused.
    assert main(["demo", "--out", str(out), "--detector", detector_spec, *TINY, "--epochs", "2"]) == 2
    assert "demo.json was written with other settings (epochs: [1] now [2])" in capsys.readouterr().err


def test_the_demo_fits_the_detection_summary_only_with_more_train_frames_than_parameters(tmp_path):
    from dqi.demo import MODELS, fitting_models

    for n, fitted in ((12, False), (60, True)):
        labels = tmp_path / f"labels{n}.parquet"
        pd.DataFrame({"frame_id": [f"{i:06d}" for i in range(n)], "dqi": 50.0}).to_parquet(labels)
        models, not_fitted = fitting_models(labels)
        names = [name for name, _ in models]
        assert ("detection_summary_f1" in names) == fitted and ("detection_summary_f1" in not_fitted) != fitted
        assert len(names) + len(not_fitted) == len(MODELS) and "spanet_small" in names  # networks always train
    assert not_fitted == {}
    assert fitting_models(tmp_path / "labels12.parquet")[1] == {
        "detection_summary_f1": "7 train frames cannot fit its 24 parameters"}


def test_the_demo_refuses_an_unknown_detector_preset_before_any_step(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--detector-preset", "yolo4", *TINY]) == 2
    assert "unknown detector preset 'yolo4'" in capsys.readouterr().err
    assert not (out / "world").exists()


def test_flagging_is_redone_when_the_demo_gains_a_model(tmp_path):
    from dqi.demo import _flagged

    names = ["spanet_small", "confidence_f1", "detections_f1"]
    assert not _flagged(tmp_path, names)
    pd.DataFrame({"name": names[:2], "auroc": [0.5, 0.8]}).to_csv(tmp_path / "comparison.csv", index=False)
    assert not _flagged(tmp_path, names)  # a demo of an older dqi compared fewer models
    pd.DataFrame({"name": names[::-1], "auroc": [0.6, 0.8, 0.5]}).to_csv(tmp_path / "comparison.csv", index=False)
    assert _flagged(tmp_path, names)
    (tmp_path / "comparison.csv").unlink()
    (tmp_path / "not_scored.txt").write_text("nothing to compare: every frame is failing\n")
    assert _flagged(tmp_path, names)
