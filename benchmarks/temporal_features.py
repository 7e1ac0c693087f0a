"""What time adds to flagging the detector's failing frames: the temporal features (dqi.monitor.temporal) on drives.

Every flag of the benchmark so far reads one frame's final boxes. Here the frames come in order: drives of `dqi
synth --drive` (10 frames/s, KITTI tracking layout), detected by `default-fast` and labelled (per-frame F1). Per
frame and causally: the mean score (`confidence`), the detection summary (dqi.inference.features) and the
temporal features of ByteTrack over the boxes (`TEMPORAL_FEATURES`). Two heads are fitted on the validation
drives: least squares to F1 (as `dqi train --model detection-summary --target f1`) and a logistic regression of
failing (F1 < 0.5, standardized features, scikit-learn); both score the test drives. Rows: confidence (the mean
score itself), detection summary, temporal alone, detection summary + temporal. Each gets the AUROC of the
failing frames with its 95 % bootstrap interval and the paired differences against confidence and against the
detection summary of the same head (`dqi.monitor.flagging.flag_summary` / `auroc_gain`, what `dqi assess`'s
scoring uses), on all test frames, on the clean drives' and on those of the drives with failure episodes.

The frames of a drive are not independent: a bootstrap over frames is narrower than it should be. Every interval
is therefore also given over resamplings of whole test drives (`dqi.experiments.drives.drive_bootstrap`, what
`dqi assess --drives` reports), and per_drive.csv gives each test drive's own AUROC of detection summary +
temporal and of the summary alone (results.md: how many drives the difference favours).

    .venv/bin/python benchmarks/temporal_features.py --val kitti-tracking:/work/runs/drives/val \
        --val-detections V.json --val-labels V.parquet --test kitti-tracking:/work/runs/drives/test \
        --test-detections T.json --test-labels T.parquet [--commands /work/runs/drives/commands.txt]

Writes OUT (benchmarks/results/temporal_features): results.csv / results.md (the table), features.csv (each
feature alone: its test AUROC, oriented by the sign of its correlation with F1 on validation, and its least-squares
coefficient in summary + temporal), per_drive.csv, coefficients.json (both heads of every row) and manifest.json
(inputs with their sha256, the commands that made them, the code commit). The per-frame features of each set are
cached in OUT/data/SET.features.parquet with the signature of their inputs: a rerun (or one after a kill) reads
them again instead of tracking every drive anew.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from dqi.errors import DataError
from dqi.experiments.drives import drive_bootstrap
from dqi.experiments.settings import FAILING
from dqi.inference.features import DETECTION_SUMMARY, detection_summary
from dqi.monitor.flagging import auroc_gain, flag_metrics, flag_summary
from dqi.monitor.operating_points import parse_condition
from dqi.monitor.temporal import TEMPORAL_FEATURES, TemporalConfig, TemporalFeatures
from dqi.types import Boxes

OUT = Path(__file__).resolve().parent / "results" / "temporal_features"
SUMMARY = ("mean_score", *DETECTION_SUMMARY)
TEMPORAL = tuple(TEMPORAL_FEATURES)
ROWS = {"confidence": ("mean_score",), "detection summary": SUMMARY, "temporal": TEMPORAL,
        "detection summary + temporal": (*SUMMARY, *TEMPORAL)}
HEADS = ("least squares", "logistic")
SUBSETS = ("all", "clean drives", "drives with episodes")


@dataclass
class Drive:
    """One drive's frames in order."""

    name: str
    frame_ids: list[str]
    boxes: list[Boxes]
    width: int
    height: int
    f1: np.ndarray
    clean: bool
    fps: float


def load_drives(spec: str, detections: Path, labels: Path) -> list[Drive]:
    """The drives of a `kitti-tracking:DIR` world (`iter_drives`: frames in time order) with their detections and
    per-frame F1; a drive is clean when the schedule gives it no failure episode."""
    from dqi.datasets import open_dataset, read_detections
    from dqi.datasets.kitti_tracking import iter_drives
    from dqi.quality.labels import read_labels, target_values

    dataset = open_dataset(spec)
    boxes = read_detections(detections, dataset)
    table = read_labels(labels, required=("frame_id", "f1"))
    f1 = pd.Series(target_values(table, "f1", labels), index=table["frame_id"].astype(str))
    drives = []
    for drive in iter_drives(dataset):
        ids = [frame.frame_id for frame in drive.frames]
        if [int(frame.attributes["frame"]) for frame in drive.frames] != list(range(len(ids))):
            raise DataError(f"drive {drive.sequence} of {spec} does not have frames 0..{len(ids) - 1}")
        missing = [i for i in ids if i not in f1.index]
        if missing:
            raise DataError(f"{len(missing)} frames of drive {drive.sequence} have no label (first {missing[0]})",
                            labels)
        first = drive.frames[0]
        drives.append(Drive(drive.sequence, ids, [boxes[i] for i in ids], first.width, first.height,
                            f1.loc[ids].to_numpy(np.float64), not drive.episodes, drive.fps))
    return drives


def frame_table(drives: list[Drive], config: TemporalConfig) -> pd.DataFrame:
    """One row per frame: drive, frame, clean, f1, mean_score, the detection summary and the temporal features."""
    parts = []
    for number, drive in enumerate(drives):
        start = time.perf_counter()
        temporal = TemporalFeatures(config)
        rows = []
        for index, boxes in enumerate(drive.boxes):
            values = {"mean_score": float(np.mean(boxes.scores)) if len(boxes) else 0.0,
                      **detection_summary(boxes, drive.height)}
            temporal.update(boxes, drive.width, drive.height, index / drive.fps)
            rows.append({**values, **temporal.last})
        part = pd.DataFrame(rows)
        part.insert(0, "f1", drive.f1)
        part.insert(0, "clean", drive.clean)
        part.insert(0, "frame", range(len(drive.boxes)))
        part.insert(0, "drive", drive.name)
        parts.append(part)
        print(f"[temporal] drive {drive.name} ({number + 1}/{len(drives)}): {len(part)} frames in "
              f"{time.perf_counter() - start:.1f} s", flush=True)
    return pd.concat(parts, ignore_index=True)


def cached_table(name: str, spec: str, detections: Path, labels: Path, config: TemporalConfig, out: Path
                 ) -> pd.DataFrame:
    """The frame table of a set, from OUT/data when its inputs have not changed since it was written."""
    from dqi._util.files import atomic_path, write_atomic

    signature = {"spec": spec, "config": asdict(config)}
    for key, path in (("detections", detections), ("labels", labels)):
        stat = path.stat()
        signature[key] = {"path": str(path.resolve()), "bytes": stat.st_size, "mtime_ns": stat.st_mtime_ns}
    data, stamp = out / "data" / f"{name}.features.parquet", out / "data" / f"{name}.signature.json"
    if data.is_file() and stamp.is_file() and json.loads(stamp.read_text(encoding="utf-8")) == signature:
        print(f"[temporal] {name}: features read from {data}", flush=True)
        return pd.read_parquet(data)
    table = frame_table(load_drives(spec, detections, labels), config)
    data.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(data, suffix=".parquet") as tmp:
        table.to_parquet(tmp, index=False)
    write_atomic(stamp, json.dumps(signature, indent=2) + "\n")
    return table


def fit_heads(val: pd.DataFrame, failing_val: np.ndarray) -> dict[tuple[str, str], dict]:
    """Per (head, row): the fitted model as plain numbers (least squares: coef, intercept; logistic: the
    standardization and the weights), for `predict`."""
    from sklearn.linear_model import LogisticRegression

    from dqi.inference.linear import least_squares

    models = {}
    target = val["f1"].to_numpy(np.float64)
    for row, columns in ROWS.items():
        x = val[list(columns)].to_numpy(np.float64)
        if row == "confidence":  # the mean score itself, unfitted: the flag to beat
            models[("least squares", row)] = models[("logistic", row)] = {"columns": columns, "raw": True}
            continue
        coef, intercept = least_squares(x, target)
        models[("least squares", row)] = {"columns": columns, "coef": list(coef), "intercept": intercept}
        mean, scale = x.mean(axis=0), x.std(axis=0)
        scale = np.where(scale > 0, scale, 1.0)
        logistic = LogisticRegression(C=1.0, max_iter=5000).fit((x - mean) / scale, failing_val)
        models[("logistic", row)] = {"columns": columns, "mean": mean.tolist(), "scale": scale.tolist(),
                                     "coef": logistic.coef_[0].tolist(), "intercept": float(logistic.intercept_[0])}
    return models


def predict(model: dict, table: pd.DataFrame) -> np.ndarray:
    """(N,) scores, higher = better frame: predicted F1, or minus the logit of failing."""
    x = table[list(model["columns"])].to_numpy(np.float64)
    if model.get("raw"):
        return x[:, 0]
    if "scale" in model:
        return -((x - np.asarray(model["mean"])) / np.asarray(model["scale"]) @ np.asarray(model["coef"])
                 + model["intercept"])
    return x @ np.asarray(model["coef"]) + model["intercept"]


def subset(table: pd.DataFrame, name: str) -> np.ndarray:
    clean = table["clean"].to_numpy(bool)
    return {"all": np.ones(len(table), bool), "clean drives": clean, "drives with episodes": ~clean}[name]


def score(test: pd.DataFrame, models: dict, failing: np.ndarray, resamples: int, seed: int) -> pd.DataFrame:
    rows = []
    for head in HEADS:
        scores = {row: predict(models[(head, row)], test) for row in ROWS}
        for name in SUBSETS:
            keep = subset(test, name)
            bad = failing[keep]
            if not bad.any() or bad.all():
                print(f"[temporal] {head}, {name}: {int(bad.sum())} failing of {int(keep.sum())}: no ROC", flush=True)
                continue
            frames = pd.DataFrame({"drive": test["drive"].to_numpy()[keep], "f1": test["f1"].to_numpy()[keep],
                                   **{row: scores[row][keep] for row in ROWS}})
            for row in ROWS:
                summary = flag_summary(scores[row][keep], bad, resamples=resamples, seed=seed)
                drives = drive_bootstrap(frames, row, resamples=resamples, seed=seed)
                out = {"head": head, "row": row, "subset": name, "drives": int(frames["drive"].nunique()),
                       "n": int(keep.sum()), "n_failing": int(bad.sum()), "auroc": summary["auroc"],
                       "auroc_lo": summary["auroc_lo"], "auroc_hi": summary["auroc_hi"],
                       "auroc_drives_lo": drives["auroc_lo"], "auroc_drives_hi": drives["auroc_hi"]}
                for against, key in (("confidence", "confidence"), ("detection summary", "summary")):
                    if row == against:
                        out |= {f"gain_{key}{end}": np.nan for end in ("", "_lo", "_hi", "_drives_lo", "_drives_hi")}
                        continue
                    gain = auroc_gain(scores[row][keep], scores[against][keep], bad, resamples=resamples, seed=seed)
                    by_drive = drive_bootstrap(frames, row, against, resamples=resamples, seed=seed)
                    out |= {f"gain_{key}": gain["auroc_gain"], f"gain_{key}_lo": gain["auroc_gain_lo"],
                            f"gain_{key}_hi": gain["auroc_gain_hi"], f"gain_{key}_drives_lo": by_drive["auroc_gain_lo"],
                            f"gain_{key}_drives_hi": by_drive["auroc_gain_hi"]}
                rows.append(out)
                print(f"[temporal] {head:13s} {name:20s} {row:28s} AUROC {out['auroc']:.3f}", flush=True)
    return pd.DataFrame(rows)


def drive_column(head: str, row: str) -> str:
    """per_drive.csv's column of a head's row: ls_detection_summary_plus_temporal, logistic_confidence, ..."""
    prefix = "ls" if head == "least squares" else "logistic"
    return f"{prefix}_{row.replace(' + ', '_plus_').replace(' ', '_')}"


def per_drive(test: pd.DataFrame, models: dict, failing: np.ndarray) -> pd.DataFrame:
    rows = []
    for drive, index in test.groupby("drive").indices.items():
        bad = failing[index]
        row = {"drive": drive, "clean": bool(test["clean"].iloc[index[0]]), "frames": len(index),
               "failing": int(bad.sum())}
        if bad.any() and not bad.all():
            part = test.iloc[index]
            for head in HEADS:
                for name in ("confidence", "detection summary", "detection summary + temporal"):
                    row[drive_column(head, name)] = flag_metrics(predict(models[(head, name)], part), bad)["auroc"]
        rows.append(row)
    return pd.DataFrame(rows)


def feature_table(val: pd.DataFrame, test: pd.DataFrame, models: dict, failing: np.ndarray) -> pd.DataFrame:
    """Each temporal feature alone on the test frames, oriented on validation, and its weight in the joint fit."""
    from dqi.metrics import spearman

    joint = models[("least squares", "detection summary + temporal")]
    weights = dict(zip(joint["columns"], joint["coef"]))
    rows = []
    for name in (*TEMPORAL, "mean_score"):
        values = val[name].to_numpy(np.float64)
        rho = spearman(values, val["f1"].to_numpy(np.float64)) if values.std() > 0 else 0.0
        sign = 1.0 if rho >= 0 else -1.0
        auroc = flag_metrics(sign * test[name].to_numpy(np.float64), failing)["auroc"]
        rows.append({"feature": name, "definition": TEMPORAL_FEATURES.get(name, "mean detection score"),
                     "val_srcc_f1": rho, "test_auroc_oriented": auroc, "ls_coef_joint": weights[name],
                     "test_mean_failing": float(test.loc[failing, name].mean()),
                     "test_mean_passing": float(test.loc[~failing, name].mean())})
    return pd.DataFrame(rows)


def markdown(results: pd.DataFrame, drives: pd.DataFrame, sizes: dict) -> str:
    def cell(r, key: str, signed: bool = True) -> str:
        value = r[key]
        if value != value:
            return ""
        form = "+.3f" if signed else ".3f"
        return (f"{value:{form}} [{r[key + '_lo']:{form}}, {r[key + '_hi']:{form}}] "
                f"[{r[key + '_drives_lo']:{form}}, {r[key + '_drives_hi']:{form}}]")

    lines = [f"Validation: {sizes['val_drives']} drives, {sizes['val_frames']} frames ({sizes['val_failing']} "
             f"failing); test: {sizes['test_drives']} drives, {sizes['test_frames']} frames ({sizes['test_failing']} "
             f"failing, {FAILING}). Each cell: the value, its 95 % percentile bootstrap interval over test frames "
             "(paired for the differences), then over whole test drives (frames of a drive are correlated; "
             "dqi.experiments.drives.drive_bootstrap).", "",
             "| head | frames | row | drives | n | failing | AUROC [frames] [drives] | - confidence | "
             "- detection summary |", "|---|---|---|---|---|---|---|---|---|"]
    for r in results.to_dict("records"):
        lines.append(f"| {r['head']} | {r['subset']} | {r['row']} | {r['drives']} | {r['n']} | {r['n_failing']} | "
                     f"{cell(r, 'auroc', signed=False)} | {cell(r, 'gain_confidence')} | {cell(r, 'gain_summary')} |")
    for head in HEADS:
        a, b = drive_column(head, "detection summary + temporal"), drive_column(head, "detection summary")
        if a in drives:
            both = drives.dropna(subset=[a, b])
            lines += ["", f"Per test drive ({head}): summary + temporal ahead of the summary alone on "
                      f"{int((both[a] > both[b]).sum())} of {len(both)} drives with failing and passing frames "
                      f"(median difference {float((both[a] - both[b]).median()):+.3f})."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for name in ("val", "test"):
        parser.add_argument(f"--{name}", required=True, help="kitti-tracking:DIR of the drives")
        parser.add_argument(f"--{name}-detections", type=Path, required=True, help="their default-fast detections")
        parser.add_argument(f"--{name}-labels", type=Path, required=True, help="their labels (per-frame f1)")
    parser.add_argument("--commands", type=Path, help="the commands that made the drives, copied to the manifest")
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--resamples", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    from dqi._util.files import file_sha256, write_atomic, write_csv
    from dqi.experiments.keep import code_commit

    config = TemporalConfig()
    args.out.mkdir(parents=True, exist_ok=True)
    val = cached_table("val", args.val, args.val_detections, args.val_labels, config, args.out)
    test = cached_table("test", args.test, args.test_detections, args.test_labels, config, args.out)
    failing_rule = parse_condition(FAILING)
    failing_val = failing_rule.apply(val["f1"].to_numpy(np.float64))
    failing = failing_rule.apply(test["f1"].to_numpy(np.float64))
    models = fit_heads(val, failing_val)
    results = score(test, models, failing, args.resamples, args.seed)
    drives = per_drive(test, models, failing)
    features = feature_table(val, test, models, failing)
    sizes = {"val_drives": int(val["drive"].nunique()), "val_frames": len(val), "val_failing": int(failing_val.sum()),
             "test_drives": int(test["drive"].nunique()), "test_frames": len(test), "test_failing": int(failing.sum())}
    write_csv(args.out / "results.csv", results, float_format="%.4f")
    write_csv(args.out / "per_drive.csv", drives, float_format="%.4f")
    write_csv(args.out / "features.csv", features, float_format="%.4f")
    text = markdown(results, drives, sizes)
    write_atomic(args.out / "results.md", text)
    write_atomic(args.out / "coefficients.json", json.dumps(
        {f"{head} / {row}": model for (head, row), model in models.items()}, indent=2, default=list) + "\n")
    inputs = {}
    for name in ("val", "test"):
        for kind in ("detections", "labels"):
            path = getattr(args, f"{name}_{kind}")
            inputs[f"{name}_{kind}"] = {"path": str(path), "sha256": file_sha256(path)}
        inputs[name] = getattr(args, name)
    commands = args.commands.read_text(encoding="utf-8").splitlines() if args.commands else []
    this = "python benchmarks/temporal_features.py " + " ".join(sys.argv[1:] if argv is None else argv)
    manifest = {"benchmark": "benchmarks/temporal_features.py", "date": datetime.date.today().isoformat(),
                "code_commit": code_commit(), "failing": FAILING, "temporal_config": asdict(config),
                "sizes": sizes, "inputs": inputs, "resamples": args.resamples, "seed": args.seed,
                "commands": [*commands, this]}
    write_atomic(args.out / "manifest.json", json.dumps(manifest, indent=2) + "\n")
    print(text)
    print(features.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
