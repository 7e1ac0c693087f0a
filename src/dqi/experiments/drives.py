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

__all__ = ["BASELINE", "drive_frames", "drive_bootstrap", "per_frame_rows", "event_rows", "markdown"]

BASELINE = "confidence"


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
