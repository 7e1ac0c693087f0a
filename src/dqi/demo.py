"""`dqi demo --out runs/demo`: the whole pipeline on the built-in synthetic world, one command.

It runs the project's own commands in order, each in this process, and writes each command line
to `OUT/commands.txt` so every step can be rerun by hand:

1. `dqi synth`: the world (KITTI layout, scene attributes);
2. `dqi detect`: the default detector over it;
3. `dqi label`: per-frame DQI labels;
4. `dqi train` + `dqi eval`: the `small` SPA-NET and the ViT baseline, on the same split;
5. `dqi stats`, `dqi validate`, `dqi show`: the label studies;
6. `dqi artifacts`: the artifact study on held-out (validation) frames, with SPA-NET's prediction;
7. `dqi report`: one HTML file with all of it.

A step whose output is complete is skipped; the commands that can resume (detect, label, train,
artifacts) pick up a killed run. The default detector must exist: without its weights the demo
stops at once and says how to make them.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from dqi._util.files import write_atomic
from dqi._util.images import parse_size
from dqi._util.journal import check_manifest
from dqi.errors import ConfigError, DQIError


@dataclass(frozen=True)
class DemoConfig:
    """Settings of the demo; the defaults fit in about 15 minutes on a 2-core CPU.

    Attributes:
        out: output folder.
        scenes: synthetic scenes (split 60/40 into DQI-train and DQI-val).
        size: scene size WIDTHxHEIGHT; the default detector was trained at 621x188.
        epochs, batch_size, lr, lr_min: training of both models (a higher rate than the paper's
            2e-5, which needs far more than a few epochs from scratch).
        artifact_frames: validation frames of the artifact study; levels: its coefficients.
        workers: processes for labelling and data loading.
        detector: detector spec.
    """

    out: str = "runs/demo"
    scenes: int = 320
    size: str = "621x188"
    seed: int = 0
    epochs: int = 6
    batch_size: int = 16
    lr: float = 5e-4
    lr_min: float = 1e-5
    artifact_frames: int = 12
    artifacts: str = "fog,darken,brighten,speed"
    levels: str = "0:1:0.25"
    workers: int = 2
    detector: str = "default"
    image_size: int | None = None


MODELS = (("spanet_small", ["--model", "spanet", "--preset", "small"]),
          ("vit_small", ["--model", "vit", "--preset", "small"]))


class _Steps:
    """Runs dqi commands in-process, logs them and their wall time, and skips those already done."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.timings: list[tuple[str, float, str]] = []
        out.mkdir(parents=True, exist_ok=True)
        self.log = out / "commands.txt"

    def run(self, name: str, argv: list[str], done: Callable[[], bool], *, always: bool = False) -> None:
        from dqi.cli import main

        line = "dqi " + " ".join(shlex.quote(a) for a in argv)
        if not always and done():
            self.timings.append((name, 0.0, "done before"))
            print(f"[demo] {name}: done before, skipped", flush=True)
            return
        print(f"[demo] {name}: {line}", flush=True)
        before = self.log.read_text(encoding="utf-8") if self.log.is_file() else ""
        write_atomic(self.log, before + line + "\n")  # rewritten whole: a kill never leaves half a line
        start = time.perf_counter()
        code = main(argv)
        seconds = time.perf_counter() - start
        if code != 0 or not done():
            raise DQIError(f"step {name!r} failed (exit status {code}): {line}\nFinished steps are kept; "
                           f"fix the cause and run the demo again to go on.")
        self.timings.append((name, seconds, "ran"))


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


def run_demo(config: DemoConfig) -> Path:
    """Run (or resume) the demo; returns the path of the report."""
    out = Path(config.out)
    world, detections, labels = out / "world", out / "detections.json", out / "labels.parquet"
    runs, studies = out / "runs", out / "studies"
    if config.scenes < 10:
        raise ConfigError(f"--scenes must be at least 10 for a train/val split, got {config.scenes}")
    parse_size(config.size)  # a bad size is refused before any step runs
    check_detector(config.detector)
    _check_manifest(out, config)
    steps = _Steps(out)
    started = time.perf_counter()
    steps.run("synth", ["synth", str(world), "--n", str(config.scenes), "--seed", str(config.seed), "--size",
                        config.size, "--workers", str(config.workers), "--no-progress"],
              lambda: _synth_done(world, config.scenes))
    dataset = f"kitti:{world}"
    steps.run("detect", ["detect", "--dataset", dataset, "--detector", config.detector, "--out", str(detections),
                         "--batch", "8"], detections.is_file)
    steps.run("label", ["label", "--dataset", dataset, "--detections", str(detections), "--out", str(labels),
                        "--workers", str(config.workers), "--no-progress"], labels.is_file)
    for name, model in MODELS:
        run_dir = runs / name
        train = ["train", "--labels", str(labels), *model, "--epochs", str(config.epochs), "--batch-size",
                 str(config.batch_size), "--lr", str(config.lr), "--lr-min", str(config.lr_min), "--seed",
                 str(config.seed), "--workers", str(config.workers), "--device", "cpu", "--out", str(run_dir)]
        if config.image_size:
            train += ["--image-size", str(config.image_size)]
        if (run_dir / "last.pt").is_file():
            train.append("--resume")
        steps.run(f"train {name}", train, lambda d=run_dir: (d / "summary.json").is_file())
        steps.run(f"eval {name}", ["eval", str(run_dir), "--labels", str(labels), "--workers", "0", "--device", "cpu"],
                  lambda d=run_dir: (d / "eval.json").is_file())
    label_studies = (("stats", ["--by", "timeofday,weather,exposure"]), ("validate", []),
                     ("show", ["--n", "4", "--detections", str(detections), "--dataset", dataset]))
    for study, extra in label_studies:
        folder = studies / study
        steps.run(study, [study, str(labels), "--out", str(folder), *extra],
                  lambda f=folder: (f / "study.json").is_file())
    folder = studies / "artifacts"
    spanet = runs / MODELS[0][0]
    steps.run("artifacts", ["artifacts", "--dataset", dataset, "--detector", config.detector, "--artifact",
                            config.artifacts, "--levels", config.levels, "--frames", str(spanet / "split.csv"),
                            "--split", "val", "--limit", str(config.artifact_frames), "--model", str(spanet),
                            "--seed", str(config.seed), "--out", str(folder)],
              lambda: (folder / "summary.csv").is_file() and (folder / "study.json").is_file())
    report = out / "report.html"
    _write_timings(out, steps.timings, time.perf_counter() - started)
    steps.run("report", ["report", str(out), "--out", str(report), "--title", "dqi demo: the built-in world"],
              report.is_file, always=True)
    print(summary_table(out, steps.timings, time.perf_counter() - started))
    return report


def _check_manifest(out: Path, config: DemoConfig) -> None:
    """Refuse to mix two demos in one folder: steps are skipped by their outputs, which would be stale."""
    import dataclasses

    wanted = {k: v for k, v in dataclasses.asdict(config).items() if k not in ("out", "workers")}
    check_manifest(out / "demo.json", wanted, "choose another --out or delete the folder")


def _synth_done(world: Path, scenes: int) -> bool:
    return (world / "attributes.csv").is_file() and len(list((world / "image_2").glob("*.png"))) >= scenes


def _write_timings(out: Path, timings: list[tuple[str, float, str]], total: float) -> None:
    lines = ["step,seconds,status", *(f"{name},{seconds:.1f},{status}" for name, seconds, status in timings),
             f"total,{total:.1f},"]
    write_atomic(out / "timings.csv", "\n".join(lines) + "\n")


def summary_table(out: Path, timings: list[tuple[str, float, str]], total: float) -> str:
    """The one-screen summary: models' metrics, label statistics, DQI vs accuracy, artifact trends, timings."""
    import pandas as pd

    lines = [f"\n== dqi demo: {out} ==", f"{'model':<14}{'R2':>8}{'SRCC':>8}{'PLCC':>8}{'RMSE':>8}  val frames"]
    for name, _ in MODELS:
        path = out / "runs" / name / "eval.json"
        if path.is_file():
            result = json.loads(path.read_text())
            m = result.get("metrics", {})
            lines.append(f"{name:<14}{m.get('r2', float('nan')):>8.3f}{m.get('srcc', float('nan')):>8.3f}"
                         f"{m.get('plcc', float('nan')):>8.3f}{m.get('rmse', float('nan')):>8.2f}  {result.get('n')}")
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
        lines.append(f"{'artifact':<10}{'DQI from':>10}{'to':>8}{'change':>9}{'mAP from':>10}{'to':>7}  paper"
                     "   (mAP@0.5: COCO 101-point)")
        for r in pd.read_csv(trends).itertuples():
            lines.append(f"{r.artifact:<10}{r.dqi_from:>10.2f}{r.dqi_to:>8.2f}{r.change_pct:>8.1f}%"
                         f"{r.map50_from:>10.3f}{r.map50_to:>7.3f}  {r.paper} ({r.measured})")
    lines.append("time: " + ", ".join(f"{name} {seconds:.0f}s" for name, seconds, status in timings
                                      if status == "ran") + f"; total {total / 60:.1f} min")
    lines.append(f"report: {out / 'report.html'}")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = DemoConfig()
    parser.add_argument("--out", default=defaults.out, help=f"output folder (default {defaults.out})")
    parser.add_argument("--scenes", type=int, default=defaults.scenes, help=f"default {defaults.scenes}")
    parser.add_argument("--size", default=defaults.size, help=f"scene size WxH (default {defaults.size})")
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--epochs", type=int, default=defaults.epochs, help=f"default {defaults.epochs}")
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--lr", type=float, default=defaults.lr, help=f"default {defaults.lr}")
    parser.add_argument("--lr-min", type=float, default=defaults.lr_min)
    parser.add_argument("--artifact-frames", type=int, default=defaults.artifact_frames,
                        help=f"validation frames of the artifact study (default {defaults.artifact_frames})")
    parser.add_argument("--artifacts", default=defaults.artifacts, help=f"default {defaults.artifacts}")
    parser.add_argument("--levels", default=defaults.levels, help=f"default {defaults.levels}")
    parser.add_argument("--workers", type=int, default=defaults.workers)
    parser.add_argument("--detector", default=defaults.detector, help="detector spec (default: default)")
    parser.add_argument("--image-size", type=int, default=None, help="model input side (default: the preset's)")


def run(args: argparse.Namespace) -> int:
    config = DemoConfig(out=args.out, scenes=args.scenes, size=args.size, seed=args.seed, epochs=args.epochs,
                        batch_size=args.batch_size, lr=args.lr, lr_min=args.lr_min,
                        artifact_frames=args.artifact_frames, artifacts=args.artifacts, levels=args.levels,
                        workers=args.workers, detector=args.detector, image_size=args.image_size)
    report = run_demo(config)
    print(f"dqi demo: open {report}", file=sys.stderr)
    return 0
