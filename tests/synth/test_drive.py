"""dqi synth --drive: determinism, resuming, identities that persist and move smoothly, the schedule in the frames."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from dqi.cli import main
from dqi.datasets.kitti_tracking import Episode
from dqi.errors import ConfigError
from dqi.synth.drive import (
    KINDS,
    SCHEDULE_COLUMNS,
    DriveSettings,
    build_drive,
    generate_drives,
    is_generated,
    render_frame,
)
from dqi.synth.drive_world import build_world

SIZE = (192, 64)
SETTINGS = DriveSettings(seed=5, size=SIZE, seconds=(2.0, 3.0), clean_share=0.5)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


@pytest.fixture(scope="module")
def drives(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("drives")
    generate_drives(out, 3, SETTINGS, progress=False)
    return out


def test_same_seed_same_bytes_across_runs_and_workers(drives, tmp_path):
    generate_drives(tmp_path / "two", 3, SETTINGS, workers=2, progress=False)
    assert _files(drives) == _files(tmp_path / "two")
    generate_drives(tmp_path / "other", 1, dataclasses.replace(SETTINGS, seed=6), progress=False)
    assert _files(tmp_path / "other")["training/image_02/0000/000000.png"] != \
        _files(drives)["training/image_02/0000/000000.png"]


def test_layout_and_tables(drives):
    training = drives / "training"
    rows = _csv(training / "drives.csv")
    assert [row["drive"] for row in rows] == ["0000", "0001", "0002"]
    for row in rows:
        frames = int(row["frames"])
        assert 20 <= frames <= 30 and row["fps"] == "10" and float(row["seconds"]) == pytest.approx(frames / 10)
        assert sorted(p.name for p in (training / "image_02" / row["drive"]).iterdir()) == \
            [f"{f:06d}.png" for f in range(frames)]
        assert (training / "calib" / f"{row['drive']}.txt").read_text().splitlines()[2].startswith("P2: ")
        lines = (training / "label_02" / f"{row['drive']}.txt").read_text().splitlines()
        assert all(len(line.split(" ")) == 17 for line in lines)
        assert [int(line.split()[0]) for line in lines] == sorted(int(line.split()[0]) for line in lines)
        for line in lines:
            fields = line.split(" ")
            assert (fields[1] == "-1") == (fields[2] == "DontCare")
    schedule = _csv(training / "schedule.csv")
    with open(training / "schedule.csv") as handle:
        assert handle.readline().strip().split(",") == list(SCHEDULE_COLUMNS)
    clean = {row["drive"] for row in rows if row["clean"] == "1"}
    assert {row["drive"] for row in schedule} == {row["drive"] for row in rows} - clean
    assert is_generated(drives, 3) and not is_generated(drives, 4)


def test_resume_keeps_frames_and_redoes_missing_ones(drives, tmp_path):
    out = tmp_path / "resume"
    generate_drives(out, 2, SETTINGS, progress=False)
    (out / "training" / "image_02" / "0001" / "000004.png").unlink()
    (out / ".frames" / "0000" / "000007.txt").unlink()
    (out / "training" / "label_02" / "0001.txt").unlink()
    kept = (out / "training" / "image_02" / "0000" / "000000.png").stat().st_mtime_ns
    generate_drives(out, 3, SETTINGS, progress=False)  # resumes, and grows by a drive
    assert (out / "training" / "image_02" / "0000" / "000000.png").stat().st_mtime_ns == kept
    assert _files(out) == _files(drives)
    with pytest.raises(ConfigError, match="seed"):
        generate_drives(out, 3, dataclasses.replace(SETTINGS, seed=9), progress=False)
    with pytest.raises(ConfigError, match="clean_share"):
        generate_drives(out, 3, dataclasses.replace(SETTINGS, clean_share=0.1), progress=False)


def test_a_folder_of_other_things_is_refused(tmp_path):
    (tmp_path / "foreign" / "training" / "image_02" / "0000").mkdir(parents=True)
    with pytest.raises(ConfigError, match="no synth.json"):
        generate_drives(tmp_path / "foreign", 1, SETTINGS, progress=False)
    with pytest.raises(ConfigError, match="seconds"):
        generate_drives(tmp_path / "bad", 1, dataclasses.replace(SETTINGS, seconds=(5.0, 2.0)), progress=False)
    with pytest.raises(ConfigError, match="clean-share"):
        generate_drives(tmp_path / "bad", 1, dataclasses.replace(SETTINGS, clean_share=1.5), progress=False)


def test_a_frame_depends_only_on_its_drive_and_index():
    drive = build_drive(SETTINGS, 1)
    first, labels = render_frame(drive, 5)
    build_drive.cache_clear()
    again, labels_again = render_frame(build_drive(SETTINGS, 1), 5)
    assert np.array_equal(first, again) and labels == labels_again
    longer = dataclasses.replace(SETTINGS, clean_share=0.0)  # another schedule, the same world
    assert build_drive(longer, 1).world.camera.tolist() == drive.world.camera.tolist()


def test_road_users_keep_their_ids_and_move_plausibly():
    world = build_world(np.random.default_rng([3, 0]), 300, 10, 12.0)
    speeds = np.diff(world.z, axis=1) * 10
    assert np.abs(speeds).max() < 25.0  # m/s: nobody jumps
    assert np.abs(np.diff(speeds, axis=1)).max() * 10 < 12.0  # m/s^2: and nobody brakes harder than a car can
    ego = np.diff(world.camera) * 10
    assert 5.0 < ego.mean() < 16.0 and ego.min() >= 0.0
    # queue members never pass through each other: same lane, same direction, order kept and gaps open
    lanes: dict[tuple, list[int]] = {}
    for row, mover in enumerate(world.movers):
        lanes.setdefault((round(mover.look.location[0], 0), mover.direction, mover.look.kind == "Pedestrian"),
                         []).append(row)
    for rows in lanes.values():
        order = np.argsort(world.z[rows, 0])
        assert (np.argsort(world.z[rows, -1]) == order).all()
    ids = [mover.track_id for mover in world.movers] + [track_id for track_id, _ in world.parked]
    assert len(set(ids)) == len(ids)


def test_a_tracks_box_moves_smoothly_between_frames():
    """Between frames 0.1 s apart a fully visible object's box moves by less than its size, and at a steady rate:
    its centre's second difference is small (the ego and the others drive at smoothly changing speeds)."""
    drive = build_drive(dataclasses.replace(SETTINGS, size=(621, 188), clean_share=1.0), 0)
    centres: dict[int, dict[int, tuple[np.ndarray, float]]] = {}
    for frame in range(20):
        _, labels = render_frame(drive, frame)
        tracked = [tid for tid, _ in labels if tid >= 0]
        assert len(set(tracked)) == len(tracked)  # one box per track id in a frame
        for tid, label in labels:
            if tid >= 0 and _whole(label):
                box = label.box
                size = max(box[2] - box[0], box[3] - box[1])
                centres.setdefault(tid, {})[frame] = (np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2]), size)
    steps = bends = 0
    for tid, seen in centres.items():
        for frame, (centre, size) in seen.items():
            if frame + 1 in seen:
                step = np.abs(seen[frame + 1][0] - centre).max()
                assert step <= 0.6 * max(size, seen[frame + 1][1]) + 4.0, (tid, frame, step, size)
                steps += 1
            if frame + 1 in seen and frame + 2 in seen:
                bend = np.abs(seen[frame + 2][0] - 2 * seen[frame + 1][0] + centre).max()
                assert bend <= 0.2 * size + 3.0, (tid, frame, bend, size)
                bends += 1
    assert steps > 40 and bends > 30


def _whole(label) -> bool:
    """A label whose box is its object's own extent: fully visible, not cut by the frame border."""
    box = label.box
    return label.occlusion == 0 and label.truncation == 0 and box[0] > 1 and box[2] < 620 and box[3] < 187


def test_episode_intensity_ramps_in_holds_and_ramps_out():
    episode = Episode("0000", 0, "fog", 10, 19, 0.8, 3, 1)
    values = [episode.intensity(f) for f in range(8, 22)]
    assert values == [0, 0, 0.25, 0.5, 0.75, 1, 1, 1, 1, 1, 1, 0.5, 0, 0]
    assert 10 in episode and 20 not in episode and episode.start_s == 1.0 and episode.end_s == 1.9


def _contrast(image: np.ndarray) -> float:
    return float(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).std())


@pytest.mark.parametrize("kind", KINDS)
def test_every_kind_of_episode_changes_the_frames_it_touches_only(kind):
    settings = dataclasses.replace(SETTINGS, clean_share=1.0)
    drive = next(build_drive(settings, i) for i in range(20)
                 if build_drive(settings, i).look["timeofday"] == "day" and build_drive(settings, i).look["weather"]
                 == "clear")
    episode = Episode(drive.sequence, 0, kind, 8, drive.frames - 1 if kind == "dusk" else 16, 1.0, 3,
                      0 if kind == "dusk" else 2)
    forced = dataclasses.replace(drive, episodes=(episode,))
    for frame in (0, 7):
        assert np.array_equal(render_frame(forced, frame)[0], render_frame(drive, frame)[0])
    peak = render_frame(forced, 12)
    clean = render_frame(drive, 12)
    assert peak[1] == clean[1]  # the ground truth is the world's, whatever the camera sees
    difference = np.abs(peak[0].astype(int) - clean[0].astype(int)).mean()
    assert difference > 5.0, (kind, difference)
    if kind == "fog":
        assert _contrast(peak[0]) < 0.7 * _contrast(clean[0])
    if kind == "dusk":
        assert peak[0].mean() < 0.7 * clean[0].mean()
    if kind == "tunnel_exit":
        assert peak[0].mean() > 1.3 * clean[0].mean()


def test_the_schedule_is_what_the_frames_show(drives):
    """A fog episode's frames are lower-contrast than the drive's clean frames."""
    settings = dataclasses.replace(SETTINGS, seconds=(20.0, 20.0), clean_share=0.0)
    found = None
    for index in range(60):
        drive = build_drive(settings, index)
        fog = [episode for episode in drive.episodes if episode.kind == "fog" and episode.severity > 0.5]
        if fog:
            found = drive, fog[0]
            break
    assert found is not None
    drive, fog = found
    inside = [f for f in range(fog.start_frame, fog.end_frame + 1) if fog.intensity(f) == 1.0][::5]
    outside = [f for f in range(drive.frames) if not any(f in e for e in drive.episodes)][::10]
    assert inside and outside
    assert max(_contrast(render_frame(drive, f)[0]) for f in inside) < \
        min(_contrast(render_frame(drive, f)[0]) for f in outside)


def test_cli_writes_drives_and_rejects_bad_flags(tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["synth", "--drive", "--out", str(out), "--n", "1", "--size", "160x48", "--seconds", "1:1.5",
                 "--clean-share", "0", "--workers", "1", "--no-progress"]) == 0
    assert "1 drives" in capsys.readouterr().out
    assert cv2.imread(str(out / "training" / "image_02" / "0000" / "000000.png")).shape == (48, 160, 3)
    assert main(["synth", "--out", str(tmp_path / "still"), "--n", "1", "--seconds", "3:4"]) == 2
    assert "--seconds needs --drive" in capsys.readouterr().err
    assert main(["synth", "--drive", "--out", str(tmp_path / "w"), "--n", "1", "--weather", "foggy"]) == 2
    assert main(["synth", "--drive", "--out", str(tmp_path / "s"), "--n", "1", "--seconds", "soon"]) == 2
    assert "--seconds must be A:B" in capsys.readouterr().err
