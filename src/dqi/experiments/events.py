"""The monitor judged as a system on drives: failure episodes, alarms, time to alarm, false alarms per hour.

Per-frame AUROC says how well a score ranks frames; a vehicle needs to know how soon an alarm comes when the
detector starts to fail and how often one comes on a road it handles. On drives (sequences in time with a
schedule of failure episodes, `dqi synth --drive`), this module:

1. decides the *failure episodes* from the labels alone, before any monitor result (`failure_episodes`): a
   scheduled episode during which the detector's per-frame F1 is below 0.5 on most of its frames (one the
   detector survives is not a failure: an alarm there is a false one), and any run of failing frames outside
   every scheduled episode lasting at least 1 s. An episode's *onset* is its first failing frame: a ramping
   fog bank starts before the detector fails, and time to alarm is counted from the failure, not the schedule;
2. replays the monitor (`dqi.monitor.Monitor`: smoothing, threshold, k low frames to raise, release with
   hysteresis) over a predictor's per-frame scores, drive by drive (`alarms`);
3. scores the alarms against the episodes (`event_figures`): the share of failure episodes alarmed at all and
   within 1 s of onset, time to alarm (median, 95th percentile), false alarms per hour of driving outside the
   failure episodes (an alarm is true when it is on at some frame of an episode, else false), and the share
   of that time spent alarmed;
4. tunes the threshold, smoothing and k on validation drives only (`tune`): the setting alarming most
   episodes within 1 s at no more than `max_false_per_hour` false alarms (1 per 10 minutes: 6 an hour), the
   fewest false alarms breaking ties; where none meets the rate, the one with the fewest false alarms.

Drives are tables with columns drive, frame, timestamp (seconds), f1 and a score column; schedules have
drive, kind, start_frame, end_frame (inclusive). Pure functions of their inputs: no files.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

from dqi.errors import DataError

__all__ = ["Episode", "Alarm", "MonitorSetting", "FAILING_F1", "MIN_RUN_S", "WITHIN_S", "MAX_FALSE_PER_HOUR",
           "failure_episodes", "alarms", "replay", "event_figures", "tune", "setting_grid"]

FAILING_F1 = 0.5  # a failing frame: F1 below this (the self-assessment benchmark's definition)
MIN_RUN_S = 1.0  # a run of failing frames outside the schedule counts as an episode from this length
WITHIN_S = 1.0  # "alarmed in time": within this many seconds of the episode's onset
MAX_FALSE_PER_HOUR = 6.0  # the goal: at most one false alarm per 10 minutes of driving outside failures


@dataclass(frozen=True)
class Episode:
    """A stretch of one drive. `onset_s`: its first failing frame's time (= start_s for an unscheduled run);
    `kind`: the schedule's kind, or "unscheduled"; `failing_share`: its frames with F1 < 0.5."""

    drive: str
    kind: str
    start_frame: int
    end_frame: int
    start_s: float
    end_s: float
    onset_s: float
    failing_share: float


@dataclass(frozen=True)
class Alarm:
    """An alarm of a replayed monitor: raised at `raised_s` (the k-th low frame), on from the first low frame
    `start_s` to the last `end_s` (the drive's end when still open)."""

    drive: str
    raised_s: float
    start_s: float
    end_s: float


@dataclass(frozen=True)
class MonitorSetting:
    """The monitor's knobs that `tune` chooses: `dqi monitor --threshold --ema --k --release-k`."""

    threshold: float
    ema: float
    k: int
    release_k: int = 10

    def to_dict(self) -> dict:
        return asdict(self)


def _check(frames: pd.DataFrame, columns: Sequence[str], what: str) -> None:
    missing = [c for c in columns if c not in frames.columns]
    if missing:
        raise DataError(f"{what} has no column {', '.join(missing)} (columns: {', '.join(map(str, frames.columns))})")


def _by_drive(frames: pd.DataFrame) -> Iterable[tuple[str, pd.DataFrame]]:
    for drive, group in frames.groupby(frames["drive"].astype(str), sort=True):
        yield drive, group.sort_values("frame", kind="stable")


def failure_episodes(frames: pd.DataFrame, schedule: pd.DataFrame, *, failing_f1: float = FAILING_F1,
                     min_run_s: float = MIN_RUN_S) -> tuple[list[Episode], list[Episode]]:
    """(failure episodes, scheduled episodes the detector survived), decided from F1 alone.

    Example:
        >>> frames = pd.DataFrame({"drive": "0000", "frame": range(40), "timestamp": np.arange(40) / 10,
        ...                        "f1": [1.0] * 10 + [0.9] * 2 + [0.2] * 8 + [1.0] * 5 + [0.0] * 12 + [1.0] * 3})
        >>> schedule = pd.DataFrame({"drive": ["0000"], "kind": ["fog"], "start_frame": [10], "end_frame": [19]})
        >>> failed, survived = failure_episodes(frames, schedule)
        >>> [(e.kind, e.start_frame, e.end_frame, e.onset_s) for e in failed]
        [('fog', 10, 19, 1.2), ('unscheduled', 25, 36, 2.5)]
    """
    _check(frames, ("drive", "frame", "timestamp", "f1"), "the drives' frames")
    _check(schedule, ("drive", "kind", "start_frame", "end_frame"), "the schedule")
    failed, survived = [], []
    plan = {drive: rows for drive, rows in schedule.groupby(schedule["drive"].astype(str))}
    for drive, group in _by_drive(frames):
        index = group["frame"].to_numpy(int)
        times = group["timestamp"].to_numpy(float)
        bad = group["f1"].to_numpy(float) < failing_f1
        inside = np.zeros(len(index), bool)
        for row in plan.get(drive, pd.DataFrame()).itertuples():
            span = (index >= int(row.start_frame)) & (index <= int(row.end_frame))
            if not span.any():
                raise DataError(f"drive {drive}: the schedule's {row.kind} episode (frames {row.start_frame}-"
                                f"{row.end_frame}) has no labelled frame")
            inside |= span
            share = float(bad[span].mean())
            first = np.flatnonzero(span & bad)
            onset = float(times[first[0]]) if len(first) else float(times[span][0])
            episode = Episode(drive, str(row.kind), int(row.start_frame), int(row.end_frame),
                              float(times[span][0]), float(times[span][-1]), onset, share)
            (failed if share > 0.5 else survived).append(episode)
        step = float(np.median(np.diff(times))) if len(times) > 1 else 0.1
        run_start = None
        for position in range(len(index) + 1):
            failing = position < len(index) and bad[position] and not inside[position]
            if failing and run_start is None:
                run_start = position
            elif not failing and run_start is not None:
                end = position - 1
                if times[end] - times[run_start] + step >= min_run_s - 1e-9:
                    failed.append(Episode(drive, "unscheduled", int(index[run_start]), int(index[end]),
                                          float(times[run_start]), float(times[end]), float(times[run_start]), 1.0))
                run_start = None
    return sorted(failed, key=lambda e: (e.drive, e.start_frame)), sorted(survived, key=lambda e: (e.drive,
                                                                                                  e.start_frame))


def alarms(frames: pd.DataFrame, score: str, setting: MonitorSetting) -> list[Alarm]:
    """The alarms a monitor at `setting` raises on each drive's `score` column, frame by frame in time order."""
    _check(frames, ("drive", "frame", "timestamp", score), "the drives' frames")
    return [alarm for drive, group in _by_drive(frames) for alarm in replay(group, drive, score, setting)[1]]


def replay(group: pd.DataFrame, drive: str, score: str, setting: MonitorSetting) -> tuple[list[float], list[Alarm]]:
    """One drive's frames (in time order) through a monitor at `setting`: its smoothed score per frame and
    the alarms it raised."""
    from dqi.monitor import Monitor

    monitor = Monitor(None, threshold=setting.threshold, ema=setting.ema, k=setting.k, release_k=setting.release_k)
    smoothed: list[float] = []
    raised: list[float] = []
    times = group["timestamp"].to_numpy(float)
    for value, t, index in zip(group[score].to_numpy(float), times, group["frame"].to_numpy(int)):
        state = monitor.push_score(value, t, int(index))
        smoothed.append(state.ema)
        if state.started is not None:
            raised.append(float(t))
    monitor.close()
    found = [Alarm(drive, at, float(event.start_time), float(event.end_time if event.end_time is not None
                                                              else times[-1]))
             for event, at in zip(monitor.events, raised, strict=True)]
    return smoothed, found


def _overlaps(alarm: Alarm, episode: Episode) -> bool:
    return alarm.drive == episode.drive and alarm.raised_s <= episode.end_s and alarm.end_s >= episode.start_s


def event_figures(frames: pd.DataFrame, episodes: list[Episode], found: list[Alarm], *,
                  within_s: float = WITHIN_S) -> dict:
    """How the alarms met the failure episodes; `frames` gives each drive's length.

    Keys: episodes, alarmed (share), alarmed_within (share within `within_s` of onset), delay_median_s and
    delay_p95_s (over the alarmed episodes; 0 when the alarm was already on at onset), alarms, false_alarms,
    outside_hours (driving outside the failure episodes), false_per_hour, alarmed_outside_share.
    """
    delays = []
    for episode in episodes:
        hits = [a for a in found if _overlaps(a, episode)]
        if hits:
            delays.append(max(0.0, min(a.raised_s for a in hits) - episode.onset_s))
    false = [a for a in found if not any(_overlaps(a, e) for e in episodes)]
    total = outside = alarmed_outside = 0.0
    for drive, group in _by_drive(frames):
        times = group["timestamp"].to_numpy(float)
        step = float(np.median(np.diff(times))) if len(times) > 1 else 0.1
        mine = [e for e in episodes if e.drive == drive]
        free = np.ones(len(times), bool)
        for episode in mine:
            free &= ~((times >= episode.start_s) & (times <= episode.end_s))
        on = np.zeros(len(times), bool)
        for alarm in (a for a in found if a.drive == drive):
            on |= (times >= alarm.raised_s) & (times <= alarm.end_s)
        total += len(times) * step
        outside += float(free.sum()) * step
        alarmed_outside += float((free & on).sum()) * step
    hours = outside / 3600.0
    return {"episodes": len(episodes), "alarmed": len(delays) / len(episodes) if episodes else math.nan,
            "alarmed_within": sum(d <= within_s + 1e-9 for d in delays) / len(episodes) if episodes else math.nan,
            "delay_median_s": float(np.median(delays)) if delays else math.nan,
            "delay_p95_s": float(np.percentile(delays, 95)) if delays else math.nan,
            "alarms": len(found), "false_alarms": len(false), "drive_hours": total / 3600.0,
            "outside_hours": hours, "false_per_hour": len(false) / hours if hours > 0 else math.nan,
            "alarmed_outside_share": alarmed_outside / outside if outside > 0 else math.nan}


def setting_grid(scores: np.ndarray, *, thresholds: int = 40, emas: Sequence[float] = (1.0, 0.5, 0.3, 0.2, 0.1),
                 ks: Sequence[int] = (1, 2, 3, 5)) -> list[MonitorSetting]:
    """The settings `tune` tries: thresholds at `thresholds` quantiles (1 % to 60 %) of the validation scores, each
    smoothing weight and k (release after 10 frames above the threshold)."""
    values = np.asarray(scores, float)
    values = values[np.isfinite(values)]
    if values.size == 0:
        raise DataError("no finite score to choose a threshold from")
    levels = np.unique(np.quantile(values, np.linspace(0.01, 0.6, thresholds)))
    return [MonitorSetting(float(t), float(e), int(k)) for t, e, k in itertools.product(levels, emas, ks)]


def tune(frames: pd.DataFrame, score: str, episodes: list[Episode], *,
         max_false_per_hour: float = MAX_FALSE_PER_HOUR, grid: list[MonitorSetting] | None = None
         ) -> tuple[MonitorSetting, dict]:
    """The setting (and its figures on these frames) that alarms most episodes within 1 s at no more than
    `max_false_per_hour`; ties: fewer false alarms, then less time alarmed outside. None meets it: fewest
    false alarms, then most episodes alarmed in time."""
    grid = setting_grid(frames[score].to_numpy(float)) if grid is None else grid
    best_key, best = None, None
    for setting in grid:
        figures = event_figures(frames, episodes, alarms(frames, score, setting))
        within = 0.0 if math.isnan(figures["alarmed_within"]) else figures["alarmed_within"]
        rate = figures["false_per_hour"]
        rate = 0.0 if math.isnan(rate) else rate
        outside = 0.0 if math.isnan(figures["alarmed_outside_share"]) else figures["alarmed_outside_share"]
        meets = rate <= max_false_per_hour + 1e-9
        key = (meets, within, -rate, -outside) if meets else (meets, -rate, within, -outside)
        if best_key is None or key > best_key:
            best_key, best = key, (setting, figures)
    return best
