from __future__ import annotations

import doctest
import math

import numpy as np
import pytest

import dqi.monitor.core
from dqi.monitor.core import Monitor, MonitorConfig, replay


def test_docstring_example_runs():
    assert doctest.testmod(dqi.monitor).failed == 0


def test_ema_and_window_follow_their_definitions():
    rng = np.random.default_rng(0)
    scores = rng.uniform(0, 50, 40)
    monitor = Monitor(None, ema=0.3, window=5)
    ema = None
    for i, s in enumerate(scores):
        record = monitor.push_score(s, i / 10)
        ema = s if ema is None else 0.3 * s + 0.7 * ema
        assert math.isclose(record.ema, ema, rel_tol=1e-12)
        assert math.isclose(record.window_mean, scores[max(0, i - 4): i + 1].mean(), rel_tol=1e-12)
        assert record.frame == i and record.raw == s


def test_alarm_covers_the_low_stretch_with_hysteresis():
    scores = [30.0] * 20 + [5.0] * 30 + [30.0] * 20
    events = replay(scores, ema=1.0, threshold=10.0, k=5, release_k=5)
    assert len(events) == 1
    event = events[0]
    assert (event.start_frame, event.end_frame) == (20, 49)
    assert event.min_score == 5.0


def test_noise_around_the_threshold_does_not_flicker():
    # Alternating just below / just above: without hysteresis a k=1 alarm would toggle every frame.
    scores = [30.0] * 10 + [9.0, 10.5] * 20 + [30.0] * 10
    events = replay(scores, ema=1.0, threshold=10.0, k=1, release_k=3, margin=2.0)
    assert len(events) == 1
    assert events[0].start_frame == 10 and events[0].end_frame == 49  # 10.5 is inside the band


def test_short_dips_under_k_raise_nothing():
    scores = ([30.0] * 5 + [5.0] * 3) * 6
    assert replay(scores, ema=1.0, threshold=10.0, k=4, release_k=2) == []


def test_open_alarm_is_closed_at_end_of_stream():
    events = replay([30.0] * 3 + [1.0] * 6, ema=1.0, threshold=10.0, k=2, release_k=2)
    assert len(events) == 1 and events[0].start_frame == 3 and events[0].end_frame == 8


def test_started_and_ended_are_reported_on_the_right_frames():
    monitor = Monitor(None, ema=1.0, threshold=10.0, k=2, release_k=2)
    records = [monitor.push_score(s, float(t)) for t, s in enumerate([20, 5, 5, 5, 30, 30])]
    assert [r.started is not None for r in records] == [False, False, True, False, False, False]
    assert [r.ended is not None for r in records] == [False, False, False, False, False, True]
    assert records[5].ended.start_frame == 1 and records[5].ended.end_frame == 3


class _BrightnessPredictor:
    def predict(self, images):
        return np.array([float(image.mean()) for image in images])


def test_update_uses_the_predictor():
    monitor = Monitor(_BrightnessPredictor(), ema=1.0)
    record = monitor.update(np.full((4, 4, 3), 42, np.uint8), 0.0)
    assert record.raw == 42.0


@pytest.mark.parametrize("kwargs", [{"ema": 0.0}, {"ema": 1.5}, {"window": 0}, {"k": 0},
                                    {"smoothing": "median"}, {"threshold": float("nan")}, {"margin": -1}])
def test_bad_settings_raise(kwargs):
    with pytest.raises(ValueError):
        MonitorConfig(**kwargs)


def test_non_finite_score_raises_naming_it():
    with pytest.raises(ValueError, match="nan"):
        Monitor(None).push_score(float("nan"), 1.0)


def test_latency_stats_match_numpy():
    rng = np.random.default_rng(1)
    samples = rng.uniform(0.001, 0.05, 50)
    stats = dqi.monitor.LatencyStats()
    for s in samples:
        stats.add({"network": s, "smoothing": s / 10})
    summary = stats.summary()
    assert summary["network"]["frames"] == 50
    assert math.isclose(summary["network"]["mean_ms"], samples.mean() * 1000, rel_tol=1e-12)
    assert math.isclose(summary["network"]["p95_ms"], np.percentile(samples, 95) * 1000, rel_tol=1e-12)
    assert math.isclose(summary["smoothing"]["max_ms"], samples.max() * 100, rel_tol=1e-12)


def test_update_times_the_stages_and_checks_the_output_shape():
    monitor = Monitor(_BrightnessPredictor(), ema=1.0)
    monitor.update(np.zeros((4, 4, 3), np.uint8), 0.0)
    assert set(monitor.last_stages) == {"network", "smoothing"}
    assert monitor.latency.summary()["network"]["frames"] == 1

    class _TwoOutputs:
        def predict(self, images):
            return np.zeros((len(images), 2))

    with pytest.raises(ValueError, match=r"shape \(1, 2\)"):
        Monitor(_TwoOutputs()).update(np.zeros((4, 4, 3), np.uint8), 0.0)
