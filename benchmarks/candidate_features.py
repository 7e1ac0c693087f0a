"""What the detector's pre-NMS candidates add to the flag of failing frames, paired (issue 39 item 3).

On the self-assessment world detected by default-fast (`dqi assess --detector default-fast`, the run of
benchmarks/results/shipped_flagger/), with each frame's candidate statistics from the same detector pass
(`dqi detect --candidates`, `dqi.detectors.candidates`, score >= 0.05 as the world's raw detections):
fit on the 2000 training frames, score the three test sets of 500 (clean, degraded, unseen artifacts).

Feature sets (per frame):
- `confidence`: the mean score of the preset's boxes (score >= 0.4), the baseline of `dqi assess`;
- `summary`: the detection summary of those boxes (`dqi.inference.linear.CLOSED_FORM["detection-summary"]`),
  what the shipped flagger reads;
- `summary_raw`: the same summary of the boxes down to 0.05 (what the candidates see, less NMS's losers);
- `candidates`: the 76 candidate statistics alone; `summary+candidates`, `summary_raw+candidates`.
Heads: `ls` least squares to F1 (as `dqi train --model detection-summary` fits), `logistic` a logistic
regression of failing (F1 < 0.5) on standardised features (sklearn, C = 1), `hgb` sklearn's
HistGradientBoostingRegressor to F1 (200 trees, learning rate 0.05, 15 leaves, seeded).

Scored as `dqi assess` scores (`dqi.monitor.flagging`): AUROC of the failing frames with its 95 % bootstrap
interval, and the paired difference (same resampled frames for both, `auroc_gain`, 1000 resamples, seed 0)
against `confidence` (ls), against `summary` (ls: the shipped flagger's fit) and against the summary the row
adds to under the same head. 18 rows x 3 test sets: an interval that just clears zero in one cell of many
is weak evidence.

Writes OUT/results.csv, OUT/results.md and OUT/manifest.json (inputs' sha256, the boxes checked equal to the
world's own raw detections, the load average). About 2 CPU-minutes.

Usage: python benchmarks/candidate_features.py [--world /work/runs/sa_fast] [--candidates /work/runs/candidates]
       [--out benchmarks/results/candidate_features] [--resamples 1000] [--seed 0]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd

SETS = {"train": "train", "clean": "test_clean", "degraded": "test_degraded", "unseen": "test_unseen"}
TESTS = ("clean", "degraded", "unseen")
HEADS = ("ls", "logistic", "hgb")
FEATURE_SETS = ("confidence", "summary", "summary_raw", "candidates", "summary+candidates", "summary_raw+candidates")
PRESET_SCORE = 0.4  # the yolov4 preset's threshold: the boxes `dqi assess` keeps from the 0.05 run
FAILING_F1 = 0.5


def frame_table(world: Path, candidates: Path, name: str) -> pd.DataFrame:
    """One split's frames: f1, failing, and every feature (summary columns of both box sets, candidates)."""
    from dqi.datasets import open_dataset
    from dqi.datasets.detections import read_detections
    from dqi.detectors.command import read_candidates
    from dqi.inference.features import compute_features
    from dqi.inference.linear import CLOSED_FORM
    from dqi.quality.labels import read_labels

    labels = read_labels(world / "data" / f"{name}.labels.parquet", required=("frame_id", "f1")).set_index("frame_id")
    dataset = open_dataset(f"kitti:{world / 'world' / SETS[name]}")
    raw = read_detections(candidates / f"{name}.raw.detections.json", dataset)
    heights = {frame.frame_id: frame.height for frame in dataset.frames}
    summary = list(CLOSED_FORM["detection-summary"])
    rows = {}
    for frame_id in labels.index:
        boxes = raw[frame_id]
        kept = boxes.scores >= PRESET_SCORE
        preset = type(boxes)(boxes.xyxy[kept], boxes.scores[kept], tuple(np.array(boxes.labels, object)[kept]))
        height = heights[frame_id] or 188
        rows[frame_id] = np.r_[compute_features(summary, None, preset, height=height),
                               compute_features(summary, None, boxes, height=height)]
    table = pd.DataFrame.from_dict(rows, orient="index", columns=summary + [f"raw_{n}" for n in summary])
    table = table.join(read_candidates(candidates / f"{name}.candidates.csv"), how="left")
    if table.isna().any().any():
        raise SystemExit(f"{name}: frames without candidate statistics")
    table["f1"] = labels["f1"].astype(np.float64)
    table["failing"] = table["f1"] < FAILING_F1
    return table


def columns(feature_set: str) -> list[str]:
    from dqi.detectors.candidates import CANDIDATE_STATISTICS
    from dqi.inference.linear import CLOSED_FORM

    summary = list(CLOSED_FORM["detection-summary"])
    parts = {"confidence": ["mean_score"], "summary": summary, "summary_raw": [f"raw_{n}" for n in summary],
             "candidates": list(CANDIDATE_STATISTICS)}
    return [name for part in feature_set.split("+") for name in parts[part]]


def fit_predict(head: str, train: pd.DataFrame, tests: dict[str, pd.DataFrame], names: list[str], seed: int) \
        -> dict[str, np.ndarray]:
    """Each test set's scores (higher = better frame) of `head` fitted on `train`'s `names`."""
    x = train[names].to_numpy(np.float64)
    if head == "ls":
        from dqi.inference.linear import least_squares

        coef, intercept = least_squares(x, train["f1"].to_numpy())
        return {k: t[names].to_numpy(np.float64) @ np.asarray(coef) + intercept for k, t in tests.items()}
    if head == "logistic":
        from sklearn.linear_model import LogisticRegression
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler

        model = make_pipeline(StandardScaler(), LogisticRegression(C=1.0, max_iter=5000))
        model.fit(x, train["failing"].to_numpy())
        return {k: 1.0 - model.predict_proba(t[names].to_numpy(np.float64))[:, 1] for k, t in tests.items()}
    from sklearn.ensemble import HistGradientBoostingRegressor

    model = HistGradientBoostingRegressor(max_iter=200, learning_rate=0.05, max_leaf_nodes=15, early_stopping=False,
                                          random_state=seed)
    model.fit(x, train["f1"].to_numpy())
    return {k: model.predict(t[names].to_numpy(np.float64)) for k, t in tests.items()}


def references(feature_set: str, head: str) -> list[tuple[str, str]]:
    """(feature set, head) pairs a row is differenced against: confidence and the shipped summary fit, and
    what it adds to under its own head."""
    pairs = [("confidence", "ls"), ("summary", "ls")]
    if "+" in feature_set:
        pairs.append((feature_set.split("+")[0], head))
    return [pair for pair in dict.fromkeys(pairs) if pair != (feature_set, head)]


def score_rows(scores: dict, tests: dict, n_features, resamples: int, seed: int, tag: str) -> list[dict]:
    """The results rows: per (feature set, head) of `scores` and test set, the AUROC [interval] of its scores
    and the paired differences from its `references`; `n_features(fs)` its column count; progress as [tag]."""
    from dqi.monitor.flagging import assess, auroc_gain

    rows = []
    for (fs, head), by_set in scores.items():
        for test in TESTS:
            table = tests[test]
            f1, bad = table["f1"].to_numpy(), table["failing"].to_numpy()
            scored = assess(by_set[test], f1, f1, {"f1": bad}, resamples=resamples, seed=seed)
            row = {"features": fs, "head": head, "test_set": test, "n": len(table), "n_failing": int(bad.sum()),
                   "n_features": n_features(fs), "auroc": scored["auroc"], "auroc_lo": scored["auroc_lo"],
                   "auroc_hi": scored["auroc_hi"], "srcc_f1": scored["srcc_f1"]}
            for ref_fs, ref_head in references(fs, head):
                gain = auroc_gain(by_set[test], scores[(ref_fs, ref_head)][test], bad, resamples=resamples,
                                  seed=seed)
                key = f"minus_{ref_fs}_{ref_head}" if (ref_fs, ref_head) in (("confidence", "ls"), ("summary", "ls")) \
                    else "minus_base_same_head"
                row |= {key: gain["auroc_gain"], f"{key}_lo": gain["auroc_gain_lo"], f"{key}_hi": gain["auroc_gain_hi"]}
            rows.append(row)
        print(f"[{tag}] {fs} / {head}: " + ", ".join(f"{r['test_set']} {r['auroc']:.3f}" for r in rows[-3:]),
              flush=True)
    return rows


def main() -> None:
    from dqi._util.files import file_sha256, write_atomic, write_csv
    from dqi.detectors.default.runtime import DEFAULT_ONNX

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--world", type=Path, default=Path("/work/runs/sa_fast"))
    parser.add_argument("--candidates", type=Path, default=Path("/work/runs/candidates"))
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/candidate_features"))
    parser.add_argument("--resamples", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    load = [os.getloadavg()[0]]

    same_boxes = {name: file_sha256(args.candidates / f"{name}.raw.detections.json")
                  == file_sha256(args.world / "data" / f"{name}.raw.detections.json") for name in SETS}
    tables = {name: frame_table(args.world, args.candidates, name) for name in SETS}
    tests = {name: tables[name] for name in TESTS}
    scores = {(fs, head): fit_predict(head, tables["train"], tests, columns(fs), args.seed)
              for fs in FEATURE_SETS for head in HEADS}
    load.append(os.getloadavg()[0])

    rows = score_rows(scores, tests, lambda fs: len(columns(fs)), args.resamples, args.seed, "candidates")
    results = pd.DataFrame(rows)
    load.append(os.getloadavg()[0])
    text = markdown(results)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    write_csv(args.out / "results.csv", results, float_format="%.6f")
    write_atomic(args.out / "results.md", text + "\n")
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--", "src", "benchmarks/candidate_features.py"],
                           capture_output=True, text=True).stdout.strip()
    manifest = {
        "benchmark": "benchmarks/candidate_features.py",
        "date": datetime.date.today().isoformat(), "code_commit": commit + ("+changes" if dirty else ""),
        "world": str(args.world), "candidates": str(args.candidates), "detector": "default-fast",
        "detector_sha256": file_sha256(DEFAULT_ONNX),
        "detector_score_threshold": 0.05, "preset_score": PRESET_SCORE, "failing": f"f1<{FAILING_F1:g}",
        "frames": {name: len(table) for name, table in tables.items()},
        "failing_frames": {name: int(table["failing"].sum()) for name, table in tables.items()},
        "boxes_identical_to_world_raw_detections": same_boxes,
        "inputs_sha256": {f"{name}.candidates.csv": file_sha256(args.candidates / f"{name}.candidates.csv")
                          for name in SETS},
        "resamples": args.resamples, "seed": args.seed, "load_average_1min": load, "cpus": os.cpu_count(),
        "commands": [f"nice -n 10 dqi detect --dataset kitti:{args.world}/world/{folder} --out "
                     f"{args.candidates}/{name}.raw.detections.json --detector default-fast --batch-size 8 --preset "
                     f"yolov4 --score-threshold 0.05 --device cpu --backend local --candidates "
                     f"{args.candidates}/{name}.candidates.csv" for name, folder in SETS.items()]
                    + [f"python benchmarks/candidate_features.py --world {args.world} --candidates {args.candidates} "
                       f"--out {args.out} --resamples {args.resamples} --seed {args.seed}"],
    }
    write_atomic(args.out / "manifest.json", json.dumps(manifest, indent=2) + "\n")


def markdown(results: pd.DataFrame) -> str:
    def cell(row, key: str) -> str:
        if f"{key}_lo" not in row or row[key] != row[key]:
            return ""
        return f"{row[key]:+.3f} [{row[f'{key}_lo']:+.3f}, {row[f'{key}_hi']:+.3f}]"

    lines = ["| features | head | test set | failing | AUROC [95% CI] | - confidence (ls) | - summary (ls) | "
             "- its base, same head |", "|---|---|---|---|---|---|---|---|"]
    for row in results.to_dict("records"):
        lines.append(f"| {row['features']} | {row['head']} | {row['test_set']} | {row['n_failing']}/{row['n']} | "
                     f"{row['auroc']:.3f} [{row['auroc_lo']:.3f}, {row['auroc_hi']:.3f}] | "
                     f"{cell(row, 'minus_confidence_ls')} | {cell(row, 'minus_summary_ls')} | "
                     f"{cell(row, 'minus_base_same_head')} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
