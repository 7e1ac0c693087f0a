"""A flagger folder as `dqi assess --export-flagger` lays it out, made in seconds for the tests.

The graph is a real `dqi export` of a detection-summary closed form (`dqi.models.export.export_linear`): its
predicted F1 is the frame's mean detection score (coefficient 1 on `mean_score`, 0 on the rest), so a frame the
default detector finds nothing in scores 0. The manifest has the keys `dqi.experiments.flagger` writes, with the
sha256 of this checkout's default detector. A quick `dqi assess` run would make a fitted one, in many minutes.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from dqi.inference.linear import CLOSED_FORM, LINEAR_FILE, LinearPredictor

THRESHOLD = 0.3


def make_flagger(folder: Path, *, threshold: float = THRESHOLD) -> Path:
    from dqi.detectors.default.model import DEFAULT_WEIGHTS
    from dqi.models.export import export_linear

    names = CLOSED_FORM["detection-summary"]
    model = LinearPredictor("detection-summary", names, tuple(1.0 if n == "mean_score" else 0.0 for n in names), 0.0,
                            target="f1")
    run = folder / "run"
    run.mkdir(parents=True)
    (run / LINEAR_FILE).write_text(json.dumps(model.to_dict()), encoding="utf-8")
    export_linear(run, folder / "flagger.onnx")
    manifest = {
        "predictor": "detection_summary_f1", "model": "detection-summary", "target": "f1",
        "score": "predicted F1 of the frame, in [0, 1]; low is bad",
        "detector": {"spec": "default", "sha256": hashlib.sha256(DEFAULT_WEIGHTS.read_bytes()).hexdigest(),
                     "preset": "yolov4"},
        "failing": "f1<0.5",
        "operating_point": {"threshold": threshold, "target_far": 0.05, "false_alarm_rate": 0.05,
                            "detection_rate": 0.5, "frames": 8, "failing_frames": 2,
                            "on": "the validation frames of the training world (20 %, split seed 0)"},
        "validation_srcc": 0.5, "test_auroc": {"clean": 0.8, "degraded": 0.75, "unseen": 0.7},
        "test_auroc_gain_over_confidence": {}, "world": {"raw_score": 0.05}, "code_commit": "", "commands": [],
    }
    (folder / "flagger.json").write_text(json.dumps(manifest, indent=2), encoding="utf-8")
    return folder
