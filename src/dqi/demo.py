"""`dqi demo --out runs/demo`: the whole pipeline on the built-in synthetic world, one command.

It calls, in this process, the Python functions behind the project's commands, and writes the
equivalent command line of each step to `OUT/commands.txt` so every step can be rerun by hand:

1. `dqi synth`: the world (KITTI layout, scene attributes);
2. `dqi detect`: the default detector over it (`default-fast`, its int8 ONNX export: torch-free, the detector
   the shipped flagger was fitted on), at the `yolov4` preset's thresholds (`--detector-preset`), those that
   define the self-assessment benchmark's failing frames;
3. `dqi label`: per-frame DQI labels;
4. `dqi train` + `dqi eval`: the `small` SPA-NET, the ViT baseline, the `small` hybrid (the exact
   saliency line plus SPA-NET) and the closed-form `saliency` and `online-dqi`, on the same split;
   and the flags of failing frames: the mean detection score, the detection summary (both lines to F1)
   and the hybrid of the detection summary and SPA-NET, trained on F1;
5. `dqi augment` + `dqi detect` + `dqi label`: a copy of the world in which half the frames carry fog,
   darkening or brightening, labelled with the same detector; `dqi train` + `dqi eval`: the `small`
   SPA-NET trained on it (same split, scored on the clean test frames);
   `dqi operating-points`: how each model's test predictions flag the failing frames (F1 < 0.5), beside the
   flagger that ships (`dqi predict` with no `--run`, on the demo's own boxes; default detector only) and the
   DQI label itself (an oracle), one ROC;
6. `dqi stats`, `dqi validate`, `dqi show`: the label studies;
7. `dqi artifacts`: the artifact study on held-out (validation) frames, with the prediction of the
   SPA-NET trained on augmented frames (one that never saw fog rises under it);
8. `dqi synth --drive` + `dqi monitor`: what ships, on a drive in time: a 30 s drive into a fog bank (the
   drive's schedule: OUT/drive/training/schedule.csv), monitored by the package's flagger on `default-fast`'s
   boxes, whatever `--detector` the rest of the demo uses; its records (OUT/monitor/drive.jsonl) and annotated
   video (OUT/monitor/drive.mp4: boxes, score, threshold, alarm state) go into the report;
9. `dqi report`: one HTML file with all of it.

A step whose output is complete is skipped; the steps that can resume (detect, label, train,
artifacts) pick up a killed run; `--restart` removes what an earlier demo wrote and starts over.
The default detector must exist: without its weights the demo stops at once and says how to make
them. Detection, training and evaluation run on the CPU, so the tables do not depend on the machine.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path

from dqi._util.arguments import add_loader_workers, add_out, add_restart, add_workers, positive_int
from dqi._util.files import write_atomic
from dqi._util.images import parse_size
from dqi._util.journal import check_manifest
from dqi.errors import ConfigError, DQIError
from dqi.experiments import steps
from dqi.experiments.stages import Stages


@dataclass(frozen=True)
class DemoConfig:
    """Settings of the demo; the defaults fit in about 15 minutes on a 2-core CPU.

    Attributes:
        out: output folder.
        scenes: synthetic scenes (split 60/20/20 into DQI-train, DQI-val and DQI-test).
        size: scene size WIDTHxHEIGHT; the default detector was trained at 621x188.
        epochs, batch_size, lr, lr_min: training of both models, with the `fast` recipe (a higher rate
            than the paper's 2e-5, which needs far more than a few epochs from scratch).
        artifact_frames: validation frames of the artifact study; levels: its coefficients.
        augment_artifacts, augment_fraction: the artifacts of the augmented world and the share of its
            frames that carry one (at a level drawn from 0 to 1).
        workers: processes for synthesis and labelling (None: every core).
        loader_workers: DataLoader workers of training.
        detector: detector spec; detector_preset: its thresholds (`dqi.detectors.presets`), `yolov4` as
            the self-assessment benchmark's failing frames are defined; None: the detector's own.
        drive_seconds, drive_seed: the monitored drive (`dqi synth --drive --seed S --n 1`); 0 seconds: none.
    """

    out: str = "runs/demo"
    scenes: int = 320
    size: str = "621x188"
    seed: int = 0
    epochs: int = 6
    batch_size: int = 16
    lr: float = 1e-3
    lr_min: float = 1e-5
    artifact_frames: int = 12
    artifacts: str = "fog,darken,brighten,speed"
    levels: str = "0:1:0.25"
    augment_artifacts: str = "fog,darken,brighten"
    augment_fraction: float = 0.5
    workers: int | None = None
    loader_workers: int = 2
    detector: str = "default-fast"
    image_size: int | None = None
    detector_preset: str | None = "yolov4"
    drive_seconds: float = 30.0
    drive_seed: int = 15  # its drive 0 drives into a fog bank at 10 s (frames 100-233) that default-fast fails in


# what the demo writes into its folder; removed by --restart
OUTPUTS = ("world", "detections.json", "detections.json.journal.jsonl", "detections.json.errors.csv",
           "labels.parquet", "labels.parquet.partial", "labels.errors.csv", "runs", "studies", "report.html",
           "commands.txt", "timings.csv", "demo.json", "augmented", "augmented_detections.json",
           "augmented_detections.json.journal.jsonl", "augmented_detections.json.errors.csv",
           "augmented_labels.parquet", "augmented_labels.parquet.partial", "augmented_labels.errors.csv", "drive",
           "monitor")
# the settings that do not change a result, so may differ between a demo and its resume
_RUNTIME = ("out", "workers", "loader_workers")

# The closed-form ones (no network) are the yardsticks a learned predictor must beat: S alone, and eq. 1
# computed online with every detection (needs detections). The hybrid is the saliency line plus SPA-NET.
MODELS = (("spanet_small", {"model": "spanet", "preset": "small"}),
          ("vit_small", {"model": "vit", "preset": "small"}),
          ("hybrid_small", {"model": "hybrid", "preset": "small"}),
          ("saliency", {"model": "saliency"}),
          ("online_dqi", {"model": "online-dqi", "detections": True}),
          # the self-assessment benchmark's flags of failing frames (docs/self_assessment.md): the baseline
          # (the detector's mean score as a line to F1) and its two best, the detection summary as a plane
          # to F1 and the hybrid of the detection summary and SPA-NET on F1
          ("confidence_f1", {"model": "confidence", "target": "f1", "detections": True}),
          ("detection_summary_f1", {"model": "detection-summary", "target": "f1", "detections": True}),
          ("detections_f1", {"model": "hybrid", "preset": "small", "inputs": "image+detections", "target": "f1",
                             "detections": True}))
# A failing frame, as the self-assessment benchmark defines it (fixed before any result): per-frame F1 < 0.5.
FAILING = "f1<0.5"
# beside the models in the flagging ROC: the package's flagger and the DQI label (an oracle)
SHIPPED, ORACLE = "shipped_flagger", "dqi_label"
# trained on the augmented world's labels, scored on the clean test frames: the model of the artifact study
AUGMENTED = ("spanet_small_aug", {"model": "spanet", "preset": "small"})


def check_detector(spec: str) -> None:
    """Fail now, with the fix, when the detector cannot be built (e.g. the default weights are missing)."""
    from dqi.detectors import create_detector

    try:
        create_detector(spec)
    except DQIError as error:
        fix = ("the default detector is trained by the project: `dqi train-detector` (see docs/detectors.md), "
               "or give another detector with --detector SPEC" if spec.split(":")[0] == "default"
               else "give another detector with --detector SPEC")
        raise ConfigError(f"dqi demo needs the detector {spec!r}, which cannot be loaded: {error}. Fix: {fix}") \
            from None


def _train(options: dict) -> None:
    from dqi.training.train import TrainConfig, train

    train(TrainConfig(**options, resume=True))


def _eval(options: dict) -> None:
    from dqi.training.evaluate import write_eval

    write_eval(options["run"], options["labels"], workers=options["loader_workers"], device=options["device"],
               split="test", predictions=Path(options["run"]) / "predictions.csv")


def _flagging(options: dict) -> None:
    """How well each model's test predictions flag the failing frames: `compare_predictors` of the runs."""
    from dqi.monitor.operating_points import NothingToCompare, compare_predictors, named_predictions, parse_condition
    from dqi.quality.labels import read_labels

    out = Path(options["out"])
    try:
        compare_predictors(read_labels(options["labels"]), parse_condition(options["bad"]),
                           named_predictions(options["predictions"]), out, resamples=options["resamples"])
    except NothingToCompare as error:  # e.g. a tiny world whose test frames all fail
        write_atomic(out / "not_scored.txt", f"{error}\n")
        print(f"[demo] flagging: not scored, {error}", flush=True)


def _score_shipped(options: dict) -> None:
    """`dqi predict INPUT --detections FILE --dataset SPEC --out FILE` with no `--run`: the package's flagger on
    the demo's own boxes (those of `default-fast`, the detector it was fitted on, or of its torch twin)."""
    from dqi.inference.predict import predict_to_csv
    from dqi.inference.shipped import load_flagger

    flagger = load_flagger()
    predict_to_csv(flagger.predictor(), options["input"], options["out"], progress=False,
                   detections=options["detections"], dataset=options["dataset"])


def _dqi_label(options: dict) -> None:
    """The DQI label itself as a flag (an oracle: it needs the ground truth), in a predictions CSV."""
    from dqi.quality.labels import read_labels

    table = read_labels(options["labels"], required=("frame_id", "dqi"))
    out = Path(options["out"])
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, table[["frame_id", "dqi"]].assign(pred=table["dqi"]).to_csv(index=False))


def _flagged(folder: Path, names: list[str]) -> bool:
    """The flagging step is done: its comparison covers exactly these models (a demo of an older dqi, with
    fewer models, is compared again), or it wrote why nothing could be compared."""
    if (folder / "not_scored.txt").is_file():
        return True
    table = folder / "comparison.csv"
    if not table.is_file():
        return False
    import pandas as pd

    return sorted(pd.read_csv(table)["name"].astype(str)) == sorted(names)


def _study(name: str) -> Callable[[dict], object]:
    def call(options: dict) -> None:
        from dqi.studies import split_names

        options = dict(options)
        labels, out = options.pop("labels"), options.pop("out")
        if name == "stats":
            from dqi.studies.stats import run_stats

            run_stats(labels, out, by=split_names(options["by"]))
        elif name == "validate":
            from dqi.studies.validate import run_validate

            run_validate(labels, out)
        else:
            from dqi.studies.show import run_show

            run_show(labels, out, **options)
    return call


def _artifacts(options: dict) -> None:
    from dqi.studies.artifact_study import artifact_study

    artifact_study(**options)


def _monitor_drive(options: dict) -> None:
    """`dqi monitor SOURCE --out RECORDS --video-out VIDEO` with no `--run`: the package's flagger on its
    detector's boxes (`Monitor.from_flagger`), through `dqi.monitor.stream.monitor_source`."""
    from dqi.monitor import Monitor, monitor_source

    result = monitor_source(Monitor.from_flagger(), options["source"], records=options["out"],
                            video=options["video_out"])
    if result.failure is not None:
        raise DQIError(f"the monitored drive stopped: {result.failure}")
    print(f"[demo] {result.line}", flush=True)


def _monitored(records: Path, video: Path) -> bool:
    """The monitor step finished: its video is written and its records end with an "ok" summary."""
    if not (records.is_file() and video.is_file()):
        return False
    lines = records.read_text(encoding="utf-8").splitlines()
    try:
        last = json.loads(lines[-1]) if lines else {}
    except ValueError:
        return False
    return last.get("type") == "summary" and last.get("status") == "ok"


def _report(options: dict) -> None:
    from dqi.report.html import write_report

    write_report(options["folders"], options["out"], title=options["title"])


def run_demo(config: DemoConfig, *, restart: bool = False) -> Path:
    """Run (or resume) the demo; returns the path of the report. `restart`: remove an earlier demo's outputs first."""
    out = Path(config.out)
    world, detections, labels = out / "world", out / "detections.json", out / "labels.parquet"
    runs, studies = out / "runs", out / "studies"
    if config.scenes < 10:
        raise ConfigError(f"--scenes must be at least 10 for a train/val split, got {config.scenes}")
    parse_size(config.size)  # a bad size is refused before any step runs
    if not (config.drive_seconds >= 0 and math.isfinite(config.drive_seconds)):
        raise ConfigError(f"--drive-seconds must be 0 (no drive) or more, got {config.drive_seconds}")
    from dqi.studies.artifact_study import parse_levels

    parse_levels(config.levels)  # ... and levels, which only the last step reads
    check_detector(config.detector)
    if config.detector_preset is not None:
        from dqi.detectors.presets import get_preset

        get_preset(config.detector_preset)  # an unknown preset is refused before any step runs
    if restart:
        for name in OUTPUTS:
            path = out / name
            if path.is_dir():
                shutil.rmtree(path)
            else:
                path.unlink(missing_ok=True)
    _check_manifest(out, config)
    stages = Stages(out, "demo", "the demo")
    started = time.perf_counter()
    from dqi.synth import is_generated

    stages.run("synth", lambda: is_generated(world, config.scenes), steps.synth, command="synth",
               options={"out": world, "n": config.scenes, "seed": config.seed, "size": config.size,
                        "workers": config.workers, "no_progress": True})
    dataset = f"kitti:{world}"
    # the CPU for detection, training and evaluation: the demo's tables are the same on any machine
    stages.run("detect", detections.is_file, steps.detect, command="detect",
               options={"dataset": dataset, "detector": config.detector, "preset": config.detector_preset,
                        "out": detections, "batch_size": 8, "device": "cpu"})
    stages.run("label", labels.is_file, steps.label, command="label",
               options={"dataset": dataset, "detections": detections, "out": labels, "workers": config.workers,
                        "no_progress": True})

    def train_and_eval(name: str, model: dict, train_labels: Path) -> None:
        run_dir = runs / name
        model = {**model, "detections": detections, "dataset": dataset} if model.get("detections") else model
        train = {"labels": train_labels, **model, "recipe": "fast", "epochs": config.epochs,
                 "batch_size": config.batch_size, "lr": config.lr, "lr_min": config.lr_min, "seed": config.seed,
                 "workers": config.loader_workers,
                 "device": "cpu", "image_size": config.image_size, "out": run_dir}
        stages.run(f"train {name}", lambda d=run_dir: (d / "summary.json").is_file(), _train, command="train",
                   options=train)
        stages.run(f"eval {name}", lambda d=run_dir: (d / "eval.json").is_file() and (d / "predictions.csv").is_file(),
                   _eval, command="eval", options={"run": run_dir, "labels": labels, "loader_workers": 0,
                                                   "device": "cpu"})

    models, not_fitted = fitting_models(labels)
    for name, why in not_fitted.items():
        print(f"[demo] {name}: not fitted, {why}", flush=True)
    for name, model in models:
        train_and_eval(name, model, labels)
    # the augmented world: the same frame ids (so the same split), half of them degraded, labelled alike
    augmented = out / "augmented"
    augmented_detections, augmented_labels = out / "augmented_detections.json", out / "augmented_labels.parquet"
    stages.run("augment", (augmented / "augment.json").is_file, steps.augment, command="augment",
               options={"dataset": dataset, "out": augmented, "artifacts": config.augment_artifacts,
                        "levels": "0:1", "fraction": config.augment_fraction, "seed": config.seed,
                        "no_progress": True})
    stages.run("detect augmented", augmented_detections.is_file, steps.detect, command="detect",
               options={"dataset": f"kitti:{augmented}", "detector": config.detector,
                        "preset": config.detector_preset, "out": augmented_detections, "batch_size": 8,
                        "device": "cpu"})
    stages.run("label augmented", augmented_labels.is_file, steps.label, command="label",
               options={"dataset": f"kitti:{augmented}", "detections": augmented_detections,
                        "out": augmented_labels, "workers": config.workers, "no_progress": True})
    train_and_eval(*AUGMENTED, augmented_labels)
    # the monitor's question on the demo's own test frames: which prediction flags the failing frames? With the
    # models, the flagger that ships (fitted on 2000 frames of another world) and the DQI label itself
    shipped, oracle = runs / SHIPPED / "predictions.csv", runs / ORACLE / "predictions.csv"
    if config.detector in ("default", "default-fast"):
        stages.run("score the shipped flagger", shipped.is_file, _score_shipped, command="predict",
                   options={"input": str(world / "image_2"), "detections": detections, "dataset": dataset,
                            "out": shipped})
    stages.run("the DQI label as a flag", oracle.is_file, lambda: _dqi_label({"labels": labels, "out": oracle}))
    flagging = studies / "flagging"
    names = [name for name, _ in (*models, AUGMENTED)] + [SHIPPED] * shipped.is_file() + [ORACLE]
    files = [f"{name}={runs / name / 'predictions.csv'}" for name in names]
    stages.run("flagging", lambda: _flagged(flagging, names), _flagging,
               command="operating-points", options={"labels": labels, "predictions": files, "bad": FAILING,
                                                    "resamples": 1000, "out": flagging})
    label_studies = (("stats", {"by": "timeofday,weather,exposure"}), ("validate", {}),
                     ("show", {"n": 4, "detections": detections, "dataset": dataset}))
    for study, extra in label_studies:
        folder = studies / study
        stages.run(study, lambda f=folder: (f / "study.json").is_file(), _study(study), command=study,
                   options={"labels": [labels], "out": folder, **extra})
    folder = studies / "artifacts"
    spanet = runs / AUGMENTED[0]
    stages.run("artifacts", lambda: (folder / "summary.csv").is_file() and (folder / "study.json").is_file(),
               _artifacts, command="artifacts",
               options={"dataset": dataset, "detector": config.detector, "artifacts": config.artifacts,
                        "levels": config.levels, "frames": spanet / "split.csv", "split": "val",
                        "limit": config.artifact_frames, "run": spanet, "seed": config.seed, "device": "cpu",
                        "out": folder})
    if config.drive_seconds > 0:  # what ships, on a drive in time
        from dqi.synth.drive import is_generated as drive_generated

        drive, records, video = out / "drive", out / "monitor" / "drive.jsonl", out / "monitor" / "drive.mp4"
        stages.run("synth drive", lambda: drive_generated(drive, 1), steps.synth, command="synth",
                   options={"out": drive, "drive": True, "n": 1, "seed": config.drive_seed, "size": config.size,
                            "seconds": f"{config.drive_seconds:g}", "clean_share": 0.0, "workers": config.workers,
                            "no_progress": True})
        stages.run("monitor drive", lambda: _monitored(records, video), _monitor_drive, command="monitor",
                   options={"source": drive / "training" / "image_02" / "0000", "out": records, "video_out": video})
    report = out / "report.html"
    _write_timings(out, stages.timings, time.perf_counter() - started)
    stages.run("report", report.is_file, _report, command="report",
               options={"folders": [out], "out": report, "title": "dqi demo: the built-in world"}, always=True)
    print(summary_table(out, stages.timings, time.perf_counter() - started))
    return report


def fitting_models(labels: Path) -> tuple[list[tuple[str, dict]], dict[str, str]]:
    """The `MODELS` the demo's train frames can fit, and why each other one cannot.

    A closed-form model of P parameters needs at least P train frames (`closed_form.parameter_count`): the
    detection summary's plane has 24, more than a tiny world's split gives (`--scenes 12`: about 7).
    """
    from dqi.quality.labels import read_labels
    from dqi.training.closed_form import CLOSED_FORM, parameter_count
    from dqi.training.config import TrainConfig

    frame_ids = read_labels(labels, required=("frame_id",))["frame_id"].astype(str).tolist()
    train = len(TrainConfig(labels=str(labels)).split(frame_ids).train)
    models, not_fitted = [], {}
    for name, model in MODELS:
        parameters = parameter_count(model["model"]) if model["model"] in CLOSED_FORM else 0
        if train < parameters:
            not_fitted[name] = f"{train} train frames cannot fit its {parameters} parameters"
        else:
            models.append((name, model))
    return models, not_fitted


def _check_manifest(out: Path, config: DemoConfig) -> None:
    """Refuse to mix two demos in one folder: steps are skipped by their outputs, which would be stale."""
    import dataclasses

    wanted = {k: v for k, v in dataclasses.asdict(config).items() if k not in _RUNTIME}
    check_manifest(out / "demo.json", wanted, "choose another --out or delete the folder")


def _write_timings(out: Path, timings: list[tuple[str, float, str]], total: float) -> None:
    lines = ["step,seconds,status", *(f"{name},{seconds:.1f},{status}" for name, seconds, status in timings),
             f"total,{total:.1f},"]
    write_atomic(out / "timings.csv", "\n".join(lines) + "\n")


def summary_table(out: Path, timings: list[tuple[str, float, str]], total: float) -> str:
    """The one-screen summary: models' metrics, label statistics, DQI vs accuracy, artifact trends, timings."""
    import pandas as pd

    width = max(len(name) for name, _ in (*MODELS, AUGMENTED)) + 2  # the names' column
    lines = [f"\n== dqi demo: {out} ==",
             f"{'model':<{width}}{'R2':>8}{'SRCC':>8}{'PLCC':>8}{'RMSE':>8}  frames (split)"]
    for name, _ in (*MODELS, AUGMENTED):
        path = out / "runs" / name / "eval.json"
        if path.is_file():
            result = json.loads(path.read_text())
            m = result.get("metrics", {})
            lines.append(f"{name:<{width}}{m.get('r2', float('nan')):>8.3f}{m.get('srcc', float('nan')):>8.3f}"
                         f"{m.get('plcc', float('nan')):>8.3f}{m.get('rmse', float('nan')):>8.2f}  {result.get('n')}"
                         f" ({result.get('split')})")
    stats = out / "studies" / "stats" / "summary.csv"
    if stats.is_file():
        row = pd.read_csv(stats).query("grouping == 'dataset'").iloc[0]
        lines.append(f"labels: {int(row['n'])} frames, DQI mean {row['mean']:.2f}, std {row['std']:.2f}")
    validate = out / "studies" / "validate" / "correlations.csv"
    if validate.is_file():
        table = pd.read_csv(validate).query("score == 'dqi'")
        lines.append("DQI vs per-frame accuracy: " + ", ".join(f"{r.accuracy} SRCC {r.srcc:.2f}"
                                                              for r in table.itertuples()))
    trends = out / "studies" / "artifacts" / "summary.csv"
    if trends.is_file():
        lines.append(f"artifacts study, predicted by {AUGMENTED[0]} (trained on augmented frames)")
        levels_path = out / "studies" / "artifacts" / "levels.csv"
        predicted = pd.read_csv(levels_path) if levels_path.is_file() else None
        lines.append(f"{'artifact':<10}{'DQI from':>10}{'to':>8}{'change':>9}{'pred from':>11}{'to':>8}"
                     f"{'same sign':>11}{'mAP from':>10}{'to':>7}  paper   (mAP@0.5: COCO 101-point)")
        for r in pd.read_csv(trends).itertuples():
            pred = predicted[predicted.artifact == r.artifact].sort_values("level") if predicted is not None else None
            first, last = (pred.pred_mean.iloc[0], pred.pred_mean.iloc[-1]) if pred is not None and len(pred) else \
                (float("nan"), float("nan"))
            same = "yes" if (last - first) * (r.dqi_to - r.dqi_from) > 0 else "no"
            lines.append(f"{r.artifact:<10}{r.dqi_from:>10.2f}{r.dqi_to:>8.2f}{r.change_pct:>8.1f}%{first:>11.2f}"
                         f"{last:>8.2f}{same:>11}{r.map50_from:>10.3f}{r.map50_to:>7.3f}  {r.paper} ({r.measured})")
    flagging = out / "studies" / "flagging" / "comparison.csv"
    if flagging.is_file():
        table = pd.read_csv(flagging)
        lines.append(f"flagging failing frames ({FAILING}) on the test frames, {int(table.n.iloc[0])} frames, "
                     f"{int(table.n_bad.iloc[0])} failing: AUROC [95% CI]")
        lines.extend(f"  {r.name:<{width}}{r.auroc:.3f} [{r.auroc_lo:.3f}, {r.auroc_hi:.3f}]"
                     for r in table.sort_values("auroc", ascending=False).itertuples())
    elif (out / "studies" / "flagging" / "not_scored.txt").is_file():
        lines.append("flagging failing frames: not scored, "
                     + (out / "studies" / "flagging" / "not_scored.txt").read_text().strip())
    records = out / "monitor" / "drive.jsonl"
    if records.is_file():
        from dqi.report.monitor import read_records

        _, alarms, summary = read_records(records)
        if summary is not None:
            starts = ", ".join(f"{a['start_time']:.1f}-{a['end_time']:.1f} s" for a in alarms) or "none"
            lines.append(f"monitored drive ({out / 'drive'}, the shipped flagger on default-fast): "
                         f"{summary['frames_processed']} frames, alarms {starts}; {out / 'monitor' / 'drive.mp4'}")
    lines.append("time: " + ", ".join(f"{name} {seconds:.0f}s" for name, seconds, status in timings
                                      if status == "ran") + f"; total {total / 60:.1f} min")
    lines.append(f"report: {out / 'report.html'}")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = DemoConfig()
    add_out(parser, "DIR", "output folder; a rerun skips the finished steps", default=defaults.out)
    parser.add_argument("--scenes", type=positive_int, metavar="N", default=defaults.scenes,
                        help="synthetic scenes (60%% DQI-train, 20%% DQI-val, 20%% DQI-test)")
    parser.add_argument("--size", metavar="WxH", default=defaults.size, help="scene size")
    parser.add_argument("--seed", type=int, metavar="N", default=defaults.seed, help="world and training seed")
    parser.add_argument("--epochs", type=positive_int, metavar="N", default=defaults.epochs,
                        help="training epochs of each model")
    parser.add_argument("--batch-size", type=positive_int, metavar="N", default=defaults.batch_size,
                        help="training batch")
    parser.add_argument("--lr", type=float, metavar="X", default=defaults.lr, help="initial learning rate")
    parser.add_argument("--lr-min", type=float, metavar="X", default=defaults.lr_min,
                        help="final learning rate of the cosine")
    parser.add_argument("--artifact-frames", type=positive_int, metavar="N", default=defaults.artifact_frames,
                        help="validation frames of the artifact study")
    parser.add_argument("--artifacts", metavar="NAMES", default=defaults.artifacts,
                        help="artifacts of the study, comma separated")
    parser.add_argument("--levels", metavar="LEVELS", default=defaults.levels,
                        help="artifact levels, start:stop:step or a comma list")
    parser.add_argument("--augment-artifacts", metavar="NAMES", default=defaults.augment_artifacts,
                        help="artifacts of the augmented world the artifact study's SPA-NET trains on")
    parser.add_argument("--augment-fraction", type=float, metavar="X", default=defaults.augment_fraction,
                        help="share of the augmented world's frames that carry an artifact")
    add_workers(parser, "processes of synthesis and labelling; auto: every core")
    add_loader_workers(parser, defaults.loader_workers)
    parser.add_argument("--detector", metavar="SPEC", default=defaults.detector, help="detector spec")
    parser.add_argument("--detector-preset", metavar="NAME", default=defaults.detector_preset,
                        type=lambda name: None if name == "none" else name,
                        help="the detector's thresholds: yolov4 (those the failing frames are defined at), "
                             "dino, or none (the detector's own)")
    parser.add_argument("--drive-seconds", type=float, metavar="X", default=defaults.drive_seconds,
                        help="length of the monitored drive (0: no drive)")
    parser.add_argument("--drive-seed", type=int, metavar="N", default=defaults.drive_seed,
                        help="the monitored drive's seed (`dqi synth --drive`)")
    parser.add_argument("--image-size", type=positive_int, metavar="N", default=None,
                        help="model input side (default: the preset's)")
    add_restart(parser, "remove the outputs of an earlier demo in --out")


def run(args: argparse.Namespace) -> int:
    from dqi._util.files import check_output

    check_output(args.out, "dir")
    config = DemoConfig(**{item.name: getattr(args, item.name) for item in fields(DemoConfig)})
    report = run_demo(config, restart=args.restart)
    print(f"dqi demo: open {report}", file=sys.stderr)
    return 0
