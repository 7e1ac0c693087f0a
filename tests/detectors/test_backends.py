"""Detector backends: each a real code path, checked against the library it wraps."""

from __future__ import annotations

import numpy as np
import pytest

from dqi.datasets.classmap import VOCABULARY
from dqi.detectors import create_detector, get_preset
from dqi.detectors.base import batched_nms, make_boxes, nms
from dqi.errors import ConfigError, DataError


def _scene(seed: int, height: int = 96, width: int = 160) -> np.ndarray:
    """A smooth random image with a few bright rectangles, BGR uint8."""
    import cv2

    rng = np.random.default_rng(seed)
    image = cv2.resize((rng.random((6, 10, 3)) * 255).astype(np.uint8), (width, height))
    for _ in range(4):
        x, y = int(rng.integers(0, width - 30)), int(rng.integers(0, height - 20))
        image[y:y + int(rng.integers(10, 20)), x:x + int(rng.integers(10, 30))] = rng.integers(0, 255, 3)
    return image


# --- NMS against torchvision -----------------------------------------------------------------------

@pytest.mark.parametrize("iou", [0.3, 0.5, 0.7])
def test_nms_matches_torchvision(iou):
    import torch
    import torchvision

    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 100, (300, 2)).astype(np.float32)
    boxes = np.concatenate([xy, xy + rng.uniform(5, 40, (300, 2)).astype(np.float32)], axis=1)
    scores = rng.random(300).astype(np.float32)
    classes = rng.integers(0, 3, 300)
    expected = torchvision.ops.nms(torch.from_numpy(boxes), torch.from_numpy(scores), iou).numpy()
    np.testing.assert_array_equal(nms(boxes, scores, iou), expected)
    expected = torchvision.ops.batched_nms(torch.from_numpy(boxes), torch.from_numpy(scores),
                                           torch.from_numpy(classes), iou).numpy()
    np.testing.assert_array_equal(batched_nms(boxes, scores, classes, iou), expected)


def test_boxes_are_clipped_to_a_1x1_image_and_those_of_no_area_dropped():
    xyxy = [[0, 0, 1, 1],           # the whole pixel
            [-5, -5, 0.5, 3],       # reaches past the border: clipped to [0, 0, 0.5, 1]
            [1, 0, 1, 1],           # zero width on the right edge
            [0, 1, 1, 1],           # zero height on the bottom edge
            [2, 2, 5, 5],           # wholly outside: clips to [1, 1, 1, 1]
            [0.6, 0, 0.2, 1],       # x2 < x1
            [np.nan, 0, 1, 1],      # not a box
            [0.25, 0.25, 0.75, 0.5]]
    boxes = make_boxes(np.array(xyxy, np.float32), np.linspace(0.9, 0.2, 8), ["car"] * 7 + [None],
                       score_threshold=0.0, image_shape=(1, 1, 3))
    np.testing.assert_array_equal(boxes.xyxy, [[0, 0, 1, 1], [0, 0, 0.5, 1]])
    np.testing.assert_allclose(boxes.scores, [0.9, 0.8])
    assert boxes.labels == ("car", "car")
    # Without an image size nothing is clipped, but boxes of no area still go.
    unclipped = make_boxes(np.array(xyxy, np.float32), np.ones(8), ["car"] * 8, score_threshold=0.5)
    np.testing.assert_array_equal(unclipped.xyxy, [[0, 0, 1, 1], [-5, -5, 0.5, 3], [2, 2, 5, 5],
                                                   [0.25, 0.25, 0.75, 0.5]])


# --- factory, presets -----------------------------------------------------------------------------

def test_unknown_specs_name_close_matches():
    with pytest.raises(ConfigError, match="did you mean torchvision"):
        create_detector("torchvison:fcos_resnet50_fpn")
    with pytest.raises(ConfigError, match="did you mean fcos_resnet50_fpn"):
        create_detector("torchvision:fcos")
    with pytest.raises(ConfigError, match="did you mean yolov4"):
        create_detector("default", preset="yolo4")
    with pytest.raises(ConfigError, match=r"in \[0, 1\]"):
        create_detector("default", score_threshold=1.5)


def test_presets_hold_the_papers_settings():
    assert (get_preset("yolov4").score_threshold, get_preset("yolov4").nms_iou) == (0.4, 0.5)
    assert (get_preset("dino").score_threshold, get_preset("dino").nms_iou) == (0.3, None)


def test_missing_coco_weights_say_where_to_put_them(tmp_path, monkeypatch):
    import torch

    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    with pytest.raises(DataError, match=r"ssdlite320_mobilenet_v3_large_coco-a79551df\.pth at .*hub/checkpoints"):
        create_detector("torchvision:ssdlite320_mobilenet_v3_large")


# --- torchvision -------------------------------------------------------------------------------------

def _direct(model, image_bgr):
    import torch

    tensor = torch.from_numpy(np.ascontiguousarray(image_bgr[:, :, ::-1])).permute(2, 0, 1).float() / 255
    with torch.inference_mode():
        return {k: v.numpy() for k, v in model.eval()([tensor])[0].items()}


def test_torchvision_weights_file_with_categories(tmp_path):
    import torch
    from torchvision.models.detection import ssdlite320_mobilenet_v3_large

    torch.manual_seed(0)
    categories = ["__background__", "car", "pedestrian", "cyclist"]
    model = ssdlite320_mobilenet_v3_large(weights=None, weights_backbone=None, num_classes=len(categories))
    path = tmp_path / "ssdlite.pt"
    torch.save({"state_dict": model.state_dict(), "categories": categories}, path)
    detector = create_detector(f"torchvision:ssdlite320_mobilenet_v3_large:{path}", score_threshold=0.0, nms_iou=0.5)
    images = [_scene(0), _scene(1, 120, 90)]
    results = detector.detect(images)
    model.score_thresh, model.nms_thresh = 0.0, 0.5
    for image, boxes in zip(images, results):
        reference = _direct(model, image)
        assert len(boxes) == len(reference["boxes"]) > 0
        np.testing.assert_allclose(boxes.xyxy, np.clip(reference["boxes"], 0, None), atol=1e-3)
        np.testing.assert_allclose(boxes.scores, reference["scores"], atol=1e-6)
        assert list(boxes.labels) == [categories[i] for i in reference["labels"]]
        assert boxes.xyxy[:, 2].max() <= image.shape[1] and boxes.xyxy[:, 3].max() <= image.shape[0]


def test_torchvision_plain_state_dict_maps_coco_names(tmp_path):
    import torch
    from torchvision.models.detection import ssdlite320_mobilenet_v3_large

    from dqi.datasets.classmap import COCO_CATEGORIES, ClassMap

    torch.manual_seed(1)
    model = ssdlite320_mobilenet_v3_large(weights=None, weights_backbone=None, num_classes=91)
    path = tmp_path / "coco.pt"
    torch.save(model.state_dict(), path)
    detector = create_detector(f"torchvision:ssdlite320_mobilenet_v3_large:{path}", score_threshold=0.0)
    boxes = detector.detect([_scene(2)])[0]
    model.score_thresh, model.nms_thresh = 0.0, detector.nms_iou
    reference = _direct(model, _scene(2))
    cmap = ClassMap.default()
    expected = [cmap.map("coco", COCO_CATEGORIES[i]) if i in COCO_CATEGORIES else None for i in reference["labels"]]
    assert list(boxes.labels) == [name for name in expected if name is not None]
    assert set(boxes.labels) <= set(VOCABULARY)


def test_torchvision_wrong_weights_file_is_one_clear_error(tmp_path):
    import torch
    from torchvision.models.detection import ssdlite320_mobilenet_v3_large

    path = tmp_path / "ssdlite.pt"
    torch.save(ssdlite320_mobilenet_v3_large(weights=None, weights_backbone=None, num_classes=91).state_dict(), path)
    with pytest.raises(DataError, match=r"ssdlite\.pt: weights do not match torchvision:fasterrcnn_mobilenet_v3"):
        create_detector(f"torchvision:fasterrcnn_mobilenet_v3_large_fpn:{path}")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file")
    with pytest.raises(DataError, match="garbage.pt: cannot read weights file"):
        create_detector(f"torchvision:ssdlite320_mobilenet_v3_large:{garbage}")
    with pytest.raises(DataError, match="not found"):
        create_detector(f"torchvision:ssdlite320_mobilenet_v3_large:{tmp_path / 'absent.pt'}")


def test_detect_rejects_bad_images():
    import torch
    from torchvision.models.detection import ssdlite320_mobilenet_v3_large

    from dqi.detectors.torchvision_backend import _run_torch_model

    model = ssdlite320_mobilenet_v3_large(weights=None, weights_backbone=None, num_classes=2).eval()
    with pytest.raises(DataError, match=r"image 1: expected a uint8 \(H, W, 3\) BGR array, got shape \(8, 8\)"):
        from dqi.detectors.base import check_images

        _run_torch_model(model, torch.device("cpu"), check_images([_scene(0), np.zeros((8, 8), np.uint8)]),
                         [None, "car"], 0.0)


# --- ONNX vs ultralytics ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def yolo_files(tmp_path_factory):
    """An untrained YOLOv8n (from its yaml) with spread-out class scores, saved as .pt and exported to ONNX."""
    pytest.importorskip("ultralytics", reason="ultralytics (optional extra dqi[yolo]) is not installed")
    import torch

    from dqi.detectors.ultralytics_backend import import_ultralytics

    import_ultralytics()
    from ultralytics import YOLO

    folder = tmp_path_factory.mktemp("yolo")
    torch.manual_seed(0)
    yolo = YOLO("yolov8n.yaml")
    head = yolo.model.model[-1]
    # With ultralytics' init the deep features fade (std ~1e-6 at the head) and every anchor gets the same
    # prior score and box. He-initialise the convolutions, then rescale the last layer of the box (cv2) and
    # class (cv3) branches LSUV-style so their logits spread with std ~2: a few hundred distinct,
    # input-dependent boxes. (Weights stay small enough for the float16 that YOLO.save writes.)
    last = [branch[-1] for branch in (*head.cv2, *head.cv3)]
    spread = {}
    hooks = [layer.register_forward_hook(lambda m, i, o, k=k: spread.__setitem__(k, float(i[0].std())))
             for k, layer in enumerate(last)]
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for module in yolo.model.modules():
            if isinstance(module, torch.nn.Conv2d):
                torch.nn.init.kaiming_normal_(module.weight, generator=generator)
        yolo.model.eval()(torch.rand(1, 3, 640, 640, generator=generator))
        for hook in hooks:
            hook.remove()
        for k, layer in enumerate(last):
            scale = 2.0 / (spread[k] * layer.weight.shape[1] ** 0.5)
            layer.weight.copy_(torch.randn(layer.weight.shape, generator=generator) * scale)
        for branch in head.cv3:
            branch[-1].bias.copy_(torch.randn(branch[-1].bias.shape, generator=generator) * 0.5 - 4.0)
    yolo.model.names = {i: VOCABULARY[i % len(VOCABULARY)] for i in range(len(yolo.model.names))}
    pt = folder / "yolov8n-random.pt"
    yolo.save(str(pt))
    onnx_path = YOLO(str(pt)).export(format="onnx", imgsz=640, simplify=False, dynamic=False, verbose=False)
    import cv2

    assert hasattr(cv2, "saliency"), "ultralytics replaced opencv-contrib: reinstall it (see Makefile)"
    return pt, onnx_path


def _sorted(boxes):
    order = np.lexsort((boxes.xyxy[:, 0], -boxes.scores))
    return boxes.xyxy[order], boxes.scores[order], [boxes.labels[i] for i in order]


def test_onnx_backend_matches_ultralytics_on_the_same_export(yolo_files):
    from ultralytics import YOLO

    _, onnx_path = yolo_files
    detector = create_detector(f"onnx:{onnx_path}", score_threshold=0.25, nms_iou=0.5)
    reference_model = YOLO(str(onnx_path), task="detect")
    images = [_scene(3, 188, 621), _scene(4, 375, 300), _scene(5, 240, 320)]
    results = detector.detect(images)
    total = 0
    for image, boxes in zip(images, results):
        ref = reference_model.predict(image, imgsz=640, conf=0.25, iou=0.5, verbose=False, save=False)[0].boxes
        # ultralytics clips to the image as we do, but keeps boxes of no area (the random head gives
        # many); every backend's output drops those (detectors.base.make_boxes).
        sized = ((ref.xyxy[:, 2] > ref.xyxy[:, 0]) & (ref.xyxy[:, 3] > ref.xyxy[:, 1])).numpy()
        ref_xyxy, ref_scores = ref.xyxy.numpy()[sized], ref.conf.numpy()[sized]
        ref_labels = [VOCABULARY[int(c) % len(VOCABULARY)] for c in ref.cls.numpy()[sized]]
        assert len(boxes) == len(ref_xyxy)
        total += len(boxes)
        ours = _sorted(boxes)
        order = np.lexsort((ref_xyxy[:, 0], -ref_scores))
        # Same input tensor, same onnxruntime: only float rounding in the rescaling differs.
        np.testing.assert_allclose(ours[0], ref_xyxy[order], atol=0.05)
        np.testing.assert_allclose(ours[1], ref_scores[order], atol=1e-5)
        assert ours[2] == [ref_labels[i] for i in order]
    assert total >= 10, "the comparison needs boxes to compare"


def test_ultralytics_backend_matches_onnx_on_square_images(yolo_files):
    pt, onnx_path = yolo_files
    # At 640x640 (the default imgsz) neither path resizes or pads: torch model and ONNX export see one tensor.
    images = [_scene(6, 640, 640), _scene(7, 640, 640)]
    ours = create_detector(f"ultralytics:{pt}", score_threshold=0.25, nms_iou=0.5).detect(images)
    onnx = create_detector(f"onnx:{onnx_path}", score_threshold=0.25, nms_iou=0.5).detect(images)
    for a, b in zip(ours, onnx):
        assert len(a) >= 10 and abs(len(a) - len(b)) <= 2  # the random head's boxes of no area are dropped
        # Scores from torch and onnxruntime differ in the last bits, so near-ties may swap: match each
        # box to its nearest one of the other path instead of comparing in order.
        distance = np.abs(a.xyxy[:, None, :] - b.xyxy[None, :, :]).max(axis=2)
        nearest = distance.argmin(axis=1)
        close = distance[np.arange(len(a)), nearest] < 0.5
        assert close.mean() >= 0.98, f"only {close.mean():.2%} of the boxes agree within 0.5 px"
        np.testing.assert_allclose(a.scores[close], b.scores[nearest[close]], atol=1e-4)
        assert [a.labels[i] for i in np.flatnonzero(close)] == [b.labels[j] for j in nearest[close]]


def test_ultralytics_missing_weights_never_download_and_imports_patch_nothing(tmp_path):
    pytest.importorskip("ultralytics")
    with pytest.raises(DataError, match="nothing is downloaded"):
        create_detector(f"ultralytics:{tmp_path / 'yolov8n.pt'}")
    import PIL.Image
    import torch

    # ultralytics replaces these at import; the adapter puts the originals back.
    assert PIL.Image.open.__module__ == "PIL.Image" and torch.save.__module__ == "torch.serialization"
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"not a png")
    with pytest.raises(PIL.UnidentifiedImageError):
        PIL.Image.open(corrupt)


def test_corrupt_onnx_is_one_clear_error(tmp_path):
    path = tmp_path / "broken.onnx"
    path.write_bytes(b"\x08\x07garbage")
    with pytest.raises(DataError, match="broken.onnx: cannot load ONNX model"):
        create_detector(f"onnx:{path}")
