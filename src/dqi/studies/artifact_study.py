"""`dqi artifacts`: the trend of DQI under synthetic artifacts (paper Fig. 15-17).

For each artifact and level every frame is altered (`dqi.studies.artifacts`, on RGB), the detector runs on
the result, and the frame's DQI (and, with a model, the predicted DQI) is computed against the
unchanged ground truth. The per-frame records go to a journal, `frames.jsonl` (one JSON line per
frame, level and artifact, with the artifact's parameters so it can be replayed), so a killed run
resumes where it stopped. At the end:

- `frames.csv`: the journal as a table (no parameters);
- `levels.csv`: per artifact and level, the mean and std of DQI and its terms, mean predicted DQI,
  mean F1 and recall, and the detection mAP@0.5 of the level (AP per class over all frames, COCO's
  101-point rule, averaged over the classes present);
- `summary.csv`: per artifact the change of mean DQI from the lowest to the highest level, the
  Spearman correlation of level and per-frame DQI, and what the paper found;
- `artifact_trends.png` and `study.json`.

Level 0 is the identity for every artifact, so it is computed once and shared.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dqi._util.arguments import (
    add_batch_size,
    add_dataset,
    add_device,
    add_limit,
    add_out,
    add_restart,
    add_run,
    deprecated,
)
from dqi._util.journal import check_settings
from dqi._util.parallel import (
    add_backend_arguments,
    check_backend_arguments,
    limit_threads,
    map_blocks,
    model_workers,
    per_process,
    runs_elsewhere,
)
from dqi.errors import ConfigError, DataError
from dqi.studies import artifacts as artifact_registry
from dqi.studies import split_names, write_study_json

# What the paper reports (section "Synthetic Artifact Effects Evaluation").
PAPER_TREND = {"darken": "falls", "fog": "falls", "speed": "falls slightly", "brighten": "rises"}
_JOURNAL = "frames.jsonl"


def parse_levels(text: str) -> list[float]:
    """`"0:1:0.1"` (start:stop:step, stop included) or `"0,0.5,1"` -> sorted levels in [0, 1]."""
    try:
        if ":" in text:
            start, stop, step = (float(v) for v in text.split(":"))
            if not step > 0:
                raise ConfigError(f"--levels {text!r}: the step must be positive")
            count = int(math.floor((stop - start) / step + 1e-9)) + 1
            levels = [start + i * step for i in range(max(0, count))]
        else:
            levels = [float(v) for v in split_names(text)]
    except ValueError:
        raise ConfigError(f"--levels {text!r}: write start:stop:step (e.g. 0:1:0.1) or a list (0,0.5,1)") from None
    levels = sorted({round(v, 6) for v in levels})
    if not levels or any(not 0.0 <= v <= 1.0 for v in levels):
        raise ConfigError(f"--levels {text!r}: levels must lie in [0, 1], got {levels}")
    return levels


def frame_seed(seed: int, artifact: str, level: float, frame_id: str) -> int:
    """The seed of one altered frame: independent of the order frames are processed in."""
    digest = hashlib.sha256(f"{seed}:{artifact}:{level:.6f}:{frame_id}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def dataset_map50(records: Sequence[dict]) -> float:
    """mAP@0.5 over frames: per class AP of the pooled ranked detections, averaged over classes with objects."""
    from dqi.quality.index import average_precision

    scores: dict[str, list[float]] = {}
    hits: dict[str, list[bool]] = {}
    n_gt: dict[str, int] = {}
    for record in records:
        for label, count in record["gt_counts"].items():
            n_gt[label] = n_gt.get(label, 0) + int(count)
        for label, score, is_tp in record["matches"]:
            scores.setdefault(label, []).append(float(score))
            hits.setdefault(label, []).append(bool(is_tp))
    aps = [average_precision(np.asarray(scores.get(c, [])), np.asarray(hits.get(c, []), bool), n)
           for c, n in sorted(n_gt.items()) if n > 0]
    return float(np.mean(aps)) if aps else float("nan")


@dataclass
class _Journal:
    """`frames.jsonl`: finished records, keyed by (artifact, level, frame_id)."""

    path: Path
    records: dict[tuple[str, float, str], dict] = field(default_factory=dict)

    def load(self) -> None:
        if not self.path.is_file():
            return
        lines = self.path.read_text(encoding="utf-8").splitlines()
        good = []
        for number, line in enumerate(lines, start=1):
            try:
                record = json.loads(line)
                key = (record["artifact"], round(float(record["level"]), 6), str(record["frame_id"]))
            except (ValueError, KeyError, TypeError):
                if number == len(lines):  # the line a kill cut short: drop it and go on
                    break
                raise DataError("malformed journal line; remove the file to start again", self.path, number) from None
            self.records[key] = record
            good.append(line)
        if len(good) != len(lines):
            self.path.write_text("".join(g + "\n" for g in good), encoding="utf-8")

    def add(self, new: list[dict]) -> None:
        with open(self.path, "a", encoding="utf-8") as handle:
            for record in new:
                handle.write(json.dumps(record) + "\n")
                self.records[(record["artifact"], record["level"], record["frame_id"])] = record
            handle.flush()


def _check_settings(out: Path, settings: dict) -> None:
    path = out / "settings.json"
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except ValueError:
            raise DataError("malformed settings file", path) from None
        check_settings(out, old, settings, fix="choose another --out")
    else:
        out.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(settings, indent=2))


def _frame_record(artifact, level, frame, seed, params, image, boxes, ground_truth, predicted) -> dict:
    from dqi.quality.index import IGNORED, compute_dqi, match_detections

    record = compute_dqi(image, boxes, ground_truth)
    matching = match_detections(boxes, ground_truth)
    kept = matching.outcome != IGNORED
    regular = ~ground_truth.ignore
    gt_counts: dict[str, int] = {}
    for label in np.asarray(ground_truth.labels, dtype=object)[regular]:
        gt_counts[label] = gt_counts.get(label, 0) + 1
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

    from dqi.detectors.base import read_image

    results, images, kept = [], [], []
    for artifact, level, frame, truth in items:
        try:
            bgr = read_image(frame.image_path)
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
    predicted = [None] * len(images) if job.predictor is None else list(_model(job.predictor).predict(images))
    return results + [_frame_record(a, v, f, s, p, image, b, gt, None if y is None else float(y))
                      for (a, v, f, s, p, gt), image, b, y in zip(kept, images, boxes, predicted)]


def _shared_identity(twin: dict, artifact: str) -> dict:
    # level 0 is the identity: the same record under another artifact's name
    return {**twin, "artifact": artifact, "params": {"name": artifact, "c": 0.0}}


def run_artifact_study(dataset, detector, out: str | Path, *, artifacts: Sequence[str], levels: Sequence[float],
                       frame_ids: Sequence[str] | None = None, limit: int | None = None, predictor=None,
                       seed: int = 0, batch_size: int = 8, settings: dict | None = None,
                       progress: bool = True, backend: str = "local", workers: int | None = None,
                       ray_address: str | None = None, ray_options: dict | None = None) -> Path:
    """Run the study (resuming a journal in `out`) and write its tables and plot; returns `levels.csv`.

    Args:
        dataset: a `dqi.datasets.Dataset`.
        detector: a `dqi.detectors.Detector`, or a `DetectorRecipe` (needed for workers other than this process).
        artifacts: names in `dqi.studies.artifacts.ARTIFACTS`.
        levels: coefficients in [0, 1].
        frame_ids: the frames to use (default: all); `limit` keeps the first N of them.
        predictor: optional object with `predict(list of BGR images) -> sequence of floats` (predicted DQI),
            or a `dqi.inference.runtime.PredictorRecipe`.
        batch_size: frames per detector call, and per task of a worker.
        settings: what identifies the study (dataset, detector, model); a journal of other settings is refused.
        backend, workers, ray_address, ray_options: as in `dqi._util.parallel.map_blocks` (default: this process).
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
    _check_settings(out, {**(settings or {}), "seed": seed, "dqi_version": _dqi_version(),
                          "predicted": predictor is not None})
    journal = _Journal(out / _JOURNAL)
    journal.load()
    identity = {f: r for (_, v, f), r in journal.records.items() if v == 0.0}
    # Level 0 of a frame is computed once, under the first artifact that needs it; the others wait for it.
    todo, shared, waiting = [], [], {}
    for artifact in artifacts:
        for level in levels:
            for frame in frames:
                if (artifact, level, frame.frame_id) in journal.records:
                    continue
                if level == 0.0 and frame.frame_id in identity:
                    shared.append(_shared_identity(identity[frame.frame_id], artifact))
                elif level == 0.0 and frame.frame_id in waiting:
                    waiting[frame.frame_id].append(artifact)
                else:
                    if level == 0.0:
                        waiting[frame.frame_id] = []
                    todo.append((artifact, level, frame))
    journal.add(shared)
    errors: list[tuple[str, str]] = []
    total = len(artifacts) * len(levels) * len(frames)
    bar = tqdm(total=total, initial=total - len(todo) - sum(map(len, waiting.values())), desc="artifacts",
               unit="frame", disable=not progress)
    truths: dict[str, object] = {}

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

    job = StudyJob(detector, predictor, seed)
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
            journal.add(new)  # this process is the only writer: a block Ray retried is written once
            bar.update(len(results) + copies)
    finally:
        bar.close()
    if errors:
        with open(out / "errors.csv", "w") as handle:
            handle.write("frame_id,error\n" + "".join(f"{f},{json.dumps(e)}\n" for f, e in sorted(set(errors))))
    return write_tables(out, journal.records, artifacts, levels, {f.frame_id for f in frames})


def _direction(change_pct: float) -> str:
    """Words for a change of mean DQI: within 1 % is flat, under 5 % slight."""
    if not math.isfinite(change_pct) or abs(change_pct) <= 1.0:
        return "flat"
    return ("rises" if change_pct > 0 else "falls") + (" slightly" if abs(change_pct) < 5.0 else "")


def _dqi_version() -> str:
    from dqi import DQI_DEFINITION_VERSION

    return DQI_DEFINITION_VERSION


def write_tables(out: Path, records: dict, artifacts: Sequence[str], levels: Sequence[float],
                 frame_ids: set[str]) -> Path:
    """frames.csv, levels.csv, summary.csv and the trend plot from the journal's records."""
    import pandas as pd
    from scipy import stats

    from dqi.report import plots
    # sorted, so the tables do not depend on the order workers finished in (AP ties, float sums)
    chosen = sorted((r for (a, v, f), r in records.items() if a in artifacts and v in levels and f in frame_ids),
                    key=lambda r: (r["artifact"], r["level"], r["frame_id"]))
    if not chosen:
        raise DataError(f"no frame could be studied; the reasons are in {out / 'errors.csv'}")
    flat = pd.DataFrame([{k: v for k, v in r.items() if k not in ("matches", "gt_counts", "params")} for r in chosen])
    flat = flat.sort_values(["artifact", "level", "frame_id"], kind="stable")
    flat.to_csv(out / "frames.csv", index=False, float_format="%.6g")
    rows, trends, summary = [], {}, []
    for artifact in artifacts:
        for level in levels:
            group = [r for r in chosen if r["artifact"] == artifact and r["level"] == level]
            if not group:
                continue
            dqi = np.array([r["dqi"] for r in group])
            predicted = [r["predicted_dqi"] for r in group if r["predicted_dqi"] is not None]
            rows.append({"artifact": artifact, "level": level, "n": len(group), "dqi_mean": dqi.mean(),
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
                        "measured": measured, "paper": expected, "agrees": agrees})
    pd.DataFrame(rows).to_csv(out / "levels.csv", index=False, float_format="%.6g")
    pd.DataFrame(summary).to_csv(out / "summary.csv", index=False, float_format="%.6g")
    if trends:
        plots.artifact_trends(trends, out / "artifact_trends.png", title=f"DQI under synthetic artifacts "
                                                                         f"({len(frame_ids)} frames)")
    settings = json.loads((out / "settings.json").read_text()) if (out / "settings.json").is_file() else {}
    write_study_json(out, "artifacts", {**settings, "artifacts": list(artifacts), "levels": list(levels),
                                        "frames": len(frame_ids)},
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
                   ray_address: str | None = None) -> Path:
    """`dqi artifacts` as a function: the study of the dataset spec `dataset` in `out`; returns `levels.csv`.

    Args:
        detector, preset: the detector spec and its threshold preset; device: its device ("auto": a GPU
            when the detector's runtime sees one).
        artifacts: names, a list or comma-separated; levels: "start:stop:step" or a comma list (`parse_levels`).
        run: a trained model (run folder or .onnx) whose predicted DQI is added.
        frames, split: a file of frame ids (`read_frame_ids`); limit: only the first N of the frames.
        restart: drop the journal of an earlier study in `out` and start over.
        backend, workers, ray_address: as in `dqi._util.parallel.map_blocks` (workers None: this process).
    """
    from dqi.datasets import open_dataset
    from dqi.detectors import DetectorRecipe, for_workers, resolve_device
    from dqi.inference.runtime import PredictorRecipe

    if limit is not None and limit < 1:
        raise ConfigError(f"--limit must be at least 1, got {limit}")
    if batch_size < 1:
        raise ConfigError(f"--batch-size must be at least 1, got {batch_size}")
    names = split_names(artifacts) if isinstance(artifacts, str) else list(artifacts)
    for name in names:
        artifact_registry.get_artifact(name)
    parsed_levels = parse_levels(levels)
    opened = open_dataset(dataset)
    recipe = DetectorRecipe(detector, device=resolve_device(detector, device), preset=preset, dataset=dataset)
    _, recipe, ray_options = for_workers(recipe, backend, workers)
    # one thread per worker (as dqi predict): the workers, not onnxruntime, share out the cores
    threads = 1 if runs_elsewhere(backend, workers) else None
    predictor = PredictorRecipe(str(run), threads=threads) if run else None
    if predictor is not None:
        per_process(predictor)  # a bad model file fails here, before any work is given out
    if restart:
        for name in (_JOURNAL, "settings.json"):
            (Path(out) / name).unlink(missing_ok=True)
    frame_ids = read_frame_ids(frames, split) if frames else None
    settings = {"dataset": dataset, "detector": detector, "preset": preset, "model": run}
    return run_artifact_study(opened, recipe, out, artifacts=names, levels=parsed_levels, frame_ids=frame_ids,
                              limit=limit, predictor=predictor, seed=seed, batch_size=batch_size, settings=settings,
                              backend=backend, workers=workers, ray_address=ray_address, ray_options=ray_options)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataset(parser)
    parser.add_argument("--detector", metavar="SPEC", default="default", help="detector spec (docs/detectors.md)")
    parser.add_argument("--preset", metavar="NAME", help="detector thresholds preset (yolov4, dino)")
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
    add_restart(parser)
    add_backend_arguments(parser, block_size=False,
                          workers_help="processes; auto: 1 (this process, whose detector uses every core), with "
                                       "--backend ray every CPU of the cluster")
    deprecated(parser, "--artifact", "--artifacts")
    deprecated(parser, "--model", "--run")


def run(args: argparse.Namespace) -> int:
    check_backend_arguments(args)
    path = artifact_study(args.dataset, args.out, detector=args.detector, preset=args.preset,
                          artifacts=args.artifacts, levels=args.levels, run=args.run, frames=args.frames,
                          split=args.split, limit=args.limit, seed=args.seed, batch_size=args.batch_size,
                          device=args.device, restart=args.restart, backend=args.backend, workers=args.workers,
                          ray_address=args.ray_address)
    import pandas as pd

    print(pd.read_csv(path.parent / "summary.csv").to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print(f"artifacts: {path.parent}")
    return 0
