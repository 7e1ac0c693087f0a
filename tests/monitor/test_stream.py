"""`dqi.monitor.stream.monitor_source`: the loop of `dqi monitor` called from Python.

The flagger of tests/inference/flagger_fixture.py (it predicts the mean detection score) runs on the boxes of
`default-fast` (the int8 ONNX detector, torch-free) over two synthetic scenes and two black frames.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from dqi.monitor import Monitor, monitor_source
from dqi.monitor.video import FolderSource
from dqi.synth import synthesize
from tests.inference.flagger_fixture import THRESHOLD, make_flagger

SIZE = (310, 94)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("stream")
    flagger = make_flagger(root / "flagger")
    frames = root / "frames"
    frames.mkdir()
    for i in range(4):
        image = synthesize(i, 5, SIZE)[0] if i < 2 else np.zeros((SIZE[1], SIZE[0], 3), np.uint8)
        cv2.imwrite(str(frames / f"{i:06d}.png"), image)
    return root, flagger, frames


def _monitor(flagger) -> Monitor:
    return Monitor.from_flagger(flagger, detector="default-fast", threads=1, k=1, release_k=1, ema=1.0)


def _records(path):
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()]


def test_a_folder_gives_the_records_the_video_and_the_summary_of_the_command(setup):
    root, flagger, frames = setup
    seen = []
    result = monitor_source(_monitor(flagger), frames, records=root / "run.jsonl", video=root / "run.avi",
                            progress=lambda record, fps, dropped, total: seen.append((record.frame, total)))
    assert result.state == "ok" and result.failure is None
    records = _records(root / "run.jsonl")
    assert [r["alarm"] for r in records if r["type"] == "frame"] == [False, False, True, True]
    assert [r["type"] for r in records] == ["frame"] * 4 + ["alarm", "summary"]
    assert records[-1] == json.loads(json.dumps(result.summary))
    assert result.summary["threshold"] == THRESHOLD and result.summary["alarm_events"] == 1
    assert result.summary["model"].endswith("flagger.onnx") and result.summary["flagger"] is not None
    assert result.line.startswith("dqi monitor: 4 frames (0 dropped), 1 alarm, 0.2 s alarmed (50 % of 0.4 s)")
    assert seen == [(0, 4), (1, 4), (2, 4), (3, 4)]
    capture = cv2.VideoCapture(str(root / "run.avi"))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 4
    capture.release()


def test_a_broken_frame_ends_the_stream_with_the_records_before_it_and_an_error_summary(setup, tmp_path):
    _, flagger, frames = setup
    broken = tmp_path / "frames"
    broken.mkdir()
    for name in ("000000.png", "000001.png"):
        (broken / name).write_bytes((frames / name).read_bytes())
    (broken / "000002.png").write_bytes(b"not a png")
    out = tmp_path / "run.jsonl"
    result = monitor_source(_monitor(flagger), FolderSource(broken), records=out)
    assert result.state == "error" and "000002.png" in str(result.failure)
    records = _records(out)
    assert [r["frame"] for r in records if r["type"] == "frame"] == [0, 1]
    assert records[-1]["type"] == "summary" and records[-1]["status"] == "error"
    assert "000002.png" in records[-1]["error"]


def test_a_limit_stops_early_and_a_missing_source_is_one_error(setup, tmp_path):
    from dqi.errors import DataError

    _, flagger, frames = setup
    result = monitor_source(_monitor(flagger), frames, records=tmp_path / "two.jsonl", limit=2)
    assert result.summary["frames_processed"] == 2
    with pytest.raises(DataError, match="source not found"):
        monitor_source(_monitor(flagger), tmp_path / "nowhere", records=tmp_path / "none.jsonl")
