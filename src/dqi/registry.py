"""Every predictor dqi knows, registered once: what it reads, what its score means, how it is fitted and run.

    list_predictors()                              # every name: networks, closed forms, the oracle
    list_predictors(family="closed-form")          # ('saliency', 'online-dqi', 'confidence', 'detection-summary')
    list_predictors(inputs="detections")           # those that read the detector's boxes (the hybrid may)
    get_predictor("spanet").presets                # ('paper', 'official', 'small', 'paper+')
    get_predictor("spanett")                       # ConfigError: ... (did you mean spanet?) ...
    score_label("f1")                              # 'predicted F1': what the monitor and the ROC call a score

In the style of timm's `register_model`/`list_models` and pyiqa's `DEFAULT_CONFIGS`, but data only: this
module imports nothing of dqi but `dqi.errors` (no torch, no models), so that every layer, help text and
the report may read it. The code of a predictor stays where it is: the networks in `dqi.models._MODELS`,
the closed forms in `dqi.inference.linear.CLOSED_FORM`; tests/test_registry.py holds the three to one
list, and SPA-NET's preset names here to `dqi.models.spanet.PRESETS`.

A predictor predicts its target (a label column: `TARGETS`, DQI by default, `dqi train --target`) in the
target's units; every target is higher-is-better, so a monitor alarms on a low score.
"""

from __future__ import annotations

import difflib
import importlib
import textwrap
from dataclasses import dataclass

from dqi.errors import ConfigError

__all__ = ["FAMILIES", "INPUTS", "TARGETS", "PredictorInfo", "TargetInfo", "get_predictor", "list_predictors",
           "trainable_predictors", "model_help", "predictor_help", "target_info", "score_label", "CHECKPOINT_RUNNER",
           "checkpoint_runner"]

FAMILIES = ("network", "closed-form", "oracle")
INPUTS = ("image", "detections", "ground-truth")
FITS = ("gradient", "least squares", "least squares, then gradient", "none")
# SPA-NET's presets (`dqi.models.spanet.PRESETS`), named here without importing torch; a test keeps them equal
SPANET_PRESETS = ("paper", "official", "small", "paper+")


@dataclass(frozen=True)
class PredictorInfo:
    """One kind of predictor.

    Attributes:
        name: what `dqi train --model` and `dqi.models.create_model` call it.
        family: "network" (torch, trained by gradient), "closed-form" (least squares of online features,
            no torch) or "oracle" (the frame's own label: no model).
        inputs: what it reads at run time (`INPUTS`); `optional_inputs`: what it may read besides
            (the hybrid's `--inputs image+detections`).
        target: the label column `dqi train` fits without `--target`.
        score: what its output is, in words.
        needs_ground_truth: it needs the frame's ground truth at run time (only the oracle).
        presets: preset names (`dqi train --preset`), `default_preset` the one taken without one.
        fitted: how it is fitted (`FITS`).
        exported: what the torch-free runtime runs ("onnx", "linear.json"); a network's run folder also
            runs through torch (its .pt checkpoint).
        module: where its code is.
        help: one line for `dqi train --help`.
    """

    name: str
    family: str
    inputs: tuple[str, ...]
    score: str
    fitted: str
    exported: tuple[str, ...]
    module: str
    help: str
    target: str = "dqi"
    optional_inputs: tuple[str, ...] = ()
    needs_ground_truth: bool = False
    presets: tuple[str, ...] = ()
    default_preset: str | None = None

    def __post_init__(self) -> None:
        assert self.family in FAMILIES and self.fitted in FITS, self
        assert set(self.inputs) | set(self.optional_inputs) <= set(INPUTS), self
        assert (self.default_preset is None) == (not self.presets), self

    @property
    def trainable(self) -> bool:
        """Whether `dqi train --model NAME` fits it."""
        return self.fitted != "none"

    @property
    def needs_torch(self) -> bool:
        """Whether fitting it needs torch (running its ONNX export never does)."""
        return self.family == "network"

    def reads(self, what: str) -> bool:
        """Whether it reads input `what`, always or optionally."""
        return what in self.inputs or what in self.optional_inputs


@dataclass(frozen=True)
class TargetInfo:
    """A label column a predictor may learn (`dqi label` writes them), and how to show a score of it.

    Attributes:
        name: the column; label: how a score of it is called ("DQI", "F1").
        low, high: its range (None: open on that side).
        step: a difference worth seeing on a plot, in its units.
        digits: decimals a score of it is shown with.
        meaning: one line.
    """

    name: str
    label: str
    low: float | None
    high: float | None
    step: float
    digits: int
    meaning: str
    higher_is_better: bool = True


_UNIT = {"low": 0.0, "high": 1.0, "step": 0.02, "digits": 3}
_SALIENCY_SCALE = {"low": 0.0, "high": None, "step": 2.0, "digits": 1}
TARGETS: dict[str, TargetInfo] = {target.name: target for target in (
    TargetInfo("dqi", "DQI", **_SALIENCY_SCALE, meaning="the Detection Quality Index of eq. 1, S + O, on the "
               "[0, 255] saliency scale (O may add more where counted boxes overlap)"),
    TargetInfo("saliency_term", "S", **_SALIENCY_SCALE, meaning="the saliency term S of eq. 1"),
    TargetInfo("object_term", "O", **_SALIENCY_SCALE, meaning="the object term O of eq. 1 (true positives)"),
    TargetInfo("f1", "F1", **_UNIT, meaning="the frame's detection F1 at IoU 0.5"),
    TargetInfo("precision", "precision", **_UNIT, meaning="the frame's detection precision at IoU 0.5"),
    TargetInfo("recall", "recall", **_UNIT, meaning="the frame's detection recall at IoU 0.5"),
    TargetInfo("ap50", "AP50", **_UNIT, meaning="the frame's average precision at IoU 0.5"),
)}


def target_info(column: str) -> TargetInfo:
    """The target's entry; a label column not in `TARGETS` is shown by its own name, range unknown."""
    column = str(column)
    return TARGETS.get(column) or TargetInfo(column, column, None, None, 0.0, 2, f"the label column {column!r}")


def score_label(target: str) -> str:
    """What a predictor's score of `target` is called where it is shown: "predicted DQI", "predicted F1"."""
    return f"predicted {target_info(target).label}"


_PREDICTORS: dict[str, PredictorInfo] = {}


def _register(info: PredictorInfo) -> None:
    if info.name in _PREDICTORS:
        raise ValueError(f"predictor {info.name!r} is registered twice")
    _PREDICTORS[info.name] = info


_NETWORK = {"family": "network", "fitted": "gradient", "exported": ("onnx",), "inputs": ("image",)}
_CLOSED_FORM = {"family": "closed-form", "fitted": "least squares", "exported": ("linear.json", "onnx"),
                "module": "dqi.inference.linear"}
_SPANET_PRESETS = {"presets": SPANET_PRESETS, "default_preset": "paper"}

_register(PredictorInfo(
    "spanet", **_NETWORK, **_SPANET_PRESETS, module="dqi.models.spanet",
    score="the target, from the frame's pixels and its superpixels (SPA-NET)",
    help="SPA-NET: a ViT of the pixels beside a transformer of SLIC superpixels (the paper's model)"))
_register(PredictorInfo(
    "vit", **_NETWORK, **_SPANET_PRESETS, module="dqi.models.spanet",
    score="the target, from the frame's pixels alone",
    help="SPA-NET's pixel branch alone, no superpixels (the paper's ViT baseline)"))
for _name, _backbone in (("hyperiqa", "ResNet-50"), ("dbcnn", "VGG-16 and a small CNN"), ("tres", "ResNet-50")):
    _register(PredictorInfo(
        _name, **_NETWORK, module="dqi.models.baselines", score="the target, from the frame's pixels",
        help=f"the IQA baseline {_name} of the paper's Table 2 ({_backbone} backbone, --backbone-weights)"))
_register(PredictorInfo(
    "hybrid", **{**_NETWORK, "fitted": "least squares, then gradient"}, **_SPANET_PRESETS, module="dqi.models.hybrid",
    optional_inputs=("detections",),
    score="the target: a least-squares line of the exact saliency term S plus a network for the rest",
    help="the exact saliency line plus SPA-NET or the ViT (--base); --inputs image+detections adds the boxes"))
_register(PredictorInfo(
    "saliency", **_CLOSED_FORM, inputs=("image",), score="the target as a line of the exact saliency term S",
    help="a line of S, computed exactly from the frame"))
_register(PredictorInfo(
    "online-dqi", **_CLOSED_FORM, inputs=("image", "detections"),
    score="the target as a plane of S and the object term over every detection (eq. 1 without ground truth)",
    help="a plane of S and O over every detection: DQI computed online (needs --detections)"))
_register(PredictorInfo(
    "confidence", **_CLOSED_FORM, inputs=("detections",),
    score="the target as a line of the detections' mean score", help="a line of the detector's mean score"))
_register(PredictorInfo(
    "detection-summary", **_CLOSED_FORM, inputs=("detections",),
    score="the target as a plane of the mean score and the detection summary",
    help="a plane of the mean score and the detection summary: counts, scores, heights, classes"))
_register(PredictorInfo(
    "oracle", family="oracle", inputs=("ground-truth",), needs_ground_truth=True, fitted="none", exported=(),
    module="dqi.quality.labels", score="the frame's own target label: the ceiling no online predictor reaches",
    help="no model: the test frames' own label, read from the label file"))


def list_predictors(family: str | None = None, inputs: str | None = None) -> tuple[str, ...]:
    """Names of the registered predictors, in registration order.

    Args:
        family: only this family (`FAMILIES`).
        inputs: only those that read this input (`INPUTS`), always or optionally.
    """
    for value, known, what in ((family, FAMILIES, "family"), (inputs, INPUTS, "input")):
        if value is not None and value not in known:
            raise ConfigError(f"unknown predictor {what} {value!r}; one of {', '.join(known)}")
    return tuple(name for name, info in _PREDICTORS.items()
                 if (family is None or info.family == family) and (inputs is None or info.reads(inputs)))


def trainable_predictors() -> tuple[str, ...]:
    """What `dqi train --model` takes: every network and closed form."""
    return tuple(name for name, info in _PREDICTORS.items() if info.trainable)


def _known() -> str:
    return "; ".join(f"{family}s {', '.join(list_predictors(family=family))}" for family in FAMILIES)


def get_predictor(name: str) -> PredictorInfo:
    """The entry of `name`; ConfigError with the close matches and every kind known otherwise."""
    if name in _PREDICTORS:
        return _PREDICTORS[name]
    close = difflib.get_close_matches(str(name), list(_PREDICTORS), n=3)
    hint = f"did you mean {', '.join(close)}? " if close else ""
    raise ConfigError(f"unknown predictor {name!r} ({hint}known: {_known()})")


def model_help() -> str:
    """`dqi train --model`'s help line: the names it takes, by family."""
    networks, closed = list_predictors(family="network"), list_predictors(family="closed-form")
    return (f"the predictor to fit (listed below): a network, trained by gradient with torch "
            f"({', '.join(networks)}; hybrid: the exact saliency line plus a network, --base), or a closed form, "
            f"least squares without torch ({', '.join(closed)})")


def predictor_help() -> str:
    """The predictors `dqi train --model` takes, one per line (`dqi train --help`'s epilog)."""
    lines = ["predictors (--model NAME; `dqi.registry`):"]
    for name in trainable_predictors():
        info = _PREDICTORS[name]
        inputs = "+".join(info.inputs) + "".join(f" [+{extra}]" for extra in info.optional_inputs)
        lines.append(textwrap.fill(f"{info.family}, reads {inputs}: {info.help}", width=79,
                                   initial_indent=f"  {name:<19}", subsequent_indent=" " * 21))
    return "\n".join(lines)


# The one predictor the torch-free runtime cannot run itself: a run folder or .pt checkpoint of a network.
# Named here, not imported, so that `dqi.inference` (which runs exported files) never imports `dqi.models`;
# `dqi.inference.runtime.Predictor` imports it (and torch) only when such a file is given.
CHECKPOINT_RUNNER = "dqi.models.checkpoint:CheckpointNetwork"


def checkpoint_runner():
    """The class that runs a network's checkpoint on numpy batches (`CHECKPOINT_RUNNER`; imports torch)."""
    module, _, name = CHECKPOINT_RUNNER.partition(":")
    return getattr(importlib.import_module(module), name)
