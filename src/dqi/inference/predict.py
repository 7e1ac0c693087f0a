"""`dqi predict --run PATH INPUT --out preds.csv`: predicted DQI per frame of images or videos.

INPUT is an image, a folder of images (sorted by name), a glob pattern (its matches sorted, images
or videos), a video file read with `cv2.VideoCapture`, or an image dataset spec `images:DIR|GLOB`
(`dqi.datasets.images`: the same files, in natural order). The CSV has one row per frame:
`source, frame, timestamp, dqi` (frame: 0-based index within its source; timestamp: seconds from
the start of a video, `frame / fps`, empty for images). A frame that cannot be read is reported on
stderr, listed in `<out>.errors.csv` (source, frame, error) and left out; the others go on, and the exit
status is 1 when any was left out.

`--run` is a run folder or checkpoint (`best.pt`; predicted with torch on the CPU) or an `.onnx`
export (predicted with onnxruntime, without importing torch); both through `dqi.inference.runtime.Predictor`.
Without `--run`, the package's flagger (`dqi.inference.shipped`) scores the frames from the boxes of the detector
its manifest names (the default detector, at the preset and score threshold it was fitted at): the CSV's column is
its target (`f1`), and the last line says how many frames fall under its threshold. `--run DIR` of a folder with
a `flagger.json` (`dqi assess --export-flagger DIR`) runs that flagger so.

Scale-out and resume: the frames go through `dqi._util.parallel.map_blocks` (in this process by default,
`--workers N` local processes, or `--backend ray`). Every finished block is appended to a journal,
`<out>.journal.jsonl` (first line: the settings; then one JSON line per frame or failure, flushed to
disk), so a rerun with the same settings scores only the frames not in it. The CSV is written at the
end, in input order, and is the same byte for byte whatever the backend, workers, block size or
interruptions: frames go to the network in fixed batches of `--batch-size` consecutive frames of the
input (a frame's score depends, in the last float digits, on the batch it was computed in).
"""

from __future__ import annotations

import argparse
import csv
import glob
import hashlib
import math
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from dqi._util import journal
from dqi._util.arguments import add_batch_size, add_out, add_restart, add_run
from dqi._util.files import atomic_path, resolve_checkpoint
from dqi._util.images import read_bgr
from dqi._util.parallel import (
    add_backend_arguments,
    check_backend_arguments,
    limit_threads,
    map_blocks,
    model_workers,
    per_process,
    runs_elsewhere,
)
from dqi.datasets.base import file_inside
from dqi.datasets.images import IMAGE_EXTENSIONS, image_files
from dqi.errors import ConfigError, DataError
from dqi.inference.runtime import PredictorRecipe

__all__ = ["IMAGE_EXTENSIONS", "VIDEO_EXTENSIONS", "FrameItem", "PredictorRecipe", "open_predictor",
           "iter_frames", "predictions_journal", "errors_path", "read_predictions_journal", "predict_to_csv",
           "add_arguments", "run"]

JOURNAL_VERSION = 1

VIDEO_EXTENSIONS = frozenset({".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv"})


@dataclass(frozen=True)
class FrameItem:
    """One frame to score: its source file, index, timestamp (s, NaN for images) and BGR image or error."""

    source: str
    frame: int
    timestamp: float
    image: np.ndarray | None
    error: str | None = None


def open_predictor(path: str | os.PathLike):
    """`dqi.inference.runtime.Predictor` of a run folder, checkpoint (torch) or .onnx export (onnxruntime, no torch)."""
    from dqi.inference.runtime import Predictor

    path = Path(path)
    if not path.exists():
        raise DataError("model not found (expected a run folder, a .pt checkpoint or an .onnx file)", path)
    return Predictor(path)


def _expand(input_spec: str) -> list[tuple[str, str]]:
    """(kind, path) of every source in INPUT; kind is "image" or "video"."""
    if input_spec.startswith("images:"):
        return [("image", str(p)) for p in image_files(input_spec.removeprefix("images:"))[1]]
    path = Path(input_spec)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
        if not files:
            raise DataError(f"no images ({', '.join(sorted(IMAGE_EXTENSIONS))}) in folder", path)
        for file in files:  # a link out of the folder is refused, never read (docs/reliability.md, rule 7)
            file_inside(path, file, "image", root_name="the folder")
        return [("image", str(p)) for p in files]
    if path.is_file():
        return [("video" if path.suffix.lower() in VIDEO_EXTENSIONS else "image", str(path))]
    if glob.has_magic(input_spec):
        matches = sorted(p for p in glob.glob(input_spec, recursive=True) if os.path.isfile(p))
        sources = [("video" if Path(p).suffix.lower() in VIDEO_EXTENSIONS else "image", p) for p in matches
                   if Path(p).suffix.lower() in IMAGE_EXTENSIONS | VIDEO_EXTENSIONS]
        if not sources:
            raise DataError(f"the pattern matches no image or video files: {input_spec}")
        return sources
    raise DataError("input not found (an image, a folder, a glob pattern or a video)", input_spec)


def _video_frames(path: str) -> Iterator[FrameItem]:
    import cv2

    capture = cv2.VideoCapture(path)
    if not capture.isOpened():
        yield FrameItem(path, 0, math.nan, None, "cannot open video")
        return
    fps = capture.get(cv2.CAP_PROP_FPS) or 0.0
    expected = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    index = 0
    try:
        while True:
            ok, image = capture.read()
            if not ok:
                break
            timestamp = index / fps if fps > 0 else capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            yield FrameItem(path, index, timestamp, image)
            index += 1
    finally:
        capture.release()
    if index == 0:
        yield FrameItem(path, 0, math.nan, None, "no frame could be decoded")
    elif expected > index + 1:  # containers often over-count by one; more is a truncated or corrupt file
        yield FrameItem(path, index, math.nan, None, f"decoding stopped after {index} of {expected} frames")


def iter_frames(sources: list[tuple[str, str]]) -> Iterator[FrameItem]:
    """The frames of every source in order; unreadable ones carry `error` instead of an image."""
    for kind, path in sources:
        if kind == "video":
            yield from _video_frames(path)
            continue
        try:
            item = FrameItem(path, 0, math.nan, read_bgr(path), None)
        except DataError as error:
            item = FrameItem(path, 0, math.nan, None, error.message)
        yield item


def _count_frames(sources: list[tuple[str, str]]) -> int | None:
    import cv2

    total = 0
    for kind, path in sources:
        if kind == "video":
            capture = cv2.VideoCapture(path)
            count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
            capture.release()
            if count <= 0:
                return None
            total += count
        else:
            total += 1
    return total


# ------------------------------------------------------------------ the work of a block (runs in a worker)

@dataclass(frozen=True)
class _Task:
    """One frame to score: an image read by the worker from `path`, or a video frame decoded by the driver."""

    source: str
    frame: int
    timestamp: float  # seconds; NaN for images
    path: str  # absolute, so a worker with another working directory finds it
    image: np.ndarray | None = None


def _score_block(model, block: list[list[_Task]], detector=None, boxes=None) -> list[dict]:
    """Journal records of a block: each inner list is one network batch (its unreadable images left out).

    `detector`: a `dqi.detectors.DetectorRecipe` whose boxes feed a model's detection features; or `boxes`, a
    `dqi.inference.detection_input.DetectionInput` holding each image's boxes from a `--detections` file.
    """
    predictor = per_process(model) if isinstance(model, PredictorRecipe) else model
    detect = per_process(detector) if detector is not None else None
    records: list[dict] = []
    for batch in block:
        good, images = [], []
        for task in batch:
            image = task.image
            if image is None:
                try:
                    image = read_bgr(task.path)
                except DataError as error:
                    records.append({"source": task.source, "frame": task.frame, "error": error.message})
                    continue
            good.append(task)
            images.append(image)
        if good:
            found = detect.detect(images) if detect is not None else None
            if boxes is not None:
                found = [boxes.boxes_of(task.path) for task in good]
            scores = np.asarray(predictor.predict(images, detections=found) if found is not None
                                else predictor.predict(images), np.float64).reshape(-1)
            records.extend({"source": task.source, "frame": task.frame,
                            "timestamp": None if math.isnan(task.timestamp) else task.timestamp,
                            "dqi": float(score)} for task, score in zip(good, scores, strict=True))
    return records


# ------------------------------------------------------------------ the journal (driver only)

def predictions_journal(out: str | os.PathLike) -> Path:
    out = Path(out)
    return out.parent / (out.name + ".journal.jsonl")


def errors_path(out: str | os.PathLike) -> Path:
    """`<out>.errors.csv`: the frames the last run could not read (none: no file)."""
    out = Path(out)
    return out.parent / (out.name + ".errors.csv")


def _fingerprint(path: Path) -> dict:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return {"size": path.stat().st_size, "sha256": digest.hexdigest()}


def read_predictions_journal(path: Path, header: dict) -> dict[tuple[str, int], dict]:
    """Scored frames recorded so far, by (source, frame) (`dqi._util.journal.read`).

    The last record of a frame wins (a failure removes an earlier score); a record without a string
    source, an integer frame, a number or null timestamp and a number dqi is a DataError naming the line.
    """
    done: dict[tuple[str, int], dict] = {}
    for number, record in journal.read(path, header, "dqi_predict_journal"):
        try:
            key = (record["source"], record["frame"])
            if not isinstance(key[0], str) or type(key[1]) is not int:
                raise TypeError("source must be a string and frame an integer")
            if "error" in record:
                done.pop(key, None)
                continue
            timestamp, score = record["timestamp"], record["dqi"]
            if not (timestamp is None or isinstance(timestamp, float | int)) or not isinstance(score, float | int):
                raise TypeError("timestamp must be a number or null and dqi a number")
            done[key] = record
        except (KeyError, TypeError, ValueError) as error:
            raise DataError(f"malformed journal line ({error}); {journal.FIX}", path, number) from None
    return done


# ------------------------------------------------------------------ the driver

def _batches(sources: list[tuple[str, str]], batch: int, done, failures: list[FrameItem],
             on_skip) -> Iterator[list[_Task]]:
    """Consecutive network batches of `batch` frames of the input; those fully in `done` are skipped.

    The batches are cut by frame position in the input, not by what is left to do, so a frame is scored
    with the same neighbours in every run. A batch that is only partly done is scored whole (only its
    missing frames are written). Videos are decoded here; their decoding failures go to `failures`.
    """
    def tasks() -> Iterator[_Task]:
        for kind, path in sources:
            if kind == "image":
                yield _Task(path, 0, math.nan, os.path.abspath(path))
                continue
            for item in _video_frames(path):
                if item.error is not None:
                    failures.append(item)
                else:
                    yield _Task(item.source, item.frame, item.timestamp, "", item.image)

    group: list[_Task] = []
    for task in tasks():
        group.append(task)
        if len(group) == batch:
            if all((t.source, t.frame) in done for t in group):
                on_skip(len(group))
            else:
                yield group
            group = []
    if group and not all((t.source, t.frame) in done for t in group):
        yield group
    elif group:
        on_skip(len(group))


def _write_csv(out: Path, sources: list[tuple[str, str]], done: dict[tuple[str, int], dict],
               column: str = "dqi") -> int:
    """The CSV of the scored frames in input order (source order, then frame), atomically; rows written.

    `column`: the name of the score column, the target the model learned (`dqi` by default).
    """
    frames: dict[str, list[int]] = {}
    for source, frame in done:
        frames.setdefault(source, []).append(frame)
    rows = 0
    with atomic_path(out) as temp, open(temp, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(["source", "frame", "timestamp", column])
        for _, source in sources:
            for frame in sorted(frames.get(source, ())):
                record = done[(source, frame)]
                timestamp = "" if record["timestamp"] is None else f"{record['timestamp']:.6f}"
                writer.writerow([source, frame, timestamp, f"{record['dqi']:.6f}"])
                rows += 1
    return rows


def predict_to_csv(predictor, input_spec: str, out: str | os.PathLike, *, batch: int = 16,
                   progress: bool = True, backend: str = "local", workers: int | None = None,
                   block_size: int = 8, ray_address: str | None = None,
                   restart: bool = False, detector: str | None = None,
                   detections: str | None = None, detector_preset: str | None = None,
                   detector_score: float | None = None, dataset: str | None = None,
                   names: str | None = None) -> tuple[int, list[FrameItem]]:
    """Score every frame of `input_spec` into the CSV `out`, resuming from `<out>.journal.jsonl`.

    Args:
        predictor: a `dqi.inference.runtime.Predictor` (or an object with `predict(list[bgr]) -> (B,)` and, for
            workers or Ray, a `path` to its model file), or the model path itself.
        batch: frames per network call; batches are fixed runs of consecutive input frames.
        backend, workers, block_size, ray_address: as `dqi._util.parallel.map_blocks`; local with one worker
            (the default) scores in this process. A block holds `block_size` frames rounded up to whole
            batches.
        restart: delete the journal of an earlier run first.
        detector: a detector spec run on every frame, for a model whose features need its boxes
            (closed-form `online-dqi`, `confidence`, a hybrid with detections); the CSV's score column is
            named by the model's target. `detector_preset` and `detector_score` set its thresholds (None: the
            detector's own), which should be those of the detections the model was trained on; `names`, a
            darknet detector's class names.
        detections, dataset: instead of `detector`, its output on the input's images (`dqi detect`: a COCO
            results JSON or a KITTI result folder) and the dataset it was written for (None: `images:INPUT`),
            read as `dqi train` reads it (`dqi.inference.detection_input`).

    Returns:
        (rows in the CSV, the frames this run could not read).
    """
    from tqdm import tqdm

    if batch < 1:
        raise ConfigError(f"batch must be >= 1, got {batch}")
    if block_size < 1:
        raise ConfigError(f"block_size must be >= 1, got {block_size}")
    if isinstance(predictor, str | os.PathLike):
        predictor = open_predictor(predictor)
    from dqi.inference.detection_input import resolve_detection_input

    sources = _expand(input_spec)
    images = None if any(kind == "video" for kind, _ in sources) else [path for _, path in sources]
    given = resolve_detection_input(predictor, detector=detector, detections=detections, dataset=dataset,
                                    preset=detector_preset, score=detector_score, names=names,
                                    input_spec=str(input_spec), images=images, command="dqi predict")
    detector, boxes = given.detector, given if given.boxes is not None else None
    detector_recipe = None
    if detector is not None:
        from dqi.detectors import DetectorRecipe, detector_device

        detector_recipe = DetectorRecipe(detector, device=detector_device(detector, "auto"), **given.options)
        per_process(detector_recipe)  # a bad spec fails here, before any work
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    workers = model_workers(backend, workers)
    in_process = not runs_elsewhere(backend, workers)
    model_path = getattr(predictor, "path", None)
    if model_path is None and not in_process:
        raise ConfigError("workers and Ray build the predictor from its model file: pass a Predictor or a path")
    if in_process:
        model = predictor
    else:
        # one thread per worker; the Predictor is CPU only (torch on the CPU or onnxruntime's CPU
        # provider), so a Ray task asks for one CPU and no GPU
        model = PredictorRecipe(str(Path(model_path).resolve()), threads=1)
    if model_path is not None:
        model_file = resolve_checkpoint(model_path)  # RUN/best.pt for a run folder; an .onnx file as it is
        header = {"dqi_predict_journal": JOURNAL_VERSION, "model": str(model_file.resolve()),
                  "model_file": _fingerprint(model_file), "input": str(input_spec), "batch": batch}
    else:  # an in-process predictor without a file: named by its type, resumed on trust
        header = {"dqi_predict_journal": JOURNAL_VERSION, "model": f"{type(predictor).__module__}."
                  f"{type(predictor).__qualname__}", "model_file": None, "input": str(input_spec), "batch": batch}
    if detector_recipe is not None:  # only then: older journals stay valid
        header["detector"] = detector
        if any(value is not None for value in given.options.values()):
            header["detector_options"] = dict(given.options)
    if boxes is not None:
        header["detections"] = str(Path(detections).resolve())
        if dataset is not None:
            header["dataset"] = dataset

    journal_file = predictions_journal(out)
    if restart:
        journal_file.unlink(missing_ok=True)
    done = read_predictions_journal(journal_file, header) if journal_file.exists() else {}
    if done:
        print(f"dqi predict: resuming, {len(done)} frames already in {journal_file}", file=sys.stderr)
    failed: list[FrameItem] = []
    video_failures: list[FrameItem] = []

    def report(records: list[dict], item: FrameItem) -> None:
        failed.append(item)
        records.append({"source": item.source, "frame": item.frame, "error": item.error})
        bar.write(f"dqi predict: skipped {item.source} frame {item.frame}: {item.error}", file=sys.stderr)

    with journal.open_append(journal_file, header) as handle, \
            tqdm(total=_count_frames(sources), unit="frame", desc="predict", disable=not progress,
                 dynamic_ncols=True) as bar:
        groups = _batches(sources, batch, done, video_failures, bar.update)
        fn = partial(_score_block, model, detector=detector_recipe, boxes=boxes)
        for results in map_blocks(fn, groups, backend=backend, workers=workers, block_size=-(-block_size // batch),
                                  ray_address=ray_address, initializer=limit_threads):
            records: list[dict] = []
            for record in results:
                key = (record["source"], record["frame"])
                if "error" in record:
                    done.pop(key, None)
                    report(records, FrameItem(*key, math.nan, None, record["error"]))
                elif key not in done:  # a partly done batch: the journal's scores stay
                    done[key] = record
                    records.append(record)
            while video_failures:
                report(records, video_failures.pop(0))
            journal.append(handle, records)
            bar.update(len(results))
        records = []
        while video_failures:
            report(records, video_failures.pop(0))
        journal.append(handle, records)
    written = _write_csv(out, sources, done, column=getattr(predictor, "target", "dqi"))
    return written, failed


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_run(parser, required=False,
            help="trained model: a `dqi train` run folder (its best.pt), a .pt checkpoint, an .onnx export of `dqi "
                 "export`, or a folder with a flagger.json (`dqi assess --export-flagger`); none: the package's "
                 "flagger on the default detector")
    parser.add_argument("input", metavar="INPUT",
                        help="image, folder, glob pattern (quote it), video file, or images:DIR|GLOB")
    add_out(parser, "FILE", "CSV output: source, frame, timestamp, dqi; a rerun resumes (journal)")
    add_batch_size(parser, 16, "frames per network call; a block holds whole batches")
    add_backend_arguments(parser, workers_help="processes; auto: 1 (this process, whose model uses every core), "
                                               "with --backend ray every CPU of the cluster")
    from dqi.inference.detection_input import add_detection_arguments

    add_detection_arguments(parser, detector_help="run this detector on every frame: models whose features need "
                                                  "its boxes (online-dqi, confidence, a hybrid with --inputs "
                                                  "image+detections)")
    add_restart(parser)


def run(args: argparse.Namespace) -> int:
    from dqi._util.files import check_output
    from dqi.inference.shipped import flagger_detector, flagger_note, flagger_of

    check_backend_arguments(args)
    out = check_output(args.out, "file")
    flagger = flagger_of(args.run)
    detector = {"detector": args.detector, "preset": args.detector_preset, "score": args.detector_score}
    if flagger is not None:
        detector = flagger_detector(flagger, detector=args.detector, detections=args.detections,
                                    preset=args.detector_preset, score=args.detector_score)
        predictor = flagger.predictor()
        print(flagger_note(flagger, None, "dqi predict", detector["detector"]), file=sys.stderr)
    else:
        predictor = open_predictor(args.run)  # here too for workers and Ray: a bad model fails before any work
    had_journal = predictions_journal(out).exists()
    written, failed = predict_to_csv(predictor, args.input, args.out, batch=args.batch_size, backend=args.backend,
                                     workers=args.workers, block_size=args.block_size,
                                     ray_address=args.ray_address, restart=args.restart,
                                     detector=detector["detector"], detections=args.detections,
                                     detector_preset=detector["preset"], detector_score=detector["score"],
                                     dataset=args.dataset, names=args.names)
    if written == 0:  # nothing was computed: no header-only CSV, no journal of failures only, to look done
        out.unlink(missing_ok=True)
        if not had_journal or args.restart:
            predictions_journal(out).unlink(missing_ok=True)
        raise DataError(f"no frame of {args.input} could be read ({len(failed)} tried)")
    report = errors_path(out)
    if failed:
        with atomic_path(report) as temp, open(temp, "w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(["source", "frame", "error"])
            writer.writerows([item.source, item.frame, item.error] for item in failed)
    else:
        report.unlink(missing_ok=True)  # an earlier run's: these frames are all scored now
    print(f"wrote {written} predictions to {args.out}" + (f"; {len(failed)} unreadable, skipped (listed in "
                                                          f"{report})" if failed else ""))
    if flagger is not None:
        print(_flagged_line(out, flagger))
    return 1 if failed else 0


def _flagged_line(out: Path, flagger) -> str:
    """How many frames of the CSV score under the flagger's threshold (its false-alarm point on validation frames)."""
    from dqi.registry import score_label, target_info

    with open(out, newline="", encoding="utf-8") as handle:
        scores = [float(row[flagger.target]) for row in csv.DictReader(handle)]
    under = sum(score < flagger.threshold for score in scores)
    point = flagger.manifest.get("operating_point", {})
    far = point.get("target_far")
    at = f", its {100 * far:g} % false-alarm point on validation frames" if isinstance(far, (int, float)) else ""
    return (f"{under} of {len(scores)} frames flagged: {score_label(flagger.target)} under "
            f"{flagger.threshold:.{target_info(flagger.target).digits}f}{at}")
