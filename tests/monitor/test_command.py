"""Proof on a stream: a model trained here watches a synthetic drive where darkness falls and lifts.

The chain is the one a user runs: synthetic scenes at several darkness levels -> DQI labels ->
`dqi.training.train` (a tiny SPA-NET) -> `dqi.models.export` (ONNX) -> `dqi predict` on held-out frames ->
`dqi operating-points` (threshold) -> `dqi monitor --run model.onnx drive.avi --operating-point ...`,
the monitor in a subprocess that checks torch is never imported.

Target: the DQI of eq. 1 computed on the scenes with the ground-truth boxes as the detections
(`compute_dqi(..., mode="all")`, confidence 1), not a detector's output: the default detector is too
slow for a unit test. Darkness (Automold's darken) rather than fog: on these scenes, the DQI falls
steadily with darkness, while Automold's fog discs add saliency of their own and move it both ways.

Also here: the monitor's bad-input paths end to end (truncated video, unopenable video, a model
whose metadata does not match). The README's monitor example runs in tests/test_docs.py.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import onnx
import pandas as pd
import pytest

from dqi.cli import main
from dqi.quality.index import compute_dqi
from dqi.synth import artifacts, synthesize
from dqi.types import Boxes, GroundTruth

SIZE = (372, 112)
LEVELS = (0.0, 0.5, 0.8, 0.9, 0.98)
DARK = 0.98
ROOT = Path(__file__).resolve().parents[2]
# A SPA-NET small enough to train in seconds: 32 px, 4 patches, 8 segments.
TINY = {"patch_size": 16, "dim": 32, "depth": 1, "heads": 2, "mlp_dim": 64,
        "sp_dim": 16, "sp_depth": 1, "sp_heads": 2, "sp_mlp_dim": 32}


def dark(image_bgr: np.ndarray, c: float) -> np.ndarray:
    if c == 0:
        return image_bgr
    rgb = artifacts.darken(cv2.cvtColor(image_bgr, cv2.COLOR_BGR2RGB), c, seed=0)
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)


def gt_dqi(image_bgr: np.ndarray, labels) -> float:
    """Eq. 1 with the ground-truth boxes as detections of confidence 1 (mode "all")."""
    objects = [label for label in labels if label.kind != "DontCare"]
    xyxy = np.array([label.box for label in objects], np.float32).reshape(-1, 4)
    names = tuple(label.kind.lower() for label in objects)
    return compute_dqi(image_bgr, Boxes(xyxy, np.ones(len(objects)), names), GroundTruth(xyxy, names), mode="all").dqi


def write_labels(folder: Path, seed: int, n_scenes: int) -> Path:
    """Frames of `n_scenes` scenes at every darkness level, with their DQI, as a `dqi label`-like file."""
    folder.mkdir(parents=True, exist_ok=True)
    rows = []
    for index in range(n_scenes):
        image, labels, _ = synthesize(index, seed, SIZE)
        for level in LEVELS:
            frame = dark(image, level)
            frame_id = f"{index:03d}_{int(level * 100):02d}"
            path = folder / f"{frame_id}.png"
            cv2.imwrite(str(path), frame)
            rows.append({"frame_id": frame_id, "image_path": str(path), "relative_path": path.name,
                         "dqi": gt_dqi(frame, labels), "attr_darkness": level, "dqi_version": "1"})
    out = folder / "labels.parquet"
    pd.DataFrame(rows).to_parquet(out)
    return out


def write_drive(path: Path, seed: int = 99, fps: float = 10.0) -> tuple[Path, np.ndarray]:
    """A 90-frame drive: clear 0-24, darkening 25-34, dark 35-59 (darken 0.98), lifting 60-69, clear 70-89.

    Held-out scenes (another seed), each shown for 10 frames and panned a few pixels per frame.
    Returns the video and each frame's darkness level.
    """
    level = np.concatenate([np.zeros(25), np.linspace(0, DARK, 10), np.full(25, DARK), np.linspace(DARK, 0, 10),
                            np.zeros(20)])
    scenes = [synthesize(i, seed, (SIZE[0] + 40, SIZE[1]))[0] for i in range(9)]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, SIZE)
    for i, c in enumerate(level):
        shift = 4 * (i % 10)
        writer.write(dark(np.ascontiguousarray(scenes[i // 10][:, shift:shift + SIZE[0]]), float(c)))
    writer.release()
    return path, level


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Train, export, predict held-out frames, choose the threshold; the files of each step."""

    from dqi.models.checkpoint import load_model
    from dqi.models.export import export_onnx
    from dqi.training.train import TrainConfig, train

    root = tmp_path_factory.mktemp("stream")
    train_labels = write_labels(root / "train", seed=1, n_scenes=12)
    held_out = write_labels(root / "held_out", seed=2, n_scenes=8)
    from dqi._util.parallel import torch_threads

    # One torch thread: on two shared cores, two threads per op are several times slower.
    with torch_threads(1):
        run = train(TrainConfig(labels=str(train_labels), out=str(root / "run"), preset="small", epochs=16,
                                batch_size=8, lr=1e-2, lr_min=1e-4, huber_delta=30.0, workers=0, image_size=32,
                                n_superpixels=8, overrides=dict(TINY), val_fraction=0.2, test_fraction=0.0,
                                seed=0))
    model, _ = load_model(run)
    onnx_path = export_onnx(model.eval(), root / "model.onnx")["path"]
    predictions = root / "held_out_preds.csv"
    assert main(["predict", "--run", onnx_path, str(root / "held_out"), "--out", str(predictions)]) == 0
    assert main(["operating-points", "--labels", str(held_out), "--predictions", str(predictions),
                 "--bad", "attr_darkness>=0.9", "--out", str(root / "op"), "--target-far", "0.05"]) == 0
    video, level = write_drive(root / "drive.avi")
    return {"root": root, "run": run, "onnx": Path(onnx_path), "op": root / "op" / "operating_point.json",
            "video": video, "level": level, "held_out": held_out}


def _monitor(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """`dqi monitor --run MODEL ...` (`args`: MODEL, then the rest) in a fresh interpreter that fails if torch
    was imported."""
    code = ("import sys\nfrom dqi.cli import main\nrc = main(sys.argv[1:])\n"
            "assert 'torch' not in sys.modules, 'torch was imported'\nsys.exit(rc)")
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    result = subprocess.run([sys.executable, "-c", code, "monitor", "--run", *args], cwd=cwd, capture_output=True,
                            env=env, timeout=120)
    # decoded by hand: text mode would turn the live line's carriage returns into newlines
    return subprocess.CompletedProcess(result.args, result.returncode, result.stdout.decode(), result.stderr.decode())


def _records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_the_threshold_separates_dark_from_clear_held_out_frames(world):
    point = json.loads(world["op"].read_text())
    assert point["auroc"] > 0.9, point  # measured: 0.943 on 8 held-out scenes x 5 levels
    assert point["n_bad"] == 16 and point["n_good"] == 24 and point["false_alarm_rate"] <= 0.05


def test_alarm_covers_the_dark_stretch_and_not_the_clear_ones(world):
    root = world["root"]
    out, annotated = root / "records.jsonl", root / "annotated.mp4"
    result = _monitor([str(world["onnx"]), str(world["video"]), "--operating-point", str(world["op"]),
                       "--ema", "0.3", "--k", "4", "--release-k", "4", "--out", str(out),
                       "--video-out", str(annotated)], root)
    assert result.returncode == 0, result.stderr
    records = _records(out)
    frames = [r for r in records if r["type"] == "frame"]
    events = [r for r in records if r["type"] == "alarm"]
    summary = records[-1]
    assert len(frames) == 90 and [r["frame"] for r in frames] == list(range(90))
    assert summary["type"] == "summary" and summary["status"] == "ok" and summary["frames_dropped"] == 0
    assert len(events) == 1, events
    event = events[0]
    # Starts while darkness falls (25-34) or soon after (EMA and k delay it), ends as it lifts (60-69).
    # Measured: frames 41-61 (training seed 0); seeds 1-4 gave 36-38 to 62-63.
    assert 25 <= event["start_frame"] <= 42 and 55 <= event["end_frame"] <= 70, event
    assert event["start_time"] == pytest.approx(event["start_frame"] / 10.0)
    alarm = np.array([r["alarm"] for r in frames])
    assert not alarm[:25].any() and not alarm[78:].any()  # the clear stretches (release_k after the ramp)
    assert alarm[44:60].all()
    # Mean raw prediction: clear frames well above the threshold, dark frames below.
    raw = np.array([r["raw"] for r in frames])
    threshold = summary["threshold"]
    assert raw[:25].mean() > threshold > raw[35:60].mean()
    for stage in ("decode", "resize", "superpixels", "network", "smoothing", "annotate"):
        assert summary["latency_ms"][stage]["frames"] == 90
    assert "network" in result.stderr  # the latency table, then the one line a person reads
    alarmed = event["end_time"] - event["start_time"] + 0.1
    assert summary["alarmed_s"] == pytest.approx(alarmed)
    share = f"{100 * alarmed / 9.0:.0f} % of 9.0 s"
    assert result.stderr.strip().splitlines()[-1].startswith(
        f"dqi monitor: 90 frames (0 dropped), 1 alarm, {alarmed:.1f} s alarmed ({share}), ")
    capture = cv2.VideoCapture(str(annotated))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 90


def test_run_folder_gives_the_same_scores_as_its_onnx_export(world):
    root = world["root"]
    assert main(["monitor", "--run", str(world["run"]), str(world["video"]), "--limit", "5",
                 "--out", str(root / "torch.jsonl")]) == 0
    assert main(["monitor", "--run", str(world["onnx"]), str(world["video"]), "--limit", "5",
                 "--out", str(root / "onnx.jsonl")]) == 0
    torch_raw = [r["raw"] for r in _records(root / "torch.jsonl") if r["type"] == "frame"]
    onnx_raw = [r["raw"] for r in _records(root / "onnx.jsonl") if r["type"] == "frame"]
    assert len(torch_raw) == 5
    np.testing.assert_allclose(torch_raw, onnx_raw, atol=1e-3)


def test_truncated_video_keeps_the_records_and_exits_cleanly(world):
    root = world["root"]
    data = world["video"].read_bytes()
    truncated = root / "truncated.avi"
    truncated.write_bytes(data[: len(data) * 2 // 3])
    out = root / "truncated.jsonl"
    result = _monitor([str(world["onnx"]), str(truncated), "--threshold", "1e9", "--k", "2", "--out", str(out)], root)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert re.search(r"dqi monitor: error: .*truncated.avi: video truncated or corrupt: decoding stopped after "
                     r"\d+ of 90 frames", result.stderr)
    records = _records(out)  # every line is whole JSON
    frames = [r for r in records if r["type"] == "frame"]
    assert 30 < len(frames) < 90 and [r["frame"] for r in frames] == list(range(len(frames)))
    assert records[-2]["type"] == "alarm" and records[-2]["end_frame"] == len(frames) - 1  # closed at the end
    assert records[-1]["status"] == "error" and "truncated" in records[-1]["error"]


def test_unopenable_video_and_missing_model(world, tmp_path):
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(b"\x00" * 1000)
    result = _monitor([str(world["onnx"]), str(broken)], tmp_path)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert f"{broken}: cannot open video" in result.stderr
    result = _monitor([str(tmp_path / "none.onnx"), str(world["video"])], tmp_path)
    assert result.returncode == 2 and "none.onnx: model file not found" in result.stderr


def _rewrite_metadata(source: Path, target: Path, **changes) -> Path:
    proto = onnx.load(str(source))
    entries = {entry.key: entry.value for entry in proto.metadata_props}
    for key, value in changes.items():
        key = "dqi." + key
        if value is None:
            entries.pop(key, None)
        else:
            entries[key] = value
    del proto.metadata_props[:]
    for key, value in entries.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(proto, str(target))
    return target


def test_model_metadata_that_does_not_match_is_refused(world, tmp_path):
    video = str(world["video"])
    stripped = _rewrite_metadata(world["onnx"], tmp_path / "stripped.onnx", preprocess=None)
    result = _monitor([str(stripped), video], tmp_path)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "stripped.onnx: ONNX model lacks dqi metadata dqi.preprocess" in result.stderr
    other = _rewrite_metadata(world["onnx"], tmp_path / "v0.onnx", definition_version="0")
    result = _monitor([str(other), video], tmp_path)
    assert result.returncode == 2 and "v0.onnx: model learned DQI definition version 0" in result.stderr
    wider = json.loads(dict((e.key, e.value) for e in onnx.load(str(world["onnx"])).metadata_props)["dqi.preprocess"])
    wider["n_superpixels"] = 50  # the graph takes 8 segments
    mismatched = _rewrite_metadata(world["onnx"], tmp_path / "wide.onnx", preprocess=json.dumps(wider))
    result = _monitor([str(mismatched), video], tmp_path)
    assert result.returncode == 2 and "wide.onnx: ONNX input" in result.stderr
    point = json.loads(world["op"].read_text())
    (tmp_path / "op.json").write_text(json.dumps({**point, "dqi_definition_version": "0"}))
    result = _monitor([str(world["onnx"]), video, "--operating-point", str(tmp_path / "op.json")], tmp_path)
    assert result.returncode == 2 and "operating point" in result.stderr and "version 0" in result.stderr


def test_realtime_on_the_drive_counts_what_it_drops(world, tmp_path):
    out = tmp_path / "realtime.jsonl"
    result = _monitor([str(world["onnx"]), str(world["video"]), "--realtime", "--fps", "60", "--out", str(out),
                       "--live"], tmp_path)
    assert result.returncode == 0, result.stderr
    records = _records(out)
    summary = records[-1]
    frames = [r["frame"] for r in records if r["type"] == "frame"]
    assert summary["frames_processed"] == len(frames) and summary["frames_read"] == 90
    assert summary["frames_processed"] + summary["frames_dropped"] == 90
    assert frames == sorted(frames) and summary["source_fps"] == 60.0
    assert summary["wall_s"] >= 89 / 60 * 0.95  # played at the source's rate, not faster
    assert result.stderr.count("\rframe ") >= 2 and "frames/s  dropped" in result.stderr  # the live status line


def test_folder_of_frames_with_its_own_frame_rate(world, tmp_path):
    capture = cv2.VideoCapture(str(world["video"]))
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(12):
        ok, image = capture.read()
        assert ok
        cv2.imwrite(str(folder / f"f{i}.png"), image)  # f2 before f10: natural order
    out = tmp_path / "folder.jsonl"
    assert main(["monitor", "--run", str(world["onnx"]), str(folder), "--fps", "5", "--out", str(out)]) == 0
    frames = [r for r in _records(out) if r["type"] == "frame"]
    np.testing.assert_allclose([r["timestamp"] for r in frames], np.arange(12) / 5.0)
    from dqi.inference.runtime import Predictor

    expected = Predictor(world["onnx"]).predict([cv2.imread(str(folder / f"f{i}.png")) for i in range(12)])
    np.testing.assert_allclose([r["raw"] for r in frames], expected, rtol=1e-5)


def test_images_dataset_spec_plays_the_folder_in_natural_order(world, tmp_path):
    capture = cv2.VideoCapture(str(world["video"]))
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(4):
        ok, image = capture.read()
        assert ok
        cv2.imwrite(str(folder / f"f{i * 5}.png"), image)  # f5 before f10 and f15
    plain, spec = tmp_path / "plain.jsonl", tmp_path / "spec.jsonl"
    assert main(["monitor", "--run", str(world["onnx"]), str(folder), "--out", str(plain)]) == 0
    assert main(["monitor", "--run", str(world["onnx"]), f"images:{folder}/*.png", "--out", str(spec)]) == 0
    raws = [[r["raw"] for r in _records(path) if r["type"] == "frame"] for path in (plain, spec)]
    assert len(raws[0]) == 4 and raws[0] == raws[1]


def test_ctrl_c_keeps_the_records_and_a_summary(world, tmp_path):
    import signal
    import time

    out = tmp_path / "interrupted.jsonl"
    # A pytest-xdist worker ignores SIGINT and a child inherits that: give the child Python's own handler.
    code = ("import signal, sys\nsignal.signal(signal.SIGINT, signal.default_int_handler)\n"
            "from dqi.cli import main\nsys.exit(main(sys.argv[1:]))")
    process = subprocess.Popen([sys.executable, "-c", code, "monitor", "--run", str(world["onnx"]),
                                str(world["video"]), "--realtime", "--fps", "3", "--out", str(out)],
                               stderr=subprocess.PIPE,
                               env={**os.environ, "PYTHONPATH": str(ROOT / "src")})
    # paced at 3 frames/s the 90-frame video lasts 30 s: on a loaded machine (start-up alone can take
    # seconds) it must still be running when the fifth record is in
    deadline = time.monotonic() + 60
    while (not out.exists() or out.read_text().count("\n") < 5) and time.monotonic() < deadline:
        time.sleep(0.1)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=30)
    assert process.returncode == 130 and b"Traceback" not in stderr and b"interrupted" in stderr
    records = _records(out)
    assert records[-1]["type"] == "summary" and records[-1]["status"] == "interrupted"
    assert 5 <= records[-1]["frames_processed"] < 90


@pytest.mark.parametrize("content, message", [("{not json", "not a readable operating point JSON"),
                                              ('{"threshold": null}', "operating point has no finite 'threshold'"),
                                              ('{"threshold": "55"}', "operating point has no finite 'threshold'")])
def test_bad_operating_point_file(world, tmp_path, capsys, content, message):
    path = tmp_path / "op.json"
    path.write_text(content)
    assert main(["monitor", "--run", str(world["onnx"]), str(world["video"]), "--operating-point", str(path)]) == 2
    assert f"{path}: {message}" in capsys.readouterr().err


def test_bad_settings_are_one_line(world, capsys):
    assert main(["monitor", "--run", str(world["onnx"]), str(world["video"]), "--ema", "1.5"]) == 2
    assert "bad monitor setting: ema must be in (0, 1]" in capsys.readouterr().err
    assert main(["monitor", "--run", str(world["onnx"]), str(world["video"]), "--temporal"]) == 2
    assert "--temporal reads the detector's boxes: this model takes none" in capsys.readouterr().err


def test_the_live_line_and_the_operating_point_name_the_target(tmp_path):
    from types import SimpleNamespace

    from dqi.errors import DataError
    from dqi.monitor.command import _check_model_matches, status_text
    from dqi.monitor.core import Monitor

    record = Monitor(threshold=0.5, k=1).push_score(0.41234, 0.1)
    line = status_text(record, "f1", fps=30.0, dropped=0)
    assert "predicted F1  0.412  ema  0.412" in line and "DQI" not in line and "ALARM" in line
    assert "predicted DQI   51.2  ema   51.2" in status_text(Monitor().push_score(51.24, 0.1), "dqi", 30.0, 0)
    f1_model = SimpleNamespace(target="f1", metadata={}, path=tmp_path / "f1.onnx")
    _check_model_matches(f1_model, {"threshold": 0.5, "target": "f1"}, "op.json")
    _check_model_matches(f1_model, {"threshold": 0.5}, "op.json")  # chosen before operating points said
    with pytest.raises(DataError, match="the model predicts f1, but the operating point op.json is a threshold of "
                                        "predicted dqi"):
        _check_model_matches(f1_model, {"threshold": 40.0, "target": "dqi"}, "op.json")
