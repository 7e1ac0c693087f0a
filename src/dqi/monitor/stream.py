"""A `Monitor` over a whole frame source: the loop behind `dqi monitor`, as a library function.

    from dqi.monitor import Monitor
    from dqi.monitor.stream import monitor_source

    monitor = Monitor.from_flagger(detector="default-fast")       # the flagger that ships, torch-free
    result = monitor_source(monitor, "drive/frames", records="drive.jsonl", video="drive.mp4")
    print(result.line)                                            # frames, alarms, time alarmed, frames/s

`monitor_source` reads the source (a video file, a folder of frames, a camera index, or an opened
`dqi.monitor.video.FrameSource`), feeds every frame to the monitor, writes one JSON Lines record per frame and
per alarm (docs/monitor.md, "Output"), draws the annotated video and ends with the summary record, whatever
stops the stream: its end, a broken source (`DataError`), Ctrl-C or a reader of stdout that went away. It
returns what happened (`StreamResult`) instead of raising, so the records before a failure are always kept;
`StreamResult.failure` holds the error.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from dqi.errors import DataError

__all__ = ["RecordSink", "StreamResult", "monitor_source", "alarmed_seconds", "summary_line"]


class RecordSink:
    """JSON Lines to a file (or stdout for None / "-"), flushed per line so a reader (or a crash) sees whole
    records."""

    def __init__(self, path: str | os.PathLike | None) -> None:
        self.path = None if path in (None, "-") else Path(path)
        if self.path is None:
            self._file = sys.stdout
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            try:
                self._file = open(self.path, "w", encoding="utf-8")
            except OSError as error:
                raise DataError(f"cannot write records: {error.strerror}", self.path) from error
        self.lines = 0

    def write(self, record: dict) -> None:
        self._file.write(json.dumps(record, allow_nan=False) + "\n")
        self._file.flush()
        self.lines += 1

    def close(self) -> None:
        if self._file is not sys.stdout:
            self._file.close()


@dataclass(frozen=True)
class StreamResult:
    """What `monitor_source` saw.

    Attributes:
        summary: the summary record (also the last line of the records): frames, drops, alarms, time alarmed,
            frames/s, the per-stage latency.
        state: "ok" (the stream ended), "error" (the source or model broke: `failure`), "interrupted"
            (Ctrl-C) or "closed" (the reader of stdout went away).
        failure: the exception that stopped the stream early, else None.
    """

    summary: dict
    state: str
    failure: BaseException | None

    @property
    def line(self) -> str:
        """The one line a person reads (`summary_line`)."""
        return summary_line(self.summary)


def alarmed_seconds(events, fps: float) -> float:
    """Seconds under alarm: each event from its first low frame to its last, one frame's time each end counted."""
    step = 1.0 / fps if fps > 0 else 0.0
    return float(sum(event.end_time - event.start_time + step for event in events if event.end_time is not None))


def summary_line(summary: dict) -> str:
    """The one line a person reads at the end: frames, alarms, time alarmed, mean frames/s, the slowest stage.

    Example:
        >>> line = summary_line({"frames_processed": 300, "frames_dropped": 0, "alarm_events": 2, "alarmed_s": 4.5,
        ...               "wall_s": 30.0, "fps": 10.0, "threshold": 0.6, "source_fps": 10.0,
        ...               "latency_ms": {"detector": {"mean_ms": 80.0}, "network": {"mean_ms": 0.4},
        ...                              "frame_total": {"mean_ms": 95.0}}})
        >>> line.split(", ")  # doctest: +NORMALIZE_WHITESPACE
        ['dqi monitor: 300 frames (0 dropped)', '2 alarms', '4.5 s alarmed (15 % of 30.0 s)', '10.0 frames/s',
         'slowest stage detector 80.0 ms a frame']
    """
    frames = summary.get("frames_processed", 0)
    stream = (frames + summary.get("frames_dropped", 0)) / summary["source_fps"] if summary.get("source_fps") else 0.0
    if summary.get("threshold") is None:
        alarms = "no threshold, no alarms"
    else:
        count = summary.get("alarm_events", 0)
        share = f" ({100 * summary.get('alarmed_s', 0.0) / stream:.0f} % of {stream:.1f} s)" if stream > 0 else ""
        alarms = f"{count} alarm{'' if count == 1 else 's'}, {summary.get('alarmed_s', 0.0):.1f} s alarmed{share}"
    stages = {name: s["mean_ms"] for name, s in summary.get("latency_ms", {}).items() if name != "frame_total"}
    slowest = max(stages, key=stages.get) if stages else None
    slow = f", slowest stage {slowest} {stages[slowest]:.1f} ms a frame" if slowest else ""
    return (f"dqi monitor: {frames} frames ({summary.get('frames_dropped', 0)} dropped), {alarms}, "
            f"{summary.get('fps', 0.0):.1f} frames/s{slow}")


def monitor_source(monitor, source, *, records: str | os.PathLike | RecordSink | None = None,
                   video: str | os.PathLike | None = None, fps: float | None = None, realtime: bool = False,
                   lag: int = 2, limit: int | None = None, detections=None, model: str | None = None,
                   progress: Callable[[object, float, int, int | None], None] | None = None) -> StreamResult:
    """Run `monitor` over every frame of `source` and write its records; never raises for a broken stream.

    Args:
        monitor: a `dqi.monitor.Monitor` with a predictor (and, for a model of the boxes, a detector or
            `detections`).
        source: what `dqi monitor SOURCE` takes (a video file, a folder of frames, `images:DIR`, a camera
            index) or an opened `FrameSource`; closed at the end either way.
        records: the JSON Lines file (None or "-": stdout), or an open `RecordSink` (closed at the end).
        video: an annotated video to write (.mp4 or .avi): the boxes, the score's curve, the threshold, the
            alarm state.
        fps: the frame rate to assume (folders: 10 by default; files and cameras: what they report).
        realtime, lag: keep up with the source's frame rate, dropping frames (`dqi.monitor.video.paced`).
        limit: stop after this many source frames.
        detections: boxes given instead of a detector (`dqi.inference.detection_input.DetectionInput` of a
            folder source's files).
        model: what the summary names as the model (default: the flagger's graph or the predictor's path).
        progress: called after each frame with (record, frames/s so far, frames dropped, total or None).

    Returns:
        a `StreamResult`; the records end with its summary unless the reader of stdout went away.
    """
    from dqi.monitor.video import AnnotatedWriter, FolderSource, FrameSource, open_source, paced

    source = source if isinstance(source, FrameSource) else open_source(str(source), fps=fps)
    try:
        sink = records if isinstance(records, RecordSink) else RecordSink(records)
        target = getattr(monitor.predictor, "target", "dqi")
        writer = AnnotatedWriter(video, source.fps, threshold=monitor.config.threshold, target=target) \
            if video is not None else None
    except BaseException:
        source.close()
        raise
    if detections is not None and not isinstance(source, FolderSource):
        source.close()
        raise DataError("given detections are matched to a folder's frames by file name; this source is not a "
                        "folder", source.name)
    files = source.files if detections is not None else None
    total = source.frame_count if limit is None else (limit if source.frame_count is None
                                                      else min(source.frame_count, limit))
    dropped: list[int] = []
    processed, state, failure = 0, "ok", None
    start = time.perf_counter()
    try:
        for frame in paced(source, realtime=realtime, lag=lag, max_frames=limit, dropped=dropped):
            began = time.perf_counter()
            found = None if detections is None else detections.boxes_of(files[frame.index])
            record = monitor.update(frame.image, frame.timestamp, frame.index, detections=found)
            stages = {"decode": frame.decode_seconds}
            sink.write(record.to_dict() if monitor.last_temporal is None
                       else {**record.to_dict(), "temporal": monitor.last_temporal})
            if record.ended is not None:
                sink.write(record.ended.to_dict())
            if writer is not None:
                annotate = time.perf_counter()
                writer.write(frame.image, record.raw, record.ema, record.alarm, boxes=monitor.last_detections)
                stages["annotate"] = time.perf_counter() - annotate
            stages["frame_total"] = time.perf_counter() - began
            monitor.latency.add(stages)
            processed += 1
            if progress is not None:
                progress(record, processed / max(time.perf_counter() - start, 1e-9), len(dropped), total)
    except DataError as error:
        state, failure = "error", error
    except KeyboardInterrupt as error:
        state, failure = "interrupted", error
    except BrokenPipeError as error:  # the reader of stdout went away (e.g. `| head`)
        state, failure = "closed", error
    finally:
        wall = time.perf_counter() - start
        summary = _finish(monitor, source, sink, writer, state, failure, processed, dropped, wall, realtime,
                          model)
    return StreamResult(summary, state, failure)


def _finish(monitor, source, sink, writer, state, failure, processed, dropped, wall, realtime, model) -> dict:
    """Close the open alarm, write the summary record and release the source and outputs."""
    summary = {}
    if model is None:
        model = str(monitor.flagger.graph if monitor.flagger is not None
                    else getattr(monitor.predictor, "path", None))
    try:
        event = monitor.close()
        summary = {"type": "summary", "status": state, "error": None if failure is None or state != "error"
                   else str(failure), "source": source.name, "model": model,
                   "flagger": None if monitor.flagger is None else monitor.flagger.name,
                   "realtime": bool(realtime), "source_fps": source.fps,
                   "frames_read": processed + len(dropped), "frames_processed": processed,
                   "frames_dropped": len(dropped), "wall_s": wall, "fps": processed / wall if wall > 0 else 0.0,
                   "alarm_events": len(monitor.events), "alarmed_s": alarmed_seconds(monitor.events, source.fps),
                   "threshold": monitor.config.threshold,
                   "target": getattr(monitor.predictor, "target", "dqi"),
                   "latency_ms": monitor.latency.summary()}
        if state != "closed":
            if event is not None:
                sink.write(event.to_dict())
            sink.write(summary)
    except BrokenPipeError:
        pass
    finally:
        source.close()
        if writer is not None:
            writer.close()
        sink.close()
    return summary
