"""`dqi detect`: run a detector over a dataset and write its detections (COCO results JSON or KITTI files).

Resumable: every finished batch is appended to a journal (`<out>.journal.jsonl`, one JSON line per
frame, flushed to disk) whose first line records the settings; a rerun with the same settings skips
the frames already there. Images that cannot be read are listed in `<out>.errors.csv`, skipped, and
make the exit status 1 (as `dqi label` does); they are tried again on the next run.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from pathlib import Path

import numpy as np

from dqi.errors import ConfigError, DataError
from dqi.types import Boxes

JOURNAL_VERSION = 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, help="dataset spec, e.g. kitti:PATH")
    parser.add_argument("--detector", default="default",
                        help="detector spec: default, torchvision:ARCH[:WEIGHTS], ultralytics:MODEL, onnx:MODEL, "
                             "file:DETECTIONS (default: default)")
    parser.add_argument("--out", required=True, type=Path,
                        help="output: a COCO results JSON file, or a folder with --format kitti")
    parser.add_argument("--format", choices=("coco", "kitti"), default="coco", help="output format (default coco)")
    parser.add_argument("--batch", type=int, default=4, help="images per detector call (default 4)")
    parser.add_argument("--preset", default=None, help="thresholds of the paper: yolov4 or dino")
    parser.add_argument("--score-threshold", type=float, default=None, help="override the score threshold")
    parser.add_argument("--nms-iou", type=float, default=None, help="override the NMS IoU threshold")
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:N] (default cpu)")
    parser.add_argument("--restart", action="store_true", help="ignore the journal of an earlier run and start over")


def journal_path(out: Path) -> Path:
    return out.parent / (out.name + ".journal.jsonl")


def errors_path(out: Path) -> Path:
    return out.parent / (out.name + ".errors.csv")


def _boxes_record(frame_id: str, boxes: Boxes) -> dict:
    # float32 -> float64 -> JSON repr is exact, so a resumed run writes the same output as an unbroken one.
    return {"frame_id": frame_id, "xyxy": boxes.xyxy.astype(np.float64).tolist(),
            "scores": boxes.scores.astype(np.float64).tolist(), "labels": list(boxes.labels)}


def read_journal(path: Path, header: dict) -> tuple[dict[str, Boxes], dict[str, str]]:
    """Detections and errors recorded so far; the last record of a frame wins.

    A truncated last line (a run killed mid-write) is dropped; any other malformed line is an error.
    """
    done: dict[str, Boxes] = {}
    failed: dict[str, str] = {}
    lines = path.read_text(encoding="utf-8").split("\n")
    complete = lines[:-1]  # everything before the last newline; the remainder is a partial line or ""
    if not complete:
        return done, failed
    try:
        found = json.loads(complete[0])
    except json.JSONDecodeError:
        raise DataError("journal header is not JSON; delete the journal or pass --restart", path, 1) from None
    if found != header:
        changed = sorted(k for k in set(found) | set(header) if found.get(k) != header.get(k))
        raise ConfigError(f"{path} was written with other settings ({', '.join(changed)}: "
                          f"{[found.get(k) for k in changed]} now {[header.get(k) for k in changed]}); "
                          "delete it or pass --restart")
    for number, line in enumerate(complete[1:], start=2):
        try:
            record = json.loads(line)
            frame_id = record["frame_id"]
            if "error" in record:
                failed[frame_id] = record["error"]
                done.pop(frame_id, None)
            else:
                done[frame_id] = Boxes(np.array(record["xyxy"], np.float32).reshape(-1, 4),
                                       np.array(record["scores"], np.float32), tuple(record["labels"]))
                failed.pop(frame_id, None)
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
            raise DataError(f"malformed journal line ({error}); delete the journal or pass --restart",
                            path, number) from None
    return done, failed


def _append(handle, records: list[dict]) -> None:
    handle.write("".join(json.dumps(record) + "\n" for record in records))
    handle.flush()
    os.fsync(handle.fileno())


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from dqi.datasets import open_dataset, write_coco_results, write_kitti_results
    from dqi.detectors import create_detector
    from dqi.detectors.base import read_image

    if args.batch < 1:
        raise ConfigError(f"--batch must be at least 1, got {args.batch}")
    dataset = open_dataset(args.dataset)
    detector = create_detector(args.detector, device=args.device, preset=args.preset,
                               score_threshold=args.score_threshold, nms_iou=args.nms_iou, dataset=dataset)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    journal = journal_path(out)
    header = {"dqi_detect_journal": JOURNAL_VERSION, "dataset": args.dataset, "detector": detector.spec,
              "score_threshold": detector.score_threshold, "nms_iou": detector.nms_iou}
    if args.restart and journal.exists():
        journal.unlink()
    done, failed = read_journal(journal, header) if journal.exists() else ({}, {})
    if done:
        print(f"dqi detect: resuming, {len(done)} of {len(dataset.frames)} frames already done", file=sys.stderr)
    pending = [frame for frame in dataset.frames if frame.frame_id not in done]
    new_journal = not journal.exists() or journal.stat().st_size == 0
    with journal.open("a", encoding="utf-8") as handle:
        if new_journal:
            _append(handle, [header])
        for start in tqdm(range(0, len(pending), args.batch), desc=f"detect ({detector.name})", unit="batch",
                          disable=not pending):
            batch = pending[start:start + args.batch]
            records, good, images = [], [], []
            for frame in batch:
                if not detector.needs_images:
                    good.append(frame)
                    continue
                try:
                    images.append(read_image(frame.image_path))
                    good.append(frame)
                except DataError as error:
                    failed[frame.frame_id] = str(error)
                    records.append({"frame_id": frame.frame_id, "error": str(error)})
            for frame, boxes in zip(good, detector.detect(images, frames=good) if good else []):
                done[frame.frame_id] = boxes
                failed.pop(frame.frame_id, None)
                records.append(_boxes_record(frame.frame_id, boxes))
            _append(handle, records)

    results = {frame.frame_id: done[frame.frame_id] for frame in dataset.frames if frame.frame_id in done}
    if args.format == "coco":
        write_coco_results(out, results, dataset)
    else:
        write_kitti_results(out, results)
    report = errors_path(out)
    if failed:
        with report.open("w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(["frame_id", "image_path", "error"])
            for frame in dataset.frames:
                if frame.frame_id in failed:
                    writer.writerow([frame.frame_id, frame.image_path, failed[frame.frame_id]])
        print(f"dqi detect: {len(failed)} frame(s) failed and were skipped; see {report}", file=sys.stderr)
    elif report.exists():
        report.unlink()
    n_boxes = sum(len(b) for b in results.values())
    print(f"dqi detect: {len(results)} frames, {n_boxes} detections -> {out}")
    return 1 if failed else 0
