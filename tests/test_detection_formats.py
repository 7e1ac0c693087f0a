"""One detections file, one reading (issue 40, item 4): every format `dqi detect` writes gives the same boxes to
every command that reads it.

`dqi detect` writes a COCO results JSON (`--out`, keyed by integer image ids) and a folder of KITTI result files
(`--kitti-out`, one per frame, keyed by file name); it writes no BDD100K. Hypothesis draws the detector's boxes on a
tiny KITTI world (integer pixels and scores of two decimals, which both formats hold exactly), `dqi detect
--detector file:` writes them in both formats, and each format is read by `dqi label`, `dqi train`, `dqi eval`,
`dqi predict` and `dqi monitor`. What each command read is seen in what it writes: label's table (its per-frame
detection statistics), train's `features.csv`, and the scores of a closed-form `online-dqi` model (its object term
is a function of every box's place, size and score) in eval's, predict's and monitor's outputs. All of them must
equal the features computed here from the boxes drawn, on every frame.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dqi.cli import main
from dqi.inference.features import compute_features
from dqi.inference.linear import load_linear
from dqi.types import Boxes
from tests.helpers import kitti_line, write_dataset

N, WIDTH, HEIGHT = 6, 64, 48
CLASSES = ("Car", "Pedestrian")


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict:
    """6 frames of 64x48, labelled from their own detections, and an `online-dqi` model of them (and its export)."""
    root = tmp_path_factory.mktemp("formats")
    kitti, results, _ = write_dataset(root / "w", n=N, size=(WIDTH, HEIGHT))
    labels = root / "labels.parquet"
    assert main(["label", "--dataset", f"kitti:{kitti}", "--detections", str(results), "--out", str(labels),
                 "--workers", "1", "--no-progress"]) == 0
    run = root / "run"
    assert main(["train", "--labels", str(labels), "--model", "online-dqi", "--detections", str(results),
                 "--dataset", f"kitti:{kitti}", "--val-fraction", "0.2", "--test-fraction", "0.2",
                 "--out", str(run)]) == 0
    assert main(["export", "--run", str(run), "--out", str(root / "run.onnx")]) == 0
    return {"kitti": kitti, "labels": labels, "run": run, "onnx": root / "run.onnx"}


def _box(draw) -> tuple[str, tuple[int, int, int, int], float]:
    x1, y1 = draw(st.integers(0, WIDTH - 4)), draw(st.integers(0, HEIGHT - 4))
    x2, y2 = draw(st.integers(x1 + 2, min(WIDTH, x1 + 40))), draw(st.integers(y1 + 2, min(HEIGHT, y1 + 30)))
    return draw(st.sampled_from(CLASSES)), (x1, y1, x2, y2), draw(st.integers(5, 100)) / 100


@st.composite
def detections(draw) -> list[list[tuple[str, tuple[int, int, int, int], float]]]:
    """The boxes of each frame: none to three, anywhere in it, and one of a fair size and score on some frame (a
    file of no box is refused; a 2x2 box of score 0.05 moves no score)."""
    frames = [[_box(draw) for _ in range(draw(st.integers(0, 3)))] for _ in range(N)]
    x1, y1 = draw(st.integers(0, WIDTH - 24)), draw(st.integers(0, HEIGHT - 16))
    frames[draw(st.integers(0, N - 1))].append(("Car", (x1, y1, x1 + 24, y1 + 16), draw(st.integers(50, 100)) / 100))
    return frames


def _frames(kitti: Path) -> list[tuple[str, Path]]:
    return [(path.stem, path) for path in sorted((kitti / "image_2").glob("*.png"))]


def _scores(table: pd.DataFrame, key: str, column: str) -> dict[str, float]:
    return {Path(str(k)).stem: float(v) for k, v in zip(table[key], table[column])}


@settings(max_examples=3, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(drawn=detections())
def test_every_command_reads_the_same_boxes_from_every_format(world, tmp_path_factory, drawn):
    tmp = tmp_path_factory.mktemp("example")
    kitti, frames = world["kitti"], _frames(world["kitti"])
    source = tmp / "drawn"
    source.mkdir()
    for (frame_id, _), boxes in zip(frames, drawn):
        (source / f"{frame_id}.txt").write_text("".join(kitti_line(kind, box, score) + "\n"
                                                        for kind, box, score in boxes))
    dataset = f"kitti:{kitti}"
    assert main(["detect", "--dataset", dataset, "--detector", f"file:{source}", "--workers", "1",
                 "--out", str(tmp / "d.json"), "--kitti-out", str(tmp / "k")]) == 0

    # what every command must have read: the features of the boxes drawn, and the model's score of them
    model = load_linear(world["run"])
    expected = {}
    for (frame_id, path), boxes in zip(frames, drawn):
        frame_boxes = Boxes(np.array([box for _, box, _ in boxes], np.float64).reshape(-1, 4),
                            np.array([score for *_, score in boxes], np.float64), [kind for kind, *_ in boxes])
        expected[frame_id] = compute_features(model.features, cv2.imread(str(path)), frame_boxes)
    score = {frame_id: float(model.predict(values[None])[0]) for frame_id, values in expected.items()}
    # the scores see the boxes: they differ from those of frames without any (so a format read as empty fails)
    blind = {frame_id: model.predict(compute_features(model.features, cv2.imread(str(path)), Boxes.empty())[None])
             for frame_id, path in frames}
    assert any(abs(score[f] - float(blind[f][0])) > 1e-3 for f in score), "the model's score does not see the boxes"

    label_tables = {}
    for name, path in (("coco", tmp / "d.json"), ("kitti", tmp / "k")):
        out = tmp / name
        # label: the per-frame statistics of the boxes; compared across the formats below
        assert main(["label", "--dataset", dataset, "--detections", str(path), "--out", str(out / "l.parquet"),
                     "--workers", "1", "--no-progress"]) == 0
        label_tables[name] = pd.read_parquet(out / "l.parquet").drop(columns=["image_path"], errors="ignore")
        # train: the features it fitted on
        assert main(["train", "--labels", str(world["labels"]), "--model", "online-dqi", "--detections", str(path),
                     "--dataset", dataset, "--out", str(out / "run")]) == 0
        features = pd.read_csv(out / "run" / "features.csv", dtype={"frame_id": str}).set_index("frame_id")
        for frame_id, values in expected.items():
            assert features.loc[frame_id, list(model.features)].to_numpy(np.float64) == \
                pytest.approx(values, rel=1e-6, abs=1e-9), f"train, {name}, frame {frame_id}"
        # eval: the model of the fixed run on every frame, its detections these
        assert main(["eval", "--run", str(world["run"]), "--labels", str(world["labels"]), "--split", "all",
                     "--detections", str(path), "--dataset", dataset, "--out", str(out / "e.json"),
                     "--predictions", str(out / "e.csv")]) == 0
        eval_scores = _scores(pd.read_csv(out / "e.csv", dtype={"frame_id": str}), "frame_id", "pred")
        # predict and monitor: its export on the frames' folder, the detections keyed by the images' names
        assert main(["predict", "--run", str(world["onnx"]), str(kitti / "image_2"), "--detections", str(path),
                     "--out", str(out / "p.csv")]) == 0
        predict_scores = _scores(pd.read_csv(out / "p.csv"), "source", pd.read_csv(out / "p.csv").columns[3])
        assert main(["monitor", "--run", str(world["onnx"]), str(kitti / "image_2"), "--detections", str(path),
                     "--out", str(out / "m.jsonl")]) == 0
        records = [json.loads(line) for line in (out / "m.jsonl").read_text().splitlines()]
        monitor_scores = {frame_id: record["raw"] for (frame_id, _), record in
                          zip(frames, [r for r in records if r["type"] == "frame"], strict=True)}
        for command, scores in (("eval", eval_scores), ("predict", predict_scores), ("monitor", monitor_scores)):
            assert set(scores) == set(score), f"{command}, {name}: frames {sorted(scores)}"
            for frame_id, value in score.items():
                assert scores[frame_id] == pytest.approx(value, rel=1e-4, abs=1e-4), \
                    f"{command}, {name}, frame {frame_id}"
    pd.testing.assert_frame_equal(label_tables["coco"], label_tables["kitti"])
