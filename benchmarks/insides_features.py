"""What the detector's insides add to the flag of failing frames, paired (issue 39 item 3).

On the self-assessment world detected by default-fast (the world of benchmarks/candidate_features.py), each
frame's pooled activations from the same detector pass as its boxes (`DefaultOnnxDetector.detect_insides`,
`dqi.detectors.insides`, score threshold 0.05 as the world's raw detections, boxes pooled under: those >= 0.4,
the preset's): fit on the training frames, score the three test sets of 500 (clean, degraded, unseen).

Stage 1, `--extract` (long: about 0.3 s a frame on the loaded 2-core VM; run under `nice -n 10`): the
families of `dqi.detectors.insides.FAMILIES` per frame into INSIDES/<split>/<chunk>.npz, 250 frames a
chunk, resumable (a finished chunk is kept), with the chunk's boxes; stage 2 checks them byte for byte
against the world's raw detections (its `dqi detect` journal).

Stage 2 (the default): feature sets per frame:
- `confidence`, `summary`: as benchmarks/candidate_features.py (the mean score and the detection summary of
  the preset's boxes, score >= 0.4);
- each family alone, and `all` (every family at once: several layers, all three poolings), each reduced
  before the heads (standardised on the training frames, then PCA fitted on them to `--components`
  components; `head` has 71 columns and is only standardised); and each with the summary (`summary+FAMILY`).
Heads: `ls` least squares to F1, `logistic` logistic regression of failing on standardised features,
`hgb` gradient boosting to F1 (as the candidates' benchmark: `candidate_features.fit_predict`).
Scored as `dqi assess` scores: AUROC with its 95 % bootstrap interval, the paired difference (`auroc_gain`,
1000 resamples, seed 0) against confidence (ls), against the summary (ls) and against the summary under the
same head. Writes OUT/results.csv, OUT/results.md and OUT/manifest.json.

Usage: python benchmarks/insides_features.py --extract [--world /work/runs/sa_fast] [--insides /work/runs/insides]
                                             [--splits clean,degraded,unseen,train] [--train-frames N]
       python benchmarks/insides_features.py [--components 16] [--out benchmarks/results/insides_features]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
import candidate_features  # noqa: E402
from candidate_features import FAILING_F1, HEADS, PRESET_SCORE, SETS, TESTS  # noqa: E402

CHUNK = 250
BATCH = 8
DETECT_SCORE = 0.05  # the world's raw detections
FAMILY_NAMES = ("head", "backbone_global", "backbone_regions", "backbone_boxes", "fpn_global", "fpn_regions",
                "fpn_boxes", "all")
FEATURE_SETS = ("confidence", "summary", *FAMILY_NAMES, *(f"summary+{family}" for family in FAMILY_NAMES))


def _journal_boxes(path: Path) -> dict[str, tuple[bytes, bytes, tuple]]:
    """frame id -> (xyxy, scores as float32 bytes, labels) as the world's `dqi detect` journal recorded them
    (float32 -> float64 -> JSON is exact); the last record of a frame wins, as `dqi detect` reads it."""
    boxes = {}
    with open(path) as handle:
        next(handle)  # the header
        for line in handle:
            record = json.loads(line)
            if "error" in record:
                boxes.pop(record["frame_id"], None)
                continue
            boxes[record["frame_id"]] = (np.array(record["xyxy"], np.float32).reshape(-1, 4).tobytes(),
                                         np.array(record["scores"], np.float32).tobytes(), tuple(record["labels"]))
    return boxes


def extract(world: Path, insides: Path, name: str, train_frames: int | None, threads: int | None) -> None:
    """One split's families into INSIDES/<name>/<chunk>.npz, with the chunk's boxes (checked against the
    world's raw detections in stage 2); a chunk already written is kept."""
    from dqi._util.files import atomic_path
    from dqi._util.images import read_bgr
    from dqi.datasets import open_dataset
    from dqi.detectors.default.runtime import DEFAULT_ONNX, DefaultOnnxDetector

    frames = open_dataset(f"kitti:{world / 'world' / SETS[name]}").frames
    if name == "train" and train_frames:
        frames = frames[:train_frames]
    detector = DefaultOnnxDetector(DEFAULT_ONNX, score_threshold=DETECT_SCORE, threads=threads)
    folder = insides / name
    folder.mkdir(parents=True, exist_ok=True)
    for first in range(0, len(frames), CHUNK):
        path = folder / f"{first // CHUNK:04d}.npz"
        if path.exists():
            continue
        chunk = frames[first:first + CHUNK]
        began = time.perf_counter()
        families: dict[str, list[np.ndarray]] = {}
        found = []
        for start in range(0, len(chunk), BATCH):
            batch = chunk[start:start + BATCH]
            images = [read_bgr(frame.image_path) for frame in batch]
            for boxes, values in detector.detect_insides(images, box_score=PRESET_SCORE):
                found.append(boxes)
                for family, vector in values.items():
                    families.setdefault(family, []).append(vector.astype(np.float32))
        seconds = time.perf_counter() - began
        with atomic_path(path) as tmp, open(tmp, "wb") as handle:
            np.savez(handle, frame_id=np.array([f.frame_id for f in chunk]), seconds=np.float64(seconds),
                     load=np.float64(os.getloadavg()[0]), box_counts=np.array([len(b) for b in found]),
                     box_xyxy=np.concatenate([b.xyxy for b in found]).astype(np.float32),
                     box_scores=np.concatenate([b.scores for b in found]).astype(np.float32),
                     box_labels=np.array([label for b in found for label in b.labels], dtype=str),
                     **{family: np.stack(vectors) for family, vectors in families.items()})
        print(f"[insides] {name} {path.name}: {len(chunk)} frames, {1000 * seconds / len(chunk):.0f} ms a frame, "
              f"load {os.getloadavg()[0]:.1f}", flush=True)


def read_insides(insides: Path, name: str, reference: dict[str, tuple] | None = None) \
        -> tuple[pd.Index, dict[str, np.ndarray], dict]:
    """A split's frame ids, family -> (frames, columns) float32, and the chunks' record (time, load and, given
    the world's `reference` boxes (`_journal_boxes`), how many frames' boxes are byte-identical to them)."""
    chunks = sorted((insides / name).glob("*.npz"))
    if not chunks:
        raise SystemExit(f"{insides / name}: no chunks; run with --extract first")
    kept = ("frame_id", "seconds", "load", "box_counts", "box_xyxy", "box_scores", "box_labels")
    ids, families, same, seconds, loads = [], {}, 0, 0.0, []
    for path in chunks:
        with np.load(path) as data:
            chunk_ids = data["frame_id"].tolist()
            ids += chunk_ids
            seconds += float(data["seconds"])
            loads.append(float(data["load"]))
            ends = np.cumsum(data["box_counts"])
            xyxy, scores, labels = data["box_xyxy"], data["box_scores"], data["box_labels"].tolist()
            for frame_id, end, count in zip(chunk_ids, ends, data["box_counts"]):
                box = (xyxy[end - count:end].tobytes(), scores[end - count:end].tobytes(),
                       tuple(labels[end - count:end]))
                same += int(reference is not None and reference.get(frame_id) == box)
            for family in data.files:
                if family not in kept:
                    families.setdefault(family, []).append(data[family])
    record = {"frames": len(ids), "boxes_identical_to_world_raw_detections": same if reference is not None else None,
              "seconds_a_frame": seconds / max(len(ids), 1), "load_average_1min": [min(loads), max(loads)]}
    return pd.Index(ids), {family: np.concatenate(parts) for family, parts in families.items()}, record


def summary_table(world: Path, name: str) -> pd.DataFrame:
    """One split's frames: f1, failing and the detection summary of the preset's boxes (score >= 0.4) of the
    world's raw detections, as benchmarks/candidate_features.py computes them."""
    from dqi.datasets import open_dataset
    from dqi.datasets.detections import read_detections
    from dqi.inference.features import compute_features
    from dqi.inference.linear import CLOSED_FORM
    from dqi.quality.labels import read_labels

    labels = read_labels(world / "data" / f"{name}.labels.parquet", required=("frame_id", "f1")).set_index("frame_id")
    dataset = open_dataset(f"kitti:{world / 'world' / SETS[name]}")
    raw = read_detections(world / "data" / f"{name}.raw.detections.json", dataset)
    heights = {frame.frame_id: frame.height for frame in dataset.frames}
    summary = list(CLOSED_FORM["detection-summary"])
    rows = {}
    for frame_id in labels.index:
        boxes = raw[frame_id]
        kept = boxes.scores >= PRESET_SCORE
        preset = type(boxes)(boxes.xyxy[kept], boxes.scores[kept], tuple(np.array(boxes.labels, object)[kept]))
        rows[frame_id] = compute_features(summary, None, preset, height=heights[frame_id] or 188)
    table = pd.DataFrame.from_dict(rows, orient="index", columns=summary)
    table["f1"] = labels["f1"].astype(np.float64)
    table["failing"] = table["f1"] < FAILING_F1
    return table


def reduced(train: dict[str, np.ndarray], tests: dict[str, dict[str, np.ndarray]], family: str, components: int,
            seed: int) -> tuple[np.ndarray, dict[str, np.ndarray], dict]:
    """A family's columns for the heads: standardised on the training frames (a constant column is left at
    zero), then for every family but `head` the first `components` principal components of the training
    frames; `all` is every family's columns side by side. Returns (train (N, k), set -> (M, k), record)."""
    from sklearn.decomposition import PCA
    from sklearn.preprocessing import StandardScaler

    names = [n for n in FAMILY_NAMES if n != "all"] if family == "all" else [family]

    def stack(families: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([families[n].astype(np.float64) for n in names], axis=1)

    x = stack(train)
    if not np.isfinite(x).all():
        raise SystemExit(f"{family}: non-finite values in the training frames")
    scaler = StandardScaler().fit(x)
    x = scaler.transform(x)
    others = {k: scaler.transform(stack(v)) for k, v in tests.items()}
    record = {"columns": x.shape[1]}
    if family == "head":
        return x, others, record
    pca = PCA(n_components=components, svd_solver="full").fit(x)
    record["explained_variance"] = float(pca.explained_variance_ratio_.sum())
    return pca.transform(x), {k: pca.transform(v) for k, v in others.items()}, record


def evaluate(args: argparse.Namespace) -> None:
    """Stage 2: every feature set under every head, scored and paired on the three test sets."""
    from dqi._util.files import file_sha256, write_atomic, write_csv
    from dqi.detectors.default.runtime import DEFAULT_ONNX
    from dqi.inference.linear import CLOSED_FORM

    load = [os.getloadavg()[0]]
    tables, families, extraction = {}, {}, {}
    for name in SETS:
        reference = _journal_boxes(args.world / "data" / f"{name}.raw.detections.json.journal.jsonl")
        ids, families[name], extraction[name] = read_insides(args.insides, name, reference)
        table = summary_table(args.world, name)
        missing = ids.difference(table.index)
        if len(missing):
            raise SystemExit(f"{name}: {len(missing)} extracted frames have no label, e.g. {missing[0]}")
        if name != "train" and len(ids) != len(table):
            raise SystemExit(f"{name}: {len(ids)} of {len(table)} frames extracted; finish --extract first")
        tables[name] = table.loc[ids]
    summary = list(CLOSED_FORM["detection-summary"])
    reductions, parts = {}, {name: [tables[name]] for name in SETS}
    for family in FAMILY_NAMES:
        train_x, test_x, reductions[family] = reduced(families["train"], {k: families[k] for k in TESTS}, family,
                                                      args.components, args.seed)
        columns = [f"{family}_{k}" for k in range(train_x.shape[1])]
        for name, values in (("train", train_x), *test_x.items()):
            parts[name].append(pd.DataFrame(values, index=tables[name].index, columns=columns))
        reductions[family]["used"] = columns
        print(f"[insides] {family}: {reductions[family]['columns']} columns -> {len(columns)}", flush=True)
    tables = {name: pd.concat(parts[name], axis=1) for name in SETS}

    def feature_columns(feature_set: str) -> list[str]:
        parts = {"confidence": ["mean_score"], "summary": summary} | {f: reductions[f]["used"] for f in FAMILY_NAMES}
        return [name for part in feature_set.split("+") for name in parts[part]]

    tests = {name: tables[name] for name in TESTS}
    scores = {(fs, head): candidate_features.fit_predict(head, tables["train"], tests, feature_columns(fs), args.seed)
              for fs in FEATURE_SETS for head in HEADS}
    load.append(os.getloadavg()[0])
    rows = candidate_features.score_rows(scores, tests, lambda fs: len(feature_columns(fs)), args.resamples,
                                         args.seed, "insides")
    results = pd.DataFrame(rows)
    load.append(os.getloadavg()[0])
    text = candidate_features.markdown(results)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    write_csv(args.out / "results.csv", results, float_format="%.6f")
    write_atomic(args.out / "results.md", text + "\n")
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--", "src", "benchmarks/insides_features.py"],
                           capture_output=True, text=True).stdout.strip()
    sets = ",".join(SETS)
    manifest = {
        "benchmark": "benchmarks/insides_features.py",
        "date": datetime.date.today().isoformat(), "code_commit": commit + ("+changes" if dirty else ""),
        "world": str(args.world), "insides": str(args.insides), "detector": "default-fast",
        "detector_sha256": file_sha256(DEFAULT_ONNX), "detector_score_threshold": DETECT_SCORE,
        "preset_score": PRESET_SCORE, "boxes_pooled_under": f"score>={PRESET_SCORE:g}", "grid": [3, 3],
        "failing": f"f1<{FAILING_F1:g}", "components": args.components,
        "frames": {name: len(table) for name, table in tables.items()},
        "failing_frames": {name: int(table["failing"].sum()) for name, table in tables.items()},
        "extraction": extraction,
        "boxes_identical_to_world_raw_detections": {
            name: record["boxes_identical_to_world_raw_detections"] == record["frames"]
            for name, record in extraction.items()},
        "families": {family: {k: v for k, v in record.items() if k != "used"} for family, record in reductions.items()},
        "resamples": args.resamples, "seed": args.seed, "load_average_1min": load, "cpus": os.cpu_count(),
        "commands": [f"nice -n 10 python benchmarks/insides_features.py --extract --world {args.world} --insides "
                     f"{args.insides} --splits {sets} --threads 1",
                     f"python benchmarks/insides_features.py --world {args.world} --insides {args.insides} "
                     f"--components {args.components} --out {args.out} --resamples {args.resamples} "
                     f"--seed {args.seed}"],
    }
    write_atomic(args.out / "manifest.json", json.dumps(manifest, indent=2) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--extract", action="store_true", help="stage 1: pool the insides of each split")
    parser.add_argument("--world", type=Path, default=Path("/work/runs/sa_fast"))
    parser.add_argument("--insides", type=Path, default=Path("/work/runs/insides"))
    parser.add_argument("--splits", default="clean,degraded,unseen,train")
    parser.add_argument("--train-frames", type=int, default=None, help="the first N training frames only")
    parser.add_argument("--threads", type=int, default=None, help="onnxruntime threads (default: one per core)")
    parser.add_argument("--components", type=int, default=16)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/insides_features"))
    parser.add_argument("--resamples", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.extract:
        for name in args.splits.split(","):
            extract(args.world, args.insides, name, args.train_frames, args.threads)
        return
    evaluate(args)


if __name__ == "__main__":
    main()
