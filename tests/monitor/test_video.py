"""Frame sources (video file, folder, camera), realtime pacing with drops, and the annotated writer."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from dqi.errors import DataError
from dqi.monitor.video import (
    AnnotatedWriter,
    CameraSource,
    FolderSource,
    VideoSource,
    _CaptureSource,
    open_source,
    paced,
)


def _frames(n: int, size=(96, 32)) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    width, height = size
    out = []
    for i in range(n):
        base = cv2.resize(rng.integers(0, 256, (4, 8, 3), dtype=np.uint8), (width, height))
        out.append(np.clip(base.astype(int) + i, 0, 255).astype(np.uint8))
    return out


def write_avi(path: Path, frames: list[np.ndarray], fps: float = 10.0) -> Path:
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (width, height))
    assert writer.isOpened()
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path


@pytest.fixture(scope="module")
def avi(tmp_path_factory) -> Path:
    return write_avi(tmp_path_factory.mktemp("video") / "clip.avi", _frames(30))


def test_video_source_gives_what_opencv_decodes(avi):
    source = VideoSource(avi)
    assert source.fps == 10.0 and source.frame_count == 30 and not source.live
    capture = cv2.VideoCapture(str(avi))
    frames = list(source.frames())
    assert len(frames) == 30
    for frame in frames:
        ok, reference = capture.read()
        assert ok and np.array_equal(frame.image, reference)
    assert [f.index for f in frames] == list(range(30))
    np.testing.assert_allclose([f.timestamp for f in frames], np.arange(30) / 10.0)
    source.close()


def test_truncated_video_raises_after_the_frames_it_had(avi, tmp_path):
    data = avi.read_bytes()
    truncated = tmp_path / "truncated.avi"
    truncated.write_bytes(data[: len(data) // 2])
    source = VideoSource(truncated)
    got = []
    with pytest.raises(DataError, match="truncated") as info:
        for frame in source.frames():
            got.append(frame.index)
    assert 0 < len(got) < 30 and got == list(range(len(got)))
    assert str(truncated) in str(info.value) and f"after {len(got)} of 30" in str(info.value)


@pytest.mark.parametrize("content", [b"", b"not a video at all" * 10])
def test_unopenable_video_names_the_file(tmp_path, content):
    path = tmp_path / "broken.mp4"
    path.write_bytes(content)
    with pytest.raises(DataError, match="broken.mp4"):
        open_source(str(path))


def test_missing_source_and_absent_camera(tmp_path):
    with pytest.raises(DataError, match="source not found"):
        open_source(str(tmp_path / "nope.mp4"))
    index = next(i for i in range(40, 64) if not Path(f"/dev/video{i}").exists())
    with pytest.raises(DataError, match=f"cannot open camera {index}"):
        CameraSource(index)


def test_a_live_capture_that_stops_is_a_disappeared_camera(avi):
    # The code path of a camera (live capture) on a real capture that ends: no camera exists here.
    source = _CaptureSource(cv2.VideoCapture(str(avi)), "camera:0", live=True, fps=None)
    got = 0
    with pytest.raises(DataError, match="camera stopped delivering frames after 30 frames"):
        for frame in source.frames():
            got += 1
            assert frame.timestamp >= 0
    assert got == 30


def test_folder_is_in_natural_order_and_bad_frames_name_the_file(tmp_path):
    frames = _frames(12)
    for i, frame in enumerate(frames):
        cv2.imwrite(str(tmp_path / f"frame_{i}.png"), frame)
    source = open_source(str(tmp_path), fps=4.0)
    assert isinstance(source, FolderSource) and source.frame_count == 12
    got = list(source.frames())
    assert all(np.array_equal(g.image, f) for g, f in zip(got, frames, strict=True))  # frame_2 before frame_10
    np.testing.assert_allclose([g.timestamp for g in got], np.arange(12) / 4.0)
    (tmp_path / "frame_5.png").write_bytes(b"garbage")
    seen = []
    with pytest.raises(DataError, match="frame_5.png"):
        for frame in paced(FolderSource(tmp_path), realtime=False):
            seen.append(frame.index)
    assert seen == [0, 1, 2, 3, 4]


def test_empty_folder_raises(tmp_path):
    with pytest.raises(DataError, match="no images"):
        open_source(str(tmp_path))


def test_paced_default_mode_keeps_every_frame_and_max_frames(avi):
    assert [f.index for f in paced(VideoSource(avi), realtime=False)] == list(range(30))
    dropped: list[int] = []
    got = [f.index for f in paced(VideoSource(avi), realtime=False, max_frames=7, dropped=dropped)]
    assert got == list(range(7)) and dropped == []


def test_realtime_drops_what_a_slow_consumer_cannot_take(tmp_path):
    for i, frame in enumerate(_frames(40)):
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), frame)
    dropped: list[int] = []
    got = []
    for frame in paced(FolderSource(tmp_path, fps=100.0), realtime=True, lag=1, dropped=dropped):
        got.append(frame.index)
        time.sleep(0.05)  # 5 frame periods per frame
    assert len(got) + len(dropped) == 40
    assert sorted(got + dropped) == list(range(40))
    assert len(dropped) > 20 and got == sorted(got)


def test_realtime_plays_at_the_frame_rate_and_a_fast_consumer_loses_nothing(tmp_path):
    for i, frame in enumerate(_frames(10)):
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), frame)
    dropped: list[int] = []
    start = time.monotonic()
    got = [f.index for f in paced(FolderSource(tmp_path, fps=20.0), realtime=True, dropped=dropped)]
    elapsed = time.monotonic() - start
    assert got == list(range(10)) and dropped == []
    assert elapsed >= 9 / 20.0 * 0.95  # paced, not as fast as it can read


def test_annotated_writer_draws_curve_and_alarm(tmp_path):
    frames = _frames(12, size=(320, 96))
    path = tmp_path / "annotated.avi"
    writer = AnnotatedWriter(path, 10.0, threshold=40.0)
    for i, frame in enumerate(frames):
        writer.write(frame, raw=50.0 - i * 2, ema=50.0 - i, alarm=i >= 8)
    writer.close()
    capture = cv2.VideoCapture(str(path))
    decoded = []
    while True:
        ok, image = capture.read()
        if not ok:
            break
        decoded.append(image.astype(int))
    assert len(decoded) == 12 and decoded[0].shape == (96, 320, 3)
    # The bottom quarter is the darkened curve panel, the top rows untouched unless in alarm.
    assert decoded[3][-20:].mean() < 0.6 * frames[3][-20:].mean()
    assert np.abs(decoded[3][5:20, 100:200] - frames[3][5:20, 100:200]).mean() < 12
    border_alarm, border_ok = decoded[10][0, 50:250], decoded[3][0, 50:250]
    assert border_alarm[:, 2].mean() > 180 and border_alarm[:, 0].mean() < 80  # red (BGR) frame in alarm
    assert np.abs(border_ok - frames[3][0, 50:250]).mean() < 20


def test_writer_to_an_unwritable_place_names_it(tmp_path):
    (tmp_path / "file").write_text("x")
    writer = AnnotatedWriter(tmp_path / "file" / "out.mp4", 10.0)
    with pytest.raises(DataError, match="out.mp4"):
        writer.write(_frames(1)[0], 1.0, 1.0, False)


def test_the_panel_names_the_target_the_model_predicts(tmp_path):
    # a model trained on F1 is not shown as "DQI": its panel says what it predicts, with F1's decimals and scale
    writer = AnnotatedWriter(tmp_path / "f1.avi", 10.0, threshold=0.5, target="f1")
    assert writer.alarm_text == "ALARM: low predicted F1"
    assert writer.caption(0.41234, 0.43) == "predicted F1 0.412  ema 0.430  threshold 0.500"
    for i, frame in enumerate(_frames(3, size=(320, 96))):
        writer.write(frame, raw=0.6 - 0.1 * i, ema=0.6, alarm=i == 2)
    writer.close()
    assert (writer._low, writer._high) == pytest.approx((0.38, 0.62))  # padded by F1's step, not 2 DQI units
    dqi = AnnotatedWriter(tmp_path / "dqi.avi", 10.0)
    assert dqi.alarm_text == "ALARM: low predicted DQI" and dqi.caption(51.24, 52.0) == "predicted DQI 51.2  ema 52.0"
