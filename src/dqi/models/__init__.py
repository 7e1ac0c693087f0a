"""SPA-NET and the IQA baselines behind one small factory.

    model = create_model("spanet", preset="small")            # or "paper", "official"
    model = create_model("spanet", preset="paper", n_superpixels=200, position_encoding=False)
    model = create_model("vit")                               # SPA-NET's pixel branch alone
    model = create_model("hyperiqa", backbone_weights="resnet50-imagenet.pth")
    model = create_model("hybrid", preset="small", base="spanet", slope=0.8, intercept=20.0, ...)  # models.hybrid

Every model has `.config` (a frozen dataclass with `to_dict`/`from_dict` and a `.preprocess`
PreprocessConfig) and `forward(batch) -> (B,)` on the arrays of `dqi.inference.preprocess` as tensors.
Overrides name a field of the model's config or of its PreprocessConfig (`image_size`,
`n_superpixels`, ...). `build_model(name, config_dict)` rebuilds a model from a checkpoint's config.
"""

from __future__ import annotations

import dataclasses
import difflib
from pathlib import Path

from torch import nn

from dqi.errors import ConfigError
from dqi.inference.preprocess import PreprocessConfig
from dqi.models.baselines import DBCNN, DBCNNConfig, HyperIQA, HyperIQAConfig, TReS, TReSConfig
from dqi.models.hybrid import HYBRID_FIELDS, HybridConfig, HybridNet
from dqi.models.spanet import PRESETS, SPANet, SPANetConfig
from dqi.registry import get_predictor

__all__ = ["create_model", "build_model", "MODEL_NAMES", "PRESETS", "SPANet", "SPANetConfig"]

# name -> (config class, model class): the networks of `dqi.registry` (tests/test_registry.py keeps them equal)
_MODELS = {
    "spanet": (SPANetConfig, SPANet),
    "vit": (SPANetConfig, SPANet),
    "hyperiqa": (HyperIQAConfig, HyperIQA),
    "dbcnn": (DBCNNConfig, DBCNN),
    "tres": (TReSConfig, TReS),
    "hybrid": (HybridConfig, HybridNet),
}
MODEL_NAMES = tuple(_MODELS)


def _check_name(name: str) -> None:
    """ConfigError unless `name` is a network: an unknown name lists every predictor (`dqi.registry`)."""
    if name not in _MODELS:
        info = get_predictor(name)  # raises for a name no predictor has, with the close matches
        raise ConfigError(f"{name!r} is not a network but a {info.family} predictor ({info.help}), without a "
                          f"torch model; networks: {', '.join(MODEL_NAMES)}")


def _base_config(name: str, preset: str | None):
    config_cls = _MODELS[name][0]
    if config_cls is not SPANetConfig:
        if preset is not None:
            raise ConfigError(f"model {name!r} has no presets, got preset {preset!r}")
        return config_cls()
    preset = "paper" if preset is None else preset
    if preset not in PRESETS:
        close = difflib.get_close_matches(str(preset), list(PRESETS), n=3)
        hint = f"did you mean {', '.join(close)}?" if close else f"known: {', '.join(PRESETS)}"
        raise ConfigError(f"unknown preset {preset!r} for {name} ({hint})")
    config = PRESETS[preset]
    if name == "vit":  # the paper's ViT baseline: no superpixel branch, 3-channel pixels
        prep = dataclasses.replace(config.preprocess, n_superpixels=0, superpixel_image=False,
                                   size_bins=0, position_bins=0, native_frame=(0, 0))
        config = dataclasses.replace(config, name="vit", preprocess=prep)
    return config


def _apply_overrides(config, overrides: dict):
    model_fields = {f.name for f in dataclasses.fields(config)} - {"name", "preset", "preprocess"}
    prep_fields = {f.name for f in dataclasses.fields(PreprocessConfig)}
    model_kw, prep_kw = {}, {}
    for key, value in overrides.items():
        if key in model_fields:
            model_kw[key] = value
        elif key in prep_fields:
            prep_kw[key] = value
        else:
            known = sorted(model_fields | prep_fields)
            close = difflib.get_close_matches(key, known, n=3)
            hint = f"did you mean {', '.join(close)}?" if close else f"known: {', '.join(known)}"
            raise ConfigError(f"unknown option {key!r} for model {config.name!r} ({hint})")
    prep = config.preprocess
    if prep_kw.get("n_superpixels", None) == 0:  # no superpixel branch: no superpixel inputs either
        prep_kw = {"superpixel_image": False, "size_bins": 0, "position_bins": 0, "native_frame": (0, 0), **prep_kw}
    try:
        prep = dataclasses.replace(prep, **prep_kw)
        return dataclasses.replace(config, preprocess=prep, **model_kw)
    except TypeError as error:
        raise ConfigError(f"bad option for model {config.name!r}: {error}") from error


def create_model(name: str, *, preset: str | None = None, backbone_weights: str | Path | None = None,
                 **overrides) -> nn.Module:
    """Build a model by name ("spanet", "vit", "hyperiqa", "dbcnn", "tres", "hybrid") with fresh weights.

    Args:
        name: model name.
        preset: SPA-NET/ViT preset ("paper" (default), "official", "small"); baselines have none.
        backbone_weights: local torchvision ImageNet state dict for the ResNet-50 / VGG-16 backbone
            of the CNN baselines (loaded with weights_only=True); never downloaded.
        **overrides: fields of the model config or its PreprocessConfig; for "hybrid", the `HybridConfig`
            fields (base, saliency, head_features, ..., and `residual_std`, the scale of its network's
            output in the "residual" way) and the network's.

    Raises:
        ConfigError: unknown name, preset or option (with close matches), or an invalid value.
    """
    _check_name(name)
    if name == "hybrid":
        return _create_hybrid(preset, backbone_weights, overrides)
    config = _apply_overrides(_base_config(name, preset), overrides)
    if name == "vit" and config.preprocess.n_superpixels:
        raise ConfigError("the 'vit' baseline has no superpixel branch; use 'spanet' with n_superpixels")
    model_cls = _MODELS[name][1]
    if model_cls is SPANet:
        if backbone_weights is not None:
            raise ConfigError(f"{name} has no pretrained backbone; backbone_weights is for hyperiqa, dbcnn, tres")
        return SPANet(config)
    return model_cls(config, backbone_weights=backbone_weights)


def _create_hybrid(preset: str | None, backbone_weights, overrides: dict) -> nn.Module:
    """The hybrid of `dqi.models.hybrid`: its own fields from `overrides`, the rest for its network (spanet, vit)."""
    overrides = dict(overrides)
    residual_std = overrides.pop("residual_std", 1.0)
    own = {key: overrides.pop(key) for key in list(overrides) if key in HYBRID_FIELDS}
    base, saliency = own.get("base", "spanet"), own.get("saliency", "residual")
    if base not in ("spanet", "vit"):
        raise ConfigError(f"the hybrid's base must be spanet or vit, got {base!r}")
    # the network's output scale: the residual's (mean 0) or, in the "input" way, the target's
    scale = {"target_mean": 0.0, "target_std": residual_std} if saliency == "residual" else \
        {"target_mean": own.get("target_mean", 0.0), "target_std": own.get("target_std", 1.0)}
    network = create_model(base, preset=preset, backbone_weights=backbone_weights,
                           **{**scale, **overrides, "extra_inputs": len(own.get("head_features", ()))})
    return HybridNet(HybridConfig(preset=network.config.preset, network=network.config, **own))


def build_model(name: str, config: dict) -> nn.Module:
    """Rebuild a model (fresh weights) from `model.config.to_dict()`, e.g. a checkpoint's "config"."""
    _check_name(name)
    config_cls, model_cls = _MODELS[name]
    parsed = config_cls.from_dict(config)
    if getattr(parsed, "name", name) != name:
        raise ConfigError(f"config is for model {parsed.name!r}, not {name!r}")
    return model_cls(parsed)
