"""Online self-assessment: smooth a stream of predicted DQI and raise alarms with hysteresis.

Pure logic, no torch and no OpenCV: a `Monitor` is fed frames (or already-predicted scores) one by
one and returns a plain record per frame, so it can be embedded in a vehicle's software. A monitor of a
model of the detector's output holds the detector too (`detector=`) and runs it on each frame;
`Monitor.from_flagger()` builds the one `dqi monitor SOURCE` runs: the package's flagger on the default
detector, at the flagger's threshold. The paper
asks for video-based assessment as future work; the smoothing here is that step: single frames are
noisy, a trend over a fraction of a second is what a planner can act on.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from dqi.errors import DataError

__all__ = ["AlarmEvent", "FrameRecord", "MonitorConfig", "Monitor", "LatencyStats", "replay"]


@dataclass(frozen=True)
class AlarmEvent:
    """A stretch of frames whose smoothed DQI stayed under the threshold.

    Attributes:
        start_frame, start_time: first frame (index, seconds) of the low stretch that raised it.
        end_frame, end_time: last low frame before release; None while the alarm is open.
        min_score: lowest smoothed DQI seen during the event.
    """

    start_frame: int
    start_time: float
    end_frame: int | None
    end_time: float | None
    min_score: float

    def to_dict(self) -> dict:
        return {"type": "alarm", **asdict(self)}


@dataclass(frozen=True)
class FrameRecord:
    """What the monitor says about one frame.

    Attributes:
        frame: index of the frame in the stream (0-based, counting dropped frames too).
        timestamp: seconds since the stream started.
        raw: predicted DQI of this frame.
        ema: exponentially smoothed DQI.
        window_mean: mean of the last `window` raw scores.
        alarm: True while an alarm is active (after this frame).
        started: the event that this frame raised, if any.
        ended: the event that this frame released, if any.
    """

    frame: int
    timestamp: float
    raw: float
    ema: float
    window_mean: float
    alarm: bool
    started: AlarmEvent | None = None
    ended: AlarmEvent | None = None

    def to_dict(self) -> dict:
        return {"type": "frame", "frame": self.frame, "timestamp": self.timestamp, "raw": self.raw,
                "ema": self.ema, "window_mean": self.window_mean, "alarm": self.alarm}


@dataclass(frozen=True)
class MonitorConfig:
    """Smoothing and alarm settings.

    Attributes:
        ema: weight of the newest frame in the exponential average, in (0, 1].
        window: length of the sliding window, frames.
        threshold: smoothed DQI under which a frame counts as low; None disables alarms.
        k: consecutive low frames that raise an alarm.
        release_k: consecutive frames at or above threshold + margin that release it.
        margin: hysteresis band above the threshold, DQI units.
        smoothing: which smoothed value drives the alarm, "ema" or "window".
    """

    ema: float = 0.2
    window: int = 15
    threshold: float | None = None
    k: int = 10
    release_k: int = 10
    margin: float = 0.0
    smoothing: str = "ema"

    def __post_init__(self) -> None:
        if not 0.0 < self.ema <= 1.0:
            raise ValueError(f"ema must be in (0, 1], got {self.ema}")
        if self.window < 1 or self.k < 1 or self.release_k < 1:
            raise ValueError(f"window, k and release_k must be >= 1, got {self.window}, {self.k}, {self.release_k}")
        if self.smoothing not in ("ema", "window"):
            raise ValueError(f"smoothing must be 'ema' or 'window', got {self.smoothing!r}")
        if self.threshold is not None and not math.isfinite(self.threshold):
            raise ValueError(f"threshold must be finite, got {self.threshold}")
        if self.margin < 0:
            raise ValueError(f"margin must be >= 0, got {self.margin}")


class Monitor:
    """Feeds frames to a predictor and tracks the smoothed score and alarm state.

    Args:
        predictor: anything with `predict(list[bgr]) -> (B,)` (e.g. `dqi.inference.runtime.Predictor`), or
            None when scores are pushed with `push_score`.
        config: a `MonitorConfig`; keyword arguments override its fields.
        detector: anything with `detect(list[bgr]) -> list[Boxes]` (`dqi.detectors.create_detector`), run on
            each frame `update` is given without its detections, for a predictor that reads them; its
            seconds are the "detector" stage.
        temporal: a `dqi.monitor.temporal.TemporalFeatures` (optional extra dqi[track]) fed each frame's
            detections in `update`; its features of the last frame are `last_temporal`, its seconds the
            "temporal" stage. Off (None): nothing changes. The score and alarms do not read them.

    Attributes:
        last_detections: the boxes of the last frame `update` scored (None without a detector or boxes).
        last_temporal: with `temporal`, the last frame's temporal features by name; else None.
        flagger: with `from_flagger`, the `dqi.inference.shipped.ShippedFlagger` it runs; else None.

    Example:
        >>> monitor = Monitor(None, ema=1.0, threshold=10.0, k=2, release_k=2)
        >>> [monitor.push_score(s, t).alarm for t, s in enumerate([20, 5, 5, 5, 30, 30, 30])]
        [False, False, True, True, True, False, False]
    """

    def __init__(self, predictor=None, config: MonitorConfig | None = None, *, detector=None, temporal=None,
                 **overrides) -> None:
        base = asdict(config) if config is not None else {}
        self.config = MonitorConfig(**{**base, **overrides})
        self.predictor = predictor
        self.detector = detector
        self.last_detections = None
        self.temporal, self.last_temporal = temporal, None
        self.flagger = None
        self._window: deque[float] = deque(maxlen=self.config.window)
        self._ema: float | None = None
        self._frame = -1
        self._low_run: list[tuple[int, float]] = []  # (frame, timestamp) of the current low streak
        self._high_run = 0
        self._last_low: tuple[int, float] | None = None
        self._open: AlarmEvent | None = None
        self.events: list[AlarmEvent] = []
        self.latency = LatencyStats()
        self.last_stages: dict[str, float] = {}

    @classmethod
    def from_flagger(cls, folder=None, *, config: MonitorConfig | None = None, detector: str | None = None,
                     device: str = "auto", threads: int | None = None, **overrides) -> Monitor:
        """The monitor of a flagger (`dqi.inference.shipped`): its graph, the detector it was fitted on (spec,
        preset, score threshold) and its threshold, unless `config` or `threshold=` give another.

        Args:
            folder: a folder holding flagger.json and flagger.onnx (None: the package's, `dqi monitor SOURCE`'s).
            detector: None (the manifest's), or `"default-fast"` for a flagger of `default`: the int8 ONNX export
                of the same weights, torch-free.
            device: the detector's ("auto": CUDA when its runtime sees one). threads: onnxruntime's (None: all).

        Raises:
            DataError naming the file: the flagger is missing or broken, or the default detector's weights are
                not those it was fitted on.
        """
        from dqi.detectors import create_detector, detector_device
        from dqi.inference.shipped import flagger_detector, load_flagger

        flagger = load_flagger(folder)
        chosen = flagger_detector(flagger, detector=detector)
        if "threshold" not in overrides and (config is None or config.threshold is None):
            overrides["threshold"] = flagger.threshold
        boxes = create_detector(chosen["detector"], device=detector_device(chosen["detector"], device),
                                preset=chosen["preset"], score_threshold=chosen["score"])
        monitor = cls(flagger.predictor(threads=threads), config, detector=boxes, **overrides)
        monitor.flagger = flagger
        return monitor

    @property
    def alarm(self) -> bool:
        return self._open is not None

    def update(self, frame_bgr: np.ndarray, timestamp: float, frame_index: int | None = None,
               detections=None) -> FrameRecord:
        """Predict the score of one BGR uint8 (H, W, 3) frame and update the state.

        `detections`: the detector's boxes of the frame (`dqi.types.Boxes`), for a model that takes them; None
        with a `detector`: it finds them. The seconds spent per stage ("detector", the predictor's
        `predict_timed` stages, else "network", and "smoothing") are added to `self.latency` and kept in
        `self.last_stages`.
        """
        if self.predictor is None:
            raise ValueError("this Monitor has no predictor; use push_score")
        found = {}
        if detections is None and self.detector is not None:
            start = time.perf_counter()
            detections = self.detector.detect([frame_bgr])[0]
            found["detector"] = time.perf_counter() - start
        self.last_detections = detections
        given = {} if detections is None else {"detections": [detections]}
        if hasattr(self.predictor, "predict_timed"):
            scores, stages = self.predictor.predict_timed([frame_bgr], **given)
            stages = {**found, **stages}
        else:
            start = time.perf_counter()
            scores = self.predictor.predict([frame_bgr], **given)
            stages = {**found, "network": time.perf_counter() - start}
        if self.temporal is not None and detections is not None:
            start = time.perf_counter()
            self.temporal.update(detections, frame_bgr.shape[1], frame_bgr.shape[0], timestamp)
            self.last_temporal, stages["temporal"] = dict(self.temporal.last), time.perf_counter() - start
        scores = np.asarray(scores)
        if scores.shape != (1,):
            raise DataError(f"the model returned an output of shape {scores.shape} for one frame; a DQI model "
                            "returns shape (1,) (is it a dqi export?)")
        start = time.perf_counter()
        record = self.push_score(float(scores[0]), timestamp, frame_index)
        stages["smoothing"] = time.perf_counter() - start
        self.last_stages = stages
        self.latency.add(stages)
        return record

    def push_score(self, score: float, timestamp: float, frame_index: int | None = None) -> FrameRecord:
        """Update the state with an already-predicted DQI (frame_index defaults to the next one)."""
        score = float(score)
        if not math.isfinite(score):
            raise DataError(f"predicted DQI at t={timestamp} is {score}; the model produced a non-finite value")
        self._frame = self._frame + 1 if frame_index is None else int(frame_index)
        self._window.append(score)
        a = self.config.ema
        self._ema = score if self._ema is None else a * score + (1 - a) * self._ema
        window_mean = float(np.mean(self._window))
        smoothed = self._ema if self.config.smoothing == "ema" else window_mean
        started, ended = self._step_alarm(smoothed, timestamp)
        return FrameRecord(self._frame, float(timestamp), score, float(self._ema), window_mean,
                           self.alarm, started, ended)

    def _step_alarm(self, smoothed: float, timestamp: float) -> tuple[AlarmEvent | None, AlarmEvent | None]:
        cfg = self.config
        if cfg.threshold is None:
            return None, None
        started = ended = None
        if self._open is None:
            if smoothed < cfg.threshold:
                self._low_run.append((self._frame, timestamp))
                if len(self._low_run) >= cfg.k:
                    first_frame, first_time = self._low_run[0]
                    self._open = AlarmEvent(first_frame, first_time, None, None, smoothed)
                    self._last_low = (self._frame, timestamp)
                    self._high_run = 0
                    started = self._open
            else:
                self._low_run = []
            if self._open is not None:
                self._low_run = []
            return started, ended
        # An alarm is open: it holds until release_k frames clear the threshold plus the margin.
        self._open = AlarmEvent(self._open.start_frame, self._open.start_time, None, None,
                                min(self._open.min_score, smoothed))
        if smoothed >= cfg.threshold + cfg.margin:
            self._high_run += 1
            if self._high_run >= cfg.release_k:
                end_frame, end_time = self._last_low
                ended = AlarmEvent(self._open.start_frame, self._open.start_time, end_frame, end_time,
                                   self._open.min_score)
                self.events.append(ended)
                self._open = None
                self._high_run = 0
        else:
            self._high_run = 0
            self._last_low = (self._frame, timestamp)
        return started, ended

    def close(self) -> AlarmEvent | None:
        """End of stream: close an open alarm at the last low frame and return it."""
        if self._open is None:
            return None
        end_frame, end_time = self._last_low
        event = AlarmEvent(self._open.start_frame, self._open.start_time, end_frame, end_time, self._open.min_score)
        self.events.append(event)
        self._open = None
        return event


class LatencyStats:
    """Per-stage latency samples (seconds) of a stream, summarised at its end.

    Example:
        >>> stats = LatencyStats()
        >>> for seconds in (0.010, 0.020, 0.030):
        ...     stats.add({"network": seconds})
        >>> round(stats.summary()["network"]["mean_ms"], 3)
        20.0
    """

    def __init__(self) -> None:
        self._samples: dict[str, list[float]] = {}

    def add(self, stages: dict[str, float]) -> None:
        for name, seconds in stages.items():
            self._samples.setdefault(name, []).append(float(seconds))

    @property
    def stages(self) -> list[str]:
        return list(self._samples)

    def summary(self) -> dict[str, dict[str, float]]:
        """Per stage: frames, total_s, mean_ms, p50_ms, p95_ms, max_ms."""
        out = {}
        for name, samples in self._samples.items():
            values = np.asarray(samples, np.float64) * 1000.0
            out[name] = {"frames": int(values.size), "total_s": float(values.sum() / 1000.0),
                         "mean_ms": float(values.mean()), "p50_ms": float(np.percentile(values, 50)),
                         "p95_ms": float(np.percentile(values, 95)), "max_ms": float(values.max())}
        return out


def replay(scores: Sequence[float], timestamps: Sequence[float] | None = None,
           on_record: Callable[[FrameRecord], None] | None = None, **settings) -> list[AlarmEvent]:
    """Run a `Monitor` over precomputed scores and return every alarm event (closed at the end)."""
    monitor = Monitor(None, **settings)
    times = range(len(scores)) if timestamps is None else timestamps
    for score, t in zip(scores, times, strict=True):
        record = monitor.push_score(score, float(t))
        if on_record is not None:
            on_record(record)
    monitor.close()
    return monitor.events
