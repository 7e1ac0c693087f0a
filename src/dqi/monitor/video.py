"""Frame sources for `dqi monitor` (video file, folder of frames, camera) and the annotated video writer.

`open_source(spec)` gives a `FrameSource`: iterating `source.frames()` yields `SourceFrame`s in time
order. A source that fails part way raises `DataError` naming it (a truncated video, a camera that
stops delivering frames) after the frames it did deliver, so a consumer keeps what it already has.

`--realtime` pacing lives in `paced(source, ...)`: a reader thread plays the source at its frame rate
(a camera paces itself) into a buffer of `lag` frames; when the consumer falls behind, the oldest
waiting frame is dropped and counted, as a camera driver would overwrite it.
"""

from __future__ import annotations

import contextlib
import math
import re
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from dqi._util.files import atomic_path
from dqi._util.images import read_bgr
from dqi.errors import DataError
from dqi.inference.predict import IMAGE_EXTENSIONS
from dqi.registry import score_label, target_info

__all__ = ["SourceFrame", "FrameSource", "VideoSource", "FolderSource", "CameraSource", "open_source",
           "paced", "AnnotatedWriter", "draw_boxes", "box_colour", "IMAGE_EXTENSIONS"]

@dataclass(frozen=True)
class SourceFrame:
    """One decoded frame.

    Attributes:
        index: 0-based position in the source, counting frames dropped later.
        timestamp: seconds since the start of the stream (file: index / fps; camera: wall clock).
        image: BGR uint8 (H, W, 3).
        decode_seconds: time spent reading and decoding it.
        name: a folder frame's file name without its suffix (its frame id in a `dqi detect` output); "" else.
    """

    index: int
    timestamp: float
    image: np.ndarray
    decode_seconds: float
    name: str = ""


class FrameSource:
    """Base of the sources. Attributes: `name` (for messages), `fps` (frames/s), `live` (a camera:
    it paces itself), `frame_count` (None when unknown)."""

    name: str = ""
    fps: float = 0.0
    live: bool = False
    frame_count: int | None = None

    next_index: int = 0

    def read(self) -> SourceFrame | None:
        """The next frame; None at the end of a complete source. Raises DataError for a broken one."""
        raise NotImplementedError

    def skip(self) -> bool:
        """Advance past one frame without converting it; False at the end. Used to drop frames."""
        raise NotImplementedError

    def frames(self) -> Iterator[SourceFrame]:
        """Every remaining frame in order."""
        while (frame := self.read()) is not None:
            yield frame

    def close(self) -> None:
        """Release the device or file."""


class _CaptureSource(FrameSource):
    """A `cv2.VideoCapture` opened on a file or a device."""

    def __init__(self, capture: cv2.VideoCapture, name: str, *, live: bool, fps: float | None) -> None:
        self._capture = capture
        self.name = name
        self.live = live
        reported = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = float(fps) if fps else (reported if reported > 0 and math.isfinite(reported) else 30.0)
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.frame_count = None if live or count <= 0 else count
        self.next_index = 0
        self._start: float | None = None

    def _stamp(self) -> float:
        if self.live:
            now = time.monotonic()
            if self._start is None:
                self._start = now
            return now - self._start
        return self.next_index / self.fps

    def read(self) -> SourceFrame | None:
        start = time.perf_counter()
        ok, image = self._capture.read()
        seconds = time.perf_counter() - start
        if not ok or image is None:
            self._finish()
            return None
        if image.ndim == 2:
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        frame = SourceFrame(self.next_index, self._stamp(), image, seconds)
        self.next_index += 1
        return frame

    def skip(self) -> bool:
        if not self._capture.grab():
            self._finish()
            return False
        self.next_index += 1
        return True

    def _finish(self) -> None:
        """End of the frames: fine for a complete file, an error for a camera or a truncated file."""
        if self.live:
            raise DataError(f"camera stopped delivering frames after {self.next_index} frames (disconnected?)",
                            self.name)
        if self.next_index == 0:
            raise DataError("no frame could be decoded (empty or corrupt video)", self.name)
        # Containers often over-count by one frame; more missing frames is a truncated or corrupt file.
        if self.frame_count is not None and self.frame_count > self.next_index + 1:
            raise DataError(f"video truncated or corrupt: decoding stopped after {self.next_index} of "
                            f"{self.frame_count} frames", self.name)

    def close(self) -> None:
        self._capture.release()


class VideoSource(_CaptureSource):
    """A video file read with OpenCV's FFmpeg backend; timestamps are index / fps."""

    def __init__(self, path: str | Path, *, fps: float | None = None) -> None:
        path = Path(path)
        if not path.is_file():
            raise DataError("video file not found", path)
        capture = cv2.VideoCapture(str(path))
        if not capture.isOpened():
            raise DataError("cannot open video (unsupported, truncated or corrupt file)", path)
        super().__init__(capture, str(path), live=False, fps=fps)


class CameraSource(_CaptureSource):
    """Camera `index` (`cv2.VideoCapture(index)`); timestamps are wall-clock seconds since the first frame."""

    def __init__(self, index: int, *, fps: float | None = None) -> None:
        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)  # each backend tried would warn
        try:
            capture = cv2.VideoCapture(int(index))
        finally:
            cv2.utils.logging.setLogLevel(level)
        if not capture.isOpened():
            raise DataError(f"cannot open camera {index} (no such device, or it is busy)", f"camera:{index}")
        super().__init__(capture, f"camera:{index}", live=True, fps=fps)


def _natural_key(path: Path) -> list:
    # frame_2.png before frame_10.png: numbers compare as numbers
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


class FolderSource(FrameSource):
    """Images of a folder in time order (natural sort of the file names), played at `fps`."""

    def __init__(self, path: str | Path, *, fps: float | None = None, files: list[Path] | None = None) -> None:
        path = Path(path)
        self.name = str(path)
        self.fps = float(fps) if fps else 10.0
        self._files = files if files is not None else sorted(
            (p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS), key=_natural_key)
        if not self._files:
            raise DataError(f"no images ({', '.join(sorted(IMAGE_EXTENSIONS))}) in folder", path)
        if files is None:
            from dqi.datasets.base import file_inside

            for file in self._files:  # a link out of the folder is refused, never read (docs/reliability.md)
                file_inside(path, file, "frame", root_name="the folder")
        self.frame_count = len(self._files)
        self.next_index = 0

    @property
    def files(self) -> list[Path]:
        """The frames' image files, in the order they are played (frame index i is `files[i]`)."""
        return list(self._files)

    def read(self) -> SourceFrame | None:
        if self.next_index >= len(self._files):
            return None
        path = self._files[self.next_index]
        start = time.perf_counter()
        try:
            image = read_bgr(path)
        except DataError as error:
            raise DataError(f"frame {self.next_index}: {error.message}", path) from None
        seconds = time.perf_counter() - start
        frame = SourceFrame(self.next_index, self.next_index / self.fps, image, seconds, Path(path).stem)
        self.next_index += 1
        return frame

    def skip(self) -> bool:
        if self.next_index >= len(self._files):
            return False
        self.next_index += 1
        return True


def open_source(spec: str, *, fps: float | None = None) -> FrameSource:
    """The source named by `spec`: a camera index ("0"), a folder of frames, `images:DIR|GLOB` or a video file.

    Args:
        spec: what the user typed as SOURCE.
        fps: frame rate to assume (folders: default 10; files and cameras: default what they report).

    Raises:
        DataError naming the source when it does not exist or cannot be opened.
    """
    if fps is not None and not (fps > 0 and math.isfinite(fps)):
        raise DataError(f"fps must be a positive number, got {fps}")
    if spec.strip().isdigit():
        return CameraSource(int(spec), fps=fps)
    if spec.strip().startswith("-") and spec.strip()[1:].isdigit():
        raise DataError(f"camera index {spec.strip()}: a camera is 0, 1, ... (the index the system gives it)")
    if spec.startswith("images:"):  # an image dataset spec: a folder or a glob, in natural order
        from dqi.datasets.images import image_files

        root, files = image_files(spec.removeprefix("images:"))
        return FolderSource(root, fps=fps, files=files)
    path = Path(spec)
    if path.is_dir():
        return FolderSource(path, fps=fps)
    if path.is_file():
        return VideoSource(path, fps=fps)
    raise DataError("source not found (expected a video file, a folder of frames or a camera index)", spec)


_END = object()


def paced(source: FrameSource, *, realtime: bool, lag: int = 2, max_frames: int | None = None,
          dropped: list[int] | None = None) -> Iterator[SourceFrame]:
    """The frames of `source`, read ahead in a thread so decoding overlaps the consumer's work.

    Args:
        source: an opened `FrameSource`.
        realtime: play a file at its frame rate (a camera paces itself) and drop the oldest waiting
            frame when `lag` frames wait; False: every frame, the reader waiting for the consumer.
        lag: frames that may wait for the consumer in realtime mode.
        max_frames: stop after this many source frames (dropped ones included).
        dropped: when given, the index of every dropped frame is appended to it.

    An error of the source (a `DataError`) is raised here after the frames before it.
    """
    if lag < 1:
        raise ValueError(f"lag must be >= 1, got {lag}")
    dropped = [] if dropped is None else dropped
    stop = threading.Event()
    condition = threading.Condition()
    waiting: deque = deque()
    errors: list[BaseException] = []

    def put(item) -> None:
        with condition:
            if realtime and item is not _END:
                while len(waiting) >= lag:  # the consumer is behind: forget the oldest frame
                    dropped.append(waiting.popleft().index)
            else:
                while len(waiting) >= lag and not stop.is_set():
                    condition.wait(0.1)
            waiting.append(item)
            condition.notify_all()

    def reader() -> None:
        start = time.monotonic()
        clocked = realtime and not source.live  # a file played at its frame rate
        try:
            while not stop.is_set() and (max_frames is None or source.next_index < max_frames):
                if clocked:  # frames whose time has passed before they were decoded are dropped too
                    due = int((time.monotonic() - start) * source.fps)
                    while source.next_index < due and (max_frames is None or source.next_index < max_frames):
                        index = source.next_index
                        if not source.skip():
                            return
                        dropped.append(index)
                    if max_frames is not None and source.next_index >= max_frames:
                        return
                frame = source.read()
                if frame is None:
                    return
                if clocked:
                    delay = start + frame.index / source.fps - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                put(frame)
        except BaseException as error:  # handed to the consumer, which raises it in its own thread
            errors.append(error)
        finally:
            put(_END)

    thread = threading.Thread(target=reader, name=f"dqi-reader-{source.name}", daemon=True)
    thread.start()
    try:
        while True:
            with condition:
                while not waiting:
                    condition.wait()
                item = waiting.popleft()
                condition.notify_all()
            if item is _END:
                break
            yield item
        if errors:
            raise errors[0]
    finally:
        stop.set()
        with condition:
            condition.notify_all()
        thread.join(timeout=5.0)


def box_colour(score: float) -> tuple[int, int, int]:
    """BGR colour of a box of confidence `score` in [0, 1]: red at 0, yellow at 0.5, green at 1."""
    score = min(1.0, max(0.0, float(score)))
    return (0, int(round(255 * min(1.0, 2 * score))), int(round(255 * min(1.0, 2 * (1 - score)))))


def draw_boxes(canvas: np.ndarray, boxes, *, scale: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """Draw each box of `boxes` (`dqi.types.Boxes`, pixels) on the BGR `canvas` in place: its rectangle coloured by
    score (`box_colour`) and "class score" above it; `scale` (x, y) maps the boxes' pixels to the canvas's."""
    height, width = canvas.shape[:2]
    font = max(0.3, min(0.6, height / 700))
    for (x1, y1, x2, y2), score, label in zip(np.asarray(boxes.xyxy, np.float64), boxes.scores, boxes.labels):
        left, top = int(round(x1 * scale[0])), int(round(y1 * scale[1]))
        right, bottom = int(round(x2 * scale[0])), int(round(y2 * scale[1]))
        colour = box_colour(score)
        cv2.rectangle(canvas, (left, top), (right, bottom), colour, 1 if height < 400 else 2, cv2.LINE_AA)
        text = f"{label} {float(score):.2f}"
        (text_w, text_h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, font, 1)
        y = top - 2 if top - text_h - base - 2 >= 0 else min(height - 1, bottom + text_h + 2)
        cv2.rectangle(canvas, (left, y - text_h - 1), (min(width - 1, left + text_w + 2), y + base - 1), colour, -1)
        cv2.putText(canvas, text, (left + 1, y - 1), cv2.FONT_HERSHEY_SIMPLEX, font, (0, 0, 0), 1, cv2.LINE_AA)
    return canvas


class AnnotatedWriter:
    """Writes frames with the detections, the curve of the predicted score and the alarm state drawn over them.

    Each frame gets the detector's boxes (`boxes=`: a box, its class and score, coloured by score), a panel at
    the bottom with the last `history` raw (grey) and smoothed (green) scores and the threshold (orange), and the
    state at the top left: "ok" in green, or "ALARM: low predicted F1" in red with a red border.

    The video is written under a temporary name and appears under `path` at `close()`, once its
    container is complete: a killed monitor leaves no unplayable file there.

    Args:
        path: output video (.mp4 -> mp4v, .avi -> MJPG).
        fps: frame rate of the output.
        threshold: alarm threshold drawn as a line (None: none).
        history: frames of the curve drawn in the panel.
        scale: (low, high) range of the panel's y axis, in the target's units; None: the range of the drawn curve.
        target: the label column the model predicts (`Predictor.target`): the panel says "predicted F1" of a
            model of F1, "predicted DQI" of one of DQI (`dqi.registry.score_label`).
    """

    def __init__(self, path: str | Path, fps: float, *, threshold: float | None = None, history: int = 150,
                 scale: tuple[float, float] | None = None, target: str = "dqi") -> None:
        self.path = Path(path)
        self.target = target_info(target)
        self.label = score_label(target)
        self.alarm_text = f"ALARM: low {self.label}"
        self.fps = float(fps)
        self.threshold = threshold
        self._raw: deque[float] = deque(maxlen=history)
        self._ema: deque[float] = deque(maxlen=history)
        self._history = history
        self._scale = scale
        self._low, self._high = scale if scale is not None else (0.0, 1.0)
        self._writer: cv2.VideoWriter | None = None
        self._file = contextlib.ExitStack()
        self._size: tuple[int, int] | None = None
        self.frames_written = 0

    def _open(self, width: int, height: int) -> None:
        try:
            # the temporary name keeps the suffix: OpenCV picks the container by it
            temp = self._file.enter_context(atomic_path(self.path, suffix=self.path.suffix))
        except OSError as error:
            raise DataError(f"cannot create the folder of the annotated video: {error.strerror}", self.path) from error
        fourcc = cv2.VideoWriter_fourcc(*("MJPG" if self.path.suffix.lower() == ".avi" else "mp4v"))
        writer = cv2.VideoWriter(str(temp), fourcc, self.fps, (width, height))
        if not writer.isOpened():
            error = DataError("cannot write the annotated video (use .mp4 or .avi)", self.path)
            self._file.__exit__(DataError, error, None)  # removes the temporary file, if OpenCV made one
            raise error
        self._writer, self._size = writer, (width, height)

    def write(self, image_bgr: np.ndarray, raw: float, ema: float, alarm: bool, label: str = "",
              boxes=None) -> None:
        """Draw the boxes and the panel over a copy of the frame and append it (frames are resized to the first's
        size; `boxes`: the frame's `dqi.types.Boxes` in its own pixels, or None)."""
        if self._writer is None:
            self._open(image_bgr.shape[1], image_bgr.shape[0])
        width, height = self._size
        canvas = image_bgr if image_bgr.shape[:2] == (height, width) else cv2.resize(image_bgr, (width, height))
        canvas = canvas.copy()
        if boxes is not None and len(boxes):
            draw_boxes(canvas, boxes, scale=(width / image_bgr.shape[1], height / image_bgr.shape[0]))
        self._raw.append(raw)
        self._ema.append(ema)
        self._draw(canvas, alarm, label)
        self._writer.write(canvas)
        self.frames_written += 1

    def _y(self, value: float, top: int, bottom: int) -> int:
        share = (value - self._low) / max(1e-9, self._high - self._low)
        return int(round(bottom - min(1.0, max(0.0, share)) * (bottom - top)))

    def _draw(self, canvas: np.ndarray, alarm: bool, label: str) -> None:
        height, width = canvas.shape[:2]
        if self._scale is None:
            values = [*self._raw, *self._ema] + ([self.threshold] if self.threshold is not None else [])
            self._low, self._high = min(values) - self.target.step, max(values) + self.target.step
        panel_h = max(24, height // 4)
        top, bottom = height - panel_h, height - 1
        region = canvas[top:bottom + 1]
        region[:] = (region.astype(np.uint16) * 2 // 5).astype(np.uint8)  # darken behind the curve
        step = width / max(1, self._history - 1)
        if self.threshold is not None:
            y = self._y(self.threshold, top, bottom)
            cv2.line(canvas, (0, y), (width - 1, y), (0, 200, 255), 1, cv2.LINE_AA)
        for values, colour, thickness in ((self._raw, (160, 160, 160), 1), (self._ema, (80, 255, 80), 2)):
            points = np.array([(int(i * step), self._y(v, top, bottom)) for i, v in enumerate(values)], np.int32)
            if len(points) > 1:
                cv2.polylines(canvas, [points.reshape(-1, 1, 2)], False, colour, thickness, cv2.LINE_AA)
        scale = max(0.35, min(1.0, height / 600))
        cv2.putText(canvas, self.caption(self._raw[-1], self._ema[-1], label), (6, top - 6), cv2.FONT_HERSHEY_SIMPLEX,
                    scale, (255, 255, 255), 1, cv2.LINE_AA)
        if alarm:
            cv2.rectangle(canvas, (0, 0), (width - 1, height - 1), (0, 0, 255), max(2, height // 80))
        state, colour = (self.alarm_text, (0, 0, 255)) if alarm else ("ok", (80, 255, 80))
        if self.threshold is None:
            state, colour = "no threshold", (200, 200, 200)
        origin = (6, int(24 * scale) + 6)
        (text_w, text_h), base = cv2.getTextSize(state, cv2.FONT_HERSHEY_SIMPLEX, scale, 2)
        cv2.rectangle(canvas, (origin[0] - 3, origin[1] - text_h - 3), (origin[0] + text_w + 3, origin[1] + base),
                      (0, 0, 0), -1)
        cv2.putText(canvas, state, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 2, cv2.LINE_AA)

    def caption(self, raw: float, ema: float, label: str = "") -> str:
        """The panel's line: "predicted F1 0.412  ema 0.430  threshold 0.620" (the target's name and decimals)."""
        digits = self.target.digits
        line = f"{self.label} {raw:.{digits}f}  ema {ema:.{digits}f}"
        if self.threshold is not None:
            line += f"  threshold {self.threshold:.{digits}f}"
        return line + (f"  {label}" if label else "")

    def close(self) -> None:
        """Finish the video and move it onto `path` (also after an error or Ctrl-C: the frames so far)."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None
            self._file.close()
