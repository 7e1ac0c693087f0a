"""The temporal features (dqi.monitor.temporal) and the tracker adapter (dqi.monitor.tracking) on hand-built
sequences of moving boxes whose counts can be worked out by hand."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from dqi.errors import DataError
from dqi.types import Boxes

pytest.importorskip("supervision", reason="the tracker's optional extra dqi[track] is not installed")

from dqi.monitor.temporal import TEMPORAL_FEATURES, TemporalFeatures, matched_iou, sequence_features  # noqa: E402
from dqi.monitor.tracking import INSTALL_HINT, ByteTracker, import_supervision  # noqa: E402

WIDTH, HEIGHT, FPS = 200, 100, 10.0
NAMES = list(TEMPORAL_FEATURES)


def car(x: float, y: float = 40.0, size: float = 20.0) -> list[float]:
    return [x, y, x + size, y + size]


def boxes_of(rows: list[list[float]], scores=None) -> Boxes:
    scores = np.full(len(rows), 0.9) if scores is None else np.asarray(scores, float)
    return Boxes(np.array(rows, float).reshape(len(rows), 4), scores, ("car",) * len(rows))


def run(frames: list[Boxes], **settings) -> list[dict[str, float]]:
    """Each frame's features by name, fed at FPS."""
    temporal = TemporalFeatures(**settings)
    return [dict(zip(NAMES, temporal.update(boxes, WIDTH, HEIGHT, i / FPS))) for i, boxes in enumerate(frames)]


def column(rows: list[dict[str, float]], name: str) -> list[float]:
    return [row[name] for row in rows]


def drive(n: int, gone: set[int] = frozenset()) -> list[Boxes]:
    """A car moving right 2 px a frame (absent from the detections on the frames `gone`) and a parked one."""
    return [boxes_of(([] if i in gone else [car(20 + 2 * i)]) + [car(120, 30, 30)]) for i in range(n)]


def test_an_object_missed_for_k_frames_in_view_is_lost_then_flickers_back():
    k, first = 3, 10
    rows = run(drive(20, set(range(first, first + k))))
    expected_lost = [1.0 if first <= i < first + k else 0.0 for i in range(20)]
    assert column(rows, "lost_in_view") == expected_lost
    assert column(rows, "lost_share") == [v / 2 for v in expected_lost]  # one box held by a track + one lost
    assert column(rows, "lost_new") == [1.0 if i == first else 0.0 for i in range(20)]
    assert column(rows, "deaths") == [1.0 if i == first else 0.0 for i in range(20)]
    assert column(rows, "flicker") == [1.0 if i == first + k else 0.0 for i in range(20)]
    assert column(rows, "births") == [2.0] + [0.0] * 19  # both tracks confirmed on the stream's first frame
    # a window of 1 s holds 10 frames at 10 frames/s: the mean lost count and the sums over it by hand
    for i, row in enumerate(rows):
        frames = range(max(0, i - 9), i + 1)
        assert row["lost_window"] == pytest.approx(sum(expected_lost[j] for j in frames) / len(frames))
        assert row["deaths_window"] == float(first in frames)
        assert row["flicker_window"] == float(first + k in frames)
        assert row["births_window"] == (2.0 if 0 in frames else 0.0)
    # the box count against its mean over the window's earlier frames
    counts = [1 if first <= i < first + k else 2 for i in range(20)]
    for i in range(1, 20):
        earlier = counts[max(0, i - 9): i]
        assert rows[i]["count_change"] == pytest.approx(counts[i] - np.mean(earlier))
    assert rows[0]["count_change"] == 0.0
    # ages are frames since the track's first box + 1, capped at the frames the window holds
    assert [rows[i]["track_age"] for i in (0, 4, 9, 15)] == [1.0, 5.0, 10.0, 10.0]


def test_an_object_driving_out_of_view_dies_without_being_lost():
    # 10 px a frame to the right: its last box (frame 5) is half inside, its next predicted one outside
    frames = [boxes_of([car(140 + 10 * i), car(20)]) if i <= 5 else boxes_of([car(20)]) for i in range(12)]
    rows = run(frames)
    assert column(rows, "deaths") == [1.0 if i == 6 else 0.0 for i in range(12)]
    assert column(rows, "lost_new") == [0.0] * 12
    assert column(rows, "lost_in_view") == [0.0] * 12


def test_a_track_is_kept_lost_frames_then_a_return_is_a_birth_not_flicker():
    lost_frames, gone = 4, set(range(5, 11))  # missed 6 frames > 4: the tracker drops it
    rows = run(drive(16, gone), lost_frames=lost_frames)
    assert column(rows, "lost_in_view") == [1.0 if 5 <= i < 5 + lost_frames else 0.0 for i in range(16)]
    assert column(rows, "flicker") == [0.0] * 16
    # back on frame 11: a new track, confirmed on its second box (frame 12)
    assert column(rows, "births") == [2.0] + [0.0] * 11 + [1.0] + [0.0] * 3
    assert rows[11]["untracked_share"] == 0.5 and rows[12]["untracked_share"] == 0.0


def test_a_new_object_is_born_on_its_second_box():
    frames = [boxes_of([car(20)] + ([car(100 + i)] if i >= 5 else [])) for i in range(9)]
    rows = run(frames)
    assert column(rows, "births") == [1.0, 0, 0, 0, 0, 0, 1.0, 0, 0]
    assert rows[5]["untracked_share"] == 0.5  # its first box: no confirmed track holds it yet
    assert rows[6]["track_age"] == pytest.approx((7 + 1) / 2)


def test_agreement_with_the_previous_frame_and_score_change():
    frames = [boxes_of([car(20), car(100)], [0.8, 0.6]),
              boxes_of([car(22), car(100), car(160)], [0.7, 0.6, 0.5]),  # one shifted 2 px, one new
              boxes_of([]), boxes_of([])]
    rows = run(frames)
    shifted = (18 * 20) / (2 * 400 - 18 * 20)  # IoU of a 20 px box and itself moved 2 px
    assert rows[1]["prev_iou"] == pytest.approx((shifted + 1.0) / 2)
    assert rows[1]["prev_matched"] == pytest.approx(2 * 2 / 5)
    assert rows[1]["score_change"] == pytest.approx(0.6 - 0.7)
    assert rows[2]["prev_iou"] == 0.0 and rows[2]["prev_matched"] == 0.0  # boxes gone: nothing agrees
    assert rows[2]["score_change"] == pytest.approx(0.0 - np.mean([0.7, 0.6]))
    assert rows[3]["prev_iou"] == 1.0 and rows[3]["prev_matched"] == 1.0  # two empty frames agree
    assert rows[0]["prev_iou"] == 0.0 and rows[0]["prev_matched"] == 0.0
    pairs, iou = matched_iou(np.array([car(0)]), np.array([car(100)]), 0.3)
    assert (pairs, iou) == (0, 0.0)


def test_the_window_is_in_seconds_of_timestamps():
    temporal = TemporalFeatures(window_s=1.0)
    empty = boxes_of([])
    for t in (0.0, 0.5, 0.9):
        temporal.update(boxes_of([car(20)]), WIDTH, HEIGHT, t)
    temporal.update(empty, WIDTH, HEIGHT, 1.4)  # 0.0 and 0.5 left the window (0.4, 1.4]
    assert temporal.last["deaths_window"] == 1.0
    assert temporal.last["count_change"] == pytest.approx(0 - 1)  # the earlier frame still in: 0.9
    assert temporal.last["track_age"] == 0.0


def test_features_of_a_frame_do_not_depend_on_later_frames():
    rng = np.random.default_rng(3)

    def noisy(n: int) -> list[Boxes]:
        frames = []
        for i in range(n):
            rows = [car(10 + 3 * i + j * 40, 20 + j * 5) for j in range(4) if rng.random() > 0.2]
            rows = [list(np.array(r) + rng.normal(0, 1, 4)) for r in rows]
            frames.append(boxes_of(rows, rng.uniform(0.3, 1.0, len(rows))))
        return frames

    frames = noisy(30)
    cut = 17
    altered = frames[:cut] + noisy(13)
    base = sequence_features([(b, WIDTH, HEIGHT, i / FPS) for i, b in enumerate(frames)])
    other = sequence_features([(b, WIDTH, HEIGHT, i / FPS) for i, b in enumerate(altered)])
    assert base.shape == (30, len(NAMES)) and np.isfinite(base).all()
    np.testing.assert_array_equal(base[:cut], other[:cut])
    assert not np.array_equal(base[cut:], other[cut:])  # the later frames did change


def test_timestamps_must_not_go_back():
    temporal = TemporalFeatures()
    temporal.update(boxes_of([car(20)]), WIDTH, HEIGHT, 1.0)
    with pytest.raises(DataError, match="non-decreasing"):
        temporal.update(boxes_of([car(20)]), WIDTH, HEIGHT, 0.5)
    with pytest.raises(DataError, match="finite"):
        temporal.update(boxes_of([car(20)]), WIDTH, HEIGHT, float("nan"))


def test_the_adapter_gives_each_box_its_track_whatever_the_order():
    tracker = ByteTracker()
    rng = np.random.default_rng(0)
    ids_of_object: dict[int, int] = {}
    for i in range(8):
        rows = [car(10 + 2 * i), car(80 - i, 30, 25), car(150, 50, 15)]
        order = rng.permutation(3)
        boxes = Boxes(np.array(rows, float)[order], np.array([0.9, 0.8, 0.7])[order],
                      tuple(np.array(["car", "pedestrian", "cyclist"])[order]))
        tracks = tracker.update(boxes)
        assert tracks.boxes is boxes and tracks.ids.shape == (3,)
        for position, obj in enumerate(order):
            ids_of_object.setdefault(int(obj), int(tracks.ids[position]))
            assert tracks.ids[position] == ids_of_object[int(obj)]
    assert sorted(ids_of_object.values()) == [1, 2, 3]
    tracks = tracker.update(Boxes.empty())
    assert tracks.ids.shape == (0,) and tracks.lost_xyxy.shape == (3, 4)
    assert sorted(tracks.lost_ids.tolist()) == [1, 2, 3]
    tracker.reset()
    assert tracker.update(Boxes.empty()).lost_ids.shape == (0,)


def test_a_missing_extra_names_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "supervision", None)  # `import supervision` now raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'dqi\[track\]'") as caught:
        import_supervision()
    assert str(caught.value) == INSTALL_HINT
    with pytest.raises(ImportError, match=r"dqi\[track\]"):
        TemporalFeatures()


def test_the_monitor_with_temporal_features_scores_and_alarms_as_without():
    from dqi.monitor import Monitor
    from dqi.synth import synthesize

    frames = [synthesize(0, 4, (310, 94))[0], synthesize(0, 4, (310, 94))[0], np.zeros((94, 310, 3), np.uint8),
              synthesize(1, 4, (310, 94))[0]]
    plain = Monitor.from_flagger(threads=1, k=1, release_k=1, ema=1.0)
    timed = Monitor.from_flagger(threads=1, k=1, release_k=1, ema=1.0, temporal=TemporalFeatures())
    reference, held = TemporalFeatures(), []
    for i, image in enumerate(frames):
        a, b = plain.update(image, i / FPS), timed.update(image, i / FPS)
        assert a.to_dict() == b.to_dict()
        assert plain.last_temporal is None and "temporal" not in plain.last_stages
        assert "temporal" in timed.last_stages and list(timed.last_temporal) == NAMES
        expected = reference.update(timed.last_detections, 310, 94, i / FPS)
        assert list(timed.last_temporal.values()) == expected.tolist()
        held.append(int((timed.temporal.last_tracks.ids >= 0).sum()))
        if i == 2:  # the black frame: every track of the repeated scene ends in view
            assert held[1] > 0 and timed.last_temporal["deaths"] == timed.last_temporal["lost_new"] == held[1]


def test_the_monitor_docs_name_every_feature():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "docs" / "monitor.md").read_text(encoding="utf-8")
    assert [name for name in NAMES if f"`{name}`" not in text] == []
