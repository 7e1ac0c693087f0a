"""SPA-NET: a pixel ViT and a superpixel transformer, fused to regress the DQI of a frame.

One configurable model, three presets (see `PRESETS` and docs/spanet.md):
- `paper`: the paper's text: 512 px, 32-px patches, ViT of 8 heads and 2 layers with a 1024-d
  feature; 500 SLIC segments of 6 values (RGB mean, std) with a size + 2D-position encoding and a
  transformer over the segment tokens (padding masked); both features normalised and concatenated
  into a feed-forward head 18 -> 1.
- `official`: the authors' released code: depth 6, a 6-channel pixel input (RGB plus the superpixel
  mean-colour image), learned lookup tables for size and x/y, head 1024 -> 512 -> 18 concatenated
  with an 18-d superpixel token -> 36 -> 1.
- `small`: a CPU-sized variant (192 px, 16-px patches, width 192, depth 3, 128 segments).
`n_superpixels=0` drops the superpixel branch (the paper's ViT baseline, model name "vit").

Every model of `dqi.models` returns DQI units: its last layer's output is de-standardised with the
config's `target_mean` and `target_std` (`dqi train` sets them to the mean and standard deviation of
its training targets; 0 and 1, the identity, for configs that lack them).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
from einops import rearrange, repeat
from torch import Tensor, nn

from dqi.errors import ConfigError
from dqi.inference.preprocess import PreprocessConfig, check_keys

__all__ = ["SPANetConfig", "SPANet", "PRESETS", "Transformer", "config_to_dict", "config_from_dict",
           "check_target_scale", "to_dqi", "PATCH_EMBEDDINGS"]

PATCH_EMBEDDINGS = ("linear", "layernorm")


def config_to_dict(config) -> dict:
    """Plain dict of a model config dataclass; its PreprocessConfig becomes a nested dict."""
    out = {}
    for item in dataclasses.fields(config):
        value = getattr(config, item.name)
        out[item.name] = value.to_dict() if isinstance(value, PreprocessConfig) else value
    return out


def config_from_dict(cls, data: dict):
    """Rebuild a model config dataclass from `config_to_dict` output; unknown keys raise ConfigError."""
    check_keys(cls, data, cls.__name__)
    data = dict(data)
    if "preprocess" in data:
        data["preprocess"] = PreprocessConfig.from_dict(data["preprocess"])
    return cls(**data)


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
        preset: the preset it was made from ("paper", "official", "small").
        patch_size: ViT patch side in pixels (image_size must be a multiple).
        dim, depth, heads, mlp_dim: pixel ViT width (= its output feature size), layers, heads, MLP width.
        sp_dim, sp_depth, sp_heads, sp_mlp_dim: the same for the superpixel transformer.
        position_encoding: add the size and centroid encoding to the superpixel tokens.
        head: "paper" (concat -> hidden -> 1) or "official" (pixel 512 -> 18, superpixel 18, 36 -> 1).
        head_hidden: hidden size of the regression head (18 in the paper).
        dropout: dropout in attention, MLPs and the head.
        patch_embedding: "linear" (the paper's ViT, Dosovitskiy et al.: a linear projection of the raw
            patch) or "layernorm" (LayerNorm, Linear, LayerNorm: what checkpoints made before this
            field existed use; it removes each patch's brightness and contrast).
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

    def __post_init__(self) -> None:
        check_target_scale(self)
        if self.patch_embedding not in PATCH_EMBEDDINGS:
            raise ConfigError(f"patch_embedding must be one of {', '.join(PATCH_EMBEDDINGS)}, "
                              f"got {self.patch_embedding!r}")
        if self.preprocess.image_size % self.patch_size:
            raise ConfigError(f"image_size {self.preprocess.image_size} is not a multiple of patch_size "
                              f"{self.patch_size}")
        for width, heads, what in ((self.dim, self.heads, "dim"), (self.sp_dim, self.sp_heads, "sp_dim")):
            if heads < 1 or width % heads:
                raise ConfigError(f"{what} {width} is not a multiple of its heads {heads}")
        if self.head not in ("paper", "official"):
            raise ConfigError(f"head must be 'paper' or 'official', got {self.head!r}")
        if self.name not in ("spanet", "vit"):
            raise ConfigError(f"SPANetConfig.name must be 'spanet' or 'vit', got {self.name!r}")

    def to_dict(self) -> dict:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict) -> SPANetConfig:
        if isinstance(data, Mapping) and "patch_embedding" not in data:
            data = {**data, "patch_embedding": "layernorm"}  # saved before the field existed: the old embedding
        return config_from_dict(cls, data)


PRESETS: dict[str, SPANetConfig] = {
    "paper": SPANetConfig(preset="paper"),
    "official": SPANetConfig(
        preset="official", depth=6, sp_depth=6, head="official",
        preprocess=PreprocessConfig(superpixel_image=True, size_bins=64, position_bins=64)),
    "small": SPANetConfig(
        preset="small", patch_size=16, dim=192, depth=3, heads=3, mlp_dim=384,
        sp_dim=64, sp_depth=2, sp_heads=4, sp_mlp_dim=128,
        preprocess=PreprocessConfig(image_size=192, n_superpixels=128)),
}


class Attention(nn.Module):
    """Multi-head self-attention; `key_mask` (B, N) bool marks the tokens that may be attended to."""

    def __init__(self, dim: int, heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.heads = heads
        self.scale = (dim // heads) ** -0.5
        self.qkv = nn.Linear(dim, 3 * dim, bias=False)
        self.out = nn.Linear(dim, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, key_mask: Tensor | None = None) -> Tensor:
        q, k, v = rearrange(self.qkv(x), "b n (three h d) -> three b h n d", three=3, h=self.heads).unbind(0)
        logits = torch.matmul(q, k.transpose(-1, -2)) * self.scale  # b h n n
        if key_mask is not None:
            logits = logits.masked_fill(~key_mask[:, None, None, :], torch.finfo(logits.dtype).min)
        weights = self.drop(logits.softmax(dim=-1))
        return self.out(rearrange(torch.matmul(weights, v), "b h n d -> b n (h d)"))


class Block(nn.Module):
    """Pre-norm transformer block: x + attn(ln(x)), then x + mlp(ln(x))."""

    def __init__(self, dim: int, heads: int, mlp_dim: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp_dim), nn.GELU(), nn.Dropout(dropout),
                                 nn.Linear(mlp_dim, dim), nn.Dropout(dropout))

    def forward(self, x: Tensor, key_mask: Tensor | None = None) -> Tensor:
        x = x + self.attn(self.norm1(x), key_mask)
        return x + self.mlp(self.norm2(x))


class Transformer(nn.Module):
    """`depth` blocks and a final LayerNorm: (B, N, dim) -> (B, N, dim)."""

    def __init__(self, dim: int, depth: int, heads: int, mlp_dim: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(Block(dim, heads, mlp_dim, dropout) for _ in range(depth))
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: Tensor, key_mask: Tensor | None = None) -> Tensor:
        for block in self.blocks:
            x = block(x, key_mask)
        return self.norm(x)


class PixelViT(nn.Module):
    """ViT over image patches: (B, C, S, S) -> (B, dim), the normalised class token."""

    def __init__(self, config: SPANetConfig) -> None:
        super().__init__()
        p, channels = config.patch_size, config.preprocess.channels
        n_patches = (config.preprocess.image_size // p) ** 2
        self.patch_size = p
        if config.patch_embedding == "linear":  # brightness and contrast of a patch reach the tokens
            self.embed = nn.Linear(p * p * channels, config.dim)
        else:  # legacy: per-patch normalisation before and after the projection
            self.embed = nn.Sequential(nn.LayerNorm(p * p * channels), nn.Linear(p * p * channels, config.dim),
                                       nn.LayerNorm(config.dim))
        self.cls = nn.Parameter(torch.zeros(1, 1, config.dim))
        self.pos = nn.Parameter(torch.randn(1, n_patches + 1, config.dim) * 0.02)
        self.transformer = Transformer(config.dim, config.depth, config.heads, config.mlp_dim, config.dropout)

    def forward(self, pixels: Tensor) -> Tensor:
        p = self.patch_size
        tokens = self.embed(rearrange(pixels, "b c (h p1) (w p2) -> b (h w) (p1 p2 c)", p1=p, p2=p))
        tokens = torch.cat([self.cls.expand(tokens.shape[0], -1, -1), tokens], dim=1) + self.pos
        return self.transformer(tokens)[:, 0]


class FourierEncoding(nn.Module):
    """Sinusoids of a few scalars, projected: (B, N, k) in about [0, 1] -> (B, N, dim)."""

    def __init__(self, n_inputs: int, dim: int, n_frequencies: int = 8) -> None:
        super().__init__()
        self.register_buffer("frequencies", math.pi * 2.0 ** torch.arange(n_frequencies), persistent=False)
        self.proj = nn.Linear(2 * n_frequencies * n_inputs, dim)

    def forward(self, values: Tensor) -> Tensor:
        angles = rearrange(values[..., None] * self.frequencies, "b n k f -> b n (k f)")
        return self.proj(torch.cat([angles.sin(), angles.cos()], dim=-1))


class SuperpixelTransformer(nn.Module):
    """Transformer over segment tokens: features (B, N, 6), size (B, N), pos (B, N, 2), mask (B, N) -> (B, sp_dim).

    Padded segments (mask False) are never attended to; the output is the normalised class token,
    so they cannot change it.
    """

    def __init__(self, config: SPANetConfig) -> None:
        super().__init__()
        prep, dim = config.preprocess, config.sp_dim
        self.embed = nn.Linear(6, dim)
        self.position_encoding = config.position_encoding
        self.lookup = prep.size_bins > 0
        if self.position_encoding and self.lookup != (prep.position_bins > 0):
            raise ConfigError("size_bins and position_bins must both be 0 (Fourier encoding) or both > 0 "
                              f"(lookup tables), got {prep.size_bins} and {prep.position_bins}")
        if self.position_encoding and self.lookup:  # the released code's learned tables
            self.size_table = nn.Embedding(prep.size_bins, dim)
            self.x_table = nn.Embedding(prep.position_bins, dim)
            self.y_table = nn.Embedding(prep.position_bins, dim)
        elif self.position_encoding:  # size (relative to the mean segment, about 1) and centroid x, y
            self.encoding = FourierEncoding(3, dim)
        self.cls = nn.Parameter(torch.zeros(1, 1, dim))
        self.transformer = Transformer(dim, config.sp_depth, config.sp_heads, config.sp_mlp_dim, config.dropout)

    def encode(self, size: Tensor, pos: Tensor) -> Tensor:
        """Size and 2D-position encoding: size (B, N), pos (B, N, 2) -> (B, N, sp_dim)."""
        if self.lookup:
            size, pos = size.long(), pos.long()
            return self.size_table(size) + self.x_table(pos[..., 0]) + self.y_table(pos[..., 1])
        size = torch.log1p(size.float()) / math.log(1.0 + 8.0)  # relative sizes 0..8 -> 0..1
        return self.encoding(torch.cat([size[..., None], pos.float()], dim=-1))

    def forward(self, features: Tensor, size: Tensor, pos: Tensor, mask: Tensor) -> Tensor:
        tokens = self.embed(features)
        if self.position_encoding:
            tokens = tokens + self.encode(size, pos)
        batch = tokens.shape[0]
        tokens = torch.cat([repeat(self.cls, "1 1 d -> b 1 d", b=batch), tokens], dim=1)
        key_mask = torch.cat([torch.ones_like(mask[:, :1]), mask], dim=1).bool()
        return self.transformer(tokens, key_mask)[:, 0]


class SPANet(nn.Module):
    """SPA-NET; `forward(batch)` takes the arrays of `dqi.inference.preprocess` as tensors and returns (B,)."""

    def __init__(self, config: SPANetConfig) -> None:
        super().__init__()
        self.config = config
        self.pixel = PixelViT(config)
        self.superpixel = SuperpixelTransformer(config) if config.preprocess.n_superpixels > 0 else None
        hidden, dropout = config.head_hidden, config.dropout
        sp_dim = config.sp_dim if self.superpixel is not None else 0
        if config.head == "paper":
            self.head = nn.Sequential(nn.Linear(config.dim + sp_dim, hidden), nn.GELU(), nn.Dropout(dropout),
                                      nn.Linear(hidden, 1))
        else:
            self.pixel_head = nn.Sequential(nn.Linear(config.dim, 512), nn.GELU(), nn.Dropout(dropout),
                                            nn.Linear(512, hidden))
            self.sp_head = nn.Linear(config.sp_dim, hidden) if self.superpixel is not None else None
            width = 2 * hidden if self.superpixel is not None else hidden
            self.head = nn.Sequential(nn.GELU(), nn.Linear(width, 1))

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """batch: "pixels" (B, C, S, S) and, with superpixels, "sp_features" (B, N, 6), "sp_size" (B, N),
        "sp_pos" (B, N, 2), "sp_mask" (B, N) bool. Returns the predicted DQI, (B,), in DQI units."""
        features = [self.pixel(batch["pixels"])]  # each branch ends with a LayerNorm: "normalised"
        if self.superpixel is not None:
            features.append(self.superpixel(batch["sp_features"], batch["sp_size"], batch["sp_pos"],
                                            batch["sp_mask"]))
        if self.config.head == "official":
            features[0] = self.pixel_head(features[0])
            if self.superpixel is not None:
                features[1] = self.sp_head(features[1])
        return to_dqi(self.head(torch.cat(features, dim=-1)).squeeze(-1), self.config)
