"""The default detector through ONNX Runtime, torch-free: the exported network, torchvision's FCOS steps in numpy.

The ONNX graph (`dqi.detectors.default.export`) holds only the backbone, the FPN and the FCOS head; what
torchvision's `FCOS.forward` does around them is done here, step for step, so boxes equal the torch path's
to float rounding (fp32 export; tests/detectors/test_default_onnx.py states the tolerances):

1. `GeneralizedRCNNTransform`: RGB / 255, ImageNet mean and std, then the checkpoint's resize rule
   (`dqi.detectors.default.model.input_height`: bilinear, half-pixel centres, aspect kept), then zero
   padding at the bottom and right to the batch's largest size, rounded up to a multiple of 32.
2. `AnchorGenerator`: one anchor per location of level l, centred at (x * stride, y * stride) with
   stride = padded size // grid size (integer division: P6 of a 288-px input has stride 57, not 64).
3. `FCOS.postprocess_detections`: score sqrt(sigmoid(class logit) * sigmoid(centre-ness)) > threshold,
   the 1000 best per level, `BoxLinearCoder` decoding (x1 = cx - l * anchor size, ...), clipping to the
   resized image, class-wise NMS, the best 100.
4. `transform.postprocess`: boxes scaled back to the input image.
Then what `DefaultDetector.detect` adds: `make_boxes` and, when the checkpoint says so, class-agnostic NMS.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from dqi.detectors.base import Detector, batched_nms, check_images, make_boxes, suppress_across_classes
from dqi.detectors.candidates import LEVEL_SCORES, Candidates, candidate_statistics
from dqi.errors import DataError
from dqi.types import Boxes, Frame

ONNX_FORMAT = "dqi-default-detector-onnx"
# the int8 export of the committed weights (`dqi.detectors.default.export.export_default_detector`)
DEFAULT_ONNX = Path(__file__).resolve().parents[2] / "assets" / "default_detector.int8.onnx"
IMAGE_MEAN = np.float32([0.485, 0.456, 0.406])  # torchvision's GeneralizedRCNNTransform defaults
IMAGE_STD = np.float32([0.229, 0.224, 0.225])
SIZE_DIVISIBLE = 32
TOPK_CANDIDATES = 1000  # FCOS's topk_candidates per level
DETECTIONS_PER_IMAGE = 100  # build_model's detections_per_img
LEVELS = 5  # P3-P7; the graph's outputs are cls0, reg0, ctr0, ..., cls4, reg4, ctr4


def network_size(height: int, width: int, min_height: int, max_height: int, train_size: tuple[int, int]) \
        -> tuple[int, int]:
    """(height, width) in pixels the network sees an image of `height` x `width` at, before padding.

    The rule of `dqi.detectors.default.model._height_range_transform` (its own size inside
    [min_height, max_height], else the nearer bound, aspect kept); without a range (old checkpoints)
    torchvision's: scaled to fit `train_size` (width, height).
    """
    if max_height:
        new_h = int(min(max(height, min_height), max_height))
        if new_h == height:
            return height, width
        return new_h, max(round(width * new_h / height), 1)
    # GeneralizedRCNNTransform._resize_image_and_masks: one scale factor, short side to min_size capped by max_size
    train_w, train_h = train_size
    scale = min(float(train_h) / min(height, width), float(train_w) / max(height, width))
    return int(np.floor(height * scale)), int(np.floor(width * scale))


def preprocess(images: list[np.ndarray], sizes: list[tuple[int, int]]) -> np.ndarray:
    """BGR uint8 images -> the padded, normalised batch (B, 3, H, W) float32 torchvision's FCOS feeds its backbone.

    `sizes`: each image's (height, width) at the network (`network_size`).
    """
    import cv2

    height = -(-max(h for h, _ in sizes) // SIZE_DIVISIBLE) * SIZE_DIVISIBLE
    width = -(-max(w for _, w in sizes) // SIZE_DIVISIBLE) * SIZE_DIVISIBLE
    batch = np.zeros((len(images), 3, height, width), np.float32)
    for index, (image, (new_h, new_w)) in enumerate(zip(images, sizes)):
        if image.shape[:2] == (new_h, new_w):
            for channel in range(3):  # a table lookup: the same float32 values as the arithmetic, 5x faster
                np.take(_NORMALISED[channel], image[:, :, 2 - channel], out=batch[index, channel, :new_h, :new_w])
            continue
        # torchvision normalises before it resizes; bilinear resizing commutes with the affine map but
        # rounds differently, so the order is kept
        bgr = cv2.resize(cv2.LUT(image, _NORMALISED_BGR), (new_w, new_h), interpolation=cv2.INTER_LINEAR)
        batch[index, :, :new_h, :new_w] = bgr.transpose(2, 0, 1)[::-1]
    return batch


# (3, 256): channel c (RGB) of pixel value v, as torchvision computes it: (v / 255 - mean) / std in float32
_NORMALISED = ((np.arange(256, dtype=np.float32)[None, :] / np.float32(255.0) - IMAGE_MEAN[:, None])
               / IMAGE_STD[:, None]).astype(np.float32)
_NORMALISED_BGR = np.ascontiguousarray(_NORMALISED[::-1].T[None])  # (1, 256, 3), cv2.LUT's table of a BGR image


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return np.float32(1.0) / (np.float32(1.0) + np.exp(-x))


def decode_image(outputs: Sequence[np.ndarray], index: int, padded: tuple[int, int], size: tuple[int, int],
                 anchor_sizes: Sequence[int], score_threshold: float, nms_iou: float) \
        -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One image's boxes from the graph's 15 outputs: torchvision's `FCOS.postprocess_detections`.

    Args:
        outputs: per level, class logits (B, C, h, w), box distances (B, 4, h, w, already ReLU'd) and
            centre-ness logits (B, 1, h, w).
        index: the image's place in the batch; padded: the batch's (H, W); size: the image's (h, w) at the
            network, before padding.
    Returns:
        xyxy (N, 4) in network pixels, scores (N,), class indices (N,) (0 is FCOS's background), at most
        DETECTIONS_PER_IMAGE, by decreasing score.
    """
    boxes, scores, labels, _, _ = decode_candidates(outputs, index, padded, size, anchor_sizes, score_threshold)
    keep = batched_nms(boxes, scores, labels, nms_iou)[:DETECTIONS_PER_IMAGE]
    return boxes[keep], scores[keep], labels[keep]


def decode_candidates(outputs: Sequence[np.ndarray], index: int, padded: tuple[int, int], size: tuple[int, int],
                      anchor_sizes: Sequence[int], score_threshold: float, *, level_statistics: bool = False) \
        -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
    """One image's candidates before NMS (`decode_image`'s arguments): what FCOS keeps of each level.

    Returns:
        xyxy (N, 4) in network pixels, scores (N,), class indices (N,), FPN levels (N,) (0 = P3), and with
        `level_statistics` (else None) each level's best score over every location and class (LEVELS,) and
        how many of them score >= each of `dqi.detectors.candidates.LEVEL_SCORES` (LEVELS, len(LEVEL_SCORES)).
    """
    all_boxes, all_scores, all_labels, all_levels = [], [], [], []
    level_max = np.zeros(LEVELS, np.float64)
    level_counts = np.zeros((LEVELS, len(LEVEL_SCORES)), np.float64)
    for level in range(len(outputs) // 3):
        logits, distances, ctrness = (outputs[3 * level + k][index] for k in range(3))
        classes, grid_h, grid_w = logits.shape
        # (C, h, w) -> (h * w, C): torchvision's permute of the head outputs, location-major
        logits = logits.reshape(classes, -1).T
        scores = np.sqrt(_sigmoid(logits) * _sigmoid(ctrness.reshape(1, -1).T)).reshape(-1)
        if level_statistics and level < LEVELS:
            # the padding's locations are left in: FCOS scores them too, and they can hold a candidate
            level_max[level] = float(scores.max()) if scores.size else 0.0
            level_counts[level] = [np.count_nonzero(scores >= t) for t in LEVEL_SCORES]
        candidates = np.flatnonzero(scores > score_threshold)
        if len(candidates) > TOPK_CANDIDATES:
            candidates = candidates[np.argsort(-scores[candidates], kind="stable")[:TOPK_CANDIDATES]]
        locations, labels = candidates // classes, candidates % classes
        stride_y, stride_x = padded[0] // grid_h, padded[1] // grid_w
        centre_x = ((locations % grid_w) * stride_x).astype(np.float32)
        centre_y = ((locations // grid_w) * stride_y).astype(np.float32)
        half = np.float32(round(anchor_sizes[level] / 2))  # AnchorGenerator rounds the cell anchor
        extent = half + half  # BoxLinearCoder: the anchor's width and height, from its corners
        codes = distances.reshape(4, -1).T[locations] * extent
        boxes = np.stack([centre_x - codes[:, 0], centre_y - codes[:, 1], centre_x + codes[:, 2],
                          centre_y + codes[:, 3]], axis=1)
        boxes[:, 0::2] = np.clip(boxes[:, 0::2], 0, size[1])
        boxes[:, 1::2] = np.clip(boxes[:, 1::2], 0, size[0])
        all_boxes.append(boxes)
        all_scores.append(scores[candidates])
        all_labels.append(labels)
        all_levels.append(np.full(len(candidates), level, np.int64))
    return (np.concatenate(all_boxes), np.concatenate(all_scores), np.concatenate(all_labels),
            np.concatenate(all_levels), (level_max, level_counts) if level_statistics else None)


def pooled_insides(outputs: Sequence[np.ndarray], layers: dict[str, np.ndarray], reads: dict, index: int,
                   padded: tuple[int, int], size: tuple[int, int], xyxy: np.ndarray, grid: tuple[int, int]) \
        -> dict[str, np.ndarray]:
    """One image's `dqi.detectors.insides.FAMILIES` from the graph's head outputs and extra layer outputs
    (`layers`: name -> the batch's raw output, read by `reads` of `insides_graph`); `xyxy` (N, 4) the boxes
    to pool under, in network pixels."""
    from dqi.detectors import insides

    maps, strides = {}, {}
    for name, raw in layers.items():
        rows, cols, stride_y, stride_x = insides.valid_cells(raw.shape[2:], padded, size)
        maps[name] = insides.read_layer(raw[index, :, :rows, :cols], *reads[name][1:])
        strides[name] = (stride_y, stride_x)
    logits, ctrness = [], []
    for level in range(LEVELS):
        rows, cols, _, _ = insides.valid_cells(outputs[3 * level].shape[2:], padded, size)
        logits.append(outputs[3 * level][index, :, :rows, :cols])
        ctrness.append(outputs[3 * level + 2][index, :, :rows, :cols])

    return insides.pool_families(maps, strides, logits, ctrness, xyxy, grid)


def read_metadata(session, path: Path) -> dict:
    """The `dqi.*` metadata of an exported default detector: its config dict and how it was made."""
    meta = dict(session.get_modelmeta().custom_metadata_map)
    if meta.get("dqi.format") != ONNX_FORMAT:
        raise DataError(f"not an ONNX export of the default detector (metadata dqi.format={ONNX_FORMAT!r} "
                        "missing): export it with dqi.detectors.default.export", path)
    try:
        meta["config"] = json.loads(meta["dqi.config"])
    except (KeyError, ValueError) as error:
        raise DataError(f"ONNX default detector has no readable dqi.config metadata: {error}", path) from None
    return meta


class DefaultOnnxDetector(Detector):
    """The default detector from its ONNX export (`default:<model.onnx>`; `default-fast` is the committed
    int8 export, DEFAULT_ONNX), onnxruntime and numpy only."""

    def __init__(self, path: str | Path, *, device: str = "cpu", score_threshold: float | None = None,
                 nms_iou: float | None = None, input_heights: tuple[int, int] | None = None,
                 class_agnostic_nms: bool | None = None, threads: int | None = None, spec: str | None = None) -> None:
        """`input_heights`, `class_agnostic_nms`: as `DefaultDetector`'s. `threads`: onnxruntime's intra-op
        threads (None: its default, one per core). `spec`: the spec it is named by (default `default:<path>`).

        Raises:
            DataError: the file is missing, not ONNX, or not an export of the default detector.
        """
        import onnxruntime as ort

        from dqi.detectors.default.model import DefaultDetectorConfig

        path = Path(path)
        if not path.is_file():
            raise DataError("ONNX default detector not found", path)
        options = ort.SessionOptions()
        if threads is not None:
            options.intra_op_num_threads = int(threads)
            options.inter_op_num_threads = 1
        providers = ["CUDAExecutionProvider", "CPUExecutionProvider"] if device.startswith("cuda") \
            else ["CPUExecutionProvider"]
        providers = [p for p in providers if p in ort.get_available_providers()]
        self._session_args = (options, providers)
        self._insides: tuple | None = None  # (session, layer reads, output names): the graph with LAYERS out
        try:
            self.session = ort.InferenceSession(str(path), options, providers=providers)
        except Exception as error:  # onnxruntime raises its own exception types for a corrupt model
            raise DataError(f"cannot load ONNX model: {error}", path) from None
        self.metadata = read_metadata(self.session, path)
        overrides = {} if input_heights is None else {"min_height": int(input_heights[0]),
                                                      "max_height": int(input_heights[1])}
        if class_agnostic_nms is not None:
            overrides["class_agnostic_nms"] = bool(class_agnostic_nms)
        self.config = config = replace(DefaultDetectorConfig.from_dict(self.metadata["config"]), **overrides)
        self.labels = [None, *config.classes]
        self.score_threshold = config.score_threshold if score_threshold is None else float(score_threshold)
        self.nms_iou = config.nms_iou if nms_iou is None else float(nms_iou)
        self.input_name = self.session.get_inputs()[0].name
        self.path = path
        self.spec = spec or f"default:{path}"
        self.name = self.spec if spec else f"default (onnx{', int8' if self.metadata.get('dqi.quantized') else ''})"

    def detect(self, images: Sequence[np.ndarray], frames: Sequence[Frame] | None = None) -> list[Boxes]:
        return [boxes for boxes, _ in self._run(images, candidates=False)]

    def detect_candidates(self, images: Sequence[np.ndarray]) -> list[tuple[Boxes, dict[str, float]]]:
        """`detect` and, from the same pass, each image's pre-NMS candidate statistics
        (`dqi.detectors.candidates.CANDIDATE_STATISTICS`, over the candidates above the score threshold):
        (boxes, name -> value) per image, the boxes equal to `detect`'s."""
        return self._run(images, candidates=True)

    def detect_insides(self, images: Sequence[np.ndarray], *, box_score: float | None = None,
                       grid: tuple[int, int] = (3, 3)) -> list[tuple[Boxes, dict[str, np.ndarray]]]:
        """`detect` and, from the same pass, each image's pooled activations (`dqi.detectors.insides`):
        (boxes, family -> 1-D float64 vector, the families of `insides.FAMILIES`) per image, the boxes equal
        to `detect`'s. `box_score`: the boxes pooled under are those scoring at least this (default: all
        the returned boxes); `grid`: (rows, columns) of the image regions."""
        return self._run(images, candidates=False, insides=(box_score, grid))

    def _insides_session(self):
        if self._insides is None:
            import onnx
            import onnxruntime as ort

            from dqi.detectors.insides import insides_graph

            model, reads = insides_graph(onnx.load(str(self.path)))
            options, providers = self._session_args
            session = ort.InferenceSession(model.SerializeToString(), options, providers=providers)
            # the head's outputs as the plain graph gives them, then each layer's, by name
            names = [output.name for output in self.session.get_outputs()] + [read[0] for read in reads.values()]
            self._insides = (session, reads, names)
        return self._insides

    def _run(self, images: Sequence[np.ndarray], *, candidates: bool, insides: tuple | None = None) \
            -> list[tuple[Boxes, dict | None]]:
        images = check_images(images)
        if not images:
            return []
        config = self.config
        sizes = [network_size(image.shape[0], image.shape[1], config.min_height, config.max_height,
                              (config.width, config.height)) for image in images]
        batch = preprocess(images, sizes)
        if insides is None:
            outputs = self.session.run(None, {self.input_name: batch})
        else:
            session, reads, names = self._insides_session()
            outputs = session.run(names, {self.input_name: batch})
            heads = len(names) - len(reads)
            layers = dict(zip(reads, outputs[heads:]))
            outputs = outputs[:heads]
        results = []
        for index, (image, size) in enumerate(zip(images, sizes)):
            xyxy, scores, classes, levels, level_stats = decode_candidates(
                outputs, index, batch.shape[2:], size, config.anchor_sizes, self.score_threshold,
                level_statistics=candidates)
            keep = batched_nms(xyxy, scores, classes, self.nms_iou)[:DETECTIONS_PER_IMAGE]
            # transform.postprocess (resize_boxes): network pixels -> the image's, float32 ratios
            ratio_y = np.float32(image.shape[0]) / np.float32(size[0])
            ratio_x = np.float32(image.shape[1]) / np.float32(size[1])
            xyxy = xyxy * np.float32([ratio_x, ratio_y, ratio_x, ratio_y])  # every candidate: the same products
            names = [self.labels[c] if 0 <= c < len(self.labels) else None for c in classes[keep]]
            # labelled by their place in `keep` to know which survive make_boxes and the class-agnostic NMS
            places = [None if name is None else str(place) for place, name in enumerate(names)]
            boxes = make_boxes(xyxy[keep], scores[keep], places, score_threshold=self.score_threshold,
                               image_shape=image.shape)
            if config.class_agnostic_nms:
                boxes = suppress_across_classes(boxes, self.nms_iou)
            final = [int(place) for place in boxes.labels]
            boxes = Boxes(boxes.xyxy, boxes.scores, tuple(names[place] for place in final))
            values = None
            if candidates:
                height, width = image.shape[:2]
                clipped = np.clip(xyxy, 0, [width, height, width, height]).astype(np.float32)
                found = Candidates(clipped, scores, classes, levels, *level_stats)
                values = candidate_statistics(found, keep[final], nms_iou=self.nms_iou,
                                              class_agnostic=config.class_agnostic_nms)
            if insides is not None:
                box_score, grid = insides
                # the pooled boxes in network pixels, as the maps see them
                network_xyxy = boxes.xyxy / np.float32([ratio_x, ratio_y, ratio_x, ratio_y])
                if box_score is not None:
                    network_xyxy = network_xyxy[boxes.scores >= box_score]
                values = pooled_insides(outputs, layers, reads, index, batch.shape[2:], size, network_xyxy, grid)
            results.append((boxes, values))
        return results
