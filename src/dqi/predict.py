"""`dqi predict RUN_OR_MODEL INPUT --out preds.csv`: predicted DQI per frame of images or videos.

INPUT is an image, a folder of images (sorted by name), a glob pattern (its matches sorted, images
or videos) or a video file read with `cv2.VideoCapture`. The CSV has one row per frame:
`source, frame, timestamp, dqi` (frame: 0-based index within its source; timestamp: seconds from
the start of a video, `frame / fps`, empty for images). A frame that cannot be read is reported on
stderr and left out; the others go on, and the exit status is 1 when any was left out.

RUN_OR_MODEL is a run folder or checkpoint (`best.pt`; predicted with torch on the CPU) or an `.onnx`
export (predicted with onnxruntime, without importing torch); both through `dqi.runtime.Predictor`.
"""

from __future__ import annotations

import argparse
import csv
import glob
import math
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dqi.errors import DataError

__all__ = ["IMAGE_EXTENSIONS", "VIDEO_EXTENSIONS", "FrameItem", "open_predictor",
           "iter_frames", "predict_to_csv", "add_arguments", "run"]

IMAGE_EXTENSIONS = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm"})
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
    """`dqi.runtime.Predictor` of a run folder, checkpoint (torch) or .onnx export (onnxruntime, no torch)."""
    from dqi.runtime import Predictor

    path = Path(path)
    if not path.exists():
        raise DataError("model not found (expected a run folder, a .pt checkpoint or an .onnx file)", path)
    return Predictor(path)


def _expand(input_spec: str) -> list[tuple[str, str]]:
    """(kind, path) of every source in INPUT; kind is "image" or "video"."""
    path = Path(input_spec)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
        if not files:
            raise DataError(f"no images ({', '.join(sorted(IMAGE_EXTENSIONS))}) in folder", path)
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
    import cv2

    for kind, path in sources:
        if kind == "video":
            yield from _video_frames(path)
            continue
        image = cv2.imread(path, cv2.IMREAD_COLOR)
        yield FrameItem(path, 0, math.nan, image, None if image is not None else "not a readable image")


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


def predict_to_csv(predictor, input_spec: str, out: str | os.PathLike, *, batch: int = 16,
                   progress: bool = True) -> tuple[int, list[FrameItem]]:
    """Score every frame of `input_spec` with `predictor` (`predict(list[bgr]) -> (B,)`) into the CSV `out`.

    Returns:
        (frames written, the unreadable FrameItems).
    """
    from tqdm import tqdm

    if batch < 1:
        raise DataError(f"batch must be >= 1, got {batch}")
    sources = _expand(input_spec)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    failed: list[FrameItem] = []
    written = 0
    with open(out, "w", newline="", encoding="utf-8") as file, \
            tqdm(total=_count_frames(sources), unit="frame", desc="predict", disable=not progress,
                 dynamic_ncols=True) as bar:
        writer = csv.writer(file)
        writer.writerow(["source", "frame", "timestamp", "dqi"])
        pending: list[FrameItem] = []

        def flush() -> None:
            nonlocal written
            if not pending:
                return
            scores = np.asarray(predictor.predict([item.image for item in pending]), np.float64).reshape(-1)
            for item, score in zip(pending, scores, strict=True):
                timestamp = "" if math.isnan(item.timestamp) else f"{item.timestamp:.6f}"
                writer.writerow([item.source, item.frame, timestamp, f"{score:.6f}"])
            file.flush()
            written += len(pending)
            bar.update(len(pending))
            pending.clear()

        for item in iter_frames(sources):
            if item.error is not None:
                failed.append(item)
                bar.write(f"dqi predict: skipped {item.source} frame {item.frame}: {item.error}", file=sys.stderr)
                continue
            pending.append(item)
            if len(pending) >= batch:
                flush()
        flush()
    return written, failed


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", metavar="RUN_OR_MODEL", help="run folder, .pt checkpoint or .onnx export")
    parser.add_argument("input", metavar="INPUT", help="image, folder, glob pattern (quote it) or video file")
    parser.add_argument("--out", required=True, help="CSV output: source, frame, timestamp, dqi")
    parser.add_argument("--batch", type=int, default=16, help="frames per network call (default 16)")


def run(args: argparse.Namespace) -> int:
    predictor = open_predictor(args.model)
    written, failed = predict_to_csv(predictor, args.input, args.out, batch=args.batch)
    if written == 0:
        raise DataError(f"no frame of {args.input} could be read ({len(failed)} tried)")
    print(f"wrote {written} predictions to {args.out}" + (f"; {len(failed)} unreadable, skipped" if failed else ""))
    return 1 if failed else 0
