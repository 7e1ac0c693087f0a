"""`dqi assess --drives`: the benchmark's predictors on drives in time, per frame and as a monitor.

A frame test set says how well a score ranks frames; drives (`dqi synth --drive`: sequences at 10 frames/s
with a schedule of failure episodes) say what a vehicle gets from it: how soon an alarm comes when the
detector starts to fail, how often one comes when it does not. `study(out)` runs on a `dqi assess` folder
whose predictors are trained:

1. drives: validation drives (seed S + 2000) and test drives (seed S + 3000), `dqi synth --drive`, never
   trained on; detected by the run's detector (`--score-threshold 0.05`, then the preset's boxes) and labelled
   (`dqi label`), as the frame test sets are;
2. every trained predictor predicts every drive frame (`dqi eval --split all --predictions`);
3. per frame: AUROC of failing frames (F1 < 0.5) on the test drives, with the paired difference against
   `confidence`; the intervals resample whole drives (frames of one drive are not independent);
4. as a monitor (`dqi.experiments.events`): the threshold, smoothing and k of each predictor tuned on the
   validation drives only, then on the test drives the share of failure episodes alarmed (within 1 s of
   onset), time to alarm, false alarms per hour outside failures and the time alarmed there;
5. OUT/drives/results.csv and results.md, and a figure per test drive (OUT/drives/figures/): the scores,
   thresholds, alarms, the schedule's episodes and the failing frames over time (`dqi report OUT` shows them).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from dqi.errors import DataError
from dqi.experiments import events

__all__ = ["BASELINE", "DRIVE_SETS", "DriveLayout", "study", "drive_frames", "drive_bootstrap", "per_frame_rows",
           "event_rows", "markdown"]

BASELINE = "confidence"
DRIVE_SETS = {"val": 2000, "test": 3000}  # drive set -> its seed, added to the run's: worlds no model trained on


class DriveLayout:
    """The paths of OUT/drives/: the drive worlds, their detections and labels, predictions, results."""

    def __init__(self, run: str | Path) -> None:
        self.root = Path(run) / "drives"

    def world(self, name: str) -> Path:
        return self.root / name

    def spec(self, name: str) -> str:
        return f"kitti-tracking:{self.world(name)}"

    def detections(self, name: str, *, raw: bool = False) -> Path:
        return self.root / "data" / (f"{name}.raw.detections.json" if raw else f"{name}.detections.json")

    def labels(self, name: str) -> Path:
        return self.root / "data" / f"{name}.labels.parquet"

    def predictions(self, predictor: str, name: str) -> Path:
        return self.root / "predictions" / predictor / f"{name}.csv"

    def eval(self, predictor: str, name: str) -> Path:
        return self.root / "predictions" / predictor / f"eval_{name}.json"

    @property
    def results(self) -> Path:
        return self.root / "results.csv"

    @property
    def results_md(self) -> Path:
        return self.root / "results.md"

    @property
    def figures(self) -> Path:
        return self.root / "figures"


def _threshold(spec: str, raw: Path, detections: Path) -> None:
    """The preset's boxes of the raw detections (`dqi.experiments.assess.at_preset`)."""
    from dqi.datasets import open_dataset, read_detections, write_coco_results
    from dqi.detectors import get_preset
    from dqi.experiments.assess import at_preset
    from dqi.experiments.settings import DETECTOR_PRESET

    dataset = open_dataset(spec)
    kept = at_preset(read_detections(raw, dataset), get_preset(DETECTOR_PRESET).score_threshold)
    write_coco_results(detections, kept, dataset)


def _oracle(labels: Path, target: str, out: Path, marker: Path) -> None:
    import json

    from dqi._util.files import write_atomic, write_csv
    from dqi.quality.labels import read_labels, target_values

    table = read_labels(labels)
    values = target_values(table, target, labels)
    write_csv(out, pd.DataFrame({"frame_id": table["frame_id"], target: values, "pred": values}))
    write_atomic(marker, json.dumps({"oracle": target, "n": len(table)}) + "\n")


def study(settings, *, drives: int = 8, seconds: str = "30:60", clean_share: float = 0.4) -> pd.DataFrame:
    """Run (or resume) the drive study of the `dqi assess` folder `settings.out` (module docstring); returns the
    per-frame and monitor rows (also OUT/drives/results.csv)."""
    import json

    from dqi._util.files import write_atomic, write_csv
    from dqi.experiments import steps
    from dqi.experiments.layout import TEST_SETS, RunLayout
    from dqi.experiments.predictors import chosen
    from dqi.experiments.settings import DETECTOR_PRESET, RAW_SCORE
    from dqi.experiments.stages import Stages
    from dqi.quality.labels import read_labels
    from dqi.synth.drive import is_generated

    runs, layout = RunLayout(settings.out), DriveLayout(settings.out)
    settings = _world_settings(settings, runs.manifest)
    predictors = [p for p in chosen(settings) if runs.eval(p.name, TEST_SETS[0]).is_file()]
    if not any(p.name == BASELINE for p in predictors):
        raise DataError(f"--drives needs the {BASELINE} predictor trained in {settings.out} (its baseline); run "
                        f"`dqi assess --out {settings.out} --predictors {BASELINE},...` first")
    _same_drives(layout, {"drive_count": int(drives), "drive_seconds": str(seconds),
                          "drive_clean_share": float(clean_share)})
    stages = Stages(layout.root, "drives", f"dqi assess --out {settings.out} --drives")
    backend = {"backend": settings.backend, "ray_address": settings.ray_address}
    for name, offset in DRIVE_SETS.items():
        world, raw, detections = layout.world(name), layout.detections(name, raw=True), layout.detections(name)
        stages.run(f"synth {name} drives ({drives}, seed {settings.seed + offset})",
                   lambda w=world: is_generated(w, drives), steps.synth, command="synth",
                   options={"out": world, "drive": True, "n": drives, "seed": settings.seed + offset,
                            "size": settings.size, "seconds": seconds, "clean_share": clean_share,
                            "workers": settings.workers, "no_progress": True})
        stages.run(f"detect {name} drives (score > {RAW_SCORE})", raw.is_file, steps.detect, command="detect",
                   options={"dataset": layout.spec(name), "out": raw, "detector": settings.detector, "batch_size": 8,
                            "preset": DETECTOR_PRESET, "score_threshold": RAW_SCORE, "device": settings.device,
                            **backend})
        stages.run(f"threshold {name} drives at the {DETECTOR_PRESET} preset", detections.is_file,
                   lambda n=name, r=raw, d=detections: _threshold(layout.spec(n), r, d))
        stages.run(f"label {name} drives", layout.labels(name).is_file, steps.label, command="label",
                   options={"dataset": layout.spec(name), "detections": detections, "out": layout.labels(name),
                            "workers": settings.workers, **backend, "no_progress": True})
        for predictor in predictors:
            out, marker = layout.predictions(predictor.name, name), layout.eval(predictor.name, name)
            label = f"predict {predictor.name} on the {name} drives"
            if predictor.oracle:
                stages.run(label, marker.is_file,
                           lambda p=predictor, n=name, o=out, m=marker: _oracle(layout.labels(n), p.target, o, m))
                continue
            stages.run(label, marker.is_file, steps.evaluate, command="eval",
                       options={"run": runs.run(predictor.name), "labels": layout.labels(name), "out": marker,
                                "split": "all", "predictions": out, "batch_size": 16, "loader_workers": 0,
                                "device": settings.device,
                                "detections": layout.detections(name, raw=predictor.raw),
                                "dataset": layout.spec(name)})
    names = [p.name for p in predictors]
    tables, schedules = {}, {}
    for name in DRIVE_SETS:
        labels = read_labels(layout.labels(name), required=("frame_id", "image_path", "f1"))
        tables[name] = drive_frames(labels, {n: pd.read_csv(layout.predictions(n, name), dtype={"frame_id": str})
                                             for n in names})
        schedules[name] = _schedule_table(layout.world(name))
    frame_rows = per_frame_rows(tables["test"], names, resamples=settings.resamples, seed=settings.seed)
    monitor_rows, chosen_settings, failed, survived = event_rows(tables["val"], tables["test"], schedules["val"],
                                                                 schedules["test"], names)
    rows = pd.DataFrame([{"table": "per_frame", **r} for r in frame_rows] +
                        [{"table": "monitor", **r} for r in monitor_rows])
    write_csv(layout.results, rows, float_format="%.4f")
    write_atomic(layout.results_md, markdown(frame_rows, monitor_rows) + "\n")
    write_atomic(layout.root / "episodes.json", json.dumps(
        {"failed": [e.__dict__ for e in failed], "survived": [e.__dict__ for e in survived]}, indent=1) + "\n")
    _figures(layout, tables["test"], schedules["test"], failed, chosen_settings)
    print(markdown(frame_rows, monitor_rows))
    return rows


def _same_drives(layout: DriveLayout, wanted: dict) -> None:
    """Record the drives' settings in OUT/drives/drives.json on the first run; ConfigError when a rerun asks for
    others (its detections and labels would silently cover the old drives only)."""
    import json

    from dqi._util.files import write_atomic
    from dqi.errors import ConfigError

    path = layout.root / "drives.json"
    if path.is_file():
        try:
            made = json.loads(path.read_text(encoding="utf-8"))
        except ValueError as error:
            raise DataError(f"not readable JSON ({error}); delete it with the folder to start the drives again",
                            path) from None
        if made != wanted:
            def flags(values: dict) -> str:
                return " ".join(f"--{key.replace('_', '-')} {value}" for key, value in values.items())

            raise ConfigError(f"{layout.root} holds the drives of {flags(made)}, not {flags(wanted)}: give the "
                              f"same flags to resume it, or delete {layout.root} (or use another --out) for others")
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(wanted, indent=1) + "\n")


def _world_settings(settings, manifest: Path):
    """`settings` with the detector, frame size and seed of the run's world (its manifest): the drives are
    detected as its frames were, whatever flags this command was given; ConfigError for a `default` world
    whose weights are not the ones `--detector` names today."""
    import dataclasses

    from dqi._util.journal import read_manifest
    from dqi.errors import ConfigError
    from dqi.experiments.settings import detector_digest

    world = read_manifest(manifest)
    if world is None:
        raise DataError(f"--drives: {manifest} is missing; run `dqi assess --out {manifest.parent}` first")
    detector = settings.detector if world["detector"] == "default" else world["detector"]
    if detector_digest(detector) != world["detector_sha256"]:
        raise ConfigError(f"--drives: the run's frames were detected by {world['detector']} of sha256 "
                          f"{world['detector_sha256'][:12]}; give --detector default:FILE of those weights")
    return dataclasses.replace(settings, detector=detector, size=world["size"], seed=world["seed"])


def _schedule_table(world: Path) -> pd.DataFrame:
    """The schedule of a drive folder as events.failure_episodes takes it."""
    from dqi.datasets.kitti_tracking import read_schedule

    rows = [(e.sequence, e.kind, e.start_frame, e.end_frame) for episodes in read_schedule(world).values()
            for e in episodes]
    return pd.DataFrame(rows, columns=["drive", "kind", "start_frame", "end_frame"])


def _figures(layout: DriveLayout, frames: pd.DataFrame, schedule: pd.DataFrame, failed: list[events.Episode],
             chosen: dict[str, events.MonitorSetting], shown: int = 3) -> None:
    """A figure per test drive: the smoothed scores of `BASELINE` and the first `shown` - 1 other predictors, each
    with its tuned threshold and alarms."""
    from dqi.report import plots

    layout.figures.mkdir(parents=True, exist_ok=True)
    names = [BASELINE] + [n for n in chosen if n != BASELINE][:shown - 1]
    failed_spans = {(e.drive, e.start_frame) for e in failed}
    for drive, group in frames.groupby("drive"):
        t = group["timestamp"].to_numpy(float)
        series, alarms = {}, {}
        for name in names:
            series[name], found = events.replay(group, str(drive), name, chosen[name])
            alarms[name] = [(a.raised_s, a.end_s) for a in found]
        episodes = [(row.start_frame / 10.0, row.end_frame / 10.0, row.kind, (drive, row.start_frame) in failed_spans)
                    for row in schedule[schedule["drive"] == drive].itertuples()]
        episodes += [(e.start_s, e.end_s, "", True) for e in failed if e.drive == drive and e.kind == "unscheduled"]
        plots.drive_timeline(t, series, layout.figures / f"drive_{drive}.png",
                             thresholds={n: chosen[n].threshold for n in names}, alarms=alarms, episodes=episodes,
                             failing=group["f1"].to_numpy(float) < events.FAILING_F1, ylabel="smoothed score",
                             title=f"test drive {drive}")


def drive_frames(labels: pd.DataFrame, predictions: dict[str, pd.DataFrame], fps: float = 10.0) -> pd.DataFrame:
    """One row per labelled drive frame: drive, frame, timestamp, f1 and one column per predictor's score.

    The drive and frame come from the image path (`.../image_02/DDDD/FFFFFF.png`, KITTI tracking's layout), the
    timestamp is frame / fps; predictions are `dqi eval --predictions` tables (frame_id, pred).
    """
    for column in ("frame_id", "image_path", "f1"):
        if column not in labels.columns:
            raise DataError(f"the drive labels have no column {column}")
    paths = labels["image_path"].astype(str).map(Path)
    frames = pd.DataFrame({"frame_id": labels["frame_id"].astype(str).to_numpy(),
                           "drive": [p.parent.name for p in paths],
                           "frame": [int(p.stem) if p.stem.isdigit() else -1 for p in paths],
                           "f1": labels["f1"].to_numpy(np.float64)})
    if (frames["frame"] < 0).any():
        bad = paths[frames["frame"].to_numpy() < 0].iloc[0]
        raise DataError("not a drive frame: its file name is not a frame number (KITTI tracking's FFFFFF.png)", bad)
    frames["timestamp"] = frames["frame"] / float(fps)
    for name, table in predictions.items():
        scores = pd.Series(table["pred"].to_numpy(np.float64), index=table["frame_id"].astype(str))
        missing = ~frames["frame_id"].isin(scores.index)
        if missing.any():
            raise DataError(f"{name}: no prediction for {int(missing.sum())} drive frames (e.g. "
                            f"{frames['frame_id'][missing].iloc[0]})")
        frames[name] = scores.loc[frames["frame_id"]].to_numpy()
    return frames.sort_values(["drive", "frame"], kind="stable").reset_index(drop=True)


def drive_bootstrap(frames: pd.DataFrame, score: str, baseline: str | None = None, *, resamples: int = 1000,
                    seed: int = 0, level: float = 0.95) -> dict[str, float]:
    """AUROC of failing frames by `score` (and its difference from `baseline`'s), with percentile intervals
    over resamplings of whole drives with replacement (a draw with one class only is drawn again)."""
    from dqi.monitor.flagging import _auroc

    bad = frames["f1"].to_numpy(np.float64) < events.FAILING_F1
    if bad.all() or not bad.any():
        raise DataError("an AUROC needs failing and passing drive frames")
    values = frames[score].to_numpy(np.float64)
    base = None if baseline is None else frames[baseline].to_numpy(np.float64)
    out = {"auroc": _auroc(values, bad)}
    if base is not None:
        out["auroc_gain"] = out["auroc"] - _auroc(base, bad)
    groups = [np.flatnonzero(frames["drive"].to_numpy() == d) for d in sorted(frames["drive"].unique())]
    rng = np.random.default_rng(seed)
    draws, gains = [], []
    attempts = 0
    while len(draws) < resamples and attempts < 20 * max(1, resamples):
        attempts += 1
        pick = np.concatenate([groups[i] for i in rng.integers(0, len(groups), len(groups))])
        if bad[pick].all() or not bad[pick].any():
            continue
        draws.append(_auroc(values[pick], bad[pick]))
        if base is not None:
            gains.append(draws[-1] - _auroc(base[pick], bad[pick]))
    tail = 100 * (1 - level) / 2
    for name, sample in (("auroc", draws), ("auroc_gain", gains)):
        if name in out:
            out[f"{name}_lo"], out[f"{name}_hi"] = ((float(np.percentile(sample, tail)),
                                                     float(np.percentile(sample, 100 - tail))) if sample
                                                    else (math.nan, math.nan))
    return out


def per_frame_rows(frames: pd.DataFrame, predictors: list[str], *, resamples: int = 1000, seed: int = 0
                   ) -> list[dict]:
    """Per predictor: frames, failing frames, AUROC [interval] and the paired gain over `BASELINE`."""
    bad = frames["f1"].to_numpy(np.float64) < events.FAILING_F1
    rows = []
    for name in predictors:
        baseline = BASELINE if BASELINE in frames.columns and name != BASELINE else None
        row = {"predictor": name, "drives": int(frames["drive"].nunique()), "frames": len(frames),
               "failing": int(bad.sum())}
        row.update(drive_bootstrap(frames, name, baseline, resamples=resamples, seed=seed))
        rows.append(row)
    return rows


def event_rows(val: pd.DataFrame, test: pd.DataFrame, val_schedule: pd.DataFrame, test_schedule: pd.DataFrame,
               predictors: list[str]) -> tuple[list[dict], dict[str, events.MonitorSetting], list[events.Episode],
                                               list[events.Episode]]:
    """Per predictor: the monitor setting tuned on the validation drives and its event figures on both.

    Returns (rows, the setting per predictor, the test drives' failure episodes, those it survived)."""
    val_failed, _ = events.failure_episodes(val, val_schedule)
    test_failed, test_survived = events.failure_episodes(test, test_schedule)
    rows, settings = [], {}
    for name in predictors:
        setting, tuned = events.tune(val, name, val_failed)
        figures = events.event_figures(test, test_failed, events.alarms(test, name, setting))
        settings[name] = setting
        rows.append({"predictor": name, **setting.to_dict(),
                     **{f"val_{key}": tuned[key] for key in ("alarmed_within", "false_per_hour")},
                     **figures, "survived_episodes": len(test_survived)})
    return rows, settings, test_failed, test_survived


def _interval(row, name: str, signed: bool = False) -> str:
    sign = "+" if signed else ""
    value, low, high = row.get(name), row.get(f"{name}_lo"), row.get(f"{name}_hi")
    if value is None or value != value:
        return ""
    return f"{value:{sign}.3f} [{low:{sign}.3f}, {high:{sign}.3f}]"


def markdown(frame_rows: list[dict], monitor_rows: list[dict]) -> str:
    """The two tables of results.md: per frame on the test drives, and the tuned monitor on them."""
    lines = [f"| predictor | drives | frames | failing | AUROC [95% CI, by drive] | AUROC - {BASELINE} [paired] |",
             "|---|---|---|---|---|---|"]
    for r in frame_rows:
        lines.append(f"| {r['predictor']} | {r['drives']} | {r['frames']} | {r['failing']} | {_interval(r, 'auroc')} | "
                     f"{_interval(r, 'auroc_gain', signed=True)} |")
    lines += ["", "| predictor | threshold | ema | k | failure episodes | alarmed | within 1 s | time to alarm "
              "median / p95 s | false alarms / h | alarmed outside failures | (val: within 1 s, false / h) |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]

    def share(x):
        return "" if x != x else f"{100 * x:.0f} %"

    def seconds(x):
        return "" if x != x else f"{x:.1f}"

    for r in monitor_rows:
        lines.append(f"| {r['predictor']} | {r['threshold']:.3f} | {r['ema']} | {r['k']} | {r['episodes']} | "
                     f"{share(r['alarmed'])} | {share(r['alarmed_within'])} | {seconds(r['delay_median_s'])} / "
                     f"{seconds(r['delay_p95_s'])} | {r['false_per_hour']:.1f} ({r['false_alarms']}) | "
                     f"{share(r['alarmed_outside_share'])} | {share(r['val_alarmed_within'])}, "
                     f"{r['val_false_per_hour']:.1f} |")
    return "\n".join(lines)
