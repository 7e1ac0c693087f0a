"""How well ByteTrack (dqi.monitor.tracking) tracks over the detector's boxes: MOTA and IDF1 on drives.

The temporal features (dqi.monitor.temporal) read a tracker run over `default-fast`'s boxes; this checks that
tracker against the track ids of the labels of `dqi synth --drive` drives (KITTI tracking layout), with
motmetrics (CLEAR MOT: MOTA, MOTP; identity: IDF1; switches, mostly tracked / lost). Per frame, the ground truth
is every labelled object of a vocabulary class (the objects the per-frame F1 counts); the hypotheses are the boxes
ByteTrack holds with a confirmed track, with its ids. A hypothesis on an ignore region (DontCare, IoA >= 0.5)
that overlaps no counted object (IoU < 0.5) is dropped, as the F1 labels leave such boxes out. Matching:
IoU >= 0.5, class-agnostic like the tracker. motmetrics' own iou_matrix calls np.asfarray, gone in numpy 2:
the distances (1 - IoU, NaN under 0.5) come from dqi.detectors.metrics.box_iou instead.

    .venv/bin/python benchmarks/tracker_quality.py --dataset kitti-tracking:/work/runs/drives/test \
        --detections T.json [--dataset kitti-tracking:/work/runs/drives/val --detections V.json]

Prints one table per world (one row per drive, then OVERALL, and the clean drives' and the other drives' totals).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from dqi.monitor.temporal import TemporalConfig
from dqi.monitor.tracking import ByteTracker

METRICS = ("num_frames", "num_unique_objects", "mota", "motp", "idf1", "num_switches", "mostly_tracked",
           "mostly_lost", "num_false_positives", "num_misses", "precision", "recall")
MATCH_IOU = 0.5


def truth_of(ground_truth) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(track ids, xyxy) of the counted objects and the xyxy of the ignore regions of one frame's GroundTruth."""
    counted = ~np.asarray(ground_truth.ignore, bool)
    xyxy = np.asarray(ground_truth.xyxy, np.float64).reshape(-1, 4)
    return np.asarray(ground_truth.track_ids)[counted], xyxy[counted], xyxy[~counted]


def accumulate(truth: list[tuple[np.ndarray, np.ndarray, np.ndarray]], hypotheses: list[tuple[np.ndarray, np.ndarray]]):
    """A motmetrics accumulator of one drive: per frame (gt ids, gt xyxy, ignore xyxy) and (hyp ids, hyp xyxy)."""
    import motmetrics

    from dqi.detectors.metrics import box_ioa, box_iou

    accumulator = motmetrics.MOTAccumulator(auto_id=True)
    for (gt_ids, gt_xyxy, ignored), (hyp_ids, hyp_xyxy) in zip(truth, hypotheses, strict=True):
        if len(hyp_xyxy) and len(ignored):
            on_counted = box_iou(hyp_xyxy, gt_xyxy).max(axis=1) >= MATCH_IOU if len(gt_xyxy) else \
                np.zeros(len(hyp_xyxy), bool)
            keep = on_counted | (box_ioa(hyp_xyxy, ignored).max(axis=1) < 0.5)
            hyp_ids, hyp_xyxy = hyp_ids[keep], hyp_xyxy[keep]
        overlap = box_iou(hyp_xyxy, gt_xyxy).T if len(gt_xyxy) and len(hyp_xyxy) else \
            np.zeros((len(gt_xyxy), len(hyp_xyxy)))
        distance = np.where(overlap >= MATCH_IOU, 1.0 - overlap, np.nan)
        accumulator.update(list(map(int, gt_ids)), list(map(int, hyp_ids)), distance)
    return accumulator


def oracle_ids(truth: tuple[np.ndarray, np.ndarray, np.ndarray], xyxy: np.ndarray, frame: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """Every box of a frame with the track id of the counted object it overlaps most (IoU >= 0.5), else an id of
    its own (negative, unique to the box): no tracker can do better with these boxes."""
    from dqi.detectors.metrics import box_iou

    gt_ids, gt_xyxy, _ = truth
    ids = -(1 + frame * 10_000 + np.arange(len(xyxy), dtype=np.int64))
    if len(xyxy) and len(gt_xyxy):
        overlap = box_iou(xyxy, gt_xyxy)
        best = overlap.argmax(axis=1)
        matched = overlap[np.arange(len(xyxy)), best] >= MATCH_IOU
        taken = set()
        for i in np.argsort(-overlap.max(axis=1)):  # one box per object: the rest are false positives
            if matched[i] and best[i] not in taken:
                ids[i] = gt_ids[best[i]]
                taken.add(best[i])
    return ids, xyxy


def markdown(table: pd.DataFrame) -> str:
    """The table as markdown: counts as integers, rates with 3 decimals."""
    columns = (*METRICS, "mota_oracle_ids")
    lines = ["| drive | " + " | ".join(columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for name, row in table.iterrows():
        cells = [f"{row[m]:.3f}" if m in ("mota", "motp", "idf1", "precision", "recall", "mota_oracle_ids")
                 else f"{int(row[m])}" for m in columns]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", action="append", required=True, help="kitti-tracking:DIR (repeatable)")
    parser.add_argument("--detections", action="append", type=Path, required=True,
                        help="the detections of each --dataset, in the same order")
    parser.add_argument("--out", type=Path, help="also write the tables to this markdown file")
    args = parser.parse_args(argv)
    if len(args.dataset) != len(args.detections):
        parser.error("give one --detections per --dataset")
    import motmetrics

    from dqi.datasets import open_dataset, read_detections
    from dqi.datasets.kitti_tracking import iter_drives

    config, texts = TemporalConfig(), []
    for spec, detections in zip(args.dataset, args.detections):
        start = time.perf_counter()
        dataset = open_dataset(spec)
        boxes = read_detections(detections, dataset)
        accumulators, bounds, names, clean, frames = [], [], [], [], 0
        for drive in iter_drives(dataset):
            tracker = ByteTracker(lost_frames=config.lost_frames, activation=config.activation,
                                  matching=config.matching)
            truth, hypotheses, oracle = [], [], []
            for frame in drive.frames:
                truth.append(truth_of(dataset.ground_truth(frame)))
                found = tracker.update(boxes[frame.frame_id])
                held = found.ids >= 0
                hypotheses.append((found.ids[held], np.asarray(found.boxes.xyxy, np.float64)[held]))
                oracle.append(oracle_ids(truth[-1], np.asarray(found.boxes.xyxy, np.float64), len(oracle)))
            accumulators.append(accumulate(truth, hypotheses))
            bounds.append(accumulate(truth, oracle))
            names.append(drive.sequence)
            clean.append(not drive.episodes)
            frames += len(drive.frames)
            print(f"[tracker] drive {drive.sequence}: {len(drive.frames)} frames", flush=True)
        host = motmetrics.metrics.create()
        table = host.compute_many(accumulators, metrics=list(METRICS), names=names, generate_overall=True)
        bound = host.compute_many(bounds, metrics=["mota"], names=names, generate_overall=True)
        for label, wanted in (("clean drives", True), ("drives with episodes", False)):
            chosen = [i for i in range(len(names)) if clean[i] == wanted]
            if chosen:
                part = host.compute_many([accumulators[i] for i in chosen], metrics=list(METRICS),
                                         names=[names[i] for i in chosen], generate_overall=True)
                table.loc[label] = part.loc["OVERALL"]
                bound.loc[label] = host.compute_many([bounds[i] for i in chosen], metrics=["mota"],
                                                     names=[names[i] for i in chosen], generate_overall=True
                                                     ).loc["OVERALL"]
        table["mota_oracle_ids"] = bound["mota"]
        text = (f"{spec}: {len(names)} drives, {frames} frames ({time.perf_counter() - start:.0f} s). mota_oracle_ids: "
                "the MOTA of every box given the id of the object it matches: perfect identities, every box "
                "kept (the tracker drops the boxes it does not confirm, so it can score above it).\n\n"
                + markdown(table) + "\n")
        print(text)
        texts.append(text)
    if args.out is not None:
        from dqi._util.files import write_atomic

        write_atomic(args.out, "\n".join(texts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
