"""`dqi augment`: degraded copies of a dataset, deterministic, replayable and resumable."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest

from dqi.cli import main
from dqi.datasets import open_dataset
from dqi.errors import ConfigError
from dqi.studies.augment import AugmentSettings, augment_dataset, draw, ground_truth_lines, parse_levels
from dqi.synth.artifacts import apply
from dqi.types import GroundTruth
from tests.helpers import write_dataset

SETTINGS = AugmentSettings(("fog", "darken", "brighten"), (0.2, 0.9), fraction=0.5, seed=3)


def files_of(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture
def source(tmp_path):
    root, _, _ = write_dataset(tmp_path / "src", n=12)
    return root


def test_degraded_frames_replay_from_the_journal_and_clean_frames_are_the_source(source, tmp_path):
    summary = augment_dataset(f"kitti:{source}", tmp_path / "out", SETTINGS, progress=False)
    assert summary["frames"] == 12 and not summary["errors"]
    assert 2 <= summary["degraded"] <= 10  # fraction 0.5 of 12 frames (seeded, so fixed)
    records = [json.loads(line) for line in (tmp_path / "out" / "augment.jsonl").read_text().splitlines()[1:]]
    assert {r["params"]["name"] for r in records} <= {"none", "fog", "darken", "brighten"}
    for record in records:
        frame_id, params = record["frame_id"], record["params"]
        original = cv2.imread(str(source / "image_2" / f"{frame_id}.png"))
        written = cv2.imread(str(tmp_path / "out" / "image_2" / f"{frame_id}.png"))
        if params["name"] == "none":
            assert np.array_equal(written, original)
        else:
            assert 0.2 <= params["c"] <= 0.9
            replay = cv2.cvtColor(apply(params["name"], cv2.cvtColor(original, cv2.COLOR_BGR2RGB), params),
                                  cv2.COLOR_RGB2BGR)
            assert np.array_equal(written, replay) and not np.array_equal(written, original)
        # KITTI labels are copied byte for byte
        assert (tmp_path / "out" / "label_2" / f"{frame_id}.txt").read_bytes() == \
            (source / "label_2" / f"{frame_id}.txt").read_bytes()
    with open(tmp_path / "out" / "attributes.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == ["frame_id", "weather", "timeofday", "artifact", "level", "source_frame_id"]
    by_id = {r["frame_id"]: r for r in records}
    assert all(row["artifact"] == by_id[row["frame_id"]]["params"]["name"] for row in rows)
    assert all(row["weather"] in ("clear", "rainy") for row in rows)
    # the output is a dataset like any other, with the source's ground truth
    out = open_dataset(f"kitti:{tmp_path / 'out'}")
    dataset = open_dataset(f"kitti:{source}")
    assert out.attribute_names[-3:] == ("artifact", "level", "source_frame_id")
    for frame in dataset.frames:
        assert np.array_equal(out.ground_truth(frame.frame_id).xyxy, dataset.ground_truth(frame).xyxy)


def test_same_seed_same_bytes_and_a_killed_run_resumes_to_them(source, tmp_path):
    augment_dataset(f"kitti:{source}", tmp_path / "a", SETTINGS, progress=False)
    augment_dataset(f"kitti:{source}", tmp_path / "b", SETTINGS, progress=False)
    assert files_of(tmp_path / "a") == files_of(tmp_path / "b")
    # a kill after 4 frames, the 5th journal line cut short: the done marker is not there yet
    journal = tmp_path / "b" / "augment.jsonl"
    lines = journal.read_text().splitlines(keepends=True)
    journal.write_text("".join(lines[:5]) + lines[5][:20])
    (tmp_path / "b" / "augment.json").unlink()
    (tmp_path / "b" / "attributes.csv").unlink()
    for line in lines[6:]:
        (tmp_path / "b" / "image_2" / f"{json.loads(line)['frame_id']}.png").unlink()
    augment_dataset(f"kitti:{source}", tmp_path / "b", SETTINGS, progress=False)
    assert files_of(tmp_path / "a") == files_of(tmp_path / "b")
    other = AugmentSettings(SETTINGS.artifacts, SETTINGS.levels, SETTINGS.fraction, seed=4)
    with pytest.raises(ConfigError, match="seed"):
        augment_dataset(f"kitti:{source}", tmp_path / "b", other, progress=False)


def test_copies_get_suffixed_ids_and_draws_depend_on_the_frame_alone(source, tmp_path):
    settings = AugmentSettings(("noise",), (0.5, 0.5), fraction=1.0, seed=0, copies=3)
    summary = augment_dataset(f"kitti:{source}", tmp_path / "out", settings, progress=False)
    assert summary["frames"] == 36 and summary["degraded"] == 36
    ids = [frame.frame_id for frame in open_dataset(f"kitti:{tmp_path / 'out'}").frames]
    assert ids[:3] == ["000000", "000000_1", "000000_2"]
    # copies of a frame differ (own draws); a frame's draw does not depend on which other frames exist
    a, b = (cv2.imread(str(tmp_path / "out" / "image_2" / f"{i}.png")) for i in ("000000", "000000_1"))
    assert not np.array_equal(a, b)
    assert draw(settings, "000003", 1, (64, 96, 3)) == draw(settings, "000003", 1, (64, 96, 3))
    assert draw(settings, "000003", 1, (64, 96, 3)) != draw(settings, "000004", 1, (64, 96, 3))


def test_ground_truth_of_another_format_is_written_as_kitti_lines(tmp_path):
    truth = GroundTruth(np.array([[1, 2, 30, 40], [5, 5, 9, 9], [0, 0, 4, 4]], np.float32),
                        ("car", "traffic light", "dontcare"), np.array([False, False, True]),
                        np.array([0.25, np.nan, np.nan], np.float32), np.array([1, np.nan, np.nan], np.float32))
    text = ground_truth_lines(truth)
    assert text.splitlines() == [
        "Car 0.25 1 -10 1.00 2.00 30.00 40.00 -1 -1 -1 -1000 -1000 -1000 -10",
        "traffic_light 0.00 0 -10 5.00 5.00 9.00 9.00 -1 -1 -1 -1000 -1000 -1000 -10",
        "DontCare -1 -1 -10 0.00 0.00 4.00 4.00 -1 -1 -1 -1000 -1000 -1000 -10"]
    (tmp_path / "k" / "image_2").mkdir(parents=True)
    (tmp_path / "k" / "label_2").mkdir()
    cv2.imwrite(str(tmp_path / "k" / "image_2" / "a.png"), np.zeros((48, 64, 3), np.uint8))
    (tmp_path / "k" / "label_2" / "a.txt").write_text(text)
    back = open_dataset(f"kitti:{tmp_path / 'k'}").ground_truth("a")
    assert back.labels == truth.labels and np.array_equal(back.xyxy, truth.xyxy)


def test_bad_settings_and_foreign_folders_are_refused(source, tmp_path, capsys):
    with pytest.raises(ConfigError, match="did you mean fog"):
        AugmentSettings(("fgo",))
    with pytest.raises(ConfigError, match="LOW:HIGH"):
        parse_levels("0-1")
    with pytest.raises(ConfigError, match="0 <= LOW <= HIGH <= 1"):
        AugmentSettings(("fog",), (0.5, 1.5))
    (tmp_path / "theirs").mkdir()
    (tmp_path / "theirs" / "holiday.png").write_bytes(b"not ours")
    assert main(["augment", "--dataset", f"kitti:{source}", "--out", str(tmp_path / "theirs"),
                 "--artifacts", "fog", "--no-progress"]) == 2
    assert "not a dqi augment folder" in capsys.readouterr().err
    assert (tmp_path / "theirs" / "holiday.png").read_bytes() == b"not ours"


def test_command_line(source, tmp_path, capsys):
    assert main(["augment", "--dataset", f"kitti:{source}", "--out", str(tmp_path / "out"), "--artifacts",
                 "fog,darken", "--levels", "0:1", "--fraction", "1", "--seed", "0", "--no-progress"]) == 0
    assert "12 frames (12 degraded" in capsys.readouterr().out
    assert json.loads((tmp_path / "out" / "augment.json").read_text())["degraded"] == 12
