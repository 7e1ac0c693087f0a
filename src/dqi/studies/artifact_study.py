"""`dqi artifacts`: the trend of DQI under synthetic artifacts (paper Fig. 15-17).

For each artifact and level every frame is altered (`dqi.synth.artifacts`, on RGB), the detector runs on
the result, and the frame's DQI (and, with a model, the predicted DQI) is computed against the
unchanged ground truth. The per-frame records go to a journal, `frames.jsonl` (one JSON line per
frame, level and artifact, with the artifact's parameters so it can be replayed; `dqi._util.journal`,
its settings in `settings.json`), so a killed run resumes where it stopped. At the end:

- `frames.csv`: the journal as a table (no parameters);
- `levels.csv`: per artifact and level, the mean and std of DQI and its terms, mean predicted DQI,
  mean F1 and recall, and the detection mAP@0.5 of the level, column `map50` (AP per class over all
  frames by COCO's 101-point rule, `dqi.detectors.metrics.ap_coco101`, averaged over the classes present);
- `summary.csv`: per artifact the change of mean DQI from the lowest to the highest level, the
  Spearman correlation of level and per-frame DQI, and what the paper found;
- `artifact_trends.png` and `study.json`.

Level 0 is the identity for every artifact, so it is computed once and shared.

Without labels (an `images:` dataset, or `--pseudo-ground-truth SCORE` on any dataset) the ground truth
of a frame is the detector's own detections on the clean frame with a score of at least SCORE (default
0.5), computed once and kept in `pseudo_ground_truth.json`: the study then measures how far the artifacts
move the detector away from what it sees in the clean frame. Every table says which ground truth it used
(`ground_truth` column: `dataset` or `pseudo>=SCORE`), and so do `settings.json` and `study.json`.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dqi._util import journal
from dqi._util.arguments import (
    add_batch_size,
    add_dataset,
    add_device,
    add_limit,
    add_out,
    add_restart,
    add_run,
)
from dqi._util.files import write_atomic, write_csv
from dqi._util.parallel import (
    add_backend_arguments,
    check_backend_arguments,
    limit_threads,
    map_blocks,
    model_workers,
    per_process,
    runs_elsewhere,
)
from dqi.detectors.metrics import STATS_VERSION, MatchRules, add_kitti_difficulty_argument, kitti_rules
from dqi.errors import ConfigError, DataError
from dqi.studies import split_names, write_study_json
from dqi.synth import artifacts as artifact_registry

# What the paper reports (section "Synthetic Artifact Effects Evaluation").
PAPER_TREND = {"darken": "falls", "fog": "falls", "speed": "falls slightly", "brighten": "rises"}
_JOURNAL = "frames.jsonl"
_FIX = "choose another --out, or delete the folder to start over"
_PSEUDO = "pseudo_ground_truth.json"
DEFAULT_PSEUDO_SCORE = 0.5


MAX_LEVELS = 1000


def parse_levels(text: str) -> list[float]:
    """`"0:1:0.1"` (start:stop:step, stop included) or `"0,0.5,1"` -> sorted levels in [0, 1]."""
    try:
        if ":" in text:
            start, stop, step = (float(v) for v in text.split(":"))
            if not step > 0:
                raise ConfigError(f"--levels {text!r}: the step must be positive")
            count = int(math.floor((stop - start) / step + 1e-9)) + 1
            levels = None if count > MAX_LEVELS else [start + i * step for i in range(max(0, count))]
        else:
            levels = [float(v) for v in split_names(text)]
    except ValueError:
        raise ConfigError(f"--levels {text!r}: write start:stop:step (e.g. 0:1:0.1) or a list (0,0.5,1)") from None
    if levels is None:  # each level is a pass of the detector over every frame
        raise ConfigError(f"--levels {text!r} makes {count} levels; at most {MAX_LEVELS}: take a larger step")
    levels = sorted({round(v, 6) for v in levels})
    if len(levels) > MAX_LEVELS:
        raise ConfigError(f"--levels {text!r} makes {len(levels)} levels; at most {MAX_LEVELS}")
    if not levels or any(not 0.0 <= v <= 1.0 for v in levels):
        raise ConfigError(f"--levels {text!r}: levels must lie in [0, 1], got {levels}")
    return levels


def frame_seed(seed: int, artifact: str, level: float, frame_id: str) -> int:
    """The seed of one altered frame: independent of the order frames are processed in."""
    digest = hashlib.sha256(f"{seed}:{artifact}:{level:.6f}:{frame_id}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def dataset_map50(records: Sequence[dict]) -> float:
    """COCO 101-point mAP@0.5 over frames: per class AP of the pooled ranked detections, mean over classes present."""
    from dqi.detectors.metrics import ap_coco101

    scores: dict[str, list[float]] = {}
    hits: dict[str, list[bool]] = {}
    n_gt: dict[str, int] = {}
    for record in records:
        for label, count in record["gt_counts"].items():
            n_gt[label] = n_gt.get(label, 0) + int(count)
        for label, score, is_tp in record["matches"]:
            scores.setdefault(label, []).append(float(score))
            hits.setdefault(label, []).append(bool(is_tp))
    aps = [ap_coco101(np.asarray(scores.get(c, [])), np.asarray(hits.get(c, []), bool), n)
           for c, n in sorted(n_gt.items()) if n > 0]
    return float(np.mean(aps)) if aps else float("nan")


def _journal_key(record: dict) -> tuple[str, float, str]:
    return record["artifact"], round(float(record["level"]), 6), str(record["frame_id"])


def _read_journal(path: Path) -> dict[tuple[str, float, str], dict]:
    """(artifact, level, frame_id) -> record of `frames.jsonl`, a headerless `dqi._util.journal` (the
    settings are in `settings.json`); a line a kill cut short is dropped."""
    records = {}
    for number, record in journal.read_records(path, fix=_FIX):
        try:
            records[_journal_key(record)] = record
        except (KeyError, TypeError, ValueError) as error:
            raise DataError(f"malformed journal line (a missing or bad artifact, level or frame_id: {error!r}); "
                            f"{_FIX}", path, number) from None
    return records


def _frame_record(artifact, level, frame, seed, params, image, boxes, ground_truth, predicted, rules=None) -> dict:
    from dqi.detectors.metrics import IGNORED, counted_per_class, match_detections
    from dqi.quality.index import compute_dqi

    record = compute_dqi(image, boxes, ground_truth, rules=rules)
    matching = match_detections(boxes, ground_truth, rules=rules)
    kept = matching.outcome != IGNORED
    gt_counts = counted_per_class(ground_truth, matching)
    stats = record.stats
    return {"artifact": artifact, "level": level, "frame_id": frame.frame_id, "seed": seed, "dqi": record.dqi,
            "saliency_term": record.saliency_term, "object_term": record.object_term, "n_counted": record.n_counted,
            "n_gt": stats.n_gt, "n_det": stats.n_det, "tp": stats.tp, "fp": stats.fp, "fn": stats.fn,
            "precision": stats.precision, "recall": stats.recall, "f1": stats.f1, "ap50": stats.ap50,
            "predicted_dqi": predicted,
            "matches": [[boxes.labels[i], float(boxes.scores[i]), bool(matching.tp[i])] for i in np.flatnonzero(kept)],
            "gt_counts": gt_counts, "params": params}


@dataclass(frozen=True)
class StudyJob:
    """What a worker needs to study a block of (artifact, level, frame, ground truth) items.

    `detector` and `predictor` are either the models themselves (this process only) or recipes
    (`dqi.detectors.DetectorRecipe`, `dqi.inference.runtime.PredictorRecipe`) each worker builds once.
    """

    detector: object
    predictor: object | None
    seed: int
    rules: MatchRules | None = None  # None: every object counts


def _is_model(thing) -> bool:
    """A detector or predictor itself, rather than a recipe of one."""
    return hasattr(thing, "detect") or hasattr(thing, "predict")


def _model(thing):
    return thing if _is_model(thing) else per_process(thing)


def study_block(job: StudyJob, items: list) -> list[dict]:
    """Journal records of a block: alter each frame, detect, predict and compute its DQI; runs in a worker.

    An image that cannot be read gives `{"frame_id", "error"}` instead of a record.
    """
    import cv2

    from dqi._util.images import read_bgr

    results, images, kept = [], [], []
    for artifact, level, frame, truth in items:
        try:
            bgr = read_bgr(frame.image_path)
        except DataError as error:
            results.append({"frame_id": frame.frame_id, "error": str(error)})
            continue
        frame_rng_seed = frame_seed(job.seed, artifact, level, frame.frame_id)
        params = artifact_registry.sample_params(artifact, bgr.shape, level, np.random.default_rng(frame_rng_seed))
        rgb = artifact_registry.apply(artifact, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), params)
        images.append(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        kept.append((artifact, level, frame, frame_rng_seed, params, truth))
    if not images:
        return results
    boxes = _model(job.detector).detect(images, [item[2] for item in kept])
    predictor = None if job.predictor is None else _model(job.predictor)
    if predictor is None:
        predicted = [None] * len(images)
    elif getattr(predictor, "needs_detections", False):  # a closed-form model of the detector's own output
        predicted = list(predictor.predict(images, detections=boxes))
    else:
        predicted = list(predictor.predict(images))
    return results + [_frame_record(a, v, f, s, p, image, b, gt, None if y is None else float(y), job.rules)
                      for (a, v, f, s, p, gt), image, b, y in zip(kept, images, boxes, predicted)]


def clean_block(detector, frames: list) -> list[dict]:
    """Detections on the unaltered frames of a block, as JSON records (or `{frame_id, error}`); runs in a worker."""
    from dqi._util.images import read_bgr

    records, images, kept = [], [], []
    for frame in frames:
        try:
            images.append(read_bgr(frame.image_path))
            kept.append(frame)
        except DataError as error:
            records.append({"frame_id": frame.frame_id, "error": str(error)})
    for frame, boxes in zip(kept, _model(detector).detect(images, kept) if images else []):
        records.append({"frame_id": frame.frame_id, "xyxy": boxes.xyxy.astype(np.float64).tolist(),
                        "scores": boxes.scores.astype(np.float64).tolist(), "labels": list(boxes.labels)})
    return records


def pseudo_ground_truth(record: dict, score: float):
    """GroundTruth of the clean frame's detections scoring at least `score` (no ignore regions)."""
    from dqi.types import GroundTruth

    xyxy = np.asarray(record["xyxy"], np.float32).reshape(-1, 4)
    keep = np.asarray(record["scores"], np.float64) >= score
    return GroundTruth(xyxy[keep], tuple(label for label, k in zip(record["labels"], keep) if k))


def _pseudo_truths(out: Path, frames: list, detector, score: float, parallel: dict) -> dict:
    """frame_id -> GroundTruth (or DataError) from the clean detections, computed once and kept in `out`."""
    from dqi._util.files import write_atomic

    path = out / _PSEUDO
    records: dict[str, dict] = {}
    if path.is_file():
        try:
            records = {r["frame_id"]: r for r in json.loads(path.read_text(encoding="utf-8"))["frames"]}
        except (ValueError, KeyError, TypeError):
            raise DataError("malformed pseudo ground truth; remove the file to compute it again", path) from None
    todo = [frame for frame in frames if frame.frame_id not in records or "error" in records[frame.frame_id]]
    if todo:
        for block in map_blocks(functools.partial(clean_block, detector), todo, **parallel,
                                initializer=limit_threads):
            records.update((r["frame_id"], r) for r in block)
        write_atomic(path, json.dumps({"score": score, "frames": [records[k] for k in sorted(records)]}) + "\n")
    return {frame_id: DataError(r["error"]) if "error" in r else pseudo_ground_truth(r, score)
            for frame_id, r in records.items()}


def _shared_identity(twin: dict, artifact: str) -> dict:
    # level 0 is the identity: the same record under another artifact's name
    return {**twin, "artifact": artifact, "params": {"name": artifact, "c": 0.0}}


def run_artifact_study(dataset, detector, out: str | Path, *, artifacts: Sequence[str], levels: Sequence[float],
                       frame_ids: Sequence[str] | None = None, limit: int | None = None, predictor=None,
                       seed: int = 0, batch_size: int = 8, settings: dict | None = None,
                       progress: bool = True, backend: str = "local", workers: int | None = None,
                       ray_address: str | None = None, ray_options: dict | None = None,
                       kitti_difficulty: str | None = None, pseudo_ground_truth: float | None = None) -> Path:
    """Run the study (resuming a journal in `out`) and write its tables and plot; returns `levels.csv`.

    Args:
        dataset: a `dqi.datasets.Dataset`.
        detector: a `dqi.detectors.Detector`, or a `DetectorRecipe` (needed for workers other than this process).
        artifacts: names in `dqi.synth.artifacts.ARTIFACTS`.
        levels: coefficients in [0, 1].
        frame_ids: the frames to use (default: all); `limit` keeps the first N of them.
        predictor: optional object with `predict(list of BGR images) -> sequence of floats` (predicted DQI),
            or a `dqi.inference.runtime.PredictorRecipe`.
        batch_size: frames per detector call, and per task of a worker.
        settings: what identifies the study (dataset, detector, model); a journal of other settings is refused.
        backend, workers, ray_address, ray_options: as in `dqi._util.parallel.map_blocks` (default: this process).
        kitti_difficulty: easy, moderate or hard: match by KITTI's evaluation rules at that level
            (`dqi.detectors.metrics.kitti_rules`, a KITTI-format dataset only); None: every object counts.
        pseudo_ground_truth: a score: the clean frame's detections at least this confident are the ground
            truth (module docstring); needed for a dataset without ground truth, where it defaults to 0.5.
    """
    from tqdm import tqdm

    out = Path(out)
    for name in artifacts:
        artifact_registry.get_artifact(name)
    levels = sorted({round(float(v), 6) for v in levels})
    frames = list(dataset.frames)
    if frame_ids is not None:
        wanted = {str(f) for f in frame_ids}
        missing = sorted(wanted - {f.frame_id for f in frames})
        if missing:
            raise DataError(f"{len(missing)} requested frames are not in the dataset, e.g. {missing[:3]}")
        frames = [f for f in frames if f.frame_id in wanted]
    frames = frames[:limit] if limit else frames
    if not frames:
        raise DataError(f"no frames to study in {dataset!r}")
    if runs_elsewhere(backend, workers) and any(map(_is_model, (detector, predictor))):
        raise ConfigError("workers build their own models: pass a DetectorRecipe / PredictorRecipe, not a model")
    rules = None
    if kitti_difficulty is not None:
        if dataset.name != "kitti":
            raise ConfigError(f"--kitti-difficulty needs a kitti: dataset, got a {dataset.name} one")
        rules = kitti_rules(kitti_difficulty)
    if pseudo_ground_truth is None and not dataset.has_ground_truth:
        pseudo_ground_truth = DEFAULT_PSEUDO_SCORE
    if pseudo_ground_truth is not None and not 0.0 <= float(pseudo_ground_truth) <= 1.0:
        raise ConfigError(f"--pseudo-ground-truth must be a score in [0, 1], got {pseudo_ground_truth}")
    ground_truth = "dataset" if pseudo_ground_truth is None else f"pseudo>={float(pseudo_ground_truth):g}"
    # the key only when pseudo: a study made before it existed resumes as before
    journal.check_manifest(out / "settings.json", {**(settings or {}), "seed": seed, "dqi_version": _dqi_version(),
                                                   "predicted": predictor is not None,
                                                   "kitti_difficulty": kitti_difficulty,
                                                   "stats_version": STATS_VERSION,
                                                   **({} if pseudo_ground_truth is None
                                                      else {"ground_truth": ground_truth})}, _FIX)
    records = _read_journal(out / _JOURNAL)
    identity = {f: r for (_, v, f), r in records.items() if v == 0.0}
    # Level 0 of a frame is computed once, under the first artifact that needs it; the others wait for it.
    todo, shared, waiting = [], [], {}
    for artifact in artifacts:
        for level in levels:
            for frame in frames:
                if (artifact, level, frame.frame_id) in records:
                    continue
                if level == 0.0 and frame.frame_id in identity:
                    shared.append(_shared_identity(identity[frame.frame_id], artifact))
                elif level == 0.0 and frame.frame_id in waiting:
                    waiting[frame.frame_id].append(artifact)
                else:
                    if level == 0.0:
                        waiting[frame.frame_id] = []
                    todo.append((artifact, level, frame))
    errors: list[tuple[str, str]] = []
    total = len(artifacts) * len(levels) * len(frames)
    bar = tqdm(total=total, initial=total - len(todo) - sum(map(len, waiting.values())), desc="artifacts",
               unit="frame", disable=not progress)
    truths: dict[str, object] = {}
    if pseudo_ground_truth is not None and todo:
        parallel = {"backend": backend, "workers": model_workers(backend, workers), "block_size": batch_size,
                    "ray_address": ray_address, "ray_options": ray_options}
        truths = _pseudo_truths(out, frames, detector, float(pseudo_ground_truth), parallel)

    def items():
        for artifact, level, frame in todo:
            if frame.frame_id not in truths:
                try:
                    truths[frame.frame_id] = dataset.ground_truth(frame)
                except DataError as error:
                    truths[frame.frame_id] = error
            truth = truths[frame.frame_id]
            if isinstance(truth, DataError):
                errors.append((frame.frame_id, str(truth)))
                bar.update(1 + (len(waiting.get(frame.frame_id, ())) if level == 0.0 else 0))
                continue
            yield artifact, level, frame, truth

    job = StudyJob(detector, predictor, seed, rules)
    # this process is the only writer of the journal: a block Ray retried is written once
    with journal.open_append(out / _JOURNAL, None) as handle:
        def add(new: list[dict]) -> None:
            journal.append(handle, new)
            records.update((_journal_key(record), record) for record in new)

        add(shared)
        try:
            for results in map_blocks(functools.partial(study_block, job), items(), backend=backend,
                                      workers=model_workers(backend, workers), block_size=batch_size,
                                      ray_address=ray_address, ray_options=ray_options, initializer=limit_threads):
                new, copies = [], 0
                for result in results:
                    if "error" in result:
                        errors.append((result["frame_id"], result["error"]))
                        continue
                    new.append(result)
                    if result["level"] == 0.0:
                        others = waiting.pop(result["frame_id"], [])
                        new.extend(_shared_identity(result, artifact) for artifact in others)
                        copies += len(others)
                add(new)
                bar.update(len(results) + copies)
        finally:
            bar.close()
    if errors:
        write_atomic(out / "errors.csv",
                     "frame_id,error\n" + "".join(f"{f},{json.dumps(e)}\n" for f, e in sorted(set(errors))))
    else:
        (out / "errors.csv").unlink(missing_ok=True)  # an earlier run's: its frames are studied now
    return write_tables(out, records, artifacts, levels, {f.frame_id for f in frames}, ground_truth)


def _direction(change_pct: float) -> str:
    """Words for a change of mean DQI: within 1 % is flat, under 5 % slight."""
    if not math.isfinite(change_pct) or abs(change_pct) <= 1.0:
        return "flat"
    return ("rises" if change_pct > 0 else "falls") + (" slightly" if abs(change_pct) < 5.0 else "")


def _dqi_version() -> str:
    from dqi.version import DQI_DEFINITION_VERSION

    return DQI_DEFINITION_VERSION


def write_tables(out: Path, records: dict, artifacts: Sequence[str], levels: Sequence[float],
                 frame_ids: set[str], ground_truth: str = "dataset") -> Path:
    """frames.csv, levels.csv, summary.csv and the trend plot from the journal's records.

    `ground_truth` ("dataset" or "pseudo>=SCORE") is written as a column of levels.csv and summary.csv.
    """
    import pandas as pd
    from scipy import stats

    from dqi.report import plots
    # sorted, so the tables do not depend on the order workers finished in (AP ties, float sums)
    chosen = sorted((r for (a, v, f), r in records.items() if a in artifacts and v in levels and f in frame_ids),
                    key=lambda r: (r["artifact"], r["level"], r["frame_id"]))
    if not chosen:
        raise DataError(f"no frame could be studied; the reasons are in {out / 'errors.csv'}")
    studied = {r["frame_id"] for r in chosen}  # a frame that could not be read (errors.csv) is not counted
    flat = pd.DataFrame([{k: v for k, v in r.items() if k not in ("matches", "gt_counts", "params")} for r in chosen])
    flat = flat.sort_values(["artifact", "level", "frame_id"], kind="stable")
    write_csv(out / "frames.csv", flat, float_format="%.6g")
    rows, trends, summary = [], {}, []
    for artifact in artifacts:
        for level in levels:
            group = [r for r in chosen if r["artifact"] == artifact and r["level"] == level]
            if not group:
                continue
            dqi = np.array([r["dqi"] for r in group])
            predicted = [r["predicted_dqi"] for r in group if r["predicted_dqi"] is not None]
            rows.append({"artifact": artifact, "level": level, "ground_truth": ground_truth, "n": len(group),
                         "dqi_mean": dqi.mean(),
                         "dqi_std": dqi.std(ddof=1) if len(group) > 1 else 0.0,
                         "saliency_term_mean": np.mean([r["saliency_term"] for r in group]),
                         "object_term_mean": np.mean([r["object_term"] for r in group]),
                         "pred_mean": np.mean(predicted) if predicted else float("nan"),
                         "f1_mean": np.mean([r["f1"] for r in group]),
                         "recall_mean": np.mean([r["recall"] for r in group]),
                         "map50": dataset_map50(group)})
        table = pd.DataFrame([r for r in rows if r["artifact"] == artifact])
        if table.empty:
            continue
        trends[artifact] = {column: table[column].tolist() for column in table.columns if column != "artifact"}
        per_frame = flat[flat.artifact == artifact]
        rho = stats.spearmanr(per_frame.level, per_frame.dqi)[0] if per_frame.level.nunique() > 1 else float("nan")
        first, last = table.dqi_mean.iloc[0], table.dqi_mean.iloc[-1]
        change = 100.0 * (last - first) / first if first else float("nan")
        expected = PAPER_TREND.get(artifact, "not studied")
        measured = _direction(change)
        agrees = "" if artifact not in PAPER_TREND else str(measured.split()[0] == expected.split()[0])
        summary.append({"artifact": artifact, "level_from": table.level.iloc[0], "level_to": table.level.iloc[-1],
                        "dqi_from": first, "dqi_to": last, "change_pct": change, "srcc_level_dqi": rho,
                        "map50_from": table.map50.iloc[0], "map50_to": table.map50.iloc[-1],
                        "measured": measured, "paper": expected, "agrees": agrees, "ground_truth": ground_truth})
    write_csv(out / "levels.csv", pd.DataFrame(rows), float_format="%.6g")
    write_csv(out / "summary.csv", pd.DataFrame(summary), float_format="%.6g")
    if trends:
        plots.artifact_trends(trends, out / "artifact_trends.png", title=f"DQI under synthetic artifacts "
                                                                         f"({len(studied)} frames)")
    settings = journal.read_manifest(out / "settings.json", _FIX) or {}
    write_study_json(out, "artifacts", {**settings, "artifacts": list(artifacts), "levels": list(levels),
                                        "frames": len(studied), "frames_failed": len(frame_ids - studied),
                                        "ground_truth": ground_truth},
                     "; ".join(f"{s['artifact']}: mean DQI {s['dqi_from']:.2f} -> {s['dqi_to']:.2f} "
                               f"({s['change_pct']:+.1f}%, paper: {s['paper']})" for s in summary))
    return out / "levels.csv"


def read_frame_ids(path: str | Path, split: str | None = None) -> list[str]:
    """Frame ids from a text file (one per line) or a CSV with a `frame_id` column (and `split`, filtered)."""
    import pandas as pd

    path = Path(path)
    if not path.is_file():
        raise DataError("frames file not found", path)
    if path.suffix == ".csv":
        table = pd.read_csv(path, dtype=str)
        if "frame_id" not in table.columns:
            raise DataError(f"no frame_id column (has {', '.join(table.columns)})", path)
        if split is not None:
            if "split" not in table.columns:
                raise DataError("--split given but the file has no split column", path)
            table = table[table["split"] == split]
        return table["frame_id"].tolist()
    return [line.strip() for line in path.read_text().splitlines() if line.strip()]


def artifact_study(dataset: str, out: str | Path, *, detector: str = "default", preset: str | None = None,
                   artifacts: str | Sequence[str] = "fog,darken,brighten,speed", levels: str = "0:1:0.1",
                   run: str | None = None, frames: str | None = None, split: str | None = None,
                   limit: int | None = None, seed: int = 0, batch_size: int = 8, device: str = "auto",
                   restart: bool = False, backend: str = "local", workers: int | None = None,
                   ray_address: str | None = None, input_size: str | None = None, names: str | None = None,
                   kitti_difficulty: str | None = None, pseudo_ground_truth: float | None = None) -> Path:
    """`dqi artifacts` as a function: the study of the dataset spec `dataset` in `out`; returns `levels.csv`.

    Args:
        detector, preset: the detector spec and its threshold preset; device: its device ("auto": a GPU
            when the detector's runtime sees one); input_size, names: of a `darknet:` / `yolov4-tiny` detector.
        artifacts: names, a list or comma-separated; levels: "start:stop:step" or a comma list (`parse_levels`).
        run: a trained model (run folder or .onnx) whose predicted DQI is added.
        frames, split: a file of frame ids (`read_frame_ids`); limit: only the first N of the frames.
        restart: drop the journal of an earlier study in `out` and start over.
        backend, workers, ray_address: as in `dqi._util.parallel.map_blocks` (workers None: this process).
        kitti_difficulty, pseudo_ground_truth: as in `run_artifact_study` (a dataset without labels gets
            pseudo ground truth at the default score).
    """
    from dqi.datasets import open_dataset
    from dqi.detectors import DetectorRecipe, detector_device, for_workers
    from dqi.inference.runtime import PredictorRecipe

    if limit is not None and limit < 1:
        raise ConfigError(f"--limit must be at least 1, got {limit}")
    if batch_size < 1:
        raise ConfigError(f"--batch-size must be at least 1, got {batch_size}")
    artifact_names = split_names(artifacts) if isinstance(artifacts, str) else list(artifacts)
    for name in artifact_names:
        artifact_registry.get_artifact(name)
    parsed_levels = parse_levels(levels)
    opened = open_dataset(dataset)
    recipe = DetectorRecipe(detector, device=detector_device(detector, device), preset=preset, dataset=dataset,
                            input_size=input_size, names=names)
    _, recipe, ray_options = for_workers(recipe, backend, workers)
    # one thread per worker (as dqi predict): the workers, not onnxruntime, share out the cores
    threads = 1 if runs_elsewhere(backend, workers) else None
    predictor = PredictorRecipe(str(run), threads=threads) if run else None
    if predictor is not None:
        per_process(predictor)  # a bad model file fails here, before any work is given out
    if restart:
        for name in (_JOURNAL, "settings.json", _PSEUDO):
            (Path(out) / name).unlink(missing_ok=True)
    frame_ids = read_frame_ids(frames, split) if frames else None
    settings = {"dataset": dataset, "detector": detector, "preset": preset, "model": run}
    if input_size is not None or names is not None:  # only then: earlier studies resume as before
        settings.update({"input_size": input_size, "names": names})
    if pseudo_ground_truth is None and not opened.has_ground_truth:
        pseudo_ground_truth = DEFAULT_PSEUDO_SCORE
        print(f"artifacts: {dataset} has no labels: the ground truth is the clean frames' detections scoring "
              f">= {pseudo_ground_truth:g} (--pseudo-ground-truth SCORE to change it)", file=sys.stderr)
    return run_artifact_study(opened, recipe, out, artifacts=artifact_names, levels=parsed_levels,
                              frame_ids=frame_ids, limit=limit, predictor=predictor, seed=seed,
                              batch_size=batch_size, settings=settings, kitti_difficulty=kitti_difficulty,
                              pseudo_ground_truth=pseudo_ground_truth, backend=backend, workers=workers,
                              ray_address=ray_address, ray_options=ray_options)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataset(parser)
    parser.add_argument("--detector", metavar="SPEC", default="default", help="detector spec (docs/detectors.md)")
    parser.add_argument("--preset", metavar="NAME", help="detector thresholds preset (yolov4, dino)")
    parser.add_argument("--input-size", metavar="WxH", default=None,
                        help="darknet and yolov4-tiny: network input size, multiples of 32 (none: the cfg's)")
    parser.add_argument("--names", metavar="FILE", default=None,
                        help="darknet: class names, one per line (none: COCO's 80 classes)")
    parser.add_argument("--artifacts", metavar="NAMES", default="fog,darken,brighten,speed",
                        help=f"artifacts, comma separated, of: {', '.join(artifact_registry.ARTIFACTS)}")
    parser.add_argument("--levels", metavar="LEVELS", default="0:1:0.1", help="start:stop:step or a comma list")
    add_out(parser, "DIR", "output folder; a rerun resumes the study there")
    add_run(parser, required=False, help="a trained model (run folder, .pt or .onnx): adds its predicted DQI")
    parser.add_argument("--frames", metavar="FILE", help="frame ids to use (text, or CSV with frame_id [and split])")
    parser.add_argument("--split", metavar="NAME", help="with a CSV --frames: keep rows of this split (e.g. val)")
    add_limit(parser, "frames (of --frames when given)")
    parser.add_argument("--seed", type=int, metavar="N", default=0, help="seed of the artifacts' random parameters")
    add_batch_size(parser, 8, "frames per detector call and per task")
    add_device(parser, "auto (a GPU when the detector's runtime sees one), cpu, cuda or cuda:N (with Ray: each "
                       "task asks for one GPU)")
    parser.add_argument("--pseudo-ground-truth", nargs="?", const=DEFAULT_PSEUDO_SCORE, type=float, default=None,
                        metavar="X",
                        help="take the clean frame's detections scoring >= X (0.5 when given alone) as the ground "
                             "truth; always so for a dataset without labels (images:DIR)")
    add_kitti_difficulty_argument(parser)
    add_restart(parser)
    add_backend_arguments(parser, block_size=False,
                          workers_help="processes; auto: 1 (this process, whose detector uses every core), with "
                                       "--backend ray every CPU of the cluster")


def run(args: argparse.Namespace) -> int:
    from dqi._util.arguments import check_device
    from dqi._util.files import check_output

    check_backend_arguments(args)
    if not str(args.detector).startswith(("onnx:", "file:")):  # torch runs these detectors
        check_device(args.device)
    check_output(args.out, "dir")
    path = artifact_study(args.dataset, args.out, detector=args.detector, preset=args.preset,
                          artifacts=args.artifacts, levels=args.levels, run=args.run, frames=args.frames,
                          split=args.split, limit=args.limit, seed=args.seed, batch_size=args.batch_size,
                          device=args.device, restart=args.restart, backend=args.backend, workers=args.workers,
                          ray_address=args.ray_address, input_size=args.input_size, names=args.names,
                          kitti_difficulty=args.kitti_difficulty, pseudo_ground_truth=args.pseudo_ground_truth)
    import pandas as pd

    print(pd.read_csv(path.parent / "summary.csv").to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print(f"artifacts: {path.parent}")
    study = json.loads((path.parent / "study.json").read_text(encoding="utf-8"))["settings"]
    if study["frames_failed"]:
        print(f"dqi artifacts: {study['frames_failed']} of {study['frames'] + study['frames_failed']} frames could "
              f"not be studied and are left out; they are listed in {path.parent / 'errors.csv'}", file=sys.stderr)
        return 1
    return 0
