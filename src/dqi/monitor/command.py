"""`dqi monitor [--run PATH] SOURCE`: score a video stream frame by frame, smooth it and raise alarms.

Without `--run`, the package's flagger (`dqi.inference.shipped`: src/dqi/assets/flagger.onnx and flagger.json)
runs on the boxes of the detector its manifest names (the default detector, at the preset and score threshold
it was fitted at), and alarms at its threshold unless `--threshold` or `--operating-point` give another; `--run
DIR` of a folder with a flagger.json runs that flagger so. Else `--run` is an `.onnx` export (onnxruntime; torch
is never imported) or a run folder / checkpoint (torch). SOURCE is a video file, a folder of frames in time order
or a camera index. Output is JSON Lines, flushed line by line, on stdout or `--out`:

    {"type": "frame", "frame": 12, "timestamp": 0.4, "raw": 51.2, "ema": 52.0, "window_mean": 51.8, "alarm": false}
    {"type": "alarm", "start_frame": 40, "start_time": 1.33, "end_frame": 71, "end_time": 2.37, "min_score": 31.5}
    {"type": "summary", "status": "ok", "frames_processed": 300, "frames_dropped": 0, "alarmed_s": 3.1, ...}

At the end, stderr gets the latency table and one line a person reads (`dqi.monitor.stream.summary_line`):
frames, alarms, time alarmed, mean frames/s and the slowest stage. A progress line with frames/s is drawn on
stderr while it runs when stderr is a terminal and the records do not go to it (`--out FILE`, or stdout not a
terminal), or with `--live`. The loop itself is `dqi.monitor.stream.monitor_source`, for use from Python.

An alarm record is written when its event ends (or at the end of the stream); frame records carry
`alarm: true` from the frame that raised it. Whatever stops the stream (its end, a broken source,
Ctrl-C) the summary record is written last and the records before it stay intact; a broken source
or model exits with status 2 and a one-line message, Ctrl-C with 130.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

from dqi._util.arguments import add_limit, add_run
from dqi.errors import ConfigError, DataError
from dqi.monitor.core import Monitor, MonitorConfig
from dqi.monitor.stream import monitor_source
from dqi.registry import score_label, target_info

__all__ = ["add_arguments", "run", "load_operating_point", "format_latency_table", "status_text"]

# what `AnnotatedWriter` writes: OpenCV's mp4v in .mp4, MJPG in .avi
VIDEO_SUFFIXES = (".mp4", ".avi")
# Rows of the latency table, in the order a frame goes through them.
_STAGE_ORDER = ("decode", "detector", "resize", "superpixels", "features", "saliency", "network", "smoothing",
                "annotate", "frame_total")


class _StatusLine:
    """A one-line live view on stderr, redrawn at most `rate` times a second."""

    def __init__(self, enabled: bool, rate: float = 10.0) -> None:
        self.enabled = enabled
        self._period = 1.0 / rate
        self._last = -math.inf
        self._width = 0
        self._pending: str | None = None

    def show(self, text: str, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last < self._period:
            self._pending = text  # drawn by the next show, or at the end: the last frame's line stays
            return
        self._last, self._pending = now, None
        sys.stderr.write("\r" + text.ljust(self._width))
        sys.stderr.flush()
        self._width = len(text)

    def end(self) -> None:
        if self.enabled and self._pending is not None:
            self.show(self._pending, force=True)
        if self.enabled and self._width:
            sys.stderr.write("\n")
            sys.stderr.flush()


def load_operating_point(path: str | Path) -> dict:
    """The JSON that `dqi operating-points` writes (`operating_point.json`); needs a finite "threshold"."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as error:
        raise DataError("operating point file not found", path) from error
    except (OSError, ValueError) as error:
        raise DataError(f"not a readable operating point JSON: {error}", path) from error
    threshold = data.get("threshold") if isinstance(data, dict) else None
    if not isinstance(threshold, (int, float)) or isinstance(threshold, bool) or not math.isfinite(threshold):
        raise DataError(f"operating point has no finite 'threshold' (got {threshold!r})", path)
    return data


def _check_model_matches(predictor, operating_point: dict, op_path: str) -> None:
    """The model must predict the target and DQI definition the operating point was chosen on."""
    from dqi.version import DQI_DEFINITION_VERSION

    chosen_on = operating_point.get("target")
    if chosen_on not in (None, "") and str(chosen_on) != predictor.target:
        raise DataError(f"the model predicts {predictor.target}, but the operating point {op_path} is a threshold "
                        f"of predicted {chosen_on}: choose one on this model's predictions", predictor.path)
    wanted = operating_point.get("dqi_definition_version")
    have = predictor.metadata.get("dqi.definition_version", DQI_DEFINITION_VERSION)
    if wanted not in (None, "") and str(wanted) != str(have):
        raise DataError(f"the model predicts DQI definition version {have}, but the operating point {op_path} was "
                        f"chosen on labels of version {wanted}: choose the threshold again on matching labels",
                        predictor.path)


def format_latency_table(latency: dict[str, dict[str, float]]) -> str:
    """The per-stage latency summary as an aligned text table (milliseconds)."""
    rows = [("stage", "frames", "mean ms", "p50 ms", "p95 ms", "max ms", "total s")]
    names = [n for n in _STAGE_ORDER if n in latency] + [n for n in latency if n not in _STAGE_ORDER]
    for name in names:
        s = latency[name]
        rows.append((name, str(s["frames"]), f"{s['mean_ms']:.2f}", f"{s['p50_ms']:.2f}", f"{s['p95_ms']:.2f}",
                     f"{s['max_ms']:.2f}", f"{s['total_s']:.3f}"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in
                               enumerate(zip(row, widths))) for row in rows)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_run(parser, required=False,
            help="trained model: an .onnx export (no torch needed), a run folder, a .pt checkpoint, or a folder "
                 "with a flagger.json (`dqi assess --export-flagger`); none: the package's flagger on the default "
                 "detector, at its threshold")
    parser.add_argument("source", metavar="SOURCE",
                        help="video file, folder of frames in time order, images:DIR|GLOB, or camera index")
    from dqi.inference.detection_input import add_detection_arguments

    add_detection_arguments(parser, detector_help="run this detector on every frame: models whose features need its "
                                                  "boxes (online-dqi, confidence, a hybrid with detections); its time "
                                                  "is the latency's detector stage")
    smoothing = parser.add_argument_group("smoothing and alarm")
    smoothing.add_argument("--ema", type=float, metavar="X", default=0.2, help="weight of the newest frame in the EMA")
    smoothing.add_argument("--window", type=int, metavar="N", default=15, help="sliding-window length, frames")
    smoothing.add_argument("--smoothing", choices=("ema", "window"), default="ema",
                           help="which smoothed score drives the alarm")
    smoothing.add_argument("--threshold", type=float, metavar="X", default=None,
                           help="alarm when the smoothed score (the model's target: predicted DQI, F1, ...) stays "
                                "under this (default: a flagger's own threshold; other models: no alarms)")
    smoothing.add_argument("--operating-point", default=None, metavar="FILE",
                           help="take the threshold from `dqi operating-points` (its operating_point.json)")
    smoothing.add_argument("--k", type=int, metavar="N", default=10, help="consecutive low frames that raise an alarm")
    smoothing.add_argument("--release-k", type=int, metavar="N", default=10,
                           help="consecutive frames at or above threshold + margin that release it")
    smoothing.add_argument("--margin", type=float, metavar="X", default=0.0,
                           help="hysteresis band above the threshold, in the units of the model's target (DQI, "
                                "F1, ...)")
    output = parser.add_argument_group("output")
    output.add_argument("--out", metavar="FILE", default=None, help="JSON Lines file (default: stdout)")
    output.add_argument("--video-out", metavar="FILE", default=None,
                        help="annotated video (.mp4 or .avi): the detections (box, class, score), the curve of "
                             "the predicted score, the threshold and the alarm state")
    output.add_argument("--temporal", action="store_true",
                        help="add each frame's temporal features to its record (\"temporal\": tracks lost while "
                             "predicted in view, births, deaths, flicker, changes in count and score; ByteTrack over "
                             "the detector's boxes, past frames only; the extra dqi[track]); the score and alarms "
                             "do not read them")
    output.add_argument("--live", action="store_true",
                        help="a live status line on stderr (default: when stderr is a terminal the records do not "
                             "go to)")
    stream = parser.add_argument_group("stream")
    stream.add_argument("--realtime", action="store_true",
                        help="keep up with the source's frame rate, dropping (and counting) frames it cannot process")
    stream.add_argument("--lag", type=int, metavar="N", default=2,
                        help="frames that may wait in --realtime before one is dropped")
    add_limit(stream, "frames of the source")
    stream.add_argument("--fps", type=float, metavar="X", default=None,
                        help="frame rate to assume (folders: default 10; files and cameras: what they report)")
    stream.add_argument("--threads", type=int, metavar="N", default=None,
                        help="onnxruntime threads (default: all cores but one, which decodes the video)")


def _config(args: argparse.Namespace, threshold: float | None) -> MonitorConfig:
    try:
        return MonitorConfig(ema=args.ema, window=args.window, threshold=threshold, k=args.k,
                             release_k=args.release_k, margin=args.margin, smoothing=args.smoothing)
    except ValueError as error:
        raise ConfigError(f"bad monitor setting: {error}") from error


def run(args: argparse.Namespace) -> int:
    from dqi._util.files import check_output
    from dqi.inference.detection_input import resolve_detection_input
    from dqi.inference.runtime import Predictor
    from dqi.inference.shipped import flagger_detector, flagger_note, flagger_of
    from dqi.monitor.video import FolderSource, open_source

    if args.lag < 1:
        raise ConfigError(f"--lag must be >= 1, got {args.lag}")
    if args.video_out is not None:
        if Path(args.video_out).suffix.lower() not in VIDEO_SUFFIXES:
            raise ConfigError(f"--video-out {args.video_out}: write .mp4 or .avi (the containers the annotated "
                              "video is written in)")
        check_output(args.video_out, "file", flag="--video-out")
    if args.out is not None:
        check_output(args.out, "file")
    if args.threads is not None and args.threads < 1:
        raise ConfigError(f"--threads must be >= 1, got {args.threads}")
    # One core is left to the reader thread: onnxruntime's spinning pool on every core starves the decoder.
    threads = args.threads if args.threads is not None else max(1, (os.cpu_count() or 2) - 1)
    flagger = flagger_of(args.run)
    detector_args = {"detector": args.detector, "preset": args.detector_preset, "score": args.detector_score}
    if flagger is not None:
        detector_args = flagger_detector(flagger, detector=args.detector, detections=args.detections,
                                         preset=args.detector_preset, score=args.detector_score)
    threshold = args.threshold
    operating_point = None
    if args.operating_point is not None:
        operating_point = load_operating_point(args.operating_point)
        if threshold is None:
            threshold = float(operating_point["threshold"])
    if threshold is None and flagger is not None:
        threshold = flagger.threshold
    config = _config(args, threshold)
    predictor = flagger.predictor(threads=threads) if flagger is not None else Predictor(args.run, threads=threads)
    source = open_source(args.source, fps=args.fps)
    detector = None
    try:
        given = resolve_detection_input(predictor, detector=detector_args["detector"], detections=args.detections,
                                        dataset=args.dataset, preset=detector_args["preset"],
                                        score=detector_args["score"], names=args.names, input_spec=args.source,
                                        command="dqi monitor",
                                        images=source.files if isinstance(source, FolderSource) else None)
        if given.detector is not None:
            from dqi.detectors import create_detector, detector_device

            detector = create_detector(given.detector, device=detector_device(given.detector, "auto"), **given.options)
        if operating_point is not None:
            _check_model_matches(predictor, operating_point, args.operating_point)
    except BaseException:
        source.close()
        raise
    if flagger is not None:
        print(flagger_note(flagger, threshold, "dqi monitor", detector_args["detector"]), file=sys.stderr)
    boxes = given if given.boxes is not None else None
    temporal = None
    if args.temporal:
        if detector is None and boxes is None:
            source.close()
            raise ConfigError("--temporal reads the detector's boxes: this model takes none; monitor with a flagger "
                              "over detections (the shipped one, or --run of a detection-summary model)")
        from dqi.monitor.temporal import TemporalFeatures

        try:
            temporal = TemporalFeatures()
        except ImportError as error:
            source.close()
            raise ConfigError(f"--temporal: {error}") from None
    monitor = Monitor(predictor, config, detector=detector, temporal=temporal)
    monitor.flagger = flagger
    status = _StatusLine(args.live or _progress_wanted(args.out))

    def progress(record, fps: float, dropped: int, total: int | None) -> None:
        status.show(status_text(record, predictor.target, fps, dropped, total=total))

    try:
        result = monitor_source(monitor, source, records=args.out, video=args.video_out, realtime=args.realtime,
                                lag=args.lag, limit=args.limit, detections=boxes,
                                model=None if flagger is not None else str(args.run), progress=progress)
    finally:
        status.end()
    if result.state == "closed":
        return 0
    if isinstance(result.failure, KeyboardInterrupt):
        print("dqi monitor: interrupted; the records so far are kept", file=sys.stderr)
        return 130
    print(format_latency_table(result.summary["latency_ms"]), file=sys.stderr)
    print(result.line, file=sys.stderr)
    if result.failure is not None:
        raise result.failure
    return 0


def _progress_wanted(out: str | None) -> bool:
    """A progress line when a person watches stderr and the records do not scroll past on the same terminal."""
    try:
        return sys.stderr.isatty() and (out is not None or not sys.stdout.isatty())
    except (AttributeError, ValueError):  # a replaced or closed stream
        return False


def status_text(record, target: str, fps: float, dropped: int, total: int | None = None) -> str:
    """The live line of a frame record (`--live`): its scores named by the model's target ("predicted F1").

    `total`: the frames the stream will have (None: unknown, a camera), shown as "frame 12/300".
    """
    info = target_info(target)
    digits = info.digits
    width = len(f"{255.0 if info.high is None else info.high:.{digits}f}") + 1  # aligned over the target's range
    of = "" if total is None else f"/{total}"
    return (f"frame {record.frame}{of}  t={record.timestamp:.2f}s  {score_label(target)} "
            f"{record.raw:{width}.{digits}f}  "
            f"ema {record.ema:{width}.{digits}f}  window {record.window_mean:{width}.{digits}f}  "
            f"{'ALARM' if record.alarm else 'ok   '}  {fps:5.1f} frames/s  dropped {dropped}")
