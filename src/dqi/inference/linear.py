"""Closed-form online predictors: a least-squares function of features computed exactly online.

    model = fit("online-dqi", features, targets)        # features (N, F) in model.features order
    model.predict(features)                              # (N,)
    onnx_bytes = to_onnx(model)                          # input "features" (B, F) -> output "dqi" (B,)

Four models (`CLOSED_FORM`), none with torch at training or run time:

- `saliency`: the target as a line of the exact saliency term S (eq. 1), computed from the image;
- `online-dqi`: a plane of S and the object term O_all over every detection (mode "all"), the DQI
  of eq. 1 computed online with the detector's output in place of the ground truth;
- `confidence`: a line of the mean detection score, the detector's own opinion of the frame;
- `detection-summary`: a plane of the mean score and every feature of the detection summary
  (`dqi.inference.features.DETECTION_SUMMARY`: counts above score thresholds, score histogram,
  box-height histogram, counts per class). Fed the detector's output down to a low score (`dqi detect
  --score-threshold 0.05`), it sees the uncertain boxes a thresholded output drops.

The run folder of such a model holds `linear.json` (`LinearPredictor.to_dict`); `dqi export` writes an
ONNX graph whose metadata name the features (`dqi.features`), so `dqi.inference.runtime.Predictor`
computes them itself before running it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dqi.errors import ConfigError, DataError
from dqi.inference.features import DETECTION_SUMMARY, FEATURES, check_names

__all__ = ["CLOSED_FORM", "LINEAR_FILE", "LinearPredictor", "fit", "least_squares", "to_onnx", "load_linear"]

CLOSED_FORM: dict[str, tuple[str, ...]] = {
    "saliency": ("saliency_term",),
    "online-dqi": ("saliency_term", "object_term_all"),
    "confidence": ("mean_score",),
    "detection-summary": ("mean_score", *DETECTION_SUMMARY),
}
LINEAR_FILE = "linear.json"


@dataclass(frozen=True)
class LinearPredictor:
    """target = intercept + features @ coef, features named and computed by `dqi.inference.features`."""

    name: str
    features: tuple[str, ...]
    coef: tuple[float, ...]
    intercept: float
    target: str = "dqi"

    def __post_init__(self) -> None:
        check_names(self.features)
        if len(self.coef) != len(self.features):
            raise ConfigError(f"{len(self.coef)} coefficients for {len(self.features)} features")
        if not all(math.isfinite(v) for v in (*self.coef, self.intercept)):
            raise ConfigError("a linear predictor's coefficients must be finite")

    def predict(self, features: np.ndarray) -> np.ndarray:
        """(N, F) features in `self.features` order -> (N,) float64 predictions of the target."""
        features = np.asarray(features, np.float64)
        if features.ndim != 2 or features.shape[1] != len(self.features):
            raise DataError(f"expected features of shape (N, {len(self.features)}), got {features.shape}")
        return features @ np.asarray(self.coef, np.float64) + self.intercept

    def to_dict(self) -> dict:
        return {"name": self.name, "features": list(self.features), "coef": list(self.coef),
                "intercept": self.intercept, "target": self.target,
                "definitions": {name: FEATURES[name] for name in self.features}}

    @classmethod
    def from_dict(cls, values: dict, where: str | Path = "") -> LinearPredictor:
        try:
            return cls(str(values["name"]), tuple(str(n) for n in values["features"]),
                       tuple(float(v) for v in values["coef"]), float(values["intercept"]),
                       str(values.get("target", "dqi")))
        except (KeyError, TypeError, ValueError, ConfigError) as error:
            raise DataError(f"not a linear predictor: {error}", where) from None


def fit(name: str, features: np.ndarray, targets: np.ndarray, *, feature_names: Sequence[str] | None = None,
        target: str = "dqi") -> LinearPredictor:
    """Least squares (with an intercept) of `targets` (N,) on `features` (N, F).

    `feature_names` default to the model's (`CLOSED_FORM[name]`); any names of `FEATURES` may be given.
    Raises DataError for fewer frames than parameters or non-finite values.
    """
    if feature_names is None:
        if name not in CLOSED_FORM:
            raise ConfigError(f"unknown closed-form model {name!r}; one of {', '.join(CLOSED_FORM)}")
        feature_names = CLOSED_FORM[name]
    features = np.asarray(features, np.float64)
    targets = np.asarray(targets, np.float64)
    if features.ndim != 2 or features.shape[1] != len(feature_names) or len(targets) != len(features):
        raise DataError(f"features {features.shape} and targets {targets.shape} do not fit {len(feature_names)} "
                        "features")
    if len(targets) < len(feature_names) + 1:
        raise DataError(f"{len(targets)} frames cannot fit {len(feature_names) + 1} parameters")
    if not (np.isfinite(features).all() and np.isfinite(targets).all()):
        raise DataError("features or targets are not finite")
    coef, intercept = least_squares(features, targets)
    return LinearPredictor(name, tuple(feature_names), coef, intercept, target)


def least_squares(features: np.ndarray, targets: np.ndarray) -> tuple[tuple[float, ...], float]:
    """(coef, intercept) of the least-squares plane of `targets` (N,) on `features` (N, F) with an intercept;
    the minimum-norm solution where the features are collinear or fewer frames than parameters."""
    design = np.hstack([np.asarray(features, np.float64), np.ones((len(features), 1))])
    solution, *_ = np.linalg.lstsq(design, np.asarray(targets, np.float64), rcond=None)
    return tuple(float(v) for v in solution[:-1]), float(solution[-1])


def load_linear(path: str | Path) -> LinearPredictor:
    """A `linear.json`, or the one in a run folder."""
    path = Path(path)
    if path.is_dir():
        path = path / LINEAR_FILE
    try:
        values = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataError("linear predictor not found", path) from None
    except (OSError, ValueError) as error:
        raise DataError(f"unreadable linear predictor: {error}", path) from None
    if not isinstance(values, dict):
        raise DataError("not a linear predictor (not a JSON object)", path)
    return LinearPredictor.from_dict(values, path)


def to_onnx(model: LinearPredictor, metadata: dict[str, str] | None = None, opset: int = 17) -> bytes:
    """An ONNX graph of the model: input "features" (B, F) float32 -> output "dqi" (B,) float32."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    weights = numpy_helper.from_array(np.asarray(model.coef, np.float32).reshape(-1, 1), "coef")
    bias = numpy_helper.from_array(np.asarray([model.intercept], np.float32), "intercept")
    shape = numpy_helper.from_array(np.asarray([-1], np.int64), "flat")
    nodes = [helper.make_node("MatMul", ["features", "coef"], ["product"]),
             helper.make_node("Add", ["product", "intercept"], ["column"]),
             helper.make_node("Reshape", ["column", "flat"], ["dqi"])]
    graph = helper.make_graph(
        nodes, f"dqi_{model.name}",
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["batch", len(model.features)])],
        [helper.make_tensor_value_info("dqi", TensorProto.FLOAT, ["batch"])], [weights, bias, shape])
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)], producer_name="dqi")
    proto.ir_version = min(proto.ir_version, 10)  # what the pinned onnxruntime reads
    for key, value in (metadata or {}).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(proto)
    return proto.SerializeToString()
