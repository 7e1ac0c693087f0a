"""Does the detector disagree with itself on the frames where it fails? Flip consistency on a `dqi assess` folder.

    nice -n 10 dqi assess --out runs/selfassess4 --flip          # after the benchmark's run into the same folder
    # the same study with a second detector on the frame itself instead of the mirror:
    nice -n 10 dqi assess --out runs/selfassess4 --flip --second default:OTHER.pt

The ceiling study (`dqi.experiments.ceiling`) showed that the detector's output on a frame says little more
about failure than its mean score. This study adds a second look at the same frame, the test-time augmentation a vehicle
can afford once: the frame mirrored left to right, detected again at the same `yolov4` preset, its boxes
mirrored back and matched one to one with the frame's own (greedy by IoU, class-agnostic, IoU >= 0.5).
A detector that is sure of a scene finds the same objects both ways; one that guesses does not.
Per frame (`FLIP_FEATURES`):

- `flip_agreement`: 2 x matched / (boxes of the frame + boxes of the mirror); 1 when both find nothing;
- `flip_iou`: the mean IoU of the matched pairs (0 without one);
- `flip_score_gap`: the mean |score difference| of the matched pairs;
- `flip_unmatched`: the boxes found one way only, per box found either way;
- `flip_count_gap`: |boxes of the frame - boxes of the mirror|;
- `tta_mean_score`: the mean score over both looks' boxes (the `confidence` baseline with the mirror's
  boxes pooled in).

The classifiers and feature sets are the ceiling study's (logistic regression fitted to the failing flag,
F1 < 0.5, on the training frames; scored on the three test sets with `dqi.monitor.flagging.assess`), with
the paired AUROC gain over the mean detection score (= the `confidence` predictor) on the same frames.

The mirrored detection is the expensive part (one more detector pass over every frame: about 20 minutes for
the default world on the 2-core VM); it is kept in RUN/flip/SET.jsonl one line per frame as it goes, so a
killed run picks up where it was (a journal of another detector or preset is refused).
Results: RUN/flip/results.csv and results.md.

`--second SPEC` asks the same of two detectors instead of two looks: the frame itself (not mirrored) through
another detector at the same preset, matched to the run's boxes the same way. The features are named
`second_*` (`second_pooled_score` for the pooled mean score), journalled to RUN/second/SET.jsonl, results
in RUN/second/. Two detectors that were trained apart disagree where one of them guesses: the ensemble
disagreement of the failure-prediction literature, for the cost of running both on the vehicle.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from dqi.errors import DataError
from dqi.experiments import ceiling
from dqi.experiments.ceiling import FAILING
from dqi.experiments.layout import SETS, RunLayout

__all__ = ["FLIP_FEATURES", "MATCH_IOU", "PRESET", "agreement", "feature_sets", "flip_features", "look_features",
           "look_name", "mirrored", "study"]


def look_features(prefix: str) -> tuple[str, ...]:
    """The agreement features of a look named `prefix` ("flip": the mirror; "second": a second detector)."""
    pooled = "tta_mean_score" if prefix == "flip" else f"{prefix}_pooled_score"
    return tuple(f"{prefix}_{name}" for name in ("agreement", "iou", "score_gap", "unmatched", "count_gap")) + (pooled,)


FLIP_FEATURES = look_features("flip")


def look_name(mirror: bool) -> str:
    """A look's folder in RUN and its features' prefix: "flip" (the mirror) or "second" (`--second`)."""
    return "flip" if mirror else "second"


def flip_journal(run: Path, name: str, mirror: bool) -> Path:
    return RunLayout(run).look_journal(look_name(mirror), name)


MATCH_IOU = 0.5
PRESET = "yolov4"


def mirrored(boxes, width: int):
    """`boxes` of a frame mirrored left to right (x -> width - x), back in the frame's coordinates."""
    from dqi.types import Boxes

    xyxy = np.asarray(boxes.xyxy, np.float32).reshape(-1, 4)
    back = np.stack([width - xyxy[:, 2], xyxy[:, 1], width - xyxy[:, 0], xyxy[:, 3]], axis=1)
    return Boxes(back, boxes.scores, boxes.labels)


def agreement(first, second, prefix: str = "flip") -> dict[str, float]:
    """`look_features(prefix)` of two looks at one frame (both in the frame's coordinates)."""
    from dqi.detectors.metrics import box_iou

    n_a, n_b = len(first), len(second)
    scores_a, scores_b = np.asarray(first.scores, np.float64), np.asarray(second.scores, np.float64)
    pooled = np.concatenate([scores_a, scores_b])
    pairs: list[tuple[int, int, float]] = []
    if n_a and n_b:
        iou = box_iou(first.xyxy, second.xyxy)
        order = np.dstack(np.unravel_index(np.argsort(-iou, axis=None), iou.shape))[0]
        used_a, used_b = set(), set()
        for i, j in order:
            if iou[i, j] < MATCH_IOU:
                break
            if i in used_a or j in used_b:
                continue
            used_a.add(i)
            used_b.add(j)
            pairs.append((int(i), int(j), float(iou[i, j])))
    total, matched = n_a + n_b, len(pairs)
    values = (2.0 * matched / total if total else 1.0,
              float(np.mean([p[2] for p in pairs])) if pairs else 0.0,
              float(np.mean([abs(scores_a[i] - scores_b[j]) for i, j, _ in pairs])) if pairs else 0.0,
              (total - 2 * matched) / total if total else 0.0,
              float(abs(n_a - n_b)),
              float(pooled.mean()) if total else 0.0)
    return dict(zip(look_features(prefix), values, strict=True))


def flip_features(run: Path, name: str, detector, *, batch: int = 8, limit: int | None = None,
                  mirror: bool = True) -> pd.DataFrame:
    """One row per labelled frame of a set (the first `limit` by frame id): frame_id and the look's features.

    The frame's own boxes are the benchmark's (`RunLayout.detections(SET)`, cut at the preset); the second
    look's are detected here by `detector` (on the mirrored frame, or with `mirror` False on the frame itself:
    `--second`), journalled to RUN/flip/SET.jsonl (RUN/second/) as they come (a rerun detects only the rest).
    """
    from dqi._util import journal
    from dqi._util.images import read_bgr
    from dqi.datasets import open_dataset, read_detections
    from dqi.quality.labels import read_labels
    from dqi.types import Boxes

    layout = RunLayout(run)
    labels = read_labels(layout.labels(name), required=("frame_id", "image_path"))
    labels = labels.sort_values("frame_id").head(limit) if limit else labels
    dataset = open_dataset(layout.spec(name))
    own = read_detections(layout.detections(name), dataset)
    prefix = look_name(mirror)
    path = flip_journal(run, name, mirror)
    path.parent.mkdir(parents=True, exist_ok=True)
    # the project's JSON Lines journal: a header of the settings, a cut last line dropped and cut off
    kind = "dqi_flip_journal" if mirror else "dqi_second_look_journal"
    header = {kind: 1, "detector": detector.spec, "preset": PRESET, "match_iou": MATCH_IOU}
    done = {record["frame_id"]: record for _, record in journal.read(path, header, kind)} if path.is_file() else {}
    todo = [(f, p) for f, p in zip(labels["frame_id"].astype(str), labels["image_path"], strict=True) if f not in done]
    empty = Boxes.empty()
    with journal.open_append(path, header) as sink:
        for start in range(0, len(todo), batch):
            chunk = todo[start:start + batch]
            images = [read_bgr(image_path) for _, image_path in chunk]
            if mirror:
                found = detector.detect([np.ascontiguousarray(image[:, ::-1]) for image in images])
                found = [mirrored(boxes, image.shape[1]) for boxes, image in zip(found, images, strict=True)]
            else:
                found = detector.detect(images)
            rows = [{"frame_id": frame_id, **agreement(own.get(frame_id, empty), boxes, prefix)}
                    for (frame_id, _), boxes in zip(chunk, found, strict=True)]
            journal.append(sink, rows)
            done.update((row["frame_id"], row) for row in rows)
            if (start // batch) % 25 == 0:
                print(f"[{prefix}] {name}: {len(labels) - len(todo) + start + len(chunk)} / {len(labels)} frames",
                      flush=True)
    return pd.DataFrame([done[f] for f in labels["frame_id"].astype(str)])


def feature_sets(ceiling_columns: list[str], prefix: str = "flip") -> dict[str, list[str]]:
    look = list(look_features(prefix))
    return {"mean_score": ["mean_score"], look[-1]: [look[-1]],
            prefix: look, f"mean_score+{prefix}": ["mean_score", *look],
            "detections": ceiling_columns, f"detections+{prefix}": [*ceiling_columns, *look]}


def study(run: Path, detector, *, resamples: int = 1000, seed: int = 0, limit: int | None = None,
          mirror: bool = True, restart: bool = False) -> pd.DataFrame:
    """RUN/flip/results.csv (RUN/second/ with `mirror` False): one row per feature set and test set, with the
    paired gain over `mean_score`. `restart`: the look's journals are deleted first (everything detected again)."""
    from dqi._util.files import write_atomic, write_csv
    from dqi.monitor.flagging import assess, auroc_gain

    prefix = look_name(mirror)
    if restart:
        for name in SETS:
            flip_journal(run, name, mirror).unlink(missing_ok=True)
    tables = {}
    for name in SETS:
        base = ceiling.features(run, name)
        flips = flip_features(run, name, detector, limit=limit if name == "train" else None, mirror=mirror)
        tables[name] = base.merge(flips, on="frame_id", how="inner", validate="one_to_one")
    detections = ceiling.feature_sets(tables["train"].columns)["detections"]
    train = tables["train"]
    failing = train["f1"].to_numpy() < FAILING
    if failing.all() or not failing.any():
        raise DataError("flip: the training frames are all one class: no classifier to fit")
    scores: dict[tuple[str, str], np.ndarray] = {}
    rows = []
    for set_name, columns in feature_sets(detections, prefix).items():
        model = ceiling.classifiers(seed)["logistic"]()
        model.fit(train[columns].to_numpy(np.float64), failing)
        for test in SETS[1:]:
            table = tables[test]
            f1 = table["f1"].to_numpy(np.float64)
            score = 1.0 - model.predict_proba(table[columns].to_numpy(np.float64))[:, 1]  # higher = better frame
            scores[set_name, test] = score
            row = assess(score, f1, f1, {"f1": f1 < FAILING}, resamples=resamples, seed=seed)
            gain = auroc_gain(score, scores["mean_score", test], f1 < FAILING, resamples=resamples, seed=seed)
            rows.append({"features": set_name, "test_set": test, **row, **gain})
        figures = ", ".join(f"{r['test_set']} {r['auroc']:.3f}" for r in rows[-3:])
        print(f"[{prefix}] {set_name}: {figures}", flush=True)
    result = pd.DataFrame(rows)
    result[["n", "n_failing"]] = result[["n", "n_failing"]].astype(int)
    csv, md = RunLayout(run).study_tables(prefix)
    write_csv(csv, result, float_format="%.4f")
    lines = ["| features | test set | n | failing | AUROC [95% CI] | gain over mean_score [95% CI] | FPR@95%TPR |",
             "|---" * 7 + "|"]
    for r in result.itertuples():
        gain = "" if r.features == "mean_score" else \
            f"{r.auroc_gain:+.3f} [{r.auroc_gain_lo:+.3f}, {r.auroc_gain_hi:+.3f}]"
        lines.append(f"| {r.features} | {r.test_set} | {int(r.n)} | {int(r.n_failing)} | "
                     f"{r.auroc:.3f} [{r.auroc_lo:.3f}, {r.auroc_hi:.3f}] | {gain} | {r.fpr_at_95tpr:.3f} |")
    write_atomic(md, "\n".join(lines) + "\n")
    print("\n".join(lines))
    return result

