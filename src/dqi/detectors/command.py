"""`dqi detect`: run a detector over a dataset and write its detections.

`--out FILE` is the COCO results JSON; `--kitti-out DIR` (also, or instead) a folder of KITTI result
files, one per frame. `detect_dataset` is the same as a Python function.

Resumable: every finished batch is appended to a journal (`<out>.journal.jsonl`, one JSON line per
frame, flushed to disk) whose first line records the settings; a rerun with the same settings skips
the frames already there. Images that cannot be read are listed in `<out>.errors.csv`, skipped, and
make the exit status 1 (as `dqi label` does); they are tried again on the next run.

`--workers N` runs N detector processes here, `--backend ray` runs blocks of `--batch-size` frames as Ray
tasks (`dqi._util.parallel`); each worker builds the detector once. Either way this process alone writes
the journal and the output, which are the same as with one process.

`--candidates FILE` (default-fast and `default:<export.onnx>`): also a CSV of each frame's pre-NMS
candidate statistics from the same pass (`dqi.detectors.candidates`: how many candidates each final box
suppressed, their score and box spread, per FPN level the scores above a few levels), one row per frame
in the dataset's order; kept in the journal like the boxes, so a rerun resumes it too.
"""

from __future__ import annotations

import argparse
import csv
import functools
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dqi._util import journal
from dqi._util.arguments import add_batch_size, add_dataset, add_device, add_limit, add_out, add_restart
from dqi._util.files import atomic_path
from dqi._util.parallel import add_backend_arguments
from dqi.errors import ConfigError, DataError
from dqi.types import Boxes, Frame

JOURNAL_VERSION = 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataset(parser)
    parser.add_argument("--detector", metavar="SPEC", default="default",
                        help="detector: the shipped one (torch) or default-fast (its int8 ONNX export), yolov4-tiny, "
                             "torchvision:ARCH[:WEIGHTS], ultralytics:MODEL, onnx:MODEL, darknet:CFG@WEIGHTS, "
                             "file:DETECTIONS (docs/detectors.md)")
    parser.add_argument("--input-size", metavar="WxH", default=None,
                        help="darknet and yolov4-tiny: network input size, multiples of 32 (none: the cfg's)")
    parser.add_argument("--names", metavar="FILE", default=None,
                        help="darknet: class names, one per line (none: COCO's 80 classes)")
    add_out(parser, "FILE", "COCO results JSON to write", required=False)
    parser.add_argument("--kitti-out", metavar="DIR", type=Path, default=None,
                        help="also (or instead of --out) write KITTI result files, one per frame, to this folder")
    parser.add_argument("--candidates", metavar="FILE", type=Path, default=None,
                        help="also write each frame's pre-NMS candidate statistics to this CSV (default-fast and "
                             "default:<export.onnx> only; docs/detectors.md)")
    add_batch_size(parser, 4, "images per detector call, and per task of a worker")
    parser.add_argument("--preset", metavar="NAME", default=None, help="thresholds of the paper: yolov4 or dino")
    parser.add_argument("--score-threshold", type=float, metavar="X", default=None,
                        help="override the score threshold")
    parser.add_argument("--nms-iou", type=float, metavar="X", default=None, help="override the NMS IoU threshold")
    add_device(parser)
    add_limit(parser, "frames of the dataset")
    add_restart(parser)
    add_backend_arguments(parser, block_size=False,
                          workers_help="detector processes; auto: 1 (this process, whose detector uses every "
                                       "core), with --backend ray every CPU; with ray and a cuda --device each "
                                       "task asks Ray for one GPU")


def detections_journal(out: Path) -> Path:
    return out.parent / (out.name + ".journal.jsonl")


def errors_path(out: Path) -> Path:
    return out.parent / (out.name + ".errors.csv")


def _boxes_record(frame_id: str, boxes: Boxes) -> dict:
    # float32 -> float64 -> JSON repr is exact, so a resumed run writes the same output as an unbroken one.
    return {"frame_id": frame_id, "xyxy": boxes.xyxy.astype(np.float64).tolist(),
            "scores": boxes.scores.astype(np.float64).tolist(), "labels": list(boxes.labels)}


def _candidates_record(frame_id: str, boxes: Boxes, values: dict[str, float]) -> dict:
    return {**_boxes_record(frame_id, boxes), "candidates": values}


def _boxes_from_record(record: dict) -> Boxes:
    return Boxes(np.array(record["xyxy"], np.float32).reshape(-1, 4), np.array(record["scores"], np.float32),
                 tuple(record["labels"]))


def read_detections_journal(path: Path, header: dict, candidates: dict[str, dict] | None = None) \
        -> tuple[dict[str, Boxes], dict[str, str]]:
    """Detections and errors recorded so far; the last record of a frame wins (`dqi._util.journal.read`).

    `candidates`: filled with each detected frame's candidate statistics, which a journal of a
    `--candidates` run must hold for every frame.
    """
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
                if candidates is not None:
                    candidates[frame_id] = _candidate_values(record.get("candidates"))
        except (KeyError, TypeError, ValueError) as error:
            raise DataError(f"malformed journal line ({error}); {journal.FIX}", path, number) from None
    return done, failed


def _candidate_values(values) -> dict[str, float]:
    from dqi.detectors.candidates import CANDIDATE_STATISTICS

    if not isinstance(values, dict) or set(values) != set(CANDIDATE_STATISTICS):
        raise ValueError("candidate statistics missing or of another version")
    return {name: float(values[name]) for name in CANDIDATE_STATISTICS}


def detect_block(recipe, frames: list[Frame], candidates: bool = False) -> list[dict]:
    """Journal records of a block of frames: detections (with `candidates`, their candidate statistics too),
    or the error of an unreadable image; runs in a worker."""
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
    if candidates:
        for frame, (boxes, values) in zip(good, detector.detect_candidates(images) if good else []):
            records.append(_candidates_record(frame.frame_id, boxes, values))
        return records
    for frame, boxes in zip(good, detector.detect(images, frames=good) if good else []):
        records.append(_boxes_record(frame.frame_id, boxes))
    return records


@dataclass(frozen=True)
class DetectResult:
    """What one `detect_dataset` run wrote: frames detected, boxes, frames that failed and the files."""

    frames: int
    boxes: int
    failed: int
    outputs: tuple[Path, ...]
    errors_path: Path | None
    candidates: Path | None = None


def detect_dataset(dataset: str, out: str | Path | None = None, *, kitti_out: str | Path | None = None,
                   detector: str = "default", batch_size: int = 4, preset: str | None = None,
                   score_threshold: float | None = None, nms_iou: float | None = None, device: str = "auto",
                   limit: int | None = None, restart: bool = False, backend: str = "local",
                   workers: int | None = None, ray_address: str | None = None, input_size: str | None = None,
                   names: str | None = None, candidates: str | Path | None = None) -> DetectResult:
    """Run `detector` over the dataset spec `dataset` (resuming its journal) and write the detections.

    Args:
        out: COCO results JSON; kitti_out: folder of KITTI result files (at least one of the two). The
            journal and the errors CSV sit beside `out` (else beside `kitti_out`).
        batch_size: images per detector call and per worker task.
        device: "auto" (`dqi.detectors.detector_device`), "cpu", "cuda" or "cuda:N".
        limit: only the first N frames of the dataset.
        restart: ignore the journal of an earlier run.
        backend, workers, ray_address: as in `dqi._util.parallel.map_blocks`; workers None: 1 locally.
        input_size, names: "WxH" network input and a class-names file of `darknet:` / `yolov4-tiny`.
        candidates: also write each frame's pre-NMS candidate statistics to this CSV (`dqi.detectors.candidates`;
            a detector with `detect_candidates`: default-fast, `default:<export.onnx>`).
    """
    from tqdm import tqdm

    from dqi._util.parallel import limit_threads, map_blocks, model_workers
    from dqi.datasets import open_dataset, write_coco_results, write_kitti_results
    from dqi.detectors import DetectorRecipe, detector_device, for_workers

    if out is None and kitti_out is None:
        raise ConfigError("give --out FILE (COCO results JSON) or --kitti-out DIR (KITTI result files)")
    if batch_size < 1:
        raise ConfigError(f"--batch-size must be at least 1, got {batch_size}")
    opened = open_dataset(dataset)
    frames = opened.frames[:limit] if limit is not None else opened.frames
    recipe = DetectorRecipe(detector, device=detector_device(detector, device), preset=preset,
                            score_threshold=score_threshold, nms_iou=nms_iou, dataset=dataset,
                            input_size=input_size, names=names)
    built, worker_recipe, ray_options = for_workers(recipe, backend, workers)
    if candidates is not None and not hasattr(built, "detect_candidates"):
        raise ConfigError(f"--candidates needs a detector that gives its candidates (default-fast or "
                          f"default:<export.onnx>), not {detector!r}")
    primary = Path(out if out is not None else kitti_out)
    primary.parent.mkdir(parents=True, exist_ok=True)
    journal_file = detections_journal(primary)
    header = {"dqi_detect_journal": JOURNAL_VERSION, "dataset": dataset, "detector": built.spec,
              "score_threshold": built.score_threshold, "nms_iou": built.nms_iou}
    if input_size is not None or names is not None:  # only then: older journals stay valid
        header.update({"input_size": list(built.input_size), "names": names})
    if candidates is not None:  # likewise: a journal without them stays valid for a run without them
        from dqi.detectors.candidates import CANDIDATE_STATISTICS

        header["candidates"] = len(CANDIDATE_STATISTICS)
    found: dict[str, dict] | None = {} if candidates is not None else None
    if restart:
        journal_file.unlink(missing_ok=True)
    done, failed = read_detections_journal(journal_file, header, found) if journal_file.exists() else ({}, {})
    if done:
        print(f"dqi detect: resuming, {len(done)} of {len(frames)} frames already done", file=sys.stderr)
    pending = [frame for frame in frames if frame.frame_id not in done]
    with journal.open_append(journal_file, header) as handle, \
            tqdm(total=len(pending), desc=f"detect ({built.name})", unit="frame", disable=not pending) as bar:
        # the driver is the only writer of the journal: blocks come back in completion order and each is
        # appended once, so a block Ray retried after its worker died is not written twice
        for records in map_blocks(functools.partial(detect_block, worker_recipe, candidates=candidates is not None),
                                  pending, backend=backend,
                                  workers=model_workers(backend, workers), block_size=batch_size,
                                  ray_address=ray_address, ray_options=ray_options,
                                  initializer=limit_threads):
            for record in records:
                if "error" in record:
                    failed[record["frame_id"]] = record["error"]
                    done.pop(record["frame_id"], None)
                else:
                    done[record["frame_id"]] = _boxes_from_record(record)
                    failed.pop(record["frame_id"], None)
                    if found is not None:
                        found[record["frame_id"]] = record["candidates"]
            journal.append(handle, records)
            bar.update(len(records))

    results = {frame.frame_id: done[frame.frame_id] for frame in frames if frame.frame_id in done}
    outputs = []
    if out is not None:
        write_coco_results(Path(out), results, opened)
        outputs.append(Path(out))
    if kitti_out is not None:
        write_kitti_results(Path(kitti_out), results)
        outputs.append(Path(kitti_out))
    if candidates is not None:
        write_candidates(Path(candidates), [(frame.frame_id, found[frame.frame_id]) for frame in frames
                                            if frame.frame_id in done])
        outputs.append(Path(candidates))
    report = errors_path(primary)
    wanted = {frame.frame_id for frame in frames}
    failed = {frame_id: error for frame_id, error in failed.items() if frame_id in wanted}
    if failed:
        with atomic_path(report) as temp, open(temp, "w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(["frame_id", "image_path", "error"])
            for frame in frames:
                if frame.frame_id in failed:
                    writer.writerow([frame.frame_id, frame.image_path, failed[frame.frame_id]])
        print(f"dqi detect: {len(failed)} frame(s) failed and were skipped; see {report}", file=sys.stderr)
    elif report.exists():
        report.unlink()
    return DetectResult(frames=len(results), boxes=sum(len(b) for b in results.values()), failed=len(failed),
                        outputs=tuple(outputs), errors_path=report if failed else None,
                        candidates=Path(candidates) if candidates is not None else None)


def write_candidates(path: Path, rows: list[tuple[str, dict[str, float]]]) -> None:
    """The candidates CSV: frame_id then `CANDIDATE_STATISTICS`, one row per frame, written whole or not at all."""
    import pandas as pd

    from dqi._util.files import write_csv
    from dqi.detectors.candidates import CANDIDATE_STATISTICS

    table = pd.DataFrame([values for _, values in rows], columns=list(CANDIDATE_STATISTICS))
    table.insert(0, "frame_id", [frame_id for frame_id, _ in rows])
    path.parent.mkdir(parents=True, exist_ok=True)
    write_csv(path, table)


def read_candidates(path: str | Path):
    """A candidates CSV (`write_candidates`) as a DataFrame indexed by frame_id, float64 columns in
    `CANDIDATE_STATISTICS` order; DataError naming the file for a missing column or a non-finite value."""
    import pandas as pd

    from dqi.detectors.candidates import CANDIDATE_STATISTICS

    path = Path(path)
    try:
        table = pd.read_csv(path, dtype={"frame_id": str})
    except FileNotFoundError:
        raise DataError("candidates file not found", path) from None
    except (OSError, ValueError) as error:
        raise DataError(f"unreadable candidates CSV: {error}", path) from None
    missing = [name for name in ("frame_id", *CANDIDATE_STATISTICS) if name not in table.columns]
    if missing:
        raise DataError(f"not a candidates CSV of this version (missing {', '.join(missing[:3])}"
                        f"{', ...' if len(missing) > 3 else ''}): write it again with dqi detect --candidates", path)
    if table["frame_id"].duplicated().any():
        raise DataError(f"frame {table['frame_id'][table['frame_id'].duplicated()].iloc[0]!r} appears twice", path)
    values = table.set_index("frame_id")[list(CANDIDATE_STATISTICS)]
    try:
        values = values.astype(np.float64)
    except ValueError as error:
        raise DataError(f"a candidate statistic is not a number ({error})", path) from None
    if not np.isfinite(values.to_numpy()).all():
        raise DataError("candidate statistics must be finite", path)
    return values


def run(args: argparse.Namespace) -> int:
    from dqi._util.arguments import check_device
    from dqi._util.files import check_output
    from dqi._util.parallel import check_backend_arguments

    check_backend_arguments(args)
    from dqi.detectors import runs_on_onnxruntime

    if not (runs_on_onnxruntime(args.detector) or str(args.detector).startswith("file:")):  # torch runs the rest
        check_device(args.device)
    out, kitti_out = args.out, args.kitti_out
    if out is None and kitti_out is None:
        raise ConfigError("give --out FILE (COCO results JSON) or --kitti-out DIR (KITTI result files)")
    if out is not None:
        check_output(out, "file")
    if kitti_out is not None:
        check_output(kitti_out, "dir", flag="--kitti-out")
    if args.candidates is not None:
        check_output(args.candidates, "file", flag="--candidates")
    result = detect_dataset(args.dataset, out, kitti_out=kitti_out, detector=args.detector,
                            batch_size=args.batch_size, preset=args.preset, score_threshold=args.score_threshold,
                            nms_iou=args.nms_iou, device=args.device, limit=args.limit, restart=args.restart,
                            backend=args.backend, workers=args.workers, ray_address=args.ray_address,
                            input_size=args.input_size, names=args.names, candidates=args.candidates)
    print(f"dqi detect: {result.frames} frames, {result.boxes} detections -> "
          + ", ".join(str(path) for path in result.outputs))
    return 1 if result.failed else 0
