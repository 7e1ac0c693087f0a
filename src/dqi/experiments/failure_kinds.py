"""Why do the failing frames fail? The detector's errors on a `dqi assess` folder, failing against passing.

    dqi assess --out runs/selfassess --failure-kinds     # after the benchmark's run into the same folder

For each test set of the benchmark and each group of frames (failing: F1 < 0.5 in the
label file; passing: the rest), from the detections the labels were computed from (the `yolov4` preset):

- mean per-frame precision and recall, class-aware (the labels' rule) and class-agnostic;
- the detector's false positives by TIDE's error kinds (`dqi.detectors.metrics.error_kinds`: duplicate,
  class, localisation, both, background), as shares of all false positives, and the missed objects per frame;
- what one label per object would change: the same detections after a class-agnostic NMS at the preset's
  IoU (`dqi.detectors.base.suppress_across_classes`), rescored: frames failing, mean precision, recall, F1.

Writes RUN/failure_kinds/results.csv and results.md.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from dqi.detectors.metrics import ERROR_KINDS
from dqi.errors import DataError
from dqi.experiments.layout import TEST_SETS, RunLayout

__all__ = ["FP_KINDS", "frame_rows", "markdown", "missing_inputs", "study", "summarise"]

FAILING = 0.5  # F1 below it: the benchmark's failing frame
FP_KINDS = tuple(kind for kind in ERROR_KINDS if kind != "missed")  # the kinds of false positive


def frame_rows(run: Path, name: str, nms_iou: float) -> pd.DataFrame:
    """One row per labelled frame of a test set: its failing flag, statistics and error counts."""
    from dqi.datasets import open_dataset, read_detections
    from dqi.detectors.base import suppress_across_classes
    from dqi.detectors.metrics import detection_stats, error_kinds, match_detections
    from dqi.quality.labels import read_labels
    from dqi.types import Boxes

    layout = RunLayout(run)
    labels = read_labels(layout.labels(name), required=("frame_id", "f1"))
    dataset = open_dataset(layout.spec(name))
    detections = read_detections(layout.detections(name), dataset)
    rows = []
    for frame_id, f1 in zip(labels["frame_id"], labels["f1"], strict=True):
        found, truth = detections.get(frame_id, Boxes.empty()), dataset.ground_truth(frame_id)
        matching = match_detections(found, truth)
        aware = detection_stats(found, truth, matching=matching)
        agnostic = detection_stats(found, truth, class_agnostic=True)
        single = detection_stats(suppress_across_classes(found, nms_iou), truth)
        rows.append({"frame_id": frame_id, "failing": bool(f1 < FAILING), "f1_label": float(f1),
                     "f1": aware.f1, "precision": aware.precision, "recall": aware.recall,
                     "precision_agnostic": agnostic.precision, "recall_agnostic": agnostic.recall,
                     "detections": len(found), "objects": aware.n_gt, "false_positives": aware.fp,
                     **error_kinds(found, truth, matching),
                     "f1_one_label": single.f1, "precision_one_label": single.precision,
                     "recall_one_label": single.recall})
    return pd.DataFrame(rows)


def summarise(frames: pd.DataFrame, name: str) -> list[dict]:
    """The failing and the passing frames of one test set, one row each."""
    rows = []
    for group, part in (("failing", frames[frames["failing"]]), ("passing", frames[~frames["failing"]])):
        false = max(int(part["false_positives"].sum()), 1)
        rows.append({"test_set": name, "frames": group, "n": len(part),
                     **{c: float(part[c].mean()) for c in ("precision", "recall", "precision_agnostic",
                                                            "recall_agnostic", "detections", "objects")},
                     **{f"fp_{k}": float(part[k].sum() / false) for k in FP_KINDS},
                     "missed_per_frame": float(part["missed"].mean()),
                     "failing_one_label": int((part["f1_one_label"] < FAILING).sum()),
                     **{c: float(part[c].mean()) for c in ("precision_one_label", "recall_one_label",
                                                            "f1_one_label")}})
    return rows


def markdown(table: pd.DataFrame) -> str:
    lines = ["| test set | frames | n | precision (agnostic) | recall (agnostic) | detections / objects | "
             "FP: duplicate / class / localisation / both / background | missed per frame | "
             "one label per object: failing, P / R |", "|---" * 9 + "|"]
    for r in table.itertuples():
        kinds = " / ".join(f"{getattr(r, f'fp_{k}'):.0%}" for k in FP_KINDS)
        lines.append(f"| {r.test_set} | {r.frames} | {r.n} | {r.precision:.3f} ({r.precision_agnostic:.3f}) | "
                     f"{r.recall:.3f} ({r.recall_agnostic:.3f}) | {r.detections:.1f} / {r.objects:.1f} | {kinds} | "
                     f"{r.missed_per_frame:.2f} | {r.failing_one_label} of {r.n}, {r.precision_one_label:.3f} / "
                     f"{r.recall_one_label:.3f} |")
    return "\n".join(lines)


def study(run: Path, *, nms_iou: float = 0.5) -> pd.DataFrame:
    from dqi._util.files import write_atomic, write_csv

    rows = []
    for name in TEST_SETS:
        frames = frame_rows(run, name, nms_iou)
        mismatch = float(np.abs(frames["f1"] - frames["f1_label"]).max()) if len(frames) else 0.0
        if mismatch > 1e-6:
            raise DataError(f"failure kinds: {name}: F1 recomputed from the detections differs from the label file's "
                            f"by {mismatch:.3g}: the labels were made under other rules; relabel first")
        rows.extend(summarise(frames, name))
    table = pd.DataFrame(rows)
    csv, md = RunLayout(run).study_tables("failure_kinds")
    csv.parent.mkdir(parents=True, exist_ok=True)
    write_csv(csv, table, float_format="%.4f")
    text = markdown(table)
    write_atomic(md, text + "\n")
    print(text)
    return table



def missing_inputs(run: Path) -> str | None:
    """What a self-assessment folder lacks for this study (labels and preset detections of every test set)."""
    layout = RunLayout(run)
    for name in TEST_SETS:
        for path in (layout.labels(name), layout.detections(name)):
            if not path.is_file():
                return f"{path} is missing: run `dqi assess --out {run}` first"
    return None
