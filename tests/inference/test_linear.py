"""Closed-form online predictors and the features they are computed from, torch-free."""

from __future__ import annotations

import json

import numpy as np
import onnxruntime as ort
import pytest

import dqi
from dqi.errors import DataError
from dqi.inference.features import compute_features, detection_summary
from dqi.inference.linear import LINEAR_FILE, LinearPredictor, fit, load_linear, to_onnx
from dqi.inference.runtime import Predictor
from dqi.quality.index import compute_dqi
from dqi.types import Boxes


def frame(seed: int, size=(48, 80)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    image = np.full((*size, 3), rng.integers(20, 200), np.uint8)
    image[10:30, 20:50] = rng.integers(0, 256, 3)
    return image


BOXES = Boxes(np.array([[20, 10, 50, 30], [0, 0, 8, 40]], np.float32), np.array([0.9, 0.3], np.float32),
              ("car", "pedestrian"))


def test_least_squares_recovers_a_plane_and_round_trips():
    rng = np.random.default_rng(0)
    features = rng.normal(size=(30, 2))
    targets = 3.0 + 2.0 * features[:, 0] - features[:, 1]
    model = fit("online-dqi", features, targets)
    assert model.coef == pytest.approx((2.0, -1.0)) and model.intercept == pytest.approx(3.0)
    assert np.allclose(model.predict(features), targets)
    assert LinearPredictor.from_dict(json.loads(json.dumps(model.to_dict()))) == model
    with pytest.raises(DataError, match="cannot fit"):
        fit("saliency", features[:1, :1], targets[:1])
    with pytest.raises(DataError, match="not a linear predictor"):
        LinearPredictor.from_dict({"name": "x", "features": ["saliency_term"], "coef": ["a"], "intercept": 0})


def test_features_are_the_labels_terms_and_the_detector_summary():
    image = frame(1)
    record = compute_dqi(image, BOXES, None, mode="all")
    values = compute_features(("saliency_term", "object_term_all", "mean_score", "n_score_ge_0.5", "n_car"),
                              image, BOXES)
    assert values.tolist() == pytest.approx([record.saliency_term, record.object_term, 0.6, 1.0, 1.0])
    summary = detection_summary(BOXES, height=48)
    # heights 20 and 40 of 48 rows: relative 0.42 (bin 3: 4/15-8/15) and 0.83 (bin 4: >= 8/15)
    assert [summary[f"height_hist_{i}"] for i in range(5)] == [0, 0, 0, 1, 1]
    assert summary["score_hist_4"] == 1 and summary["score_hist_1"] == 1 and summary["score_max"] == pytest.approx(0.9)
    with pytest.raises(DataError, match="need the frame's detections"):
        compute_features(("object_term_all",), image)


def test_onnx_and_run_folder_compute_their_features_themselves(tmp_path):
    model = LinearPredictor("online-dqi", ("saliency_term", "object_term_all"), (1.5, 0.5), 4.0)
    metadata = {"dqi.features": json.dumps(list(model.features)), "dqi.model_name": model.name,
                "dqi.definition_version": dqi.DQI_DEFINITION_VERSION, "dqi.target": "dqi"}
    path = tmp_path / "online.onnx"
    path.write_bytes(to_onnx(model, metadata))
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / LINEAR_FILE).write_text(json.dumps(model.to_dict()))
    images = [frame(2), frame(3)]
    records = [compute_dqi(image, BOXES, None, mode="all") for image in images]
    expected = [4.0 + 1.5 * r.saliency_term + 0.5 * r.object_term for r in records]
    for predictor in (Predictor(path), Predictor(tmp_path / "run")):
        assert predictor.needs_detections and predictor.target == "dqi"
        assert predictor.predict(images, detections=[BOXES, BOXES]) == pytest.approx(expected, rel=1e-5)
        with pytest.raises(DataError, match="needs the detector's boxes"):
            predictor.predict(images)
    # the graph alone, as another runtime would run it
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    features = np.array([[10.0, 2.0]], np.float32)
    assert session.run(["dqi"], {"features": features})[0] == pytest.approx([20.0])
    assert load_linear(tmp_path / "run") == model


def test_saliency_model_needs_no_detections():
    model = LinearPredictor("saliency", ("saliency_term",), (2.0,), -1.0)
    image = frame(4)
    predictor_values = model.predict(compute_features(model.features, image)[None])
    assert predictor_values == pytest.approx([2.0 * compute_dqi(image, BOXES, None, mode="all").saliency_term - 1.0])

