"""The report's section of a monitored stream: a `dqi monitor` JSON Lines file (docs/monitor.md, "Output").

A file is one when its first line is a JSON object of `"type": "frame"` (or `"summary"`: a stream that ended
before its first frame). Its section has the score over time with the threshold and the alarms shaded
(`plots.monitor_timeline`), the summary record (frames, frames/s, alarms, time alarmed, threshold) and the alarm
events. When the annotated video of the stream (`dqi monitor --video-out`) sits beside it under the same name
(`drive.jsonl`, `drive.mp4` or `drive.avi`), the section links it and shows a strip of its frames: the frame
before each of the first alarms, the frame that raised it and the first after it cleared (a stream without
alarms: evenly spaced frames). A line that is not a JSON object, or a frame record without its numbers, is one
DataError naming the file and line; a file cut short (no summary: the monitor was killed) is shown with a note.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from dqi.errors import DataError

__all__ = ["is_monitor_records", "read_records", "monitor_section", "filmstrip_frames", "filmstrip"]

VIDEO_SUFFIXES = (".mp4", ".avi")  # what `dqi monitor --video-out` writes
_TILES = 6  # frames in a strip

_FRAME_KEYS = ("frame", "timestamp", "raw", "ema", "alarm")
_SUMMARY_ROWS = (("status", "status"), ("source", "source"), ("flagger", "flagger"), ("target", "predicts"),
                 ("threshold", "threshold"), ("frames_processed", "frames processed"),
                 ("frames_dropped", "frames dropped"), ("fps", "frames/s"), ("alarm_events", "alarms"),
                 ("alarmed_s", "seconds alarmed"), ("wall_s", "wall seconds"))


def is_monitor_records(path: Path) -> bool:
    """Whether the first line of `path` is a monitor record (a frame's, or the summary of an empty stream)."""
    try:
        with open(path, encoding="utf-8") as handle:
            first = handle.readline(1 << 16)
        record = json.loads(first)
    except (OSError, UnicodeDecodeError, ValueError):
        return False
    return isinstance(record, dict) and record.get("type") in ("frame", "summary")


def read_records(path: Path) -> tuple[list[dict], list[dict], dict | None]:
    """(frame records, alarm records, the summary or None) of a monitor JSON Lines file.

    Raises:
        DataError naming the file and line: not a JSON object, or a frame record without its numbers.
    """
    frames, alarms, summary = [], [], None
    try:
        with open(path, encoding="utf-8") as handle:
            for number, line in enumerate(handle, start=1):
                if not line.strip():
                    continue
                try:
                    record = json.loads(line)
                except ValueError as error:
                    raise DataError(f"not a JSON record ({error.msg})", path, number) from None
                if not isinstance(record, dict):
                    raise DataError("a monitor record is a JSON object", path, number)
                kind = record.get("type")
                if kind == "frame":
                    bad = [key for key in _FRAME_KEYS if key not in record
                           or (key != "alarm" and not isinstance(record[key], (int, float)))]
                    if bad:
                        raise DataError(f"a frame record without a number for {', '.join(bad)}", path, number)
                    frames.append(record)
                elif kind == "alarm":
                    alarms.append(record)
                elif kind == "summary":
                    summary = record
    except (OSError, UnicodeDecodeError) as error:
        raise DataError(f"cannot read the monitor records: {error}", path) from None
    return frames, alarms, summary


def filmstrip_frames(frames: list[dict], fps: float | None) -> list[int]:
    """Positions (0-based, in the records' order) of the frames a strip shows: for each of the first alarms the
    frame a second before it was raised, the frame that raised it and the first after it cleared; without alarms,
    six evenly spaced frames.

    Example:
        >>> records = [{"alarm": 20 <= i < 40} for i in range(60)]
        >>> filmstrip_frames(records, fps=10.0)
        [10, 20, 40]
    """
    if not frames:
        return []
    step = max(1, int(round(fps))) if fps else 10
    alarm = [bool(r["alarm"]) for r in frames]
    raised = [i for i, on in enumerate(alarm) if on and (i == 0 or not alarm[i - 1])]
    picks: list[int] = []
    for start in raised:
        cleared = next((i for i in range(start, len(alarm)) if not alarm[i]), None)
        for index in (start - step, start, cleared):
            if index is not None and 0 <= index < len(frames) and index not in picks and len(picks) < _TILES:
                picks.append(index)
    if not picks:
        count = min(_TILES, len(frames))
        picks = sorted({int(round(i * (len(frames) - 1) / max(1, count - 1))) for i in range(count)})
    return sorted(picks)


def filmstrip(video: Path, frames: list[dict], picks: list[int], path: Path) -> Path | None:
    """The picked frames of the annotated `video` in one figure, each titled with its time and alarm state;
    None when the video cannot be read (it is then only linked)."""
    import cv2

    from dqi.report import plots

    capture = cv2.VideoCapture(str(video))
    tiles = []
    try:
        for index in picks:
            capture.set(cv2.CAP_PROP_POS_FRAMES, index)
            ok, image = capture.read()
            if ok:
                tiles.append((index, image[:, :, ::-1]))
    finally:
        capture.release()
    if not tiles:
        return None
    titles = [f"t = {frames[i]['timestamp']:.1f} s, {'ALARM' if frames[i]['alarm'] else 'ok'}" for i, _ in tiles]
    return plots.frame_strip([image for _, image in tiles], titles, path, columns=3)


def monitor_section(paths: list[Path], workdir: Path, base: Path | None = None, videos: set[Path] | None = None):
    """The "Monitored streams" section of these record files (its figures drawn into `workdir`); `videos`: the
    annotated videos the report may read (those inside its folders)."""
    from dqi.registry import score_label
    from dqi.report import plots
    from dqi.report.page import Section, _escape, image_html, relative_paths, shown_path, table_html

    section = Section("Monitored streams (dqi monitor)")
    section.html.append("<p class='note'>Each stream's predicted score frame by frame, the threshold it alarms at "
                        "and the alarms it raised. An alarm starts at the first of the low frames that raised it "
                        "and ends at the last low one before the score cleared the threshold again.</p>")
    for index, path in enumerate(paths):
        frames, alarms, summary = read_records(path)
        name = shown_path(path, base)
        section.html.append(f"<h3>{_escape(name)}</h3>")
        target = str((summary or {}).get("target") or "dqi")
        threshold = (summary or {}).get("threshold")
        if frames:
            png = plots.monitor_timeline([r["timestamp"] for r in frames], [r["raw"] for r in frames],
                                         [r["ema"] for r in frames], [bool(r["alarm"]) for r in frames],
                                         workdir / f"monitor_{index}.png", threshold=threshold,
                                         ylabel=score_label(target), title=Path(path).name)
            section.html.append(image_html(png, f"{score_label(target)} over time, {name}"))
            video = next((v for v in (Path(path).with_suffix(s) for s in VIDEO_SUFFIXES) if v in (videos or ())),
                         None)
            if video is not None:
                shown = _escape(shown_path(video, base))
                section.html.append(f"<p>The annotated video: <a href='{shown}'>{shown}</a> (boxes, score, "
                                    "threshold, alarm state).</p>")
                strip = filmstrip(video, frames, filmstrip_frames(frames, (summary or {}).get("source_fps")),
                                  workdir / f"monitor_{index}_frames.png")
                if strip is not None:
                    section.html.append(image_html(strip, f"frames of {shown_path(video, base)}"))
        if summary is None:
            section.html.append("<p class='note'>No summary record: the stream was cut short (the monitor was "
                                "stopped before it could write one).</p>")
        else:
            shown = relative_paths(summary, base)
            rows = [[label, _value(shown.get(key))] for key, label in _SUMMARY_ROWS if shown.get(key) is not None]
            section.html.append(table_html(["summary", "value"], rows))
        if alarms:
            section.html.append(table_html(["alarm", "start frame", "start s", "end frame", "end s", "lowest score"],
                                           [[i + 1, a.get("start_frame"), a.get("start_time"), a.get("end_frame"),
                                             a.get("end_time"), a.get("min_score")] for i, a in enumerate(alarms)]))
        elif threshold is not None:
            section.html.append("<p class='note'>No alarm.</p>")
    return section


def _value(value):
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value if isinstance(value, (int, float, str)) else json.dumps(value)
