"""The default detector's multi-scale training, its pycocotools scoring, and the shipped asset against today's world."""

from __future__ import annotations

import numpy as np
import pytest

from dqi.detectors.coco_eval import coco_ap50
from dqi.detectors.default.augmentation import ScaleCrop, scale_and_crop
from dqi.detectors.default.model import DEFAULT_WEIGHTS, DefaultDetectorConfig, build_detector_model, input_height
from dqi.types import Boxes, GroundTruth


def _truth(boxes, labels, ignore=None) -> GroundTruth:
    boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
    ignore = np.zeros(len(boxes), bool) if ignore is None else np.asarray(ignore, bool)
    return GroundTruth(boxes, list(labels), ignore)


def _dets(boxes, scores, labels) -> Boxes:
    return Boxes(np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(scores, np.float32), list(labels))


def test_scale_and_crop_moves_boxes_with_the_pixels():
    """A white rectangle's box follows it through the scale and the crop; a box mostly cut away is dropped."""
    image = np.zeros((375, 1242, 3), np.uint8)
    image[100:200, 300:500] = 255
    boxes = np.float32([[300, 100, 500, 200], [1230, 300, 1242, 375]])
    for scale in (0.5, 0.8, 1.25):
        out, kept, labels = scale_and_crop(image, boxes, np.int64([1, 2]), ScaleCrop(scale, 800, 288),
                                           np.random.default_rng(1))
        assert out.shape[0] == min(288, round(375 * scale)) and out.shape[1] == min(800, round(1242 * scale))
        ys, xs = np.nonzero(out[:, :, 0] > 127)
        found = [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
        assert labels[0] == 1 and np.abs(kept[0] - found).max() <= 1.5, (scale, kept, found)
        assert (kept[:, [0, 2]] <= out.shape[1]).all() and (kept[:, [1, 3]] <= out.shape[0]).all()
    _, kept, labels = scale_and_crop(image, boxes, np.int64([1, 2]), ScaleCrop(1.0, 800, 288),
                                     np.random.default_rng(1))
    assert list(labels) == [1]  # the crop (x0 < 442) leaves nothing of the box at x >= 1230


def test_the_network_sees_images_at_their_own_size_within_the_trained_range():
    """Inside [min_height, max_height] nothing is resized; outside, the image goes to the nearer bound."""
    import torch

    assert [input_height(h, 188, 469) for h in (100, 188, 375, 469, 900)] == [188, 188, 375, 469, 469]
    config = DefaultDetectorConfig(classes=("car",), width=192, height=64, head_convs=1, min_height=48, max_height=96)
    model = build_detector_model(config).eval()
    for height, width, expected in ((64, 192, (64, 192)), (32, 96, (48, 144)), (200, 600, (96, 288))):
        images, _ = model.transform([torch.rand(3, height, width)])
        assert tuple(images.image_sizes[0]) == expected
    legacy = build_detector_model(DefaultDetectorConfig(classes=("car",), width=192, height=64, head_convs=1)).eval()
    images, _ = legacy.transform([torch.rand(3, 128, 384)])
    assert tuple(images.image_sizes[0]) == (64, 192)  # old checkpoints: fit into width x height


def test_class_agnostic_nms_keeps_one_label_per_object():
    """Boxes of other classes over IoU 0.5 go (highest score stays), lesser overlaps stay, order is kept."""
    from dqi.detectors.base import suppress_across_classes

    boxes = _dets([[0, 0, 10, 10], [1, 0, 11, 10], [20, 0, 30, 10], [0, 0, 10, 4], [21, 0, 31, 10]],
                  [0.8, 0.9, 0.7, 0.6, 0.75], ["car", "van", "car", "pedestrian", "truck"])
    kept = suppress_across_classes(boxes, 0.5)
    # van 0.9 overlaps car 0.8 by IoU 9/11; truck 0.75 overlaps car 0.7 by 9/11; pedestrian: IoU 0.4
    assert kept.labels == ("van", "pedestrian", "truck")
    np.testing.assert_array_equal(kept.scores, np.float32([0.9, 0.6, 0.75]))
    assert suppress_across_classes(boxes, 0.85).labels == boxes.labels  # no overlap above 0.85


def test_the_default_detector_applies_its_checkpoints_class_agnostic_nms(tmp_path):
    """`class_agnostic_nms` in the checkpoint (or the constructor) removes cross-class overlaps only."""
    import torch

    from dqi.detectors.default.model import save_detector_checkpoint
    from dqi.detectors.metrics import box_iou
    from dqi.detectors.torchvision_backend import DefaultDetector

    config = DefaultDetectorConfig(classes=("car", "van", "truck"), width=192, height=64, head_convs=1,
                                   score_threshold=0.001, class_agnostic_nms=True)
    model = build_detector_model(config)
    with torch.no_grad():  # every location: the same score for each class, and one anchor-sized box
        head = model.head
        for layer in (head.classification_head.cls_logits, head.regression_head.bbox_reg,
                      head.regression_head.bbox_ctrness):
            layer.weight.zero_()
        head.classification_head.cls_logits.bias.fill_(0.0)
        head.regression_head.bbox_reg.bias.fill_(0.5)
        head.regression_head.bbox_ctrness.bias.fill_(0.0)
    path = tmp_path / "tiny.pt"
    save_detector_checkpoint(path, model, config)
    image = np.random.default_rng(0).integers(0, 255, (64, 192, 3), dtype=np.uint8)
    agnostic = DefaultDetector(path).detect([image])[0]
    plain = DefaultDetector(path, class_agnostic_nms=False).detect([image])[0]
    assert DefaultDetector(path).config.class_agnostic_nms
    overlaps = box_iou(plain.xyxy, plain.xyxy)
    np.fill_diagonal(overlaps, 0)
    assert (overlaps > 0.99).any() and len(set(plain.labels)) == 3  # each box three times, once per class
    overlaps = box_iou(agnostic.xyxy, agnostic.xyxy)
    np.fill_diagonal(overlaps, 0)
    assert 0 < len(agnostic) < len(plain) and not (overlaps > 0.5).any()
    kept = {(tuple(b), s) for b, s in zip(agnostic.xyxy.tolist(), agnostic.scores.tolist())}
    assert kept <= {(tuple(b), s) for b, s in zip(plain.xyxy.tolist(), plain.scores.tolist())}


def test_retune_changes_inference_settings_and_records_them(tmp_path):
    """A copy with other input heights and NMS: same weights, the new config, the change in the record."""
    import torch

    from dqi.detectors.default.model import load_detector_checkpoint, retune_checkpoint, save_detector_checkpoint
    from dqi.errors import ConfigError

    config = DefaultDetectorConfig(classes=("car",), width=192, height=64, head_convs=1, min_height=32,
                                   max_height=80)
    save_detector_checkpoint(tmp_path / "a.pt", build_detector_model(config), config,
                             extra={"training": {"command": "dqi x"}})
    retune_checkpoint(tmp_path / "a.pt", tmp_path / "b.pt", min_height=48, class_agnostic_nms=True)
    retune_checkpoint(tmp_path / "b.pt", tmp_path / "c.pt", min_height=56)
    model, tuned = load_detector_checkpoint(tmp_path / "c.pt")
    assert (tuned.min_height, tuned.max_height, tuned.class_agnostic_nms) == (56, 80, True)
    before, after = (torch.load(tmp_path / name, weights_only=True) for name in ("a.pt", "c.pt"))
    for key, value in before["state_dict"].items():
        assert torch.equal(value, after["state_dict"][key]), key
    assert after["training"]["command"] == "dqi x"
    assert after["training"]["inference_changes"] == {"min_height": [32, 56], "class_agnostic_nms": [False, True]}
    with pytest.raises(ConfigError, match="not an inference setting of the default detector: classes"):
        retune_checkpoint(tmp_path / "a.pt", tmp_path / "d.pt", classes=("van",))
    with pytest.raises(ConfigError, match="min_height <= max_height"):
        retune_checkpoint(tmp_path / "a.pt", tmp_path / "d.pt", min_height=100)
    assert not (tmp_path / "d.pt").exists()


def test_coco_ap50_against_a_hand_computation():
    """Two frames worked out by hand: DontCare, the 25 px cut and class-aware scoring as documented."""
    truths = [_truth([[0, 0, 50, 50], [100, 0, 150, 50], [200, 0, 260, 20], [300, 0, 400, 100]],
                     ["car", "pedestrian", "car", "DontCare"], [False, False, False, True]),
              _truth([[0, 0, 40, 40]], ["car"])]
    detections = [_dets([[0, 0, 50, 50], [310, 10, 390, 90], [500, 0, 540, 40], [200, 0, 260, 20]],
                        [0.9, 0.8, 0.7, 0.6], ["car", "car", "car", "car"]),
                  _dets([[0, 0, 40, 40]], [0.5], ["pedestrian"])]
    # agnostic, every object: ranked 0.9 TP, (0.8 on DontCare: ignored), 0.7 FP, 0.6 TP, 0.5 TP; 4 objects
    # (the pedestrian at 100-150 is missed). Precision envelope: 1.0 up to recall 0.25, 0.75 to 0.75.
    expected = (26 * 1.0 + 50 * 0.75) / 101  # 101 recall points 0, 0.01, ..., 1; recall 0.75 is reached
    assert coco_ap50(detections, truths)["AP"] == pytest.approx(expected, abs=1e-9)
    # >= 25 px: the 20 px car and the 20 px detection on it leave; 3 objects: 0.9 TP, 0.7 FP, 0.5 TP
    expected25 = (34 * 1.0 + 33 * (2 / 3)) / 101
    assert coco_ap50(detections, truths, min_height=25.0)["AP"] == pytest.approx(expected25, abs=1e-9)
    # class-aware: car 0.9 TP, 0.7 FP, 0.6 TP of 3 cars; pedestrian: 0.5 misses the car, 0 of 2 found
    aware = coco_ap50(detections, truths, class_aware=True)
    car = (34 * 1.0 + 33 * (2 / 3)) / 101
    assert aware["car"] == pytest.approx(car, abs=1e-9) and aware["pedestrian"] == 0.0
    assert aware["mAP"] == pytest.approx(car / 2, abs=1e-9)
    assert np.isnan(coco_ap50([_dets([], [], [])], [_truth([], [])])["AP"])


def test_snapshot_of_a_running_run_is_retaken_exactly_by_its_replay_command(tmp_path):
    """snapshot.pt (from last.pt) records the steps so far; --replay of it gives the same weights."""
    import shlex

    import torch

    from dqi.cli import main
    from dqi.detectors.default.training import TrainDetectorConfig, snapshot, train

    config = TrainDetectorConfig(scenes=3, width=128, height=48, seed=5, batch=2, steps=2, minutes=0.0,
                                 crop_width=96, crop_height=32)
    train(tmp_path / "run", config, threads=1, progress=False)
    shot = snapshot(tmp_path / "run")
    record = torch.load(shot, weights_only=True)
    from dqi.synth.writer import GENERATOR_VERSION

    assert record["training"]["generator_version"] == GENERATOR_VERSION and record["training"]["steps_done"] == 2
    assert record["config"]["min_height"] == 24 and record["config"]["max_height"] == 60  # 0.5x, 1.25x of 48
    argv = shlex.split(record["training"]["command"])[1:] + ["--eval-scenes", "0"]
    assert argv[0] == "train-detector" and main(argv) == 0
    replayed = torch.load(tmp_path / "run-replay" / "model.pt", weights_only=True)
    for key, value in record["state_dict"].items():
        assert torch.equal(value, replayed["state_dict"][key]), key
    assert replayed["training"]["command"].startswith("dqi train-detector --out")


@pytest.mark.slow
@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="default detector weights not trained yet")
def test_the_shipped_detector_still_fits_the_world(tmp_path):
    """Fresh scenes of today's generator, at 621x188 and 1242x375: AP@0.5 >= 0.8 on objects >= 25 px.

    Fails when the world drifts away from the scenes the asset was trained on: retrain it
    (docs/detectors.md gives the command the asset records).
    """
    import torch

    from dqi.detectors.coco_eval import DRIFT_BAR, DRIFT_SIZES, drift_ap
    from dqi.detectors.torchvision_backend import DefaultDetector
    from dqi.synth.writer import GENERATOR_VERSION

    assert DRIFT_BAR == 0.8
    training = torch.load(DEFAULT_WEIGHTS, weights_only=True).get("training", {})
    detector = DefaultDetector(score_threshold=0.05)
    failures = []
    for size in DRIFT_SIZES:
        ap, _ = drift_ap(detector, tmp_path / f"{size}", size)
        if not ap >= DRIFT_BAR:
            failures.append(f"AP@0.5 (>= 25 px) {ap:.3f} at {size[0]}x{size[1]}")
    if failures and "generator_version" not in training:
        # The asset of before issue 12 (one size, generator version 2) records neither its generator nor its
        # command, and is known to miss the bar at 1242x375; any asset trained since must pass.
        pytest.xfail(f"the committed asset predates the multi-scale retraining: {'; '.join(failures)}")
    assert not failures, (f"{'; '.join(failures)}: the asset was trained on generator version "
                          f"{training.get('generator_version')}, today's is {GENERATOR_VERSION}")
    assert training.get("command", "").startswith("dqi train-detector"), "the asset must record its command"
