"""The hybrid model end to end: dqi train -> eval -> export -> predict / monitor, both ways of using S."""

from __future__ import annotations

import json

import cv2
import numpy as np
import onnx
import pandas as pd
import pytest
import torch

from dqi.cli import main
from dqi.datasets import split_frames
from dqi.inference.features import DETECTION_SUMMARY, compute_features
from dqi.inference.runtime import Predictor
from dqi.models import create_model
from dqi.models.checkpoint import load_model
from dqi.quality.labeling import label_dataset
from dqi.training.data import DQIDataset
from dqi.training.hybrid import fit_hybrid, hybrid_inputs
from dqi.training.train import train
from tests.helpers import tiny_config, write_dataset


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root, results, _ = write_dataset(tmp_path_factory.mktemp("kitti") / "kitti", n=20, size=(96, 64))
    labels = root.parent / "labels.parquet"
    label_dataset(f"kitti:{root}", results, labels, workers=1, progress=False)
    return {"root": root, "results": results, "labels": labels, "table": pd.read_parquet(labels)}


def _train(world, out, **changes):
    config = tiny_config(world["labels"], out, model="hybrid", epochs=1, **changes)
    train(config)
    return config


def test_the_line_is_least_squares_on_the_train_frames_and_the_network_adds_the_rest(world, tmp_path):
    run = tmp_path / "run"
    _train(world, run)
    table = world["table"]
    train_ids, _, test_ids = split_frames(table["frame_id"], val_fraction=0.2, test_fraction=0.2, seed=0)
    part = table.set_index("frame_id").loc[list(train_ids)]
    slope, intercept = np.polyfit(part["saliency_term"], part["dqi"], 1)
    model, checkpoint = load_model(run)
    config = model.config
    assert (config.name, config.base, config.saliency, config.head_features) == ("hybrid", "spanet", "residual", ())
    assert config.line_features == ("saliency_term",)
    assert (config.coef[0], config.intercept) == (pytest.approx(slope), pytest.approx(intercept))
    # the network's output scale is the residual's: mean 0, the residual's standard deviation
    residual = part["dqi"] - (slope * part["saliency_term"] + intercept)
    assert config.network.target_mean == 0.0 and config.network.target_std == pytest.approx(residual.std(ddof=0))
    dataset = DQIDataset(table, config.preprocess, list(test_ids)[:3], extras=hybrid_inputs(config, table))
    batch = {key: torch.stack([dataset[i][key] for i in range(3)]) for key in dataset[0]}
    with torch.no_grad():
        whole, network = model(batch), model.residual(batch)
    s = table.set_index("frame_id").loc[list(test_ids)[:3], "saliency_term"].to_numpy()
    s = torch.tensor(s, dtype=torch.float32)
    assert torch.allclose(batch["line"][:, 0], s)
    assert torch.allclose(whole, network + slope * s + intercept, atol=1e-4)
    assert main(["eval", "--run", str(run), "--labels", str(world["labels"])]) == 0
    result = json.loads((run / "eval.json").read_text())
    assert result["model"] == "hybrid" and result["n"] == len(test_ids)


def test_export_says_the_runtime_computes_s_and_the_runtime_matches_torch(world, tmp_path):
    run = tmp_path / "run"
    _train(world, run)
    onnx_path = tmp_path / "hybrid.onnx"
    assert main(["export", "--run", str(run), "--out", str(onnx_path)]) == 0
    meta = {entry.key: entry.value for entry in onnx.load(str(onnx_path)).metadata_props}
    assert "exact saliency term" in json.loads(meta["dqi.runtime_computes"])["saliency_term"]
    line = json.loads(meta["dqi.saliency_line"])
    model, _ = load_model(run)
    assert line == {"features": ["saliency_term"], "coef": list(model.config.coef), "intercept": model.config.intercept}
    images = [cv2.imread(path) for path in world["table"]["image_path"][:3]]
    exported, checkpoint = Predictor(onnx_path), Predictor(run)
    assert exported.computes_saliency and not exported.needs_detections
    from_onnx, stages = exported.predict_timed(images)
    assert stages["saliency"] > 0  # computed beside the network, timed apart
    assert from_onnx == pytest.approx(checkpoint.predict(images), abs=1e-3)
    assert from_onnx == pytest.approx(exported.predict(images), abs=1e-5)
    # by hand: the graph's residual plus the line of S computed from the pixels as `dqi label` does
    s = np.array([compute_features(("saliency_term",), image)[0] for image in images])
    stored = world["table"]["saliency_term"].to_numpy()[:3]
    assert s == pytest.approx(stored, rel=1e-6)
    residual = exported._run_graph(exported._prepare_network(images, None, None, {"saliency_term": s})[0])
    assert from_onnx == pytest.approx(residual + line["coef"][0] * s + line["intercept"], abs=1e-4)
    # the monitor's latency has the saliency stage, computed beside the network
    records = tmp_path / "monitor.jsonl"
    assert main(["monitor", "--run", str(onnx_path), str(world["root"] / "image_2"), "--limit", "3",
                 "--out", str(records)]) == 0
    lines = [json.loads(line) for line in records.read_text().splitlines()]
    assert [line["raw"] for line in lines if line["type"] == "frame"] == pytest.approx(from_onnx, abs=1e-4)
    assert lines[-1]["latency_ms"]["saliency"]["frames"] == 3


@pytest.mark.parametrize("way", ["input", "residual"])
def test_detection_inputs_train_export_and_predict_from_a_detections_file(world, tmp_path, way):
    run = tmp_path / "run"
    _train(world, run, saliency=way, inputs="image+detections", detections=str(world["results"]))
    model, _ = load_model(run)
    every = ("saliency_term", "object_term_all", "mean_score", *DETECTION_SUMMARY)
    assert model.config.line_features == every
    assert model.config.head_features == (every if way == "input" else DETECTION_SUMMARY)
    assert model.config.network.extra_inputs == len(model.config.head_features)
    onnx_path = tmp_path / "hybrid.onnx"
    assert main(["export", "--run", str(run), "--out", str(onnx_path)]) == 0
    predictor = Predictor(onnx_path)
    assert predictor.needs_detections and (predictor.saliency_line is None) == (way == "input")
    with pytest.raises(Exception, match="detector's boxes"):
        predictor.predict([cv2.imread(world["table"]["image_path"][0])])
    out = tmp_path / "preds.csv"
    folder = world["root"] / "image_2"
    assert main(["predict", "--run", str(onnx_path), str(folder), "--out", str(out),
                 "--detections", str(world["results"])]) == 0
    rows = pd.read_csv(out)
    assert len(rows) == len(world["table"])
    assert main(["eval", "--run", str(run), "--labels", str(world["labels"]), "--split", "all",
                 "--predictions", str(tmp_path / "eval.csv")]) == 0
    evaluated = pd.read_csv(tmp_path / "eval.csv", dtype={"frame_id": str}).set_index("frame_id")
    ids = [f"{i:06d}" for i in range(len(rows))]
    assert rows["dqi"].to_numpy() == pytest.approx(evaluated.loc[ids, "pred"].to_numpy(), abs=1e-3)
    # the monitor over the folder finds each frame's boxes in the same file
    records = tmp_path / "monitor.jsonl"
    assert main(["monitor", "--run", str(onnx_path), str(folder), "--limit", "4", "--out", str(records),
                 "--detections", str(world["results"])]) == 0
    raw = [json.loads(line)["raw"] for line in records.read_text().splitlines() if '"frame"' in line]
    assert raw == pytest.approx(rows["dqi"].to_numpy()[:4], abs=1e-4)


def test_fit_hybrid_standardises_the_head_features_on_the_train_frames(world, tmp_path):
    config = tiny_config(world["labels"], tmp_path / "x", model="hybrid", saliency="input",
                         inputs="image+detections", detections=str(world["results"]))
    table = world["table"]
    train_ids = list(table["frame_id"][:12])
    targets = table["dqi"].to_numpy()[:12]
    overrides, inputs = fit_hybrid(config, table, train_ids, targets)
    assert inputs["features"].shape == (len(table), 3 + len(DETECTION_SUMMARY)) and "line" not in inputs
    assert inputs["features"][:, 0] == pytest.approx(table["saliency_term"].to_numpy(), rel=1e-6)
    assert overrides["feature_mean"][0] == pytest.approx(table["saliency_term"][:12].mean(), rel=1e-6)
    assert overrides["target_mean"] == pytest.approx(targets.mean())
    model = create_model("hybrid", preset="small", **overrides, image_size=32, n_superpixels=8)
    assert model.config.network.target_mean == pytest.approx(targets.mean())  # the "input" way: the target's


def test_bad_settings_are_refused(world, tmp_path):
    from dqi.errors import ConfigError

    with pytest.raises(ConfigError, match="image\\+detections.*hybrid"):
        tiny_config(world["labels"], tmp_path / "a", inputs="image+detections")
    with pytest.raises(ConfigError, match="--detections"):
        _train(world, tmp_path / "b", inputs="image+detections")


def test_over_the_vit_baseline_the_config_round_trips_and_the_line_is_added(tmp_path):
    from dqi.models import build_model
    from dqi.models.export import sample_batch

    model = create_model("hybrid", base="vit", preset="small", coef=(0.5,), intercept=10.0, residual_std=4.0,
                         target_mean=60.0, target_std=8.0, image_size=32, patch_size=16, dim=32, depth=1, heads=2,
                         mlp_dim=64).eval()
    config = model.config
    assert (config.base, config.network.name, config.preprocess.n_superpixels) == ("vit", "vit", 0)
    assert (config.network.target_mean, config.network.target_std) == (0.0, 4.0)  # the residual's scale
    rebuilt = build_model("hybrid", config.to_dict())
    assert rebuilt.config == config
    rebuilt.load_state_dict(model.state_dict())
    rebuilt.eval()  # small's conv stem has batch norm: compare both with their running statistics
    sample = sample_batch(config.preprocess, model_config=config)
    batch = {key: torch.from_numpy(value) for key, value in sample.items()}
    with torch.no_grad():
        assert torch.allclose(rebuilt(batch), model.residual(batch) + 0.5 * batch["line"][:, 0] + 10.0)
    with pytest.raises(Exception, match="spanet or vit"):
        create_model("hybrid", base="dbcnn")


def test_extra_inputs_must_be_row_for_row_of_the_labels(world):
    from dqi.errors import DataError

    table = world["table"]
    with pytest.raises(DataError, match="rows"):
        DQIDataset(table, create_model("spanet", preset="small").config.preprocess, extras={"line": np.zeros((3, 1))})
