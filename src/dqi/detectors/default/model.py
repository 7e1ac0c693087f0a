"""The project's default detector: FCOS on a ResNet-18 FPN, small enough to train from scratch on a CPU.

torchvision's `resnet_fpn_backbone` is made for ImageNet-initialised backbones: it freezes batch norm
and the early layers and hard-codes 256 FPN channels. From random weights that is useless, so the
backbone here is built with `BackboneWithFPN` directly: trainable `BatchNorm2d`, every layer trained,
128 FPN channels, pyramid levels P3-P7 (strides 8-128) with one anchor per location of 8-128 px.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from dqi._util.config import config_from_dict, config_to_dict
from dqi.errors import ConfigError, DataError

DEFAULT_WEIGHTS = Path(__file__).resolve().parents[2] / "assets" / "default_detector.pt"


@dataclass(frozen=True)
class DefaultDetectorConfig:
    """Everything needed to rebuild the default detector; stored next to its weights.

    Attributes:
        classes: class names in the project vocabulary; label i of the model is classes[i - 1]
            (FCOS keeps index 0 for the background).
        width, height: the scene size in pixels the model was trained on.
        min_height, max_height: the network sees an image at its own size when its height lies in
            [min_height, max_height] pixels, else scaled (aspect kept) to the nearer bound; the range
            the multi-scale training covered. 0 and 0 (checkpoints from before multi-scale training):
            every image is resized to fit width x height, torchvision's GeneralizedRCNNTransform.
        fpn_channels: channels of every pyramid level.
        head_convs: convolutions in each FCOS head branch.
        score_threshold, nms_iou: defaults applied at inference.
        class_agnostic_nms: after the class-wise NMS, boxes of different classes overlapping by IoU > nms_iou
            suppress each other too, so an object gets one label (False in checkpoints from before it).
    """

    classes: tuple[str, ...] = ("car", "pedestrian", "cyclist")
    width: int = 621
    height: int = 188
    fpn_channels: int = 128
    head_convs: int = 4
    score_threshold: float = 0.3
    nms_iou: float = 0.5
    anchor_sizes: tuple[int, ...] = field(default=(8, 16, 32, 64, 128))
    min_height: int = 0
    max_height: int = 0
    class_agnostic_nms: bool = False

    @classmethod
    def from_dict(cls, values: dict) -> DefaultDetectorConfig:
        return config_from_dict(cls, values, where="default-detector config")

    def to_dict(self) -> dict:
        return config_to_dict(self)


def build_detector_model(config: DefaultDetectorConfig):
    """The FCOS model of `config` with random weights (nothing is downloaded)."""
    import torch
    from torchvision.models import resnet18
    from torchvision.models.detection import FCOS
    from torchvision.models.detection.anchor_utils import AnchorGenerator
    from torchvision.models.detection.backbone_utils import BackboneWithFPN
    from torchvision.models.detection.fcos import FCOSHead
    from torchvision.ops.feature_pyramid_network import LastLevelP6P7

    resnet = resnet18(weights=None, norm_layer=torch.nn.BatchNorm2d)
    channels = config.fpn_channels
    # layer2..layer4 are strides 8, 16, 32; P6 and P7 (strides 64, 128) come from P5.
    backbone = BackboneWithFPN(resnet, return_layers={"layer2": "0", "layer3": "1", "layer4": "2"},
                               in_channels_list=[128, 256, 512], out_channels=channels,
                               extra_blocks=LastLevelP6P7(channels, channels))
    anchors = AnchorGenerator(sizes=tuple((size,) for size in config.anchor_sizes),
                              aspect_ratios=((1.0,),) * len(config.anchor_sizes))
    num_classes = len(config.classes) + 1
    head = FCOSHead(channels, num_anchors=1, num_classes=num_classes, num_convs=config.head_convs)
    model = FCOS(backbone, num_classes=num_classes, min_size=config.height, max_size=config.width,
                 anchor_generator=anchors, head=head, score_thresh=config.score_threshold,
                 nms_thresh=config.nms_iou, detections_per_img=100)
    if config.max_height:
        model.transform = _height_range_transform(model.transform, config.min_height, config.max_height)
    return model


def input_height(height: int, min_height: int, max_height: int) -> int:
    """The height in pixels the network sees an image of `height` at: its own, clamped to the trained range."""
    return int(min(max(height, min_height), max_height))


def _height_range_transform(transform, min_height: int, max_height: int):
    """torchvision's transform (normalisation, batching, box mapping back) with our resize rule.

    In training the image is left as it is (`dqi.detectors.default.augmentation` already scaled and cropped it);
    at inference it keeps its size when its height is in [min_height, max_height], else it is scaled
    (bilinear, aspect kept) to the nearer bound. Boxes come back in the input image's pixels through
    torchvision's own postprocess.
    """
    import torch
    from torchvision.models.detection.transform import GeneralizedRCNNTransform, resize_boxes

    class HeightRangeTransform(GeneralizedRCNNTransform):
        def resize(self, image, target=None):
            height, width = image.shape[-2:]
            if self.training:
                return image, target
            new_h = input_height(int(height), min_height, max_height)
            if new_h == height:
                return image, target
            new_w = max(round(width * new_h / height), 1)
            image = torch.nn.functional.interpolate(image[None], size=(new_h, new_w), mode="bilinear",
                                                    align_corners=False)[0]
            if target is not None:
                target["boxes"] = resize_boxes(target["boxes"], (height, width), (new_h, new_w))
            return image, target

    return HeightRangeTransform(transform.min_size, transform.max_size, transform.image_mean, transform.image_std,
                                size_divisible=transform.size_divisible)


def save_detector_checkpoint(path: str | Path, model, config: DefaultDetectorConfig, *, half: bool = True,
                             extra: dict | None = None) -> None:
    """Write weights (float16 when `half`) and the config that rebuilds them, loadable with weights_only;
    atomically and fsynced (`dqi._util.files.atomic_path`)."""
    import torch

    from dqi._util.files import atomic_path

    state = {key: (value.half() if half and value.is_floating_point() else value).clone()
             for key, value in model.state_dict().items()}
    with atomic_path(path, durable=True) as temp:
        torch.save({"format": "dqi-default-detector", "config": config.to_dict(), "state_dict": state,
                    **(extra or {})}, str(temp))


def read_detector_checkpoint(path: str | Path) -> dict:
    """The dict of a checkpoint written by `save_detector_checkpoint` (weights, config, training record).

    Raises:
        DataError: the file is missing, unreadable, or not a default-detector checkpoint.
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise DataError("default detector weights not found; train them with `dqi train-detector`", path)
    try:
        checkpoint = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for a corrupt or foreign file
        from dqi.errors import checkpoint_refusal as refusal

        raise DataError(f"cannot read detector weights: {refusal(error)}", path) from None
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != "dqi-default-detector":
        raise DataError("not a dqi default-detector checkpoint (expected key format='dqi-default-detector')", path)
    return checkpoint


def load_detector_checkpoint(path: str | Path, **overrides):
    """Rebuild the model from a checkpoint written by `save_detector_checkpoint`: (model in eval mode, config).

    `overrides`: config fields to change that do not touch the weights (min_height, max_height, thresholds,
    class_agnostic_nms).
    """
    checkpoint = read_detector_checkpoint(path)
    config = replace(DefaultDetectorConfig.from_dict(checkpoint["config"]), **overrides)
    model = build_detector_model(config)
    state = {key: value.float() if value.is_floating_point() else value
             for key, value in checkpoint["state_dict"].items()}
    try:
        model.load_state_dict(state)
    except RuntimeError as error:
        raise DataError(f"weights do not match the default-detector config: {error}", path) from error
    model.eval()
    return model, config


# Config fields that change what the detector does at inference but not its weights.
INFERENCE_FIELDS = ("score_threshold", "nms_iou", "min_height", "max_height", "class_agnostic_nms")


def retune_checkpoint(source: str | Path, target: str | Path, **changes) -> dict:
    """Copy a default-detector checkpoint with inference settings (INFERENCE_FIELDS) changed, weights untouched.

    The training record gains `inference_changes` (field -> [before, after], added to any earlier ones), so
    the file says what its training command alone would not give. Returns the new config as a dict.

    Raises:
        ConfigError: a field that is not an inference setting, or a value the config refuses.
    """
    from dqi._util.files import atomic_path

    unknown = sorted(set(changes) - set(INFERENCE_FIELDS))
    if unknown:
        raise ConfigError(f"not an inference setting of the default detector: {', '.join(unknown)} "
                          f"(these are: {', '.join(INFERENCE_FIELDS)})")
    import torch

    checkpoint = read_detector_checkpoint(source)
    before = DefaultDetectorConfig.from_dict(checkpoint["config"])
    after = replace(before, **changes)
    if not 0 < after.min_height <= after.max_height and (after.min_height or after.max_height):
        raise ConfigError(f"need 0 < min_height <= max_height, got {after.min_height} and {after.max_height}")
    training = dict(checkpoint.get("training", {}))
    record = dict(training.get("inference_changes", {}))
    for name, value in changes.items():
        old = record.get(name, [getattr(before, name), None])[0]
        record[name] = [old, value]
    training["inference_changes"] = record
    with atomic_path(target, durable=True) as temp:
        torch.save({**checkpoint, "config": after.to_dict(), "training": training}, str(temp))
    return after.to_dict()
