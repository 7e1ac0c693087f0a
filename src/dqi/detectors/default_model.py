"""The project's default detector: FCOS on a ResNet-18 FPN, small enough to train from scratch on a CPU.

torchvision's `resnet_fpn_backbone` is made for ImageNet-initialised backbones: it freezes batch norm
and the early layers and hard-codes 256 FPN channels. From random weights that is useless, so the
backbone here is built with `BackboneWithFPN` directly: trainable `BatchNorm2d`, every layer trained,
128 FPN channels, pyramid levels P3-P7 (strides 8-128) with one anchor per location of 8-128 px.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

from dqi.errors import DataError
from dqi.inference.preprocess import check_keys

DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "assets" / "default_detector.pt"


@dataclass(frozen=True)
class DefaultDetectorConfig:
    """Everything needed to rebuild the default detector; stored next to its weights.

    Attributes:
        classes: class names in the project vocabulary; label i of the model is classes[i - 1]
            (FCOS keeps index 0 for the background).
        width, height: input size in pixels the model was trained at; other images are resized
            so that they fit it (torchvision's GeneralizedRCNNTransform, aspect ratio kept).
        fpn_channels: channels of every pyramid level.
        head_convs: convolutions in each FCOS head branch.
        score_threshold, nms_iou: defaults applied at inference.
    """

    classes: tuple[str, ...] = ("car", "pedestrian", "cyclist")
    width: int = 621
    height: int = 188
    fpn_channels: int = 128
    head_convs: int = 4
    score_threshold: float = 0.3
    nms_iou: float = 0.5
    anchor_sizes: tuple[int, ...] = field(default=(8, 16, 32, 64, 128))

    @classmethod
    def from_dict(cls, values: dict) -> DefaultDetectorConfig:
        check_keys(cls, values, "default-detector config")
        values = dict(values)
        for key in ("classes", "anchor_sizes"):
            if key in values:
                values[key] = tuple(values[key])
        return cls(**values)

    def to_dict(self) -> dict:
        values = asdict(self)
        values["classes"] = list(self.classes)
        values["anchor_sizes"] = list(self.anchor_sizes)
        return values


def build_model(config: DefaultDetectorConfig):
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
    return FCOS(backbone, num_classes=num_classes, min_size=config.height, max_size=config.width,
                anchor_generator=anchors, head=head, score_thresh=config.score_threshold,
                nms_thresh=config.nms_iou, detections_per_img=100)


def save_checkpoint(path: str | Path, model, config: DefaultDetectorConfig, *, half: bool = True,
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


def load_checkpoint(path: str | Path):
    """Rebuild the model from a checkpoint written by `save_checkpoint`: (model in eval mode, config)."""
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
    config = DefaultDetectorConfig.from_dict(checkpoint["config"])
    model = build_model(config)
    state = {key: value.float() if value.is_floating_point() else value
             for key, value in checkpoint["state_dict"].items()}
    try:
        model.load_state_dict(state)
    except RuntimeError as error:
        raise DataError(f"weights do not match the default-detector config: {error}", path) from error
    model.eval()
    return model, config
