"""dqi.synth: determinism, KITTI labels consistent with the geometry, attributes, the reader, the CLI."""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from dqi.cli import main
from dqi.errors import ConfigError
from dqi.synth import Camera, SceneObject, generate, is_generated, render_scene, sample_scene, synthesize
from dqi.synth.scene import CLASSES

SIZE = (320, 96)
TYPES = set(CLASSES) | {"DontCare"}


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _labels(path: Path) -> list[list[str]]:
    return [line.split(" ") for line in path.read_text().splitlines()]


def _corners(dims, location, ry) -> np.ndarray:
    """KITTI devkit's 3D box corners (camera coordinates), written out plainly."""
    h, w, length = dims
    x = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * length / 2
    y = np.array([0, 0, 0, 0, -1, -1, -1, -1]) * h
    z = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * w / 2
    rotation = np.array([[math.cos(ry), 0, math.sin(ry)], [0, 1, 0], [-math.sin(ry), 0, math.cos(ry)]])
    return (rotation @ np.stack([x, y, z])).T + np.array(location)


def _project(camera: Camera, points: np.ndarray) -> np.ndarray:
    homogeneous = camera.projection_matrix() @ np.vstack([points.T, np.ones(len(points))])
    return (homogeneous[:2] / homogeneous[2]).T


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("world")
    generate(out, 6, seed=3, size=SIZE, progress=False)
    return out


def test_same_seed_same_bytes_across_runs_and_workers(world, tmp_path):
    generate(tmp_path / "two", 6, seed=3, size=SIZE, workers=2, progress=False)
    assert _files(world) == _files(tmp_path / "two")
    generate(tmp_path / "other", 2, seed=4, size=SIZE, progress=False)
    assert _files(tmp_path / "other")["image_2/000000.png"] != _files(world)["image_2/000000.png"]


def test_frames_depend_only_on_seed_and_index(world, tmp_path):
    out = tmp_path / "grow"
    generate(out, 3, seed=3, size=SIZE, progress=False)
    generate(out, 6, seed=3, size=SIZE, progress=False)  # grows: frames 3-5 added
    assert _files(out) == _files(world)


def test_resume_skips_complete_frames_and_redoes_missing_ones(world, tmp_path):
    out = tmp_path / "resume"
    generate(out, 4, seed=3, size=SIZE, progress=False)
    (out / "image_2" / "000002.png").unlink()
    (out / "label_2" / "000003.txt").unlink()
    kept = (out / "image_2" / "000000.png").stat().st_mtime_ns
    generate(out, 4, seed=3, size=SIZE, progress=False)
    assert (out / "image_2" / "000000.png").stat().st_mtime_ns == kept
    reference = _files(world)
    for name, data in _files(out).items():
        if name not in ("attributes.csv", "synth.json"):  # these two list 4 frames, not the world's 6
            assert data == reference[name], name
    with pytest.raises(ConfigError, match="seed"):
        generate(out, 4, seed=9, size=SIZE, progress=False)


def test_label_files_have_15_meaningful_fields_inside_the_image(world):
    n_objects = 0
    for path in sorted((world / "label_2").glob("*.txt")):
        image = cv2.imread(str(world / "image_2" / f"{path.stem}.png"))
        assert image.shape == (SIZE[1], SIZE[0], 3)
        for fields in _labels(path):
            assert len(fields) == 15 and fields[0] in TYPES
            values = [float(v) for v in fields[1:]]
            x1, y1, x2, y2 = values[3:7]
            assert 0 <= x1 < x2 <= SIZE[0] and 0 <= y1 < y2 <= SIZE[1]
            if fields[0] == "DontCare":
                assert values[:3] == [-1, -1, -10] and values[7:] == [-1, -1, -1, -1000, -1000, -1000, -10]
                continue
            n_objects += 1
            truncation, occlusion, alpha = values[:3]
            assert 0 <= truncation <= 1 and occlusion in (0, 1, 2)
            h, w, length, x, y, z, ry = values[7:]
            assert min(h, w, length) > 0 and z > 0 and y == pytest.approx(1.65)
            # alpha = rotation_y - atan2(x, z): the observation angle of KITTI's devkit
            expected = math.remainder(ry - math.atan2(x, z), 2 * math.pi)
            assert abs(math.remainder(alpha - expected, 2 * math.pi)) < 0.02
    assert n_objects >= 12


def test_truncation_is_the_fraction_of_the_projected_box_outside_the_frame(world):
    camera = Camera.for_size(SIZE)
    truncated = 0
    for path in sorted((world / "label_2").glob("*.txt")):
        for fields in _labels(path):
            if fields[0] == "DontCare":
                continue
            values = [float(v) for v in fields[1:]]
            uv = _project(camera, _corners(values[7:10], values[10:13], values[13]))
            x1, y1 = uv.min(0)
            x2, y2 = uv.max(0)
            inside = (min(x2, SIZE[0]) - max(x1, 0)) * (min(y2, SIZE[1]) - max(y1, 0))
            expected = 1 - inside / ((x2 - x1) * (y2 - y1))
            # dimensions and location are written with 2 decimals: a few hundredths of slack
            assert values[0] == pytest.approx(expected, abs=0.03)
            # the visible box lies within the projected 3D box (plus a pixel for rounding)
            assert values[3] >= max(x1, 0) - 1.5 and values[5] <= min(x2, SIZE[0]) + 1.5
            assert values[4] >= max(y1, 0) - 1.5 and values[6] <= min(y2, SIZE[1]) + 1.5
            truncated += values[0] > 0
    assert truncated >= 1, "no object cut by the frame border in 6 scenes"


def _bare(params, objects):
    return dataclasses.replace(params, objects=tuple(objects), trees=(), poles=(), buildings=())


def _car(x: float, z: float) -> SceneObject:
    return SceneObject("Car", (1.5, 1.6, 3.9), (x, 1.65, z), -math.pi / 2, (40, 40, 200), (40, 40, 200))


def test_occlusion_comes_from_nearer_objects_and_truncation_from_the_border():
    params = sample_scene(np.random.default_rng(0), (640, 192))
    _, alone = render_scene(_bare(params, [_car(1.8, 18.0)]))
    assert len(alone) == 1 and alone[0].occlusion == 0 and alone[0].truncation == 0
    assert alone[0].visible_fraction == 1.0
    _, both = render_scene(_bare(params, [_car(1.8, 18.0), _car(0.0, 9.0)]))
    near = [label for label in both if label.location[2] == 9.0]
    far = [label for label in both if label.location[2] == 18.0]
    assert near[0].occlusion == 0 and far[0].kind == "Car"
    assert 0.1 < 1 - far[0].visible_fraction < 0.8 and far[0].occlusion in (1, 2)
    # the visible extent lies inside the box it has alone, and keeps its right-hand (unhidden) edge
    assert far[0].box[0] >= alone[0].box[0] and far[0].box[1] >= alone[0].box[1]
    assert far[0].box[3] <= alone[0].box[3] and far[0].box[2] == pytest.approx(alone[0].box[2], abs=1)
    # mostly hidden: an ignore region, not a positive
    _, mostly = render_scene(_bare(params, [_car(0.9, 18.0), _car(0.0, 9.0)]))
    assert [label.kind for label in mostly] == ["DontCare", "Car"] and mostly[0].visible_fraction < 0.2
    # wholly hidden behind a bus: omitted
    _, hidden = render_scene(_bare(params, [_car(0.0, 30.0), SceneObject(
        "Bus", (3.1, 2.55, 11.5), (0.0, 1.65, 12.0), -math.pi / 2, (0, 0, 0), (0, 0, 0))]))
    assert [label.kind for label in hidden] == ["Bus"]
    _, cut = render_scene(_bare(params, [_car(4.5, 7.0)]))
    assert cut[0].truncation > 0.1 and cut[0].box[2] == 640


def test_attributes_one_row_per_frame(world):
    with open(world / "attributes.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert [row["frame_id"] for row in rows] == [p.stem for p in sorted((world / "image_2").glob("*.png"))]
    for row in rows:
        # BDD100K's words, so synthetic and real frames pool by condition
        assert row["timeofday"] in ("daytime", "dawn/dusk", "night")
        assert row["weather"] in ("clear", "overcast", "rainy")
        labels = _labels(world / "label_2" / f"{row['frame_id']}.txt")
        assert int(row["n_objects"]) == sum(fields[0] != "DontCare" for fields in labels)
        assert float(row["noise"]) >= 0 and float(row["motion_blur"]) >= 0


def test_night_is_darker_than_day_and_deterministic():
    day, night = [], []
    for index in range(3):
        params = sample_scene(np.random.default_rng([5, index]), SIZE)
        params = dataclasses.replace(params, weather="clear", exposure=0.0)
        day.append(render_scene(dataclasses.replace(params, timeofday="day"))[0].mean())
        night.append(render_scene(dataclasses.replace(params, timeofday="night"))[0].mean())
    assert np.mean(night) < 0.5 * np.mean(day)
    first, labels, params = synthesize(7, 1, SIZE)
    again, labels_again, params_again = synthesize(7, 1, SIZE)
    assert np.array_equal(first, again) and labels == labels_again and params == params_again


def test_the_kitti_reader_reads_the_output_unchanged(world):
    datasets = pytest.importorskip("dqi.datasets")
    dataset = datasets.open_dataset(f"kitti:{world}")
    assert [frame.frame_id for frame in dataset.frames] == [f"{i:06d}" for i in range(6)]
    seen = set()
    for frame in dataset.frames:
        assert (frame.width, frame.height) == SIZE
        assert frame.attributes["timeofday"] in ("daytime", "dawn/dusk", "night")
        truth = dataset.ground_truth(frame)
        lines = _labels(world / "label_2" / f"{frame.frame_id}.txt")
        assert len(truth) == len(lines)  # every type maps to the vocabulary, Bus included
        assert int(truth.ignore.sum()) == sum(fields[0] == "DontCare" for fields in lines)
        seen.update(truth.labels)
    assert {"car", "pedestrian"} <= seen


def test_cli_writes_the_dataset_and_rejects_bad_flags(tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["synth", "--out", str(out), "--n", "2", "--size", "160x48", "--seed", "1", "--workers", "1",
                 "--no-progress"]) == 0
    assert sorted(p.name for p in (out / "image_2").iterdir()) == ["000000.png", "000001.png"]
    assert cv2.imread(str(out / "image_2" / "000001.png")).shape == (48, 160, 3)
    assert "2 scenes" in capsys.readouterr().out
    assert main(["synth", "--out", str(out), "--n", "2", "--size", "160by48"]) == 2
    assert "WIDTHxHEIGHT" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path / "neg"), "--n", "-1"]) == 2
    assert main(["synth", "--out", str(tmp_path / "tiny"), "--n", "1", "--size", "8x8"]) == 2


def test_objects_never_overlap_on_the_ground():
    for index in range(40):
        params = sample_scene(np.random.default_rng([8, index]), SIZE)
        extents = []
        for obj in params.objects:  # the ground rectangle of each 3D box, from its corners
            corners = _corners(obj.dimensions, obj.location, obj.rotation_y)
            extents.append((corners[:, 0].min(), corners[:, 0].max(), corners[:, 2].min(), corners[:, 2].max()))
        for i, a in enumerate(extents):
            for b in extents[i + 1:]:
                assert not (a[0] < b[1] and b[0] < a[1] and a[2] < b[3] and b[2] < a[3]), (index, a, b)


def test_bad_arguments_raise_clear_errors(tmp_path):
    (tmp_path / "file").write_text("not a folder")
    with pytest.raises(ConfigError, match="not a folder"):
        generate(tmp_path / "file", 1, seed=0, size=SIZE, progress=False)
    for kwargs, message in (({"n": -1}, "n must"), ({"seed": -2}, "seed must"), ({"workers": 0}, "workers"),
                            ({"size": (10, 10)}, "size must"), ({"size": (10000, 300)}, "size must")):
        arguments = {"n": 1, "seed": 0, "size": SIZE, **kwargs}
        with pytest.raises(ConfigError, match=message):
            generate(tmp_path / "out", progress=False, **arguments)


def test_a_killed_run_leaves_nothing_a_reader_sees_and_is_cleaned_up(tmp_path):
    out = tmp_path / "killed"
    generate(out, 1, seed=3, size=SIZE, progress=False)
    stale = out / "image_2" / ".000001.png.tmp999"
    stale.write_bytes(b"half a png")  # what a kill during the write of frame 1 leaves
    datasets = pytest.importorskip("dqi.datasets")
    assert [frame.frame_id for frame in datasets.open_dataset(f"kitti:{out}").frames] == ["000000"]
    generate(out, 2, seed=3, size=SIZE, progress=False)
    assert not stale.exists() and (out / "image_2" / "000001.png").exists()


def test_every_label_agrees_with_its_object_drawn_alone():
    """In full scenes: what a nearer thing hides only shrinks an object's box, and a fully visible
    object has exactly the box it has when drawn alone."""
    checked = 0
    for index in range(4):
        params = sample_scene(np.random.default_rng([11, index]), SIZE)
        _, labels = render_scene(params)
        by_location = {obj.location: obj for obj in params.objects}
        for label in labels:
            if label.kind == "DontCare":
                continue
            _, alone = render_scene(_bare(params, [by_location[label.location]]))
            assert len(alone) == 1 and alone[0].kind == label.kind
            box, whole = label.box, alone[0].box
            assert whole[0] <= box[0] and whole[1] <= box[1] and box[2] <= whole[2] and box[3] <= whole[3]
            assert label.truncation == alone[0].truncation and 0 < label.visible_fraction <= 1
            if label.visible_fraction == 1:
                assert box == whole and label.occlusion == 0
            checked += 1
    assert checked >= 10


def test_a_folder_of_synth_before_frames_were_listed_resumes(tmp_path):
    """synth.json without "frames" (older runs): attributes.csv says how many frames are ours."""
    import json

    from dqi.synth.writer import generate

    generate(tmp_path / "s", 2, 0, size=(64, 32), progress=False)
    manifest = json.loads((tmp_path / "s" / "synth.json").read_text())
    assert manifest.pop("frames") == 2
    (tmp_path / "s" / "synth.json").write_text(json.dumps(manifest))
    assert len(generate(tmp_path / "s", 3, 0, size=(64, 32), progress=False)) == 3
    assert json.loads((tmp_path / "s" / "synth.json").read_text())["frames"] == 3


def test_is_generated_needs_the_attributes_and_enough_images(tmp_path):
    world = tmp_path / "world"
    assert not is_generated(world, 1)
    generate(world, 3, 0, size=(96, 48), progress=False)
    assert is_generated(world, 3) and not is_generated(world, 4)
    (world / "attributes.csv").unlink()  # written last: without it the world is unfinished
    assert not is_generated(world, 3)
