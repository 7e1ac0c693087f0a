"""The flagger that ships: a predictor of an assess run exported with its operating point (`--export-flagger`).

    dqi assess --out runs/assess --export-flagger src/dqi/assets --flagger detection_summary_f1

writes DIR/flagger.onnx (the torch-free ONNX graph of the run's predictor, `dqi export`) and DIR/flagger.json,
its manifest: which predictor and target, the detector it reads (spec, preset, sha256: the flagger was fitted
on that detector's boxes and means nothing on another's), the threshold at `--target-far` false alarms on the
run's *validation* frames (the training world's held-out 20 %, never the test sets), what it caught there,
its AUROC on the three test sets (results.csv), the code commit, and the commands that made it.
`dqi monitor` and `dqi predict` without `--run` load these two files (`dqi.inference.shipped`).
"""

from __future__ import annotations

import json
from pathlib import Path

from dqi.errors import ConfigError, DataError
from dqi.experiments.layout import TEST_SETS, RunLayout

__all__ = ["export_flagger", "FAILING"]

FAILING = "f1<0.5"


def export_flagger(run: str | Path, out: str | Path, predictor: str = "detection_summary_f1", *,
                   target_far: float = 0.05) -> tuple[Path, Path]:
    """Export `predictor` of the assess run `run` as OUT/flagger.onnx with its manifest OUT/flagger.json.

    Raises:
        DataError: the run lacks the predictor's run folder, its training labels or its test results;
            ConfigError: the predictor is a network (only closed forms ship: a few numbers, no torch).
    """
    import pandas as pd

    from dqi._util.files import write_atomic
    from dqi.experiments.keep import code_commit
    from dqi.inference.linear import LINEAR_FILE
    from dqi.models.export import export_linear
    from dqi.monitor.flagging import roc_table
    from dqi.monitor.operating_points import parse_condition, suggest_threshold
    from dqi.training.closed_form import evaluate_closed_form

    layout, out = RunLayout(run), Path(out)
    folder = layout.run(predictor)
    if not (folder / LINEAR_FILE).is_file():
        if (folder / "best.pt").is_file():
            raise ConfigError(f"--flagger {predictor} is a network; the shipped flagger is a closed form (no torch)")
        raise DataError(f"--export-flagger: no trained {predictor} in {layout.root} (run it with --predictors first)",
                        folder)
    for needed in (layout.manifest, layout.labels("train"), layout.results):
        if not needed.is_file():
            raise DataError("--export-flagger: the run is not finished", needed)
    world = json.loads(layout.manifest.read_text(encoding="utf-8"))
    summary = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    config = summary.get("train_config", {})
    out.mkdir(parents=True, exist_ok=True)
    validation = out / ".flagger_validation.csv"
    try:
        result = evaluate_closed_form(folder, layout.labels("train"), split="val", predictions=validation)
        preds = pd.read_csv(validation, dtype={"frame_id": str})
    finally:
        validation.unlink(missing_ok=True)
    labels = pd.read_parquet(layout.labels("train"), columns=["frame_id", "f1"]).set_index("frame_id")
    failing = parse_condition(FAILING).apply(labels.loc[preds["frame_id"], "f1"].to_numpy())
    if failing.all() or not failing.any():
        raise DataError(f"--export-flagger: the validation frames are all of one kind ({FAILING}): no threshold",
                        layout.labels("train"))
    point = suggest_threshold(roc_table(preds["pred"].to_numpy(), failing), target_far)
    results = pd.read_csv(layout.results)
    rows = results[results["predictor"] == predictor].set_index("test_set")
    if not set(TEST_SETS) <= set(rows.index):
        raise DataError(f"--export-flagger: {predictor} has no results on every test set", layout.results)
    onnx = out / "flagger.onnx"
    export_linear(folder, onnx)
    lines = layout.commands.read_text(encoding="utf-8").splitlines() if layout.commands.is_file() else []
    root = str(layout.root.resolve())
    mine = f"runs/{predictor}"
    commands = [line.replace(root, "RUN") for line in lines  # the world's steps and this predictor's, RUN = --out
                if line.split()[:2] in (["dqi", "synth"], ["dqi", "augment"], ["dqi", "detect"], ["dqi", "label"])
                or (mine + " " in line + " " or mine + "/" in line)]
    manifest = {
        "predictor": predictor, "model": config.get("model"), "target": config.get("target"),
        "score": f"predicted {str(config.get('target', '')).upper()} of the frame, in [0, 1]; low is bad",
        "detector": {"spec": world.get("detector"), "sha256": world.get("detector_sha256"),
                     "preset": world.get("preset")},
        "failing": FAILING,
        "operating_point": {"threshold": float(point["threshold"]), "target_far": target_far,
                            "false_alarm_rate": float(point["false_alarm_rate"]),
                            "detection_rate": float(point["detection_rate"]),
                            "frames": int(len(preds)), "failing_frames": int(failing.sum()),
                            "on": "the validation frames of the training world (20 %, split seed 0)"},
        "validation_srcc": result["metrics"]["srcc"],
        "test_auroc": {s: float(rows.loc[s, "auroc"]) for s in TEST_SETS},
        "test_auroc_gain_over_confidence": {s: float(rows.loc[s, "auroc_gain"]) for s in TEST_SETS
                                            if "auroc_gain" in rows.columns},
        "world": world, "code_commit": code_commit(),
        "commands": commands,
        "made_by": [f"dqi assess --out RUN --train-frames {world.get('train_frames')} --test-frames "
                    f"{world.get('test_frames')} --size {world.get('size')} --seed {world.get('seed')} "
                    f"--predictors oracle_dqi,confidence,{predictor}",
                    f"dqi assess --out RUN --export-flagger DIR --flagger {predictor} --target-far {target_far:g}"],
    }
    path = out / "flagger.json"
    write_atomic(path, json.dumps(manifest, indent=2) + "\n")
    return onnx, path
