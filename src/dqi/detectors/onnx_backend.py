"""YOLO-format ONNX exports run with onnxruntime (`onnx:<model.onnx>`): letterbox, decoding and NMS here.

This lets users run YOLOv5u/v8/v11 exports without the AGPL ultralytics runtime. Supported outputs:
- (B, 4 + nc, anchors): YOLOv8/v11 heads, rows cx, cy, w, h (input pixels) then nc class scores
  (already sigmoid); decoded as ultralytics does: best class per anchor, score > threshold,
  class-aware NMS, at most `max_det` boxes.
- (B, N, 6): end-to-end exports (YOLOv10/26, `nms=True`), rows x1, y1, x2, y2, score, class.
Class names come from the export's metadata (`names`, written by ultralytics), mapped to the
vocabulary with the COCO map (names that are vocabulary names map to themselves).
"""

from __future__ import annotations

import ast
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dqi.datasets.classmap import ClassMap
from dqi.detectors.base import DEFAULT_NMS_IOU, DEFAULT_SCORE_THRESHOLD, Detector, batched_nms, check_images, make_boxes
from dqi.errors import DataError
from dqi.types import Boxes, Frame

PAD_VALUE = 114  # grey of the YOLO letterbox


def letterbox(image: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, tuple[float, float], tuple[int, int]]:
    """Resize keeping the aspect ratio and pad to `size` (height, width), centred, YOLO's convention.

    Returns:
        (padded image (h, w, 3) uint8, (gain_x, gain_y), (pad_left, pad_top)).
    """
    import cv2

    height, width = image.shape[:2]
    ratio = min(size[0] / height, size[1] / width)
    new_w, new_h = max(round(width * ratio), 1), max(round(height * ratio), 1)
    if (new_w, new_h) != (width, height):
        image = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    pad_w, pad_h = (size[1] - new_w) / 2, (size[0] - new_h) / 2
    # The -0.1/+0.1 split puts an odd padding pixel at the bottom/right, as ultralytics does.
    top, bottom = round(pad_h - 0.1), round(pad_h + 0.1)
    left, right = round(pad_w - 0.1), round(pad_w + 0.1)
    padded = cv2.copyMakeBorder(image, top, bottom, left, right, cv2.BORDER_CONSTANT, value=(PAD_VALUE,) * 3)
    return padded, (new_w / width, new_h / height), (left, top)


def decode_yolo(output: np.ndarray, *, score_threshold: float, nms_iou: float,
                max_det: int = 300) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One image's raw head output (4 + nc, anchors) -> xyxy (N, 4) in input pixels, scores (N,), classes (N,)."""
    predictions = np.asarray(output, np.float32).T  # (anchors, 4 + nc)
    class_scores = predictions[:, 4:]
    classes = class_scores.argmax(axis=1)
    scores = class_scores[np.arange(len(classes)), classes]
    keep = scores > score_threshold
    cx, cy, w, h = predictions[keep, :4].T
    xyxy = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)
    scores, classes = scores[keep], classes[keep]
    kept = batched_nms(xyxy, scores, classes, nms_iou)[:max_det]
    return xyxy[kept], scores[kept], classes[kept]


def _names_from_metadata(metadata: dict[str, str], path: Path) -> dict[int, str] | None:
    text = metadata.get("names")
    if text is None:
        return None
    try:
        names = ast.literal_eval(text)  # a dict literal such as "{0: 'person', ...}"; literal_eval runs no code
    except (ValueError, SyntaxError) as error:
        raise DataError(f"ONNX metadata 'names' is not a dict literal: {text[:80]!r}", path) from error
    if isinstance(names, list):
        names = dict(enumerate(names))
    if not isinstance(names, dict):
        raise DataError(f"ONNX metadata 'names' is not a dict: {text[:80]!r}", path)
    return {int(k): str(v) for k, v in names.items()}


class OnnxYoloDetector(Detector):
    """A YOLO ONNX export run with onnxruntime."""

    def __init__(self, path: str | Path, *, device: str = "cpu", score_threshold: float | None = None,
                 nms_iou: float | None = None, class_map: ClassMap | None = None, max_det: int = 300) -> None:
        import onnxruntime

        path = Path(path)
        if not path.is_file():
            raise DataError("ONNX model not found", path)
        providers = ["CUDAExecutionProvider", "CPUExecutionProvider"] if device.startswith("cuda") \
            else ["CPUExecutionProvider"]
        providers = [p for p in providers if p in onnxruntime.get_available_providers()]
        try:
            self.session = onnxruntime.InferenceSession(str(path), providers=providers)
        except Exception as error:  # onnxruntime raises its own exception types for a corrupt model
            raise DataError(f"cannot load ONNX model: {error}", path) from error
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4:
            raise DataError(f"expected one image input (B, 3, H, W), got {[(i.name, i.shape) for i in inputs]}", path)
        self.input_name = inputs[0].name
        metadata = self.session.get_modelmeta().custom_metadata_map
        height, width = inputs[0].shape[2:]
        if not isinstance(height, int) or not isinstance(width, int):  # dynamic axes: use the export's imgsz
            imgsz = ast.literal_eval(metadata.get("imgsz", "[640, 640]"))
            height, width = (imgsz, imgsz) if isinstance(imgsz, int) else imgsz
        self.input_size = (int(height), int(width))
        self.fixed_batch = inputs[0].shape[0] if isinstance(inputs[0].shape[0], int) else None
        output_shape = self.session.get_outputs()[0].shape
        self.end2end = metadata.get("end2end", "False") == "True" or (len(output_shape) == 3 and output_shape[2] == 6)
        names = _names_from_metadata(metadata, path)
        if names is None:
            if self.end2end or not isinstance(output_shape[1], int):
                raise DataError("ONNX model has no 'names' metadata and an output whose classes cannot be counted",
                                path)
            names = {i: f"class{i}" for i in range(output_shape[1] - 4)}
        class_map = class_map or ClassMap.default()
        self.class_names = names
        self.labels = {i: class_map.map("coco", name) for i, name in names.items()}
        self.score_threshold = DEFAULT_SCORE_THRESHOLD if score_threshold is None else float(score_threshold)
        self.nms_iou = DEFAULT_NMS_IOU if nms_iou is None else float(nms_iou)
        self.max_det = max_det
        self.name = f"onnx:{path.name}"
        self.spec = f"onnx:{path}"
        self.path = path

    def preprocess(self, images: list[np.ndarray]) -> tuple[np.ndarray, list]:
        """Letterboxed (B, 3, H, W) float32 RGB in [0, 1] and each image's (gain, pad)."""
        batch, transforms = [], []
        for image in images:
            padded, gain, pad = letterbox(image, self.input_size)
            batch.append(padded[:, :, ::-1].transpose(2, 0, 1))
            transforms.append((gain, pad))
        return np.ascontiguousarray(np.stack(batch), dtype=np.float32) / np.float32(255.0), transforms

    def _infer(self, batch: np.ndarray) -> np.ndarray:
        if self.fixed_batch is None or self.fixed_batch == len(batch):
            return self.session.run(None, {self.input_name: batch})[0]
        # A static-batch export (ultralytics' default is batch 1): run it image by image.
        return np.concatenate([self.session.run(None, {self.input_name: batch[i:i + self.fixed_batch]})[0]
                               for i in range(0, len(batch), self.fixed_batch)])

    def detect(self, images: Sequence[np.ndarray], frames: Sequence[Frame] | None = None) -> list[Boxes]:
        images = check_images(images)
        if not images:
            return []
        batch, transforms = self.preprocess(images)
        outputs = self._infer(batch)
        results = []
        for image, output, ((gain_x, gain_y), (left, top)) in zip(images, outputs, transforms):
            if self.end2end:
                output = output[output[:, 4] > self.score_threshold][: self.max_det]
                xyxy, scores, classes = output[:, :4], output[:, 4], output[:, 5].astype(np.int64)
            else:
                xyxy, scores, classes = decode_yolo(output, score_threshold=self.score_threshold,
                                                    nms_iou=self.nms_iou, max_det=self.max_det)
            xyxy = (xyxy - np.array([left, top, left, top], np.float32)) / np.array([gain_x, gain_y, gain_x, gain_y],
                                                                                     np.float32)
            names = [self.labels.get(int(c)) for c in classes]
            results.append(make_boxes(xyxy, scores, names, score_threshold=self.score_threshold,
                                      image_shape=image.shape))
        return results
