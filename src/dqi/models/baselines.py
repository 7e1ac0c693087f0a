"""The blind-IQA baselines of the paper's tables, written here from their papers.

- `hyperiqa`: Su et al., "Blindly Assess Image Quality in the Wild Guided by a Self-Adaptive Hyper
  Network" (CVPR 2020): a ResNet-50; local distortion-aware vectors from several stages form the
  input of a small target network whose weights a hyper network generates from the semantic
  (last-stage) features.
- `dbcnn`: Zhang et al., "Blind Image Quality Assessment Using a Deep Bilinear Convolutional Neural
  Network" (TCSVT 2020): two CNN streams (a small S-CNN for synthetic distortions and VGG-16 for
  authentic ones) merged by bilinear pooling, signed square root, L2 normalisation and a linear layer.
- `tres`: Golestaneh et al., "No-Reference Image Quality Assessment via Transformers, Relative
  Ranking, and Self-Consistency" (WACV 2022): multi-scale ResNet-50 features through a transformer
  encoder, fused with the CNN's pooled features. Only the architecture is here: its relative-ranking
  and self-consistency losses belong to training and are not implemented.
The `vit` baseline is SPA-NET's pixel branch alone (`dqi.models.spanet`, n_superpixels=0).

Backbones start untrained; `backbone_weights=PATH` loads a local torchvision ImageNet state dict.
Every model takes `batch["pixels"]` (B, 3, S, S) and returns (B,).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
import torchvision
from einops import rearrange
from torch import Tensor, nn

from dqi._util.config import config_from_dict, config_to_dict
from dqi.errors import ConfigError
from dqi.inference.preprocess import PreprocessConfig
from dqi.models.layers import Transformer
from dqi.models.spanet import check_target_scale, to_dqi

__all__ = ["HyperIQAConfig", "HyperIQA", "DBCNNConfig", "DBCNN", "TReSConfig", "TReS", "load_backbone_weights"]


def _baseline_preprocess() -> PreprocessConfig:
    return PreprocessConfig(image_size=224, n_superpixels=0)


class _ConfigMixin:
    def to_dict(self) -> dict:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict):
        return config_from_dict(cls, data)

    def _check_pixels_only(self) -> None:
        check_target_scale(self)
        if self.preprocess.n_superpixels != 0 or self.preprocess.superpixel_image:
            raise ConfigError(f"{self.name} takes pixels only: n_superpixels must be 0")


def load_backbone_weights(module: nn.Module, path: str | Path, *, prefix: str = "",
                          ignore_prefixes: tuple[str, ...] = ()) -> None:
    """Load a local ImageNet state dict (torchvision's key names) into `module`, torch.load(weights_only=True).

    Only keys starting with `prefix` are used (the prefix stripped); keys starting with one of
    `ignore_prefixes` (the classifier) are skipped; any other missing or unexpected key raises
    ConfigError naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"backbone weights file not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for corrupt files
        from dqi.errors import checkpoint_refusal as refusal

        raise ConfigError(f"cannot read backbone weights {path}: {refusal(error)}") from None
    for key in ("state_dict", "model"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict):
        raise ConfigError(f"backbone weights {path} hold no state dict")
    state = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
    state = {k: v for k, v in state.items() if not k.startswith(ignore_prefixes)}
    own = {k for k in module.state_dict() if not k.startswith(ignore_prefixes)}
    missing, unexpected = sorted(own - set(state)), sorted(set(state) - own)
    if missing or unexpected:
        raise ConfigError(f"backbone weights {path} do not fit: missing {missing[:5]}, unexpected {unexpected[:5]}")
    module.load_state_dict(state, strict=False)


def _resnet50_stages(backbone_weights: str | Path | None) -> nn.Module:
    resnet = torchvision.models.resnet50(weights=None)
    if backbone_weights is not None:
        load_backbone_weights(resnet, backbone_weights, ignore_prefixes=("fc.",))
    resnet.fc = nn.Identity()
    return resnet


def _resnet_features(resnet: nn.Module, x: Tensor) -> list[Tensor]:
    """The four stage outputs of a ResNet-50: strides 4, 8, 16, 32 with 256, 512, 1024, 2048 channels."""
    x = resnet.maxpool(resnet.relu(resnet.bn1(resnet.conv1(x))))
    out = []
    for stage in (resnet.layer1, resnet.layer2, resnet.layer3, resnet.layer4):
        x = stage(x)
        out.append(x)
    return out


# -- HyperIQA ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class HyperIQAConfig(_ConfigMixin):
    """HyperIQA's options: target network widths (input = the concatenated local vectors) and hyper width."""

    name: str = "hyperiqa"
    preset: str | None = None
    target_widths: tuple[int, ...] = (224, 112, 56, 28, 14)
    hyper_channels: int = 112
    target_mean: float = 0.0
    target_std: float = 1.0
    preprocess: PreprocessConfig = field(default_factory=_baseline_preprocess)

    def __post_init__(self) -> None:
        object.__setattr__(self, "target_widths", tuple(int(v) for v in self.target_widths))
        self._check_pixels_only()
        if self.target_widths[0] % 4:
            raise ConfigError(f"target_widths[0] must be a multiple of 4, got {self.target_widths[0]}")


class HyperIQA(nn.Module):
    """ResNet-50 + hyper network: pixels (B, 3, S, S) -> (B,).

    Local distortion-aware (LDA) vectors from stages 1-4 make the target network's input (B, W0).
    The hyper network turns the last stage into a (B, hyper, 7, 7) map (resampled to 7 x 7 when
    the image is not 224 px), and from it each target
    layer's weight (a conv whose output is reshaped to (out, in)) and bias (pooled + linear).
    """

    GRID = 7

    def __init__(self, config: HyperIQAConfig, backbone_weights: str | Path | None = None) -> None:
        super().__init__()
        self.config = config
        self.backbone = _resnet50_stages(backbone_weights)
        widths, hyper = config.target_widths, config.hyper_channels
        part = widths[0] // 4
        self.lda = nn.ModuleList(  # 1x1 conv, global average pooling, linear
            nn.Sequential(nn.Conv2d(channels, 16 * channels // 256, 1), nn.ReLU(), nn.AdaptiveAvgPool2d(1),
                          nn.Flatten(), nn.Linear(16 * channels // 256, part))
            for channels in (256, 512, 1024, 2048))
        self.hyper = nn.Sequential(nn.Conv2d(2048, 1024, 1), nn.ReLU(), nn.Conv2d(1024, 512, 1), nn.ReLU(),
                                   nn.Conv2d(512, hyper, 1), nn.ReLU())
        self.weight_makers = nn.ModuleList()
        self.bias_makers = nn.ModuleList()
        for n_in, n_out in zip(widths[:-1], widths[1:]):
            # A (B, c, 7, 7) map holds c * 49 numbers: c = out * in / 49, rounded up then cropped.
            channels = -(-n_in * n_out // self.GRID ** 2)
            self.weight_makers.append(nn.Conv2d(hyper, channels, 3, padding=1))
            self.bias_makers.append(nn.Linear(hyper, n_out))
        self.last_weight = nn.Linear(hyper, widths[-1])
        self.last_bias = nn.Linear(hyper, 1)

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        stages = _resnet_features(self.backbone, batch["pixels"])
        x = torch.cat([lda(stage) for lda, stage in zip(self.lda, stages)], dim=1)  # b w0
        semantic = self.hyper(stages[-1])  # b hyper h w (7 x 7 at 224 px)
        if semantic.shape[-1] != self.GRID or semantic.shape[-2] != self.GRID:  # other sizes: resample to 7 x 7
            semantic = F.interpolate(semantic, size=(self.GRID, self.GRID), mode="bilinear", align_corners=False)
        pooled = semantic.mean(dim=(2, 3))  # b hyper
        widths = self.config.target_widths
        for i, (n_in, n_out) in enumerate(zip(widths[:-1], widths[1:])):
            weight = rearrange(self.weight_makers[i](semantic), "b c h w -> b (c h w)")[:, : n_in * n_out]
            weight = rearrange(weight, "b (o i) -> b o i", o=n_out)
            x = torch.sigmoid(torch.einsum("boi,bi->bo", weight, x) + self.bias_makers[i](pooled))
        return to_dqi((self.last_weight(pooled) * x).sum(dim=1) + self.last_bias(pooled).squeeze(1), self.config)


# -- DBCNN -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DBCNNConfig(_ConfigMixin):
    """DBCNN's options: the S-CNN stream's widths (its last one is its feature size)."""

    name: str = "dbcnn"
    preset: str | None = None
    scnn_widths: tuple[int, ...] = (48, 48, 64, 64, 64, 64, 128, 128, 128)
    target_mean: float = 0.0
    target_std: float = 1.0
    preprocess: PreprocessConfig = field(default_factory=_baseline_preprocess)

    def __post_init__(self) -> None:
        object.__setattr__(self, "scnn_widths", tuple(int(v) for v in self.scnn_widths))
        self._check_pixels_only()


def _vgg16_features() -> nn.Sequential:
    """VGG-16's 13 conv layers up to the ReLU after conv5_3 (no last max-pool): (B, 3, S, S) -> (B, 512, S/16, S/16).

    Layer indices match torchvision's `vgg16().features`, so its ImageNet weights load; built here to
    skip the 120M-parameter classifier that torchvision would initialise and we would throw away.
    """
    layers, channels = [], 3
    for width in (64, 64, "pool", 128, 128, "pool", 256, 256, 256, "pool", 512, 512, 512, "pool", 512, 512, 512):
        if width == "pool":
            layers.append(nn.MaxPool2d(2, 2))
            continue
        conv = nn.Conv2d(channels, width, 3, padding=1)
        nn.init.kaiming_normal_(conv.weight, mode="fan_out", nonlinearity="relu")
        nn.init.zeros_(conv.bias)
        layers += [conv, nn.ReLU(inplace=True)]
        channels = width
    return nn.Sequential(*layers)


def _scnn(widths: tuple[int, ...]) -> nn.Sequential:
    """The S-CNN stream: 3x3 conv-BN-ReLU layers, every other one of stride 2 (overall stride 16 or 32)."""
    layers, channels = [], 3
    for i, width in enumerate(widths):
        stride = 2 if i % 2 == 0 and i < 10 else 1
        layers += [nn.Conv2d(channels, width, 3, stride=stride, padding=1, bias=False),
                   nn.BatchNorm2d(width), nn.ReLU(inplace=True)]
        channels = width
    return nn.Sequential(*layers)


class DBCNN(nn.Module):
    """Bilinear pooling of VGG-16 conv5_3 (512) and S-CNN (c) maps: pixels (B, 3, S, S) -> (B,)."""

    def __init__(self, config: DBCNNConfig, backbone_weights: str | Path | None = None) -> None:
        super().__init__()
        self.config = config
        self.vgg = _vgg16_features()
        if backbone_weights is not None:  # torchvision's vgg16: "features.N.weight", ...
            load_backbone_weights(self.vgg, backbone_weights, prefix="features.")
        self.scnn = _scnn(config.scnn_widths)
        self.fc = nn.Linear(512 * config.scnn_widths[-1], 1)

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        pixels = batch["pixels"]
        a = self.vgg(pixels)  # b 512 h w
        b = self.scnn(pixels)
        b = F.interpolate(b, size=a.shape[-2:], mode="bilinear", align_corners=False)
        a, b = rearrange(a, "b c h w -> b c (h w)"), rearrange(b, "b c h w -> b c (h w)")
        bilinear = rearrange(torch.bmm(a, b.transpose(1, 2)) / a.shape[-1], "b c d -> b (c d)")
        bilinear = torch.sign(bilinear) * torch.sqrt(bilinear.abs() + 1e-8)
        return to_dqi(self.fc(F.normalize(bilinear, dim=1)).squeeze(1), self.config)


# -- TReS --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TReSConfig(_ConfigMixin):
    """TReS's options: transformer width, layers, heads over the (S/32)^2 map of multi-scale features."""

    name: str = "tres"
    preset: str | None = None
    dim: int = 256
    depth: int = 2
    heads: int = 8
    mlp_dim: int = 512
    dropout: float = 0.1
    target_mean: float = 0.0
    target_std: float = 1.0
    preprocess: PreprocessConfig = field(default_factory=_baseline_preprocess)

    def __post_init__(self) -> None:
        self._check_pixels_only()
        if self.dim % self.heads:
            raise ConfigError(f"dim {self.dim} is not a multiple of heads {self.heads}")
        if self.preprocess.image_size % 32:
            raise ConfigError(f"tres needs image_size a multiple of 32, got {self.preprocess.image_size}")


class TReS(nn.Module):
    """ResNet-50 + transformer: pixels (B, 3, S, S) -> (B,).

    The four stage maps, each average-pooled to the last stage's (S/32, S/32) and L2-normalised over channels, are
    concatenated (3840 channels), projected to `dim` tokens with a learned position embedding and
    encoded by a transformer; the mean token and the CNN's pooled last stage go to a linear head.
    """

    def __init__(self, config: TReSConfig, backbone_weights: str | Path | None = None) -> None:
        super().__init__()
        self.config = config
        self.backbone = _resnet50_stages(backbone_weights)
        grid = config.preprocess.image_size // 32
        self.pool = nn.AdaptiveAvgPool2d(grid)  # exact: stage sides S/4 .. S/32 are multiples of S/32
        self.proj = nn.Conv2d(256 + 512 + 1024 + 2048, config.dim, 1)
        self.pos = nn.Parameter(torch.randn(1, grid ** 2, config.dim) * 0.02)
        self.transformer = Transformer(config.dim, config.depth, config.heads, config.mlp_dim, config.dropout)
        self.cnn_proj = nn.Linear(2048, config.dim)
        self.head = nn.Sequential(nn.Linear(2 * config.dim, config.dim), nn.GELU(), nn.Dropout(config.dropout),
                                  nn.Linear(config.dim, 1))

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        stages = _resnet_features(self.backbone, batch["pixels"])
        multi = torch.cat([F.normalize(self.pool(stage), dim=1) for stage in stages], dim=1)
        tokens = rearrange(self.proj(multi), "b d h w -> b (h w) d") + self.pos
        encoded = self.transformer(tokens).mean(dim=1)  # b d
        cnn = self.cnn_proj(stages[-1].mean(dim=(2, 3)))
        return to_dqi(self.head(torch.cat([encoded, cnn], dim=1)).squeeze(1), self.config)
