"""The hybrid model: the exact saliency line of DQI plus a network (SPA-NET or the ViT) that learns the rest.

DQI = S + O (eq. 1). The saliency term S needs no ground truth: it is computed exactly from the frame
(`dqi.quality.saliency` at native resolution; `dqi label` stores it as `saliency_term`, the runtime
computes it online). A least-squares line of S alone already predicts DQI (the closed-form `saliency`
model); the hybrid adds a network for what the line misses. Two ways (`saliency`):

    "residual"  prediction = coef . line + intercept + network(image [, extras])
                the network learns the rest of a least-squares line of S (with the detector's output: of
                S, O_all and the detection summary); the runtime computes them beside it
    "input"     prediction = network(image, S [, O_all, extras])
                S (standardised) is one more input of the fusion head, beside the branch features

`line_features` name the line's values ("saliency_term"; with detections also "object_term_all", eq. 1's
object term over every detection from the boxes and the same saliency map, the mean score and the
detection summary). `head_features` are the
per-frame values fed into the fusion head (SPANetConfig.extra_inputs): the line's values in the "input"
way, and with `--inputs image+detections` the detection summary of the detector's boxes (counts, scores,
box heights, classes). They are standardised inside the model with the training frames' mean and
standard deviation (`feature_mean`, `feature_std`). All names are `dqi.inference.features`'.

Inputs besides `dqi.inference.preprocess`'s arrays: "features" (B, F) float32, the raw head features in
`head_features` order (when there are any), and "line" (B, L) float32, the raw line values (the
"residual" way). `residual(batch)` is the network's part alone (DQI units); `forward` adds the line.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from dqi._util.config import config_from_dict, config_to_dict
from dqi.errors import ConfigError
from dqi.inference.features import check_names
from dqi.inference.preprocess import PreprocessConfig
from dqi.models.spanet import SPANet, SPANetConfig, check_target_scale

__all__ = ["HybridConfig", "HybridNet", "SALIENCY_WAYS", "HYBRID_FIELDS"]

SALIENCY_WAYS = ("residual", "input")
_TUPLES = ("line_features", "head_features", "feature_mean", "feature_std", "coef")


@dataclass(frozen=True)
class HybridConfig:
    """The hybrid model's options; the network's are `network` (a SPANetConfig, `extra_inputs` = F).

    Attributes:
        name: "hybrid".
        base: "spanet" or "vit", the network's architecture.
        preset: the network's preset.
        saliency: "residual" or "input" (module docstring).
        line_features: names (`dqi.inference.features.FEATURES`) of the line's values.
        head_features: names of the values fed to the fusion head.
        feature_mean, feature_std: their standardisation (the training frames').
        coef, intercept: the least-squares line of the target in `line_features` on the training frames
            ("residual"; the "input" way keeps them as a record).
        target_mean, target_std: the training targets' (the loss is computed on target / target_std).
        network: the network's config; its own target_mean, target_std de-standardise its output
            (the residual's 0 and standard deviation, or the target's in the "input" way).
    """

    name: str = "hybrid"
    base: str = "spanet"
    preset: str | None = "paper"
    saliency: str = "residual"
    line_features: tuple[str, ...] = ("saliency_term",)
    head_features: tuple[str, ...] = ()
    feature_mean: tuple[float, ...] = ()
    feature_std: tuple[float, ...] = ()
    coef: tuple[float, ...] = (0.0,)
    intercept: float = 0.0
    target_mean: float = 0.0
    target_std: float = 1.0
    network: SPANetConfig = field(default_factory=SPANetConfig)

    def __post_init__(self) -> None:
        for key in _TUPLES:  # lists from YAML and checkpoints
            object.__setattr__(self, key, tuple(getattr(self, key)))
        if isinstance(self.network, Mapping):
            object.__setattr__(self, "network", SPANetConfig.from_dict(dict(self.network)))
        check_target_scale(self)
        if self.name != "hybrid":
            raise ConfigError(f"HybridConfig.name must be 'hybrid', got {self.name!r}")
        if self.base not in ("spanet", "vit") or self.network.name != self.base:
            raise ConfigError(f"hybrid base must be 'spanet' or 'vit' (its network's name), got {self.base!r}")
        if self.saliency not in SALIENCY_WAYS:
            raise ConfigError(f"hybrid saliency must be one of {', '.join(SALIENCY_WAYS)}, got {self.saliency!r}")
        check_names(self.line_features)
        if self.head_features:
            check_names(self.head_features)
        if self.line_features[0] != "saliency_term" or len(self.coef) != len(self.line_features):
            raise ConfigError(f"the hybrid's line starts at the saliency term and has one coefficient per value, got "
                              f"{self.line_features} and {len(self.coef)} coefficients")
        if (set(self.line_features) <= set(self.head_features)) != (self.saliency == "input"):
            raise ConfigError("the line's values are head features in the 'input' way and only there")
        n = len(self.head_features)
        if len(self.feature_mean) != n or len(self.feature_std) != n or self.network.extra_inputs != n:
            raise ConfigError(f"{n} head features need as many means, standard deviations and network "
                              f"extra_inputs, got {len(self.feature_mean)}, {len(self.feature_std)}, "
                              f"{self.network.extra_inputs}")
        values = (*self.feature_mean, *self.feature_std, *self.coef, self.intercept)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values) or \
                not all(v > 0 for v in self.feature_std):
            raise ConfigError("hybrid line and feature scales must be finite numbers (standard deviations > 0)")

    @property
    def preprocess(self) -> PreprocessConfig:
        return self.network.preprocess

    def to_dict(self) -> dict:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict) -> HybridConfig:
        if isinstance(data, Mapping) and "network" not in data:
            data = {**data, "network": {}}  # as ever: the network of SPANetConfig.from_dict({})
        return config_from_dict(cls, data)


# the fields `dqi.models.create_model("hybrid", ...)` takes for the hybrid itself; the rest go to the network
HYBRID_FIELDS = frozenset(item.name for item in dataclasses.fields(HybridConfig)) - {"name", "preset", "network"}


class HybridNet(nn.Module):
    """The hybrid model; `forward(batch) -> (B,)` in the target's units (module docstring for the inputs)."""

    def __init__(self, config: HybridConfig) -> None:
        super().__init__()
        self.config = config
        self.network = SPANet(config.network)
        # from the config, not the state dict: a checkpoint's config rebuilds them
        self.register_buffer("feature_mean", torch.tensor(config.feature_mean, dtype=torch.float32), persistent=False)
        self.register_buffer("feature_std", torch.tensor(config.feature_std, dtype=torch.float32), persistent=False)
        self.register_buffer("coef", torch.tensor(config.coef, dtype=torch.float32), persistent=False)

    def residual(self, batch: dict[str, Tensor]) -> Tensor:
        """The network's part, (B,): the residual over the line ("residual") or the whole prediction ("input")."""
        inner = dict(batch)
        if self.config.head_features:
            inner["extras"] = (batch["features"].float() - self.feature_mean) / self.feature_std  # b f
        return self.network(inner)

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        out = self.residual(batch)
        if self.config.saliency == "residual":
            out = out + batch["line"].to(out.dtype) @ self.coef + self.config.intercept  # b l, l -> b
        return out
