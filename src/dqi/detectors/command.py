"""`dqi detect`: run a detector over a dataset and write its detections (COCO results JSON or KITTI files).

Resumable: every finished batch is appended to a journal (`<out>.journal.jsonl`, one JSON line per
frame, flushed to disk) whose first line records the settings; a rerun with the same settings skips
the frames already there. Images that cannot be read are listed in `<out>.errors.csv`, skipped, and
make the exit status 1 (as `dqi label` does); they are tried again on the next run.

`--workers N` runs N detector processes here, `--backend ray` runs blocks of `--batch` frames as Ray
tasks (`dqi._util.parallel`); each worker builds the detector once. Either way this process alone writes
the journal and the output, which are the same as with one process.
"""

from __future__ import annotations

import argparse
import csv
import functools
import sys
from pathlib import Path

import numpy as np

from dqi._util import journal
from dqi._util.files import atomic_path
from dqi._util.parallel import add_backend_arguments
from dqi.errors import ConfigError, DataError
from dqi.types import Boxes, Frame

JOURNAL_VERSION = 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, help="dataset spec, e.g. kitti:PATH")
    parser.add_argument("--detector", default="default",
                        help="detector spec: default, yolov4-tiny, torchvision:ARCH[:WEIGHTS], ultralytics:MODEL, "
                             "onnx:MODEL, darknet:CFG@WEIGHTS, file:DETECTIONS (default: default)")
    parser.add_argument("--input-size", metavar="WxH", default=None,
                        help="darknet and yolov4-tiny: network input size, multiples of 32 (default: the cfg's)")
    parser.add_argument("--names", metavar="FILE", default=None,
                        help="darknet: class names, one per line (default: COCO's 80 classes)")
    parser.add_argument("--out", required=True, type=Path,
                        help="output: a COCO results JSON file, or a folder with --format kitti")
    parser.add_argument("--format", choices=("coco", "kitti"), default="coco", help="output format (default coco)")
    parser.add_argument("--batch", type=int, default=4,
                        help="images per detector call, and per task of a worker (default 4)")
    parser.add_argument("--preset", default=None, help="thresholds of the paper: yolov4 or dino")
    parser.add_argument("--score-threshold", type=float, default=None, help="override the score threshold")
    parser.add_argument("--nms-iou", type=float, default=None, help="override the NMS IoU threshold")
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:N] (default cpu)")
    parser.add_argument("--restart", action="store_true", help="ignore the journal of an earlier run and start over")
    add_backend_arguments(parser, block_size=False,
                          workers_help="local: detector processes (default 1, this process); ray: CPUs (default "
                                       "all); with ray and a cuda --device each task asks Ray for one GPU")


def journal_path(out: Path) -> Path:
    return out.parent / (out.name + ".journal.jsonl")


def errors_path(out: Path) -> Path:
    return out.parent / (out.name + ".errors.csv")


def _boxes_record(frame_id: str, boxes: Boxes) -> dict:
    # float32 -> float64 -> JSON repr is exact, so a resumed run writes the same output as an unbroken one.
    return {"frame_id": frame_id, "xyxy": boxes.xyxy.astype(np.float64).tolist(),
            "scores": boxes.scores.astype(np.float64).tolist(), "labels": list(boxes.labels)}


def _boxes_from_record(record: dict) -> Boxes:
    return Boxes(np.array(record["xyxy"], np.float32).reshape(-1, 4), np.array(record["scores"], np.float32),
                 tuple(record["labels"]))


def read_journal(path: Path, header: dict) -> tuple[dict[str, Boxes], dict[str, str]]:
    """Detections and errors recorded so far; the last record of a frame wins (`dqi._util.journal.read`)."""
    done: dict[str, Boxes] = {}
    failed: dict[str, str] = {}
    for number, record in journal.read(path, header, "dqi_detect_journal"):
        try:
            frame_id = record["frame_id"]
            if "error" in record:
                failed[frame_id] = record["error"]
                done.pop(frame_id, None)
            else:
                done[frame_id] = _boxes_from_record(record)
                failed.pop(frame_id, None)
        except (KeyError, TypeError, ValueError) as error:
            raise DataError(f"malformed journal line ({error}); {journal.FIX}", path, number) from None
    return done, failed


def detect_block(recipe, frames: list[Frame]) -> list[dict]:
    """Journal records of a block of frames: detections, or the error of an unreadable image; runs in a worker."""
    from dqi._util.images import read_bgr
    from dqi._util.parallel import per_process

    detector = per_process(recipe)
    records, good, images = [], [], []
    for frame in frames:
        if not detector.needs_images:
            good.append(frame)
            continue
        try:
            images.append(read_bgr(frame.image_path))
            good.append(frame)
        except DataError as error:
            records.append({"frame_id": frame.frame_id, "error": str(error)})
    for frame, boxes in zip(good, detector.detect(images, frames=good) if good else []):
        records.append(_boxes_record(frame.frame_id, boxes))
    return records


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from dqi._util.parallel import check_backend_arguments, limit_threads, map_blocks, model_workers
    from dqi.datasets import open_dataset, write_coco_results, write_kitti_results
    from dqi.detectors import DetectorRecipe, for_workers

    if args.batch < 1:
        raise ConfigError(f"--batch must be at least 1, got {args.batch}")
    check_backend_arguments(args)
    dataset = open_dataset(args.dataset)
    recipe = DetectorRecipe(args.detector, device=args.device, preset=args.preset,
                            score_threshold=args.score_threshold, nms_iou=args.nms_iou, dataset=args.dataset,
                            input_size=args.input_size, names=args.names)
    detector, worker_recipe, ray_options = for_workers(recipe, args.backend, args.workers)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    journal_file = journal_path(out)
    header = {"dqi_detect_journal": JOURNAL_VERSION, "dataset": args.dataset, "detector": detector.spec,
              "score_threshold": detector.score_threshold, "nms_iou": detector.nms_iou}
    if args.input_size is not None or args.names is not None:  # only then: older journals stay valid
        header.update({"input_size": list(detector.input_size), "names": args.names})
    if args.restart:
        journal_file.unlink(missing_ok=True)
    done, failed = read_journal(journal_file, header) if journal_file.exists() else ({}, {})
    if done:
        print(f"dqi detect: resuming, {len(done)} of {len(dataset.frames)} frames already done", file=sys.stderr)
    pending = [frame for frame in dataset.frames if frame.frame_id not in done]
    with journal.open_append(journal_file, header) as handle, \
            tqdm(total=len(pending), desc=f"detect ({detector.name})", unit="frame", disable=not pending) as bar:
        # the driver is the only writer of the journal: blocks come back in completion order and each is
        # appended once, so a block Ray retried after its worker died is not written twice
        for records in map_blocks(functools.partial(detect_block, worker_recipe), pending, backend=args.backend,
                                  workers=model_workers(args.backend, args.workers), block_size=args.batch,
                                  ray_address=args.ray_address, ray_options=ray_options,
                                  initializer=limit_threads):
            for record in records:
                if "error" in record:
                    failed[record["frame_id"]] = record["error"]
                    done.pop(record["frame_id"], None)
                else:
                    done[record["frame_id"]] = _boxes_from_record(record)
                    failed.pop(record["frame_id"], None)
            journal.append(handle, records)
            bar.update(len(records))

    results = {frame.frame_id: done[frame.frame_id] for frame in dataset.frames if frame.frame_id in done}
    if args.format == "coco":
        write_coco_results(out, results, dataset)
    else:
        write_kitti_results(out, results)
    report = errors_path(out)
    if failed:
        with atomic_path(report) as temp, open(temp, "w", newline="", encoding="utf-8") as handle:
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
