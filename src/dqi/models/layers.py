"""Transformer pieces shared by SPA-NET's two branches and the TReS baseline.

Pre-norm blocks (x + attn(ln(x)), x + mlp(ln(x))), as in vit-pytorch, which the paper's released
code builds on. The attention's width (heads x head size) may differ from the token width: the
released SPA-NET uses 8 heads of 64 (512) on 1024-d pixel tokens and on 18-d superpixel tokens.
"""

from __future__ import annotations

import math

import torch
from einops import rearrange
from torch import Tensor, nn

__all__ = ["Attention", "Block", "Transformer", "FourierEncoding"]


class Attention(nn.Module):
    """Multi-head self-attention: (B, N, dim) -> (B, N, dim), computed at width `inner` (default dim).

    `key_mask` (B, N) bool marks the tokens that may be attended to (None: all).
    """

    def __init__(self, dim: int, heads: int, dropout: float = 0.0, *, inner: int | None = None) -> None:
        super().__init__()
        inner = inner or dim
        self.heads = heads
        self.scale = (inner // heads) ** -0.5
        self.qkv = nn.Linear(dim, 3 * inner, bias=False)
        self.out = nn.Linear(inner, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, key_mask: Tensor | None = None) -> Tensor:
        q, k, v = rearrange(self.qkv(x), "b n (three h d) -> three b h n d", three=3, h=self.heads).unbind(0)
        logits = torch.matmul(q, k.transpose(-1, -2)) * self.scale  # b h n n
        if key_mask is not None:
            logits = logits.masked_fill(~key_mask[:, None, None, :], torch.finfo(logits.dtype).min)
        weights = self.drop(logits.softmax(dim=-1))
        return self.out(rearrange(torch.matmul(weights, v), "b h n d -> b n (h d)"))


class Block(nn.Module):
    """Pre-norm transformer block: x + attn(ln(x)), then x + mlp(ln(x)); (B, N, dim) -> (B, N, dim)."""

    def __init__(self, dim: int, heads: int, mlp_dim: int, dropout: float = 0.0, *, inner: int | None = None) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, dropout, inner=inner)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp_dim), nn.GELU(), nn.Dropout(dropout),
                                 nn.Linear(mlp_dim, dim), nn.Dropout(dropout))

    def forward(self, x: Tensor, key_mask: Tensor | None = None) -> Tensor:
        x = x + self.attn(self.norm1(x), key_mask)
        return x + self.mlp(self.norm2(x))


class Transformer(nn.Module):
    """`depth` blocks, then a LayerNorm unless `final_norm` is False: (B, N, dim) -> (B, N, dim).

    Args:
        dim, depth, heads, mlp_dim: token width, blocks, attention heads, MLP width.
        dropout: in the attention weights and the MLPs.
        inner: attention width (heads x head size); None = dim.
        final_norm: end with a LayerNorm (the released SPA-NET has none: its branch outputs are the
            raw class tokens).
    """

    def __init__(self, dim: int, depth: int, heads: int, mlp_dim: int, dropout: float = 0.0, *,
                 inner: int | None = None, final_norm: bool = True) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(Block(dim, heads, mlp_dim, dropout, inner=inner) for _ in range(depth))
        self.norm = nn.LayerNorm(dim) if final_norm else nn.Identity()

    def forward(self, x: Tensor, key_mask: Tensor | None = None) -> Tensor:
        for block in self.blocks:
            x = block(x, key_mask)
        return self.norm(x)


class FourierEncoding(nn.Module):
    """Sinusoids of a few scalars, projected: (B, N, k) in about [0, 1] -> (B, N, dim)."""

    def __init__(self, n_inputs: int, dim: int, n_frequencies: int = 8) -> None:
        super().__init__()
        self.register_buffer("frequencies", math.pi * 2.0 ** torch.arange(n_frequencies), persistent=False)
        self.proj = nn.Linear(2 * n_frequencies * n_inputs, dim)

    def forward(self, values: Tensor) -> Tensor:
        angles = rearrange(values[..., None] * self.frequencies, "b n k f -> b n (k f)")
        return self.proj(torch.cat([angles.sin(), angles.cos()], dim=-1))
