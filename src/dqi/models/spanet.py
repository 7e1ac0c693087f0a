"""SPA-NET: a pixel ViT and a superpixel transformer, fused to regress the DQI of a frame.

One configurable model, four presets (see `PRESETS` and docs/spanet.md):
- `paper`: the paper's text: 512 px, 32-px patches, ViT of 8 heads and 2 layers with a 1024-d
  feature; 500 SLIC segments of 6 values (RGB mean, std) with a size + 2D-position encoding and a
  transformer over the segment tokens (padding masked); both features normalised and concatenated
  into a feed-forward head 18 -> 1.
- `official`: the authors' released network (CeZh/Camera_Perception_Quality at 22a6e61), layer for
  layer, 33,683,225 parameters with its BDD100K tables: a 6-channel pixel input (RGB and the
  superpixel mean-colour image), a 6-layer 1024-d ViT with 8 heads of 64 (attention width 512) and
  MLP 1024; an 18-d superpixel token (6 colour statistics and 3 learned 1-d scalars looked up by
  native pixel count, column and row, concatenated, 9 -> 18 -> 18, plus a 501 x 18 token-index
  embedding) through a 6-layer transformer of width 18 (attention 512, MLP 1024) that attends to
  the padding; no LayerNorm on either branch output; head 1024 -> 512 -> 18, concatenated with the
  superpixel token, 36 -> 36 -> 1; dropout 0.1 on the embeddings and 0.2 in the head. Superpixels
  are computed on the native frame.
- `small`: a CPU-sized variant (192 px, 16-px patches, width 192, depth 3, 128 segments) with a
  strided-convolution stem and the centre-surround contrast channel (docs/spanet.md, the ablation).
- `paper+`: `paper` with the convolution stem and the contrast channel.
`n_superpixels=0` drops the superpixel branch (the paper's ViT baseline, model name "vit").

Every model of `dqi.models` returns DQI units: its last layer's output is de-standardised with the
config's `target_mean` and `target_std` (`dqi train` sets them to the mean and standard deviation of
its training targets; 0 and 1, the identity, for configs that lack them).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
from einops import rearrange, repeat
from torch import Tensor, nn

from dqi._util.config import config_from_dict, config_to_dict
from dqi.errors import ConfigError
from dqi.inference.preprocess import PreprocessConfig
from dqi.models.layers import FourierEncoding, Transformer

__all__ = ["SPANetConfig", "SPANet", "PRESETS", "Transformer", "check_target_scale", "to_dqi", "PATCH_EMBEDDINGS",
           "SP_EMBEDDINGS"]

PATCH_EMBEDDINGS = ("linear", "layernorm", "conv")
SP_EMBEDDINGS = ("paper", "official")


def check_target_scale(config) -> None:
    """`target_mean` finite and `target_std` finite and > 0 (stored as floats); ConfigError otherwise."""
    for key in ("target_mean", "target_std"):
        value = getattr(config, key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{config.name}: {key} must be a finite number, got {value!r}")
        object.__setattr__(config, key, float(value))
    if config.target_std <= 0:
        raise ConfigError(f"{config.name}: target_std must be > 0, got {config.target_std}")


def to_dqi(raw: Tensor, config) -> Tensor:
    """A network's standardised output in DQI units: raw * target_std + target_mean."""
    return raw * config.target_std + config.target_mean


@dataclass(frozen=True)
class SPANetConfig:
    """SPA-NET's options; the preprocessing (image size, superpixels, encodings) lives in `preprocess`.

    Attributes:
        name: "spanet", or "vit" for the pixel branch alone.
        preset: the preset it was made from ("paper", "official", "small", "paper+").
        patch_size: ViT patch side in pixels (image_size must be a multiple).
        dim, depth, heads, mlp_dim: pixel ViT width (= its output feature size), layers, heads, MLP width.
        sp_dim, sp_depth, sp_heads, sp_mlp_dim: the same for the superpixel transformer.
        attention_dim, sp_attention_dim: attention width (heads x head size) of each transformer;
            0 = its token width. The release: 512 (8 heads of 64) in both.
        position_encoding: encode the segments' size and centroid.
        sp_embedding: "paper" (Linear(6, sp_dim) plus an added size + position encoding: Fourier
            features, or lookup tables with size_bins/position_bins) or "official" (the released code:
            the 6 values and 3 learned scalars indexed by the preprocess `native_frame` pixel count,
            column and row, concatenated, Linear(9, sp_dim), Dropout, Linear(sp_dim, sp_dim), plus a
            learned (N + 1, sp_dim) embedding of the token index).
        mask_padding: padded segments are never attended to (the release attends to them).
        branch_norm: each branch's transformer ends with a LayerNorm ("both features normalised");
            the release has none.
        head: "paper" (concat -> head_hidden -> 1) or "official" (the release: pixel feature -> Dropout,
            Linear head_hidden, Dropout, GELU, Linear sp_dim; concatenated with the superpixel token;
            Linear 2 sp_dim, Dropout, GELU, Linear 1).
        head_hidden: hidden size of the regression head (18 in the paper, 512 in the release).
        dropout: dropout in attention weights and MLPs.
        embedding_dropout: dropout on the token embeddings (the release: 0.1).
        head_dropout: dropout in the head (the release: 0.2); None = `dropout`.
        extra_inputs: width of `batch["extras"]` (B, E), per-frame values concatenated into the fusion head
            beside the branch features (the hybrid model's saliency term and detection summary; 0: none).
        patch_embedding: "linear" (the paper's ViT, Dosovitskiy et al.: a linear projection of the raw
            patch) or "layernorm" (LayerNorm, Linear, LayerNorm: what checkpoints made before this
            field existed use; it removes each patch's brightness and contrast) or "conv" (a strided
            convolution stem, Xiao et al. 2021: log2(patch_size) 3x3 stride-2 convolutions with BatchNorm
            and ReLU, then a 1x1 to dim; patch_size a power of 2).
        target_mean, target_std: the output is `network * target_std + target_mean` (DQI units).
        preprocess: the input settings.
    """

    name: str = "spanet"
    preset: str | None = "paper"
    patch_size: int = 32
    dim: int = 1024
    depth: int = 2
    heads: int = 8
    mlp_dim: int = 2048
    sp_dim: int = 128
    sp_depth: int = 2
    sp_heads: int = 8
    sp_mlp_dim: int = 256
    position_encoding: bool = True
    head: str = "paper"
    head_hidden: int = 18
    dropout: float = 0.0
    patch_embedding: str = "linear"
    target_mean: float = 0.0
    target_std: float = 1.0
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    # Added for the released network; their defaults are what configs saved before them meant.
    attention_dim: int = 0
    sp_attention_dim: int = 0
    sp_embedding: str = "paper"
    mask_padding: bool = True
    branch_norm: bool = True
    embedding_dropout: float = 0.0
    head_dropout: float | None = None
    extra_inputs: int = 0

    def __post_init__(self) -> None:
        check_target_scale(self)
        if self.patch_embedding not in PATCH_EMBEDDINGS:
            raise ConfigError(f"patch_embedding must be one of {', '.join(PATCH_EMBEDDINGS)}, "
                              f"got {self.patch_embedding!r}")
        if self.patch_embedding == "conv" and (self.patch_size < 2 or self.patch_size & (self.patch_size - 1)):
            raise ConfigError(f"patch_embedding 'conv' needs a power-of-2 patch_size, got {self.patch_size}")
        if self.preprocess.image_size % self.patch_size:
            raise ConfigError(f"image_size {self.preprocess.image_size} is not a multiple of patch_size "
                              f"{self.patch_size}")
        for width, heads, what in ((self.attention_dim or self.dim, self.heads, "dim"),
                                   (self.sp_attention_dim or self.sp_dim, self.sp_heads, "sp_dim")):
            if heads < 1 or width % heads:
                raise ConfigError(f"{what} attention width {width} is not a multiple of its heads {heads}")
        if self.head not in ("paper", "official"):
            raise ConfigError(f"head must be 'paper' or 'official', got {self.head!r}")
        if self.name not in ("spanet", "vit"):
            raise ConfigError(f"SPANetConfig.name must be 'spanet' or 'vit', got {self.name!r}")
        if self.sp_embedding not in SP_EMBEDDINGS:
            raise ConfigError(f"sp_embedding must be one of {', '.join(SP_EMBEDDINGS)}, got {self.sp_embedding!r}")
        for key in ("dropout", "embedding_dropout", "head_dropout"):
            value = getattr(self, key)
            if value is not None and not 0.0 <= value < 1.0:
                raise ConfigError(f"{key} must be in [0, 1), got {value}")
        if self.extra_inputs < 0 or self.extra_inputs and self.head == "official" and not self.preprocess.n_superpixels:
            raise ConfigError("extra_inputs need a fusion head: the 'official' head without superpixels has none")
        prep = self.preprocess
        if prep.n_superpixels > 0 and self.position_encoding:
            native = prep.native_frame != (0, 0)
            if self.sp_embedding == "official" and not native:
                raise ConfigError("sp_embedding 'official' indexes its size, x and y tables by native pixel count "
                                  "and coordinates: set preprocess native_frame (width, height)")
            if self.sp_embedding == "paper" and native:
                raise ConfigError("native_frame indexes the 1-d tables of sp_embedding 'official'; sp_embedding "
                                  "'paper' encodes floats (Fourier) or size_bins/position_bins")

    @property
    def head_p(self) -> float:
        """Dropout probability in the head."""
        return self.dropout if self.head_dropout is None else self.head_dropout

    def to_dict(self) -> dict:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict) -> SPANetConfig:
        if isinstance(data, Mapping) and "patch_embedding" not in data:
            data = {**data, "patch_embedding": "layernorm"}  # saved before the field existed: the old embedding
        if isinstance(data, Mapping) and data.get("head") == "official" and "sp_embedding" not in data:
            raise ConfigError("this config is of the former `official` preset (58.3 M parameters, not the "
                              "released network), which dqi no longer builds: train the new `official` again")
        return config_from_dict(cls, data)


PRESETS: dict[str, SPANetConfig] = {
    "paper": SPANetConfig(preset="paper"),
    # The release at 22a6e61, configs/bdd100k/super_vit_linear.yaml (its default dataset); only the size,
    # x and y tables depend on native_frame: KITTI's 1242 x 375 gives 33,226,992 parameters.
    "official": SPANetConfig(
        preset="official", depth=6, mlp_dim=1024, attention_dim=512,
        sp_dim=18, sp_depth=6, sp_heads=8, sp_mlp_dim=1024, sp_attention_dim=512,
        sp_embedding="official", mask_padding=False, branch_norm=False,
        head="official", head_hidden=512, embedding_dropout=0.1, head_dropout=0.2,
        preprocess=PreprocessConfig(superpixel_image=True, superpixels_at="native", native_frame=(1280, 720))),
    # The ablation of docs/spanet.md: a convolution stem and the contrast channel lift the demo's test SRCC.
    "small": SPANetConfig(
        preset="small", patch_size=16, dim=192, depth=3, heads=3, mlp_dim=384,
        sp_dim=64, sp_depth=2, sp_heads=4, sp_mlp_dim=128, patch_embedding="conv",
        preprocess=PreprocessConfig(image_size=192, n_superpixels=128, contrast=True)),
    # `paper` with what the ablation adopted into `small`.
    "paper+": SPANetConfig(preset="paper+", patch_embedding="conv", preprocess=PreprocessConfig(contrast=True)),
}


def conv_stem(channels: int, dim: int, patch_size: int) -> nn.Sequential:
    """(B, channels, S, S) -> (B, dim, S / p, S / p): log2(p) 3x3 stride-2 convolutions, BatchNorm, ReLU,
    then a 1x1 to dim. Widths double from min(32, dim / 2^(k-1)) to min(dim, 32 * 2^(k-1)); k = log2(p)."""
    stages = patch_size.bit_length() - 1
    layers, width_in = [], channels
    for i in range(stages):
        width = max(8, min(dim >> (stages - 1 - i), 32 << i))
        layers += [nn.Conv2d(width_in, width, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(width), nn.ReLU()]
        width_in = width
    return nn.Sequential(*layers, nn.Conv2d(width_in, dim, 1))


class PixelViT(nn.Module):
    """ViT over image patches: (B, C, S, S) -> (B, dim), the class token (normalised with `branch_norm`)."""

    def __init__(self, config: SPANetConfig) -> None:
        super().__init__()
        p, channels = config.patch_size, config.preprocess.channels
        n_patches = (config.preprocess.image_size // p) ** 2
        self.patch_size = p
        self.conv = config.patch_embedding == "conv"
        if self.conv:  # a convolution finds centre-surround contrast directly (docs/spanet.md, ablation)
            self.embed = conv_stem(channels, config.dim, p)
        elif config.patch_embedding == "linear":  # brightness and contrast of a patch reach the tokens
            self.embed = nn.Linear(p * p * channels, config.dim)
        else:  # legacy: per-patch normalisation before and after the projection
            self.embed = nn.Sequential(nn.LayerNorm(p * p * channels), nn.Linear(p * p * channels, config.dim),
                                       nn.LayerNorm(config.dim))
        self.cls = nn.Parameter(torch.zeros(1, 1, config.dim))
        self.pos = nn.Parameter(torch.randn(1, n_patches + 1, config.dim) * 0.02)
        self.drop = nn.Dropout(config.embedding_dropout)
        self.transformer = Transformer(config.dim, config.depth, config.heads, config.mlp_dim, config.dropout,
                                       inner=config.attention_dim or None, final_norm=config.branch_norm)

    def forward(self, pixels: Tensor) -> Tensor:
        p = self.patch_size
        if self.conv:
            tokens = rearrange(self.embed(pixels), "b d h w -> b (h w) d")
        else:
            tokens = self.embed(rearrange(pixels, "b c (h p1) (w p2) -> b (h w) (p1 p2 c)", p1=p, p2=p))
        tokens = torch.cat([self.cls.expand(tokens.shape[0], -1, -1), tokens], dim=1) + self.pos
        return self.transformer(self.drop(tokens))[:, 0]


class SuperpixelTransformer(nn.Module):
    """Transformer over segment tokens: features (B, N, 6), size (B, N), pos (B, N, 2), mask (B, N) -> (B, sp_dim).

    The output is the class token. With `mask_padding`, padded segments (mask False) are never attended
    to, so they cannot change it; the release attends to its zero padding.

    Token embeddings (`sp_embedding`):
    - "paper": Linear(6, sp_dim) + encoding(size, pos), where the encoding is Fourier features of the
      relative size and centroid (float inputs) or learned sp_dim-wide lookup tables of their bins.
    - "official": [features, size_table[size], x_table[pos x], y_table[pos y]] (B, N, 9), tables of one
      learned scalar per native pixel count (W*H), column (W) and row (H) -> Linear(9, sp_dim), Dropout,
      Linear(sp_dim, sp_dim); after the class token, a learned (N + 1, sp_dim) token-index embedding is added.
    """

    def __init__(self, config: SPANetConfig) -> None:
        super().__init__()
        prep, dim = config.preprocess, config.sp_dim
        self.official = config.sp_embedding == "official"
        self.position_encoding = config.position_encoding
        self.mask_padding = config.mask_padding
        if self.official:
            if self.position_encoding:  # validated by SPANetConfig: native_frame is set
                width, height = prep.native_frame
                self.size_table = nn.Embedding(width * height, 1)
                self.x_table = nn.Embedding(width, 1)
                self.y_table = nn.Embedding(height, 1)
            self.embed = nn.Sequential(nn.Linear(6 + 3, dim), nn.Dropout(config.embedding_dropout), nn.Linear(dim, dim))
            self.index = nn.Parameter(torch.randn(1, prep.n_superpixels + 1, dim) * 0.02)
        else:
            self.embed = nn.Linear(6, dim)
            self.lookup = prep.size_bins > 0
            if self.position_encoding and self.lookup != (prep.position_bins > 0):
                raise ConfigError("size_bins and position_bins must both be 0 (Fourier encoding) or both > 0 "
                                  f"(lookup tables), got {prep.size_bins} and {prep.position_bins}")
            if self.position_encoding and self.lookup:
                self.size_table = nn.Embedding(prep.size_bins, dim)
                self.x_table = nn.Embedding(prep.position_bins, dim)
                self.y_table = nn.Embedding(prep.position_bins, dim)
            elif self.position_encoding:  # size (relative to the mean segment, about 1) and centroid x, y
                self.encoding = FourierEncoding(3, dim)
        self.cls = nn.Parameter(torch.zeros(1, 1, dim))
        self.drop = nn.Dropout(config.embedding_dropout)
        self.transformer = Transformer(dim, config.sp_depth, config.sp_heads, config.sp_mlp_dim, config.dropout,
                                       inner=config.sp_attention_dim or None, final_norm=config.branch_norm)

    def encode(self, size: Tensor, pos: Tensor) -> Tensor:
        """The "paper" size and 2D-position encoding: size (B, N), pos (B, N, 2) -> (B, N, sp_dim)."""
        if self.lookup:
            size, pos = size.long(), pos.long()
            return self.size_table(size) + self.x_table(pos[..., 0]) + self.y_table(pos[..., 1])
        size = torch.log1p(size.float()) / math.log(1.0 + 8.0)  # relative sizes 0..8 -> 0..1
        return self.encoding(torch.cat([size[..., None], pos.float()], dim=-1))

    def tokens(self, features: Tensor, size: Tensor, pos: Tensor) -> Tensor:
        """Segment tokens with the class token first: (B, N + 1, sp_dim)."""
        batch = features.shape[0]
        cls = repeat(self.cls, "1 1 d -> b 1 d", b=batch)
        if not self.official:
            tokens = self.embed(features)
            if self.position_encoding:
                tokens = tokens + self.encode(size, pos)
            return torch.cat([cls, tokens], dim=1)
        if self.position_encoding:
            size, pos = size.long(), pos.long()
            scalars = torch.cat([self.size_table(size), self.x_table(pos[..., 0]), self.y_table(pos[..., 1])], dim=-1)
        else:  # the same layers, the three scalars held at zero
            scalars = features.new_zeros(*features.shape[:2], 3)
        tokens = self.embed(torch.cat([features, scalars], dim=-1))  # b n (6 + 3) -> b n d
        return torch.cat([cls, tokens], dim=1) + self.index

    def forward(self, features: Tensor, size: Tensor, pos: Tensor, mask: Tensor) -> Tensor:
        tokens = self.drop(self.tokens(features, size, pos))
        key_mask = None
        if self.mask_padding:
            key_mask = torch.cat([torch.ones_like(mask[:, :1]), mask], dim=1).bool()
        return self.transformer(tokens, key_mask)[:, 0]


class SPANet(nn.Module):
    """SPA-NET; `forward(batch)` takes the arrays of `dqi.inference.preprocess` as tensors and returns (B,)."""

    def __init__(self, config: SPANetConfig) -> None:
        super().__init__()
        self.config = config
        self.pixel = PixelViT(config)
        self.superpixel = SuperpixelTransformer(config) if config.preprocess.n_superpixels > 0 else None
        hidden, p = config.head_hidden, config.head_p
        if config.head == "paper":
            sp_dim = config.sp_dim if self.superpixel is not None else 0
            self.head = nn.Sequential(nn.Linear(config.dim + sp_dim + config.extra_inputs, hidden), nn.GELU(),
                                      nn.Dropout(p), nn.Linear(hidden, 1))
        else:  # the release's regressor: the pixel feature is brought to the superpixel token's width
            out = config.sp_dim if self.superpixel is not None else 1
            self.pixel_head = nn.Sequential(nn.Dropout(p), nn.Linear(config.dim, hidden), nn.Dropout(p), nn.GELU(),
                                            nn.Linear(hidden, out))
            fused = 2 * config.sp_dim
            self.head = nn.Identity() if self.superpixel is None else nn.Sequential(
                nn.Linear(fused + config.extra_inputs, fused), nn.Dropout(p), nn.GELU(), nn.Linear(fused, 1))

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """batch: "pixels" (B, C, S, S) and, with superpixels, "sp_features" (B, N, 6), "sp_size" (B,
        N) and "sp_pos" (B, N, 2) (float, or int64 indices), "sp_mask" (B, N) bool; with `extra_inputs`,
        "extras" (B, E). Returns the predicted DQI, (B,), in DQI units."""
        features = [self.pixel(batch["pixels"])]
        if self.superpixel is not None:
            features.append(self.superpixel(batch["sp_features"], batch["sp_size"], batch["sp_pos"],
                                            batch["sp_mask"]))
        if self.config.head == "official":
            features[0] = self.pixel_head(features[0])  # (B, sp_dim), or (B, 1) without superpixels
        if self.config.extra_inputs:
            features.append(batch["extras"].to(features[0].dtype))
        return to_dqi(self.head(torch.cat(features, dim=-1)).squeeze(-1), self.config)
