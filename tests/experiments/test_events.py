"""dqi.experiments.events: failure episodes from the labels, alarms replayed, event figures, tuning."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from dqi.errors import DataError
from dqi.experiments.events import (
    Alarm,
    MonitorSetting,
    alarms,
    event_figures,
    failure_episodes,
    tune,
)


def drive(name: str, f1: list[float], score: list[float] | None = None) -> pd.DataFrame:
    """A drive at 10 frames/s with these per-frame F1 (and a score: F1 itself by default)."""
    n = len(f1)
    return pd.DataFrame({"drive": name, "frame": np.arange(n), "timestamp": np.arange(n) / 10.0, "f1": f1,
                         "score": f1 if score is None else score})


def schedule(*rows) -> pd.DataFrame:
    return pd.DataFrame(rows, columns=["drive", "kind", "start_frame", "end_frame"])


def test_an_episode_fails_when_most_of_its_frames_fail_and_its_onset_is_the_first_failing_frame():
    frames = drive("a", [1.0] * 10 + [0.8] * 3 + [0.1] * 7 + [1.0] * 10 + [0.1] * 4 + [1.0] * 6 + [1.0] * 10)
    plan = schedule(("a", "fog", 10, 19), ("a", "rain", 30, 39))
    failed, survived = failure_episodes(frames, plan)
    assert [(e.kind, e.onset_s, e.failing_share) for e in failed] == [("fog", 1.3, 0.7)]
    assert [(e.kind, e.failing_share) for e in survived] == [("rain", 0.4)]  # 4 of 10 frames: survived


def test_a_failing_run_outside_the_schedule_counts_from_one_second():
    frames = drive("a", [1.0] * 5 + [0.0] * 10 + [1.0] * 5 + [0.0] * 9 + [1.0] * 5)
    failed, _ = failure_episodes(frames, schedule())
    assert [(e.kind, e.start_frame, e.end_frame) for e in failed] == [("unscheduled", 5, 14)]  # 9 frames: too short


def test_a_schedule_row_without_frames_is_an_error():
    with pytest.raises(DataError, match="drive a: the schedule's fog episode .frames 50-60. has no labelled frame"):
        failure_episodes(drive("a", [1.0] * 20), schedule(("a", "fog", 50, 60)))


def test_alarms_are_raised_at_the_kth_low_frame_and_scored_against_the_episodes():
    # drive a: a failure from frame 20 to 39; the score falls at frame 22. Drive b: clean, one dip at 50-54.
    a = drive("a", [1.0] * 20 + [0.0] * 20 + [1.0] * 60, [1.0] * 22 + [0.0] * 18 + [1.0] * 60)
    b = drive("b", [1.0] * 100, [1.0] * 50 + [0.0] * 5 + [1.0] * 45)
    frames = pd.concat([a, b], ignore_index=True)
    episodes, _ = failure_episodes(frames, schedule(("a", "fog", 20, 39)))
    found = alarms(frames, "score", MonitorSetting(threshold=0.5, ema=1.0, k=3, release_k=2))
    assert found == [Alarm("a", 2.4, 2.2, 3.9), Alarm("b", 5.2, 5.0, 5.4)]
    figures = event_figures(frames, episodes, found)
    assert figures["episodes"] == 1 and figures["alarmed"] == 1.0 and figures["alarmed_within"] == 1.0
    assert figures["delay_median_s"] == pytest.approx(0.4)  # raised at 2.4 s, failing from 2.0 s
    assert figures["false_alarms"] == 1
    assert figures["outside_hours"] == pytest.approx(18.0 / 3600)  # 20 s of drive, 2 s of it failing
    assert figures["false_per_hour"] == pytest.approx(3600 / 18)
    assert figures["alarmed_outside_share"] == pytest.approx(0.3 / 18)  # b: on from 5.2 to 5.4 s


def test_tuning_chooses_the_setting_that_alarms_in_time_without_false_alarms():
    rng = np.random.default_rng(0)
    # a noisy score: single low frames on the clean drive, a sustained fall in the episode
    clean = np.clip(0.8 + 0.05 * rng.standard_normal(300), 0, 1)
    clean[[40, 90, 200]] = 0.1
    episode = np.r_[np.full(100, 0.8), np.full(30, 0.2), np.full(170, 0.8)] + 0.02 * rng.standard_normal(300)
    frames = pd.concat([drive("a", [1.0] * 300, clean),
                        drive("b", [1.0] * 100 + [0.0] * 30 + [1.0] * 170, episode)], ignore_index=True)
    episodes, _ = failure_episodes(frames, schedule(("b", "fog", 100, 129)))
    grid = [MonitorSetting(0.5, 1.0, 1), MonitorSetting(0.5, 1.0, 3), MonitorSetting(0.5, 0.1, 3)]
    setting, figures = tune(frames, "score", episodes, grid=grid, max_false_per_hour=0.0)
    assert setting == MonitorSetting(0.5, 1.0, 3)  # k=1 cries wolf at the dips; ema 0.1 is late
    assert figures["false_alarms"] == 0 and figures["alarmed_within"] == 1.0
    slow = event_figures(frames, episodes, alarms(frames, "score", MonitorSetting(0.5, 0.1, 3)))
    assert slow["delay_median_s"] > 0.2 and not math.isnan(slow["delay_p95_s"])


def test_drive_frames_come_from_the_tracking_layout_and_the_bootstrap_resamples_drives(tmp_path):
    from dqi.experiments.drives import drive_bootstrap, drive_frames, markdown, per_frame_rows

    rows = [(f"{d:04d}_{f:06d}", f"/w/training/image_02/{d:04d}/{f:06d}.png", 0.0 if (d + f) % 7 == 0 else 1.0)
            for d in range(4) for f in range(30)]
    labels = pd.DataFrame(rows, columns=["frame_id", "image_path", "f1"])
    good = labels.assign(pred=labels["f1"] + 0.01 * np.arange(len(labels)) % 0.05)[["frame_id", "pred"]]
    noise = labels.assign(pred=np.random.default_rng(0).random(len(labels)))[["frame_id", "pred"]]
    frames = drive_frames(labels, {"good": good, "confidence": noise})
    assert list(frames.columns) == ["frame_id", "drive", "frame", "f1", "timestamp", "good", "confidence"]
    assert frames["drive"].nunique() == 4 and frames["timestamp"].max() == pytest.approx(2.9)
    result = drive_bootstrap(frames, "good", "confidence", resamples=200)
    assert result["auroc"] == 1.0 and result["auroc_lo"] == 1.0
    noise_auroc = drive_bootstrap(frames, "confidence", resamples=0)["auroc"]
    assert result["auroc_gain"] == pytest.approx(1.0 - noise_auroc) and result["auroc_gain_lo"] > 0
    table = markdown(per_frame_rows(frames, ["confidence", "good"], resamples=50), [])
    assert "| good | 4 | 120 |" in table
    with pytest.raises(DataError, match="good: no prediction for 1 drive frames"):
        drive_frames(labels, {"good": good.iloc[1:]})
    with pytest.raises(DataError, match="not a drive frame"):
        drive_frames(labels.assign(image_path="/w/frame.png"), {})
