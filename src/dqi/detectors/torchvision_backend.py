"""torchvision detection models (`torchvision:<arch>[:<weights.pt>]`) and the project's default detector.

Nothing downloads: models are built with `weights=None, weights_backbone=None` and the weights come
from a local file, or from the torch hub cache (`torch.hub.get_dir()/checkpoints/<file>`) where a
user has put torchvision's COCO weights. A weights file is either a plain state dict (COCO's 91
classes) or `{"state_dict": ..., "categories": [name, ...]}` with categories[0] the background.
"""

from __future__ import annotations

import difflib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dqi.datasets.classmap import ClassMap
from dqi.detectors.base import (
    DEFAULT_NMS_IOU,
    DEFAULT_SCORE_THRESHOLD,
    Detector,
    check_images,
    make_boxes,
    suppress_across_classes,
)
from dqi.errors import ConfigError, DataError
from dqi.types import Boxes, Frame

# arch -> name of its torchvision COCO weights enum
ARCHITECTURES: dict[str, str] = {
    "fasterrcnn_resnet50_fpn": "FasterRCNN_ResNet50_FPN_Weights",
    "fasterrcnn_resnet50_fpn_v2": "FasterRCNN_ResNet50_FPN_V2_Weights",
    "fasterrcnn_mobilenet_v3_large_fpn": "FasterRCNN_MobileNet_V3_Large_FPN_Weights",
    "retinanet_resnet50_fpn": "RetinaNet_ResNet50_FPN_Weights",
    "retinanet_resnet50_fpn_v2": "RetinaNet_ResNet50_FPN_V2_Weights",
    "fcos_resnet50_fpn": "FCOS_ResNet50_FPN_Weights",
    "ssd300_vgg16": "SSD300_VGG16_Weights",
    "ssdlite320_mobilenet_v3_large": "SSDLite320_MobileNet_V3_Large_Weights",
}


def check_architecture(arch: str) -> str:
    if arch not in ARCHITECTURES:
        close = [name for name in ARCHITECTURES if arch and arch.lower() in name][:3]
        close = close or difflib.get_close_matches(arch, list(ARCHITECTURES), n=3, cutoff=0.4)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise ConfigError(f"unknown torchvision architecture {arch!r}{hint}; known: {', '.join(ARCHITECTURES)}")
    return arch


def coco_weights(arch: str):
    """torchvision's COCO weights enum entry of `arch` (metadata only; nothing is fetched)."""
    from torchvision.models import get_weight

    return get_weight(f"{ARCHITECTURES[check_architecture(arch)]}.COCO_V1")


def hub_cache_path(arch: str) -> Path:
    """Where torch's hub cache keeps the COCO weights of `arch`."""
    import torch

    return Path(torch.hub.get_dir()) / "checkpoints" / coco_weights(arch).url.rsplit("/", 1)[-1]


def build_architecture(arch: str, num_classes: int):
    """A torchvision detection model with random weights."""
    import torchvision.models.detection as detection

    builder = getattr(detection, check_architecture(arch))
    return builder(weights=None, weights_backbone=None, num_classes=num_classes)


def _read_weights(path: Path) -> tuple[dict, list[str]]:
    import torch

    try:
        checkpoint = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for a corrupt or non-torch file
        from dqi.errors import checkpoint_refusal as refusal

        raise DataError(f"cannot read weights file: {refusal(error)}", path) from None
    if not isinstance(checkpoint, dict):
        raise DataError(f"weights file holds a {type(checkpoint).__name__}, expected a state dict", path)
    if "state_dict" in checkpoint or "categories" in checkpoint:
        state = checkpoint.get("state_dict")
        categories = checkpoint.get("categories")
        if not isinstance(state, dict) or not isinstance(categories, list) or not categories:
            raise DataError("a weights file with categories holds {'state_dict': dict, 'categories': [names]}", path)
        return state, [str(name) for name in categories]
    return checkpoint, []


def _load_state(model, state: dict, arch: str, path: Path) -> None:
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as error:
        shapes = [line.strip() for line in str(error).splitlines() if "size mismatch" in line][:3]
        raise DataError(f"weights do not match torchvision:{arch}: " + ("; ".join(shapes) or str(error)[:300]),
                        path) from error
    # COCO checkpoints store FrozenBatchNorm2d buffers; the randomly-initialised builder uses
    # BatchNorm2d, which also has num_batches_tracked. In eval mode the two compute the same thing.
    missing = [key for key in missing if not key.endswith("num_batches_tracked")]
    if missing or unexpected:
        listed = ", ".join((missing + unexpected)[:4])
        raise DataError(f"weights do not match torchvision:{arch}: {len(missing)} missing and {len(unexpected)} "
                        f"unexpected keys (e.g. {listed})", path)


class TorchvisionDetector(Detector):
    """A torchvision detection model; labels mapped from COCO names (or the file's categories)."""

    def __init__(self, arch: str, weights: str | Path | None = None, *, device: str = "cpu",
                 score_threshold: float | None = None, nms_iou: float | None = None,
                 class_map: ClassMap | None = None) -> None:
        import torch

        check_architecture(arch)
        if weights is None:
            path = hub_cache_path(arch)
            if not path.is_file():
                raise DataError(f"no weights for torchvision:{arch}: put torchvision's COCO weights file "
                                f"{path.name} at {path} (nothing is downloaded), or pass a local file as "
                                f"torchvision:{arch}:WEIGHTS.pt", path)
        else:
            path = Path(weights)
            if not path.is_file():
                raise DataError(f"weights file for torchvision:{arch} not found", path)
        state, categories = _read_weights(path)
        if not categories:
            categories = list(coco_weights(arch).meta["categories"])
        class_map = class_map or ClassMap.default()
        # categories[0] is the background; COCO's unused ids are "N/A".
        self.labels = [None] + [None if name in ("N/A", "__background__") else class_map.map("coco", name)
                                for name in categories[1:]]
        model = build_architecture(arch, len(categories))
        _load_state(model, state, arch, path)
        self.score_threshold = DEFAULT_SCORE_THRESHOLD if score_threshold is None else float(score_threshold)
        self.nms_iou = DEFAULT_NMS_IOU if nms_iou is None else float(nms_iou)
        _set_thresholds(model, self.score_threshold, self.nms_iou)
        self.device = torch.device(device)
        self.model = model.eval().to(self.device)
        self.name = f"torchvision:{arch}"
        self.spec = f"torchvision:{arch}" + ("" if weights is None else f":{weights}")

    def detect(self, images: Sequence[np.ndarray], frames: Sequence[Frame] | None = None) -> list[Boxes]:
        return _run_torch_model(self.model, self.device, check_images(images), self.labels, self.score_threshold)


def _set_thresholds(model, score_threshold: float, nms_iou: float) -> None:
    """Let the model keep everything we may keep: the project applies the score threshold itself too."""
    owner = model.roi_heads if hasattr(model, "roi_heads") else model  # Faster R-CNN keeps them in roi_heads
    owner.score_thresh = score_threshold
    owner.nms_thresh = nms_iou


def _run_torch_model(model, device, images: list[np.ndarray], labels: list[str | None],
                     score_threshold: float) -> list[Boxes]:
    import torch

    if not images:
        return []
    tensors = [torch.from_numpy(np.ascontiguousarray(image[:, :, ::-1])).to(device).permute(2, 0, 1).float() / 255.0
               for image in images]  # BGR -> RGB, [0, 1]: what torchvision models expect
    with torch.inference_mode():
        outputs = model(tensors)
    results = []
    for image, output in zip(images, outputs):
        indices = output["labels"].cpu().numpy()
        names = [labels[i] if 0 <= i < len(labels) else None for i in indices]
        results.append(make_boxes(output["boxes"].cpu().numpy(), output["scores"].cpu().numpy(), names,
                                  score_threshold=score_threshold, image_shape=image.shape))
    return results


class DefaultDetector(Detector):
    """The project's default detector (`default` or `default:<checkpoint.pt>`): FCOS, ResNet-18 FPN."""

    def __init__(self, weights: str | Path | None = None, *, device: str = "cpu", score_threshold: float | None = None,
                 nms_iou: float | None = None, input_heights: tuple[int, int] | None = None,
                 class_agnostic_nms: bool | None = None) -> None:
        """`input_heights`: (min, max) network input height in pixels instead of the checkpoint's
        (`DefaultDetectorConfig.min_height`, `max_height`); for studies of the inference scale.
        `class_agnostic_nms`: instead of the checkpoint's (`DefaultDetectorConfig.class_agnostic_nms`)."""
        import torch

        from dqi.detectors.default.model import DEFAULT_WEIGHTS, load_detector_checkpoint

        overrides = {} if input_heights is None else {"min_height": int(input_heights[0]),
                                                      "max_height": int(input_heights[1])}
        if class_agnostic_nms is not None:
            overrides["class_agnostic_nms"] = bool(class_agnostic_nms)
        model, config = load_detector_checkpoint(DEFAULT_WEIGHTS if weights is None else weights, **overrides)
        self.config = config
        self.labels = [None, *config.classes]
        self.score_threshold = config.score_threshold if score_threshold is None else float(score_threshold)
        self.nms_iou = config.nms_iou if nms_iou is None else float(nms_iou)
        _set_thresholds(model, self.score_threshold, self.nms_iou)
        self.device = torch.device(device)
        self.model = model.to(self.device)
        self.name = "default"
        self.spec = "default" if weights is None else f"default:{weights}"

    def detect(self, images: Sequence[np.ndarray], frames: Sequence[Frame] | None = None) -> list[Boxes]:
        results = _run_torch_model(self.model, self.device, check_images(images), self.labels, self.score_threshold)
        if self.config.class_agnostic_nms:
            results = [suppress_across_classes(boxes, self.nms_iou) for boxes in results]
        return results
