"""`dqi detect` end to end on a tiny generated KITTI dataset; the file backend; the default detector."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from dqi.cli import main
from dqi.detectors import create_detector
from dqi.detectors.command import detections_journal
from dqi.detectors.default.model import (
    DEFAULT_WEIGHTS,
    DefaultDetectorConfig,
    build_detector_model,
    save_detector_checkpoint,
)
from dqi.errors import ConfigError
from tests.helpers import png_claiming


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """Five synthetic scenes (one with a corrupt image) and a small untrained default-detector checkpoint."""
    import torch

    root = tmp_path_factory.mktemp("detect")
    assert main(["synth", "--out", str(root / "kitti"), "--n", "5", "--seed", "3", "--size", "192x64", "--workers", "1",
                 "--no-progress"]) == 0
    torch.manual_seed(0)
    config = DefaultDetectorConfig(classes=("car", "pedestrian"), width=192, height=64, head_convs=1)
    weights = root / "tiny.pt"
    model = build_detector_model(config)
    with torch.no_grad():  # an untrained FCOS regresses ReLU(<0) = 0: boxes of no area, which detectors drop
        model.head.regression_head.bbox_reg.bias.fill_(0.5)
    save_detector_checkpoint(weights, model, config)
    return root, weights


def _coco(path):
    return json.loads(path.read_text())


def test_detect_writes_coco_and_resumes(tiny, tmp_path):
    root, weights = tiny
    out = tmp_path / "dets.json"
    args = ["detect", "--dataset", f"kitti:{root / 'kitti'}", "--detector", f"default:{weights}", "--out", str(out),
            "--batch-size", "2", "--score-threshold", "0"]
    assert main(args) == 0
    first = _coco(out)
    image_ids = {entry["image_id"] for entry in first}
    assert image_ids == {0, 1, 2, 3, 4}, "every frame has detections at threshold 0"
    assert all(len(entry["bbox"]) == 4 and 0 <= entry["score"] <= 1 for entry in first)

    # Simulate a kill: keep the header and two frames, then half a line. Tamper with one kept record,
    # so the output shows whether the rerun reused it (it must) or recomputed it.
    journal = detections_journal(out)
    lines = journal.read_text().splitlines()
    assert len(lines) == 6
    kept = json.loads(lines[1])
    kept["scores"] = [0.999] + kept["scores"][1:]
    journal.write_text("\n".join([lines[0], json.dumps(kept), lines[2], lines[3][:25]]))
    assert main(args) == 0
    resumed = _coco(out)
    assert len(resumed) == len(first)
    assert len(journal.read_text().splitlines()) == 3 + 3, "only the three unfinished frames were run again"
    assert main(args) == 0, "the journal a resumed run appended to reads back (the cut line is gone)"
    assert len(journal.read_text().splitlines()) == 6
    tampered = [e for e in resumed if e["image_id"] == int(kept["frame_id"])]
    assert max(e["score"] for e in tampered) == 0.999
    untouched = [e for e in resumed if e["image_id"] != int(kept["frame_id"])]
    assert untouched == [e for e in first if e["image_id"] != int(kept["frame_id"])]

    with pytest.raises(ConfigError, match="other settings.*score_threshold"):
        import argparse

        from dqi.detectors.command import add_arguments, run

        parser = argparse.ArgumentParser()
        add_arguments(parser)
        run(parser.parse_args(args[1:-1] + ["0.5"]))
    assert main(args[:-1] + ["0.5", "--restart"]) == 0
    assert all(entry["score"] >= 0.5 for entry in _coco(out))


def test_detect_skips_and_reports_a_corrupt_image(tiny, tmp_path):
    import shutil

    root, weights = tiny
    kitti = tmp_path / "kitti"
    shutil.copytree(root / "kitti", kitti)
    (kitti / "image_2" / "000002.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    out = tmp_path / "kitti_dets"
    args = ["detect", "--dataset", f"kitti:{kitti}", "--detector", f"default:{weights}", "--kitti-out", str(out),
            "--score-threshold", "0"]
    assert main(args) == 1
    with open(tmp_path / "kitti_dets.errors.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert [row["frame_id"] for row in rows] == ["000002"]
    assert "000002.png" in rows[0]["error"] and "not a readable image" in rows[0]["error"]
    assert sorted(p.name for p in out.iterdir()) == ["000000.txt", "000001.txt", "000003.txt", "000004.txt"]
    assert all(len(p.read_text().splitlines()) > 0 for p in out.iterdir())


def test_detect_workers_and_ray_write_what_one_process_writes(tiny, tmp_path, ray_cluster):
    """2 local processes, and Ray finishing a journal the local backend began, give the same output file."""
    root, weights = tiny
    args = ["detect", "--dataset", f"kitti:{root / 'kitti'}", "--detector", f"default:{weights}", "--batch-size", "2",
            "--score-threshold", "0"]
    from dqi._util.parallel import torch_threads

    one = tmp_path / "one.json"
    with torch_threads(1):  # as in each worker: other thread counts change convolutions' float rounding
        assert main([*args, "--out", str(one)]) == 0
    two = tmp_path / "two.json"
    assert main([*args, "--out", str(two), "--workers", "2"]) == 0
    assert two.read_bytes() == one.read_bytes()

    ray_out = tmp_path / "ray.json"
    lines = detections_journal(one).read_text().splitlines(keepends=True)
    detections_journal(ray_out).write_text("".join(lines[:3]))  # the header and two frames, as if killed there
    assert main([*args, "--out", str(ray_out), "--backend", "ray", "--workers", "2"]) == 0
    assert ray_out.read_bytes() == one.read_bytes()
    after = detections_journal(ray_out).read_text().splitlines()
    assert len(after) == 6 and sorted(json.loads(line)["frame_id"] for line in after[1:]) == \
        [f"{i:06d}" for i in range(5)], "each frame once: the two done were not run again"


def test_detect_block_retried_after_its_ray_worker_is_killed(tiny, tmp_path, ray_cluster):
    from functools import partial

    from dqi.datasets import open_dataset
    from dqi.detectors import DetectorRecipe
    from dqi.detectors.command import detect_block
    from tests.worker_faults import records_despite_a_kill

    root, weights = tiny
    dataset = open_dataset(f"kitti:{root / 'kitti'}")
    recipe = DetectorRecipe(f"default:{weights}", score_threshold=0.0)
    written = records_despite_a_kill(partial(detect_block, recipe), dataset.frames, tmp_path / "killed", block_size=4)
    assert sorted(r["frame_id"] for r in written) == [f.frame_id for f in dataset.frames]  # none lost, none twice
    # the kill split a block into smaller detector batches: the same boxes, to float rounding
    direct = sorted(detect_block(recipe, dataset.frames), key=lambda r: r["frame_id"])
    for got, want in zip(sorted(written, key=lambda r: r["frame_id"]), direct):
        assert got["labels"] == want["labels"]
        np.testing.assert_allclose(got["xyxy"], want["xyxy"], atol=1e-3)
        np.testing.assert_allclose(got["scores"], want["scores"], atol=1e-5)


def test_detect_backend_flags_are_checked(tiny, tmp_path, capsys):
    root, weights = tiny
    args = ["detect", "--dataset", f"kitti:{root / 'kitti'}", "--detector", f"default:{weights}",
            "--out", str(tmp_path / "d.json")]
    assert main([*args, "--workers", "0"]) == 2
    assert "--workers: must be at least 1" in capsys.readouterr().err
    assert main([*args, "--ray-address", "auto"]) == 2  # --ray-address without --backend ray
    assert main(["detect", "--dataset", f"kitti:{root / 'kitti'}", "--detector", f"default:{weights}"]) == 2
    assert "--out FILE" in capsys.readouterr().err  # neither output given


def _canonical(boxes):
    """An order that does not depend on ties: by rounded score, then rounded coordinates."""
    keys = np.round(np.column_stack([-boxes.scores, boxes.xyxy]).astype(np.float64), 2)
    return np.lexsort(keys.T[::-1])


def test_file_backend_reads_back_what_detect_wrote(tiny, tmp_path):
    from dqi.datasets import open_dataset

    root, weights = tiny
    out = tmp_path / "dets.json"
    assert main(["detect", "--dataset", f"kitti:{root / 'kitti'}", "--detector", f"default:{weights}",
                 "--out", str(out), "--score-threshold", "0.0"]) == 0
    dataset = open_dataset(f"kitti:{root / 'kitti'}")
    direct = create_detector(f"default:{weights}", score_threshold=0.0)
    from dqi._util.images import read_bgr

    images = [read_bgr(frame.image_path) for frame in dataset.frames]
    expected = direct.detect(images)
    from_file = create_detector(f"file:{out}", dataset=dataset)
    assert not from_file.needs_images
    got = from_file.detect([], frames=dataset.frames)
    for a, b in zip(expected, got):
        order_a, order_b = _canonical(a), _canonical(b)
        np.testing.assert_allclose(a.xyxy[order_a], b.xyxy[order_b], atol=2e-3)  # JSON keeps 3 decimals
        np.testing.assert_allclose(a.scores[order_a], b.scores[order_b], atol=1e-6)
        assert [a.labels[i] for i in order_a] == [b.labels[i] for i in order_b]

    # The dino preset keeps scores >= 0.3 only; an NMS IoU makes the file backend suppress overlaps.
    thresholded = create_detector(f"file:{out}", dataset=dataset, preset="dino").detect([], frames=dataset.frames)
    for a, b in zip(got, thresholded):
        assert len(b) == int((a.scores >= 0.3).sum())
    # NMS on a hand-written results file: two cars overlapping at IoU 0.81, a third far away, and a
    # pedestrian on the first car (another class: never suppressed by a car).
    frame_id = int(dataset.frames[0].frame_id)
    entries = [{"image_id": frame_id, "category_id": 3, "bbox": bbox, "score": score}
               for bbox, score in (([10, 10, 40, 20], 0.9), ([12, 10, 36, 20], 0.8), ([100, 30, 20, 20], 0.7))]
    entries.append({"image_id": frame_id, "category_id": 1, "bbox": [10, 10, 40, 20], "score": 0.6})
    handmade = tmp_path / "handmade.json"
    handmade.write_text(json.dumps(entries))
    kept = create_detector(f"file:{handmade}", dataset=dataset, nms_iou=0.5).detect([], frames=dataset.frames[:2])
    assert kept[0].scores.tolist() == pytest.approx([0.9, 0.7, 0.6]) and len(kept[1]) == 0
    assert kept[0].labels == ("car", "car", "pedestrian")
    everything = create_detector(f"file:{handmade}", dataset=dataset).detect([], frames=dataset.frames[:1])
    assert len(everything[0]) == 4, "without nms_iou a results file is taken as it is"
    with pytest.raises(ConfigError, match="needs the dataset"):
        create_detector(f"file:{out}")


def test_default_checkpoint_round_trip_and_mismatch(tmp_path):
    import torch

    from dqi.detectors.default.model import load_detector_checkpoint
    from dqi.errors import DataError

    config = DefaultDetectorConfig(classes=("car",), width=96, height=64, head_convs=1)
    model = build_detector_model(config)
    path = tmp_path / "m.pt"
    save_detector_checkpoint(path, model, config)
    loaded, loaded_config = load_detector_checkpoint(path)
    assert loaded_config == config
    for (name, a), b in zip(model.state_dict().items(), loaded.state_dict().values()):
        assert torch.allclose(a.float(), b.float(), atol=1e-2 * float(a.float().abs().max()) + 1e-3), name  # fp16 file
    checkpoint = torch.load(path, weights_only=True)
    checkpoint["config"]["head_convs"] = 2
    torch.save(checkpoint, path)
    with pytest.raises(DataError, match="m.pt: weights do not match the default-detector config"):
        load_detector_checkpoint(path)
    torch.save({"something": torch.zeros(1)}, path)
    with pytest.raises(DataError, match="not a dqi default-detector checkpoint"):
        create_detector(f"default:{path}")


@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="default detector weights not trained yet")
def test_default_detector_finds_large_unoccluded_cars(tmp_path):
    """On fresh scenes (a seed never used in training) it finds most large, fully visible cars."""
    from dqi._util.images import read_bgr
    from dqi.datasets import open_dataset
    from dqi.detectors.metrics import box_iou

    assert main(["synth", "--out", str(tmp_path / "fresh"), "--n", "8", "--seed", "4242", "--size", "621x188",
                 "--workers", "1", "--no-progress"]) == 0
    dataset = open_dataset(f"kitti:{tmp_path / 'fresh'}")
    detector = create_detector("default")
    found = total = 0
    for frame in dataset.frames:
        truth = dataset.ground_truth(frame)
        boxes = detector.detect([read_bgr(frame.image_path)])[0]
        heights = truth.xyxy[:, 3] - truth.xyxy[:, 1]
        large = [i for i, label in enumerate(truth.labels) if label == "car" and heights[i] >= 40
                 and truth.occlusion[i] == 0 and truth.truncation[i] < 0.1 and not truth.ignore[i]]
        cars = boxes.xyxy[[i for i, label in enumerate(boxes.labels) if label == "car"]]
        for i in large:
            total += 1
            found += bool(len(cars) and box_iou(truth.xyxy[i:i + 1], cars).max() >= 0.5)
    assert total >= 5, "the scenes must hold large cars to test"
    assert found / total >= RECALL_BAR, f"recall of large unoccluded cars {found}/{total}"


RECALL_BAR = 0.8


def test_train_detector_resume_takes_the_same_steps(tmp_path):
    """Stopped after one step and resumed, a run ends with the weights of a run never stopped."""
    import torch

    from dqi.detectors.default.training import TrainDetectorConfig, train

    config = TrainDetectorConfig(scenes=3, width=96, height=64, seed=5, batch=2, steps=2, minutes=0.0)
    straight = train(tmp_path / "straight", config, threads=1, progress=False)
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "STOP").touch()
    train(tmp_path / "broken", config, threads=1, progress=False)
    assert torch.load(tmp_path / "broken" / "last.pt", weights_only=True)["step"] == 1
    (tmp_path / "broken" / "STOP").unlink()
    resumed = train(tmp_path / "broken", config, threads=1, progress=False)
    a = torch.load(straight, weights_only=True)["state_dict"]
    b = torch.load(resumed, weights_only=True)["state_dict"]
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    with pytest.raises(ConfigError, match="belongs to another run"):
        train(tmp_path / "broken", TrainDetectorConfig(scenes=3, width=96, height=64, seed=6, batch=2, steps=2,
                                                       minutes=0.0), threads=1, progress=False)


def test_a_forged_image_header_is_one_failed_frame_of_detect(tiny, tmp_path):
    """A PNG claiming 40000 x 40000 pixels is refused from its header, before OpenCV allocates anything."""
    import shutil

    root, weights = tiny
    kitti = tmp_path / "kitti"
    shutil.copytree(root / "kitti", kitti)
    (kitti / "image_2" / "000001.png").write_bytes(png_claiming(40000, 40000))
    out = tmp_path / "dets.json"
    assert main(["detect", "--dataset", f"kitti:{kitti}", "--detector", f"default:{weights}", "--out", str(out),
                 "--score-threshold", "0"]) == 1
    with open(tmp_path / "dets.json.errors.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert [row["frame_id"] for row in rows] == ["000001"] and "decompression bomb" in rows[0]["error"]
    assert {entry["image_id"] for entry in _coco(out)} == {0, 2, 3, 4}


def test_detect_then_label_on_a_1x1_image(tiny, tmp_path):
    """Boxes a detector returns for a 1x1 image are clipped to it; those of no area are dropped; label runs."""
    import shutil

    import cv2
    import pandas as pd

    root, weights = tiny
    kitti = tmp_path / "kitti"
    shutil.copytree(root / "kitti", kitti)
    cv2.imwrite(str(kitti / "image_2" / "000005.png"), np.full((1, 1, 3), 90, np.uint8))
    (kitti / "label_2" / "000005.txt").write_text("")
    out = tmp_path / "dets.json"
    assert main(["detect", "--dataset", f"kitti:{kitti}", "--detector", f"default:{weights}", "--out", str(out),
                 "--score-threshold", "0"]) == 0
    tiny_boxes = [entry["bbox"] for entry in _coco(out) if entry["image_id"] == 5]
    assert tiny_boxes, "the detector returns boxes for the 1x1 image too"
    for x, y, w, h in tiny_boxes:
        assert 0 <= x < 1 and 0 <= y < 1 and 0 < w <= 1 - x + 1e-3 and 0 < h <= 1 - y + 1e-3
    assert all(entry["bbox"][2] > 0 and entry["bbox"][3] > 0 for entry in _coco(out))
    labels = tmp_path / "labels.parquet"
    assert main(["label", "--dataset", f"kitti:{kitti}", "--detections", str(out), "--out", str(labels),
                 "--workers", "1", "--no-progress"]) == 0
    table = pd.read_parquet(labels).set_index("frame_id")
    assert len(table) == 6 and table.loc["000005", "n_det"] == len(tiny_boxes)


def test_replay_of_a_code_carrying_checkpoint_is_refused_without_torchs_advice(tmp_path, capsys):
    import os

    import torch

    class Carrier:
        def __reduce__(self):
            return (os.getcwd, ())

    path = tmp_path / "carrier.pt"
    torch.save({"lr_schedule": [0.1], "payload": Carrier()}, path)
    assert main(["train-detector", "--out", str(tmp_path / "run"), "--replay", str(path), "--scenes", "2",
                 "--size", "64x32"]) == 2
    err = capsys.readouterr().err
    assert "not a plain-weights checkpoint" in err and "could run code" in err
    assert "weights_only=False" not in err and "Traceback" not in err
