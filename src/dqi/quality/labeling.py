"""`dqi label`: per-frame DQI labels of a dataset and a detector's output, as one Parquet row per frame.

The run is resumable: finished rows go to a journal, `<out>.partial/` (`dqi._util.journal.ChunkJournal`:
one Parquet chunk per flush, each written to a temporary name, fsynced and renamed), and frames found
there or in an existing output of the same settings are not computed again. When every frame is done
the journal is consolidated into `out` (temporary file + `os.replace`, so `out` is never half written)
and removed. A frame that fails (unreadable image, malformed label file, a bad entry of its detections)
goes to the errors file and is tried again by the next run.
Columns: docs/design.md and docs/labels.md.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import sys
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from dqi._util.arguments import add_dataset, add_limit, add_out, add_restart
from dqi._util.files import atomic_path, write_atomic
from dqi._util.images import read_bgr
from dqi._util.journal import ChunkJournal, check_settings
from dqi._util.parallel import (
    BACKENDS,
    add_backend_arguments,
    check_backend_arguments,
    default_workers,
    limit_threads,
    map_blocks,
)
from dqi.datasets.classmap import ClassMap
from dqi.detectors.metrics import STATS_VERSION, MatchRules, add_kitti_difficulty_argument, kitti_rules
from dqi.errors import ConfigError, DataError, DQIError
from dqi.quality.index import MODES, compute_dqi
from dqi.types import Boxes, Frame, GroundTruth
from dqi.version import DQI_DEFINITION_VERSION

STAT_COLUMNS = ("n_gt", "n_det", "tp", "fp", "fn", "precision", "recall", "f1", "ap50")
COLUMNS = ("frame_id", "image_path", "relative_path", "dataset", "dqi", "saliency_term", "object_term",
           "n_counted", *STAT_COLUMNS)  # then attr_<name>..., settings_hash, dqi_version
_FLUSH_SECONDS = 10.0  # a journal chunk at least this often, however few rows


@dataclass(frozen=True)
class FrameError:
    """A frame that could not be labelled: its id, the file at fault and why."""

    frame_id: str
    file: str
    reason: str


@dataclass(frozen=True)
class LabelResult:
    """What one `label_dataset` run did.

    Attributes:
        out: the label file (written only when `complete`).
        n_frames: frames of the dataset.
        n_resumed: frames whose rows came from the journal or an earlier output.
        n_computed: frames computed by this run (failed ones included).
        errors: frames that failed in this run.
        complete: every frame was tried; False when `stop_after` stopped the run early (journal kept).
        errors_path: the CSV listing `errors`.
    """

    out: Path
    n_frames: int
    n_resumed: int
    n_computed: int
    errors: tuple[FrameError, ...]
    complete: bool
    errors_path: Path


@dataclass(frozen=True)
class _Job:
    mode: str
    iou: float
    class_agnostic: bool
    dataset: str
    attribute_names: tuple[str, ...]
    settings_hash: str
    rules: MatchRules | None = None


def settings_hash(*, mode: str, iou: float, class_agnostic: bool, dataset_name: str, class_map: ClassMap,
                  detections: Mapping[str, Boxes], kitti_difficulty: str | None = None) -> str:
    """SHA-256 (16 hex digits) of everything a row's values depend on but the image and label files.

    Covers the DQI definition version, the matching rules' version, mode, IoU, class-agnostic flag, KITTI
    difficulty, dataset format, class map and the content of every frame's detections (frames without
    detections do not enter, so new empty frames can join a resumed run).
    """
    digest = hashlib.sha256()
    header = {"dqi_version": DQI_DEFINITION_VERSION, "stats_version": STATS_VERSION, "mode": mode,
              "iou": float(iou), "class_agnostic": bool(class_agnostic), "kitti_difficulty": kitti_difficulty,
              "dataset": dataset_name,
              "class_map": {source: dict(sorted(table.items())) for source, table in sorted(class_map.tables.items())}}
    digest.update(json.dumps(header, sort_keys=True).encode())
    for frame_id in sorted(detections):
        boxes = detections[frame_id]
        if len(boxes):
            digest.update(frame_id.encode() + b"\0" + boxes.xyxy.tobytes() + boxes.scores.tobytes()
                          + "\0".join(boxes.labels).encode() + b"\1")
    return digest.hexdigest()[:16]


def _label_block(job: _Job, block: list[tuple[Frame, GroundTruth, Boxes]]) -> list[dict | FrameError]:
    """Rows (or errors) of a block of frames; runs in a worker."""
    results: list[dict | FrameError] = []
    for frame, truth, boxes in block:
        try:
            image = read_bgr(frame.image_path)
            # one thread per frame: parallel over frames, never within one (no waiting on a straggler thread)
            record = compute_dqi(image, boxes, truth, mode=job.mode, iou=job.iou, class_agnostic=job.class_agnostic,
                                 rules=job.rules, threads=1)
        except DataError as error:
            results.append(FrameError(frame.frame_id, frame.image_path, str(error)))
            continue
        stats = record.stats
        row = {"frame_id": frame.frame_id, "image_path": frame.image_path, "relative_path": frame.relative_path,
               "dataset": job.dataset, "dqi": record.dqi, "saliency_term": record.saliency_term,
               "object_term": record.object_term, "n_counted": record.n_counted}
        if stats is None:  # no ground truth (images:): only the detections are known
            row.update({name: len(boxes) if name == "n_det" else None for name in STAT_COLUMNS})
        else:
            row.update({name: getattr(stats, name) for name in STAT_COLUMNS})
        row.update({f"attr_{name}": frame.attributes.get(name) for name in job.attribute_names})
        row.update({"settings_hash": job.settings_hash, "dqi_version": DQI_DEFINITION_VERSION})
        results.append(row)
    return results


def _table(rows: list[dict], attribute_names: tuple[str, ...]):
    import pandas as pd

    columns = [*COLUMNS, *(f"attr_{name}" for name in attribute_names), "settings_hash", "dqi_version"]
    frame = pd.DataFrame(rows, columns=columns)
    for name in ("n_counted", "n_gt", "n_det", "tp", "fp", "fn"):
        # missing (no ground truth) stays missing: a nullable integer column, never a made-up 0
        frame[name] = frame[name].astype("Int64" if frame[name].isna().any() else np.int64)
    for name in ("dqi", "saliency_term", "object_term", "precision", "recall", "f1", "ap50"):
        frame[name] = frame[name].astype(np.float64)
    for name in columns:
        if name.startswith("attr_") or name in ("frame_id", "image_path", "relative_path", "dataset",
                                                "settings_hash", "dqi_version"):
            frame[name] = frame[name].astype(object)
    return frame


def _read_existing_output(out: Path) -> list[dict]:
    import pandas as pd

    try:
        return pd.read_parquet(out).to_dict("records")
    except (OSError, ValueError) as error:
        raise DataError(f"cannot read the existing label file ({error}); use --restart to replace it", out) from None


def _journal(out: Path) -> ChunkJournal:
    """The journal of an unfinished run of `out`: `<out>.partial/` (settings.json + Parquet chunks)."""
    return ChunkJournal(out.with_name(out.name + ".partial"), fix="use --restart to discard it, or another --out")


def _finished_rows(out: Path, journal: ChunkJournal, settings: dict, overwrite: bool) -> dict[str, dict]:
    """frame_id -> row of frames done before: the existing output, then the journal; refuses other settings."""
    if overwrite:
        journal.remove()
        return {}
    journal.check(settings)
    done: dict[str, dict] = {}
    if out.exists():
        previous = _read_existing_output(out)
        hashes = {str(row.get("settings_hash")) for row in previous} - {settings["settings_hash"]}
        if hashes:
            check_settings(out, {"settings_hash": ", ".join(sorted(hashes))},
                           {"settings_hash": settings["settings_hash"]},
                           fix="use --restart to replace it, or another --out")
        done.update((row["frame_id"], row) for row in previous)
    for row in journal.read():
        done.setdefault(row["frame_id"], row)  # a row is kept once even if a crash left it twice
    return done


def _pending_items(dataset, frames, detections, errors: list[FrameError],
                   detection_errors: Mapping[str, DataError]) -> Iterator[tuple[Frame, GroundTruth, Boxes]]:
    """(frame, ground truth, detections) of frames still to do; a bad detection entry or label file is an error."""
    for frame in frames:
        error = detection_errors.get(frame.frame_id)
        if error is not None:
            errors.append(FrameError(frame.frame_id, error.path or frame.image_path, str(error)))
            continue
        if not dataset.has_ground_truth:  # mode "all" only (label_dataset checks)
            yield frame, None, detections.get(frame.frame_id, Boxes.empty())
            continue
        try:
            truth = dataset.ground_truth(frame)
        except DataError as error:
            errors.append(FrameError(frame.frame_id, error.path or frame.image_path, str(error)))
            continue
        yield frame, truth, detections.get(frame.frame_id, Boxes.empty())


def label_dataset(dataset, detections, out: str | Path, *, mode: str = "tp", iou: float = 0.5,
                  class_agnostic: bool = False, kitti_difficulty: str | None = None,
                  class_map: ClassMap | None = None, workers: int | None = None,
                  backend: str = "local", ray_address: str | None = None, block_size: int = 8,
                  json_path: str | Path | None = None, errors_path: str | Path | None = None,
                  overwrite: bool = False, limit: int | None = None, stop_after: int | None = None,
                  journal_every: int = 64, progress: bool = True) -> LabelResult:
    """Label every frame of a dataset with its DQI and detection statistics; resumable (module docstring).

    Args:
        dataset: a spec (`kitti:PATH`, see `dqi.datasets.open_dataset`) or an open `Dataset`.
        detections: a results file/folder for `dqi.datasets.read_detections`, or frame_id -> Boxes.
        out: the Parquet label file.
        mode, iou, class_agnostic: as in `dqi.compute_dqi`.
        kitti_difficulty: easy, moderate or hard: match by KITTI's evaluation rules at that level
            (`dqi.detectors.metrics.kitti_rules`; a KITTI-format dataset only); None: every object counts.
        class_map: maps dataset and detector class names to the vocabulary (default: the project's).
        workers: processes (local) or CPUs (Ray); default: all cores (Ray: of the cluster, or of this machine
            for a Ray started here).
        backend: "local" or "ray" (`dqi._util.parallel`); ray_address: a running cluster, None starts one.
        block_size: frames per task.
        json_path: also write the paper authors' format [{"image_id": relative path, "perceptual_score": DQI}].
        errors_path: CSV of failed frames (frame_id, file, reason); default `<out stem>.errors.csv`.
        overwrite: start over: discard an existing output or journal (`--restart`), also of other settings.
        limit: label only the first N frames of the dataset (frame_id order).
        stop_after: compute at most this many frames in this run, then stop keeping the journal (for trials).
        journal_every: rows per journal chunk (a chunk is also written every 10 s): the most work a kill loses.
        progress: show a tqdm progress bar.
    """
    from dqi.datasets import open_dataset, read_detections

    if mode not in MODES:
        raise ConfigError(f"--mode must be one of {', '.join(MODES)}, got {mode!r}")
    if not 0.0 < float(iou) <= 1.0:
        raise ConfigError(f"--iou must be in (0, 1], got {iou}")
    if backend not in BACKENDS:
        raise ConfigError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if limit is not None and limit < 1:
        raise ConfigError(f"--limit must be >= 1, got {limit}")
    if stop_after is not None and stop_after < 0:
        raise ConfigError(f"--stop-after must be >= 0, got {stop_after}")
    if journal_every < 1:
        raise ConfigError(f"--journal-every must be >= 1, got {journal_every}")
    out = Path(out)
    class_map = class_map or ClassMap.default()
    if isinstance(dataset, str):
        dataset = open_dataset(dataset, class_map=class_map)
    detection_errors: dict[str, DataError] = {}  # a bad entry fails its frame, not the run
    if not isinstance(detections, Mapping):
        detections = read_detections(detections, dataset, class_map=class_map, frame_errors=detection_errors)
    if not dataset.frames:
        raise ConfigError(f"{dataset!r} has no frames")
    if not dataset.has_ground_truth and mode != "all":
        raise ConfigError(f"the {dataset.name} dataset at {dataset.root} has no ground truth, so no true positives "
                          "to count: label it with --mode all (every detection counts)")
    rules = None
    if kitti_difficulty is not None:
        if dataset.name != "kitti":
            raise ConfigError(f"--kitti-difficulty needs a kitti: dataset, got a {dataset.name} one")
        rules = kitti_rules(kitti_difficulty)
    attribute_names = tuple(dataset.attribute_names)
    digest = settings_hash(mode=mode, iou=iou, class_agnostic=class_agnostic, dataset_name=dataset.name,
                           class_map=class_map, detections=detections, kitti_difficulty=kitti_difficulty)
    if backend == "local":
        workers = workers or default_workers()  # Ray without --workers: all of the cluster's CPUs
    job = _Job(mode=mode, iou=float(iou), class_agnostic=bool(class_agnostic), dataset=dataset.name,
               attribute_names=attribute_names, settings_hash=digest, rules=rules)
    errors_path = Path(errors_path) if errors_path is not None else out.with_name(out.stem + ".errors.csv")

    settings = {"settings_hash": digest, "mode": mode, "iou": float(iou), "class_agnostic": bool(class_agnostic),
                "kitti_difficulty": kitti_difficulty, "dataset": dataset.name, "dqi_version": DQI_DEFINITION_VERSION,
                "stats_version": STATS_VERSION}
    journal = _journal(out)
    done = _finished_rows(out, journal, settings, overwrite)
    frames = dataset.frames[:limit] if limit is not None else dataset.frames
    known = {frame.frame_id for frame in frames}
    done = {frame_id: row for frame_id, row in done.items() if frame_id in known}
    n_resumed = len(done)
    todo = [frame for frame in frames if frame.frame_id not in done]
    stopped_early = stop_after is not None and len(todo) > stop_after
    todo = todo[:stop_after] if stop_after is not None else todo
    journal.start(settings)

    errors: list[FrameError] = []
    label_errors: list[FrameError] = []
    buffer: list[dict] = []
    n_computed = 0
    bar_label_errors = 0
    last_flush = time.monotonic()
    from tqdm import tqdm

    bar = tqdm(total=len(frames), initial=n_resumed, unit="frame", desc="dqi label", disable=not progress,
               file=sys.stderr)
    in_process = backend == "local" and workers == 1
    if in_process:  # the work runs here: one OpenCV thread, as in a worker, restored afterwards
        import cv2

        opencv_threads = cv2.getNumThreads()
        cv2.setNumThreads(1)
    try:
        items = _pending_items(dataset, todo, detections, label_errors, detection_errors)
        fn = partial(_label_block, job)
        for results in map_blocks(fn, items, backend=backend, workers=workers, block_size=block_size,
                                  ray_address=ray_address, initializer=limit_threads):
            for result in results:
                if isinstance(result, FrameError):
                    errors.append(result)
                elif result["frame_id"] not in done:
                    done[result["frame_id"]] = result
                    buffer.append(result)
            n_computed += len(results)
            bar.update(len(results) + len(label_errors) - bar_label_errors)
            bar_label_errors = len(label_errors)
            if len(buffer) >= journal_every or time.monotonic() - last_flush > _FLUSH_SECONDS:
                journal.append(_table(buffer, attribute_names))
                buffer, last_flush = [], time.monotonic()
        bar.update(len(label_errors) - bar_label_errors)
    finally:
        journal.append(_table(buffer, attribute_names))  # also when interrupted: what is done stays done
        bar.close()
        if in_process:
            cv2.setNumThreads(opencv_threads)
    n_computed += len(label_errors)  # frames whose label file failed were tried too, in this process
    errors = sorted([*errors, *label_errors], key=lambda error: error.frame_id)
    _write_errors(errors_path, errors)
    result = LabelResult(out=out, n_frames=len(frames), n_resumed=n_resumed, n_computed=n_computed,
                         errors=tuple(errors), complete=not stopped_early,
                         errors_path=errors_path)
    if stopped_early:
        return result
    rows = [done[frame.frame_id] for frame in frames if frame.frame_id in done]
    table = _table(rows, attribute_names)
    with atomic_path(out) as temp:
        table.to_parquet(temp, index=False)
    if json_path is not None:
        entries = [{"image_id": row["relative_path"], "perceptual_score": float(row["dqi"])} for row in rows]
        text = json.dumps(entries, indent=1) + "\n"
        write_atomic(json_path, text)
    journal.remove()
    return result


def _write_errors(path: Path, errors: list[FrameError]) -> None:
    """The errors file of this run's failed frames; none (an earlier run's removed) when every frame was labelled."""
    if not errors:
        path.unlink(missing_ok=True)
        return
    with atomic_path(path) as temp, open(temp, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(["frame_id", "file", "reason"])
        writer.writerows([error.frame_id, error.file, error.reason] for error in errors)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataset(parser)
    parser.add_argument("--detections", metavar="PATH", required=True,
                        help="COCO or BDD100K results JSON, or a folder of KITTI result files (`dqi detect`)")
    add_out(parser, "FILE", "Parquet label file to write")
    parser.add_argument("--mode", choices=MODES, default="tp",
                        help="tp: count true positives only (the paper's); all: every detection")
    parser.add_argument("--iou", type=float, metavar="X", default=0.5, help="IoU of a true positive")
    parser.add_argument("--class-agnostic", action="store_true", help="match detections across classes")
    add_kitti_difficulty_argument(parser)
    parser.add_argument("--class-map", metavar="FILE", help="YAML class map laid over the default (docs/datasets.md)")
    add_backend_arguments(parser, workers_help="processes; auto: every core (with --backend ray: every CPU of "
                                               "the cluster)")
    parser.add_argument("--json", metavar="FILE", dest="json_path",
                        help="also write the paper authors' JSON label format")
    parser.add_argument("--errors", metavar="FILE", dest="errors_path",
                        help="CSV of failed frames (default: <out stem>.errors.csv)")
    add_limit(parser, "frames of the dataset")
    parser.add_argument("--stop-after", type=int, metavar="N", default=None,
                        help="compute at most N frames now and keep the journal; run again to continue")
    add_restart(parser, "discard an earlier output or journal, also one made with other settings")
    parser.add_argument("--journal-every", type=int, metavar="N", default=64,
                        help="rows per journal chunk: at most this much work is lost when killed")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from dqi._util.files import check_output

    check_backend_arguments(args)
    check_output(args.out, "file")
    for flag, path in (("--json", args.json_path), ("--errors", args.errors_path)):
        if path is not None:
            check_output(path, "file", flag=flag)
    class_map = ClassMap.from_yaml(args.class_map) if args.class_map else None
    try:
        result = label_dataset(args.dataset, args.detections, args.out, mode=args.mode, iou=args.iou,
                               class_agnostic=args.class_agnostic, kitti_difficulty=args.kitti_difficulty,
                               class_map=class_map, workers=args.workers,
                               backend=args.backend, ray_address=args.ray_address, block_size=args.block_size,
                               json_path=args.json_path, errors_path=args.errors_path, overwrite=args.restart,
                               limit=args.limit, stop_after=args.stop_after, journal_every=args.journal_every,
                               progress=not args.no_progress)
    except ImportError as error:
        if isinstance(error, DQIError):
            raise
        raise ConfigError(str(error)) from error
    done = result.n_resumed + result.n_computed - len(result.errors)
    print(f"dqi label: {done}/{result.n_frames} frames labelled ({result.n_resumed} resumed, "
          f"{result.n_computed} computed now), {len(result.errors)} failed", file=sys.stderr)
    if result.errors:
        print(f"dqi label: failed frames are listed in {result.errors_path}", file=sys.stderr)
    if not result.complete:
        print(f"dqi label: stopped after --stop-after {args.stop_after}; the journal is kept, run again to finish",
              file=sys.stderr)
    else:
        print(f"dqi label: wrote {result.out}", file=sys.stderr)
    return 1 if result.errors else 0
