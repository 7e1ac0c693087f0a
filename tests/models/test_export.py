"""ONNX export: onnxruntime against torch, metadata, dynamic batch, quantisation, the CLI."""

from __future__ import annotations

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

import dqi
from dqi.cli import main
from dqi.inference.preprocess import preprocess, stack
from dqi.models import create_model
from dqi.models.checkpoint import save_checkpoint
from dqi.models.export import export_onnx, sample_image

TINY = dict(image_size=32, n_superpixels=12, patch_size=16, dim=16, heads=2, depth=1, mlp_dim=32,
            sp_dim=16, sp_heads=2, sp_depth=1, sp_mlp_dim=32)


def _fresh_batch(config, n: int) -> dict[str, np.ndarray]:
    # other images than the ones export_onnx traces and checks with
    return stack([preprocess(sample_image(50, 90, seed=100 + i), config) for i in range(n)])


def _compare(model, path, n: int = 3) -> float:
    batch = _fresh_batch(model.config.preprocess, n)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [item.name for item in session.get_inputs()]
    onnx_out = session.run(["dqi"], {name: batch[name] for name in names})[0]
    with torch.no_grad():
        torch_out = model({k: torch.from_numpy(v) for k, v in batch.items()}).numpy()
    assert onnx_out.shape == (n,)
    return float(np.abs(onnx_out - torch_out).max())


@pytest.mark.parametrize("name, preset, overrides", [
    ("spanet", "paper", TINY),
    ("spanet", "official", TINY),
    ("spanet", "small", dict(TINY, position_encoding=False)),
    ("vit", None, dict(image_size=32, patch_size=16, dim=16, heads=2, depth=1, mlp_dim=32)),
])
def test_onnx_matches_torch_within_1e4(tmp_path, name, preset, overrides):
    torch.manual_seed(0)
    model = create_model(name, preset=preset, **overrides).eval()
    path = tmp_path / "model.onnx"
    summary = export_onnx(model, path)
    assert summary["max_abs_diff"] < 1e-4
    assert _compare(model, path, n=3) < 1e-4  # batch of 3: the batch axis is dynamic
    assert _compare(model, path, n=1) < 1e-4
    names = [item.name for item in ort.InferenceSession(str(path)).get_inputs()]
    assert summary["inputs"] == names  # what the runtime feeds


def test_paper_graph_takes_the_padding_mask(tmp_path):
    path = tmp_path / "model.onnx"
    summary = export_onnx(create_model("spanet", preset="paper", **TINY).eval(), path, check=False)
    assert summary["inputs"] == ["pixels", "sp_features", "sp_size", "sp_pos", "sp_mask"]


def test_metadata_holds_what_the_runtime_needs(tmp_path):
    model = create_model("spanet", preset="official", **TINY)
    path = tmp_path / "model.onnx"
    export_onnx(model, path, check=False)
    meta = {entry.key: entry.value for entry in onnx.load(str(path)).metadata_props}
    assert json.loads(meta["dqi.preprocess"]) == model.config.preprocess.to_dict()
    assert json.loads(meta["dqi.model_config"]) == model.config.to_dict()
    assert meta["dqi.model_name"] == "spanet" and meta["dqi.preset"] == "official"
    assert meta["dqi.definition_version"] == dqi.DQI_DEFINITION_VERSION and meta["dqi.version"] == dqi.__version__
    # the release attends to its padding: no mask input (the runtime feeds what dqi.inputs lists)
    assert json.loads(meta["dqi.inputs"]) == ["pixels", "sp_features", "sp_size", "sp_pos"]
    assert json.loads(meta["dqi.preprocess"])["superpixels_at"] == "native"
    assert meta["dqi.quantized"] == ""
    assert (float(meta["dqi.target_mean"]), float(meta["dqi.target_std"])) == (0.0, 1.0)


@pytest.mark.parametrize("name, overrides", [("spanet", TINY), ("hyperiqa", dict(image_size=32))])
def test_target_scale_is_in_the_graph_and_the_metadata(tmp_path, name, overrides):
    torch.manual_seed(0)
    model = create_model(name, preset="small" if name == "spanet" else None, target_mean=83.25, target_std=11.7,
                         **overrides).eval()
    path = tmp_path / "model.onnx"
    summary = export_onnx(model, path)
    assert summary["max_abs_diff"] < 1e-4 and _compare(model, path, n=2) < 1e-4  # in DQI units
    meta = {entry.key: entry.value for entry in onnx.load(str(path)).metadata_props}
    assert (float(meta["dqi.target_mean"]), float(meta["dqi.target_std"])) == (83.25, 11.7)
    assert json.loads(meta["dqi.model_config"])["target_std"] == 11.7
    # The graph de-standardises: the same weights with mean 0, std 1 give (out - 83.25) / 11.7.
    plain = create_model(name, preset="small" if name == "spanet" else None, **overrides).eval()
    plain.load_state_dict(model.state_dict())
    batch = _fresh_batch(model.config.preprocess, 2)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    onnx_out = session.run(["dqi"], {item.name: batch[item.name] for item in session.get_inputs()})[0]
    with torch.no_grad():
        raw = plain({k: torch.from_numpy(v) for k, v in batch.items()}).numpy()
    np.testing.assert_allclose(onnx_out, raw * 11.7 + 83.25, atol=1e-4, rtol=0)


def test_quantised_export_is_smaller_and_close(tmp_path):
    torch.manual_seed(0)
    # the model this test was measured on: linear patch embedding (dynamic int8 quantises linear layers only), RGB
    model = create_model("spanet", preset="small", **dict(TINY, dim=64, mlp_dim=128, patch_embedding="linear",
                                                             contrast=False)).eval()
    fp32, int8 = tmp_path / "fp32.onnx", tmp_path / "int8.onnx"
    export_onnx(model, fp32)
    summary = export_onnx(model, int8, quantize=True)
    assert int8.stat().st_size < 0.6 * fp32.stat().st_size
    meta = {e.key: e.value for e in onnx.load(str(int8)).metadata_props}
    assert meta["dqi.quantized"] == "int8-dynamic"
    with torch.no_grad():
        scale = float(model({k: torch.from_numpy(v) for k, v in _fresh_batch(model.config.preprocess, 4).items()})
                      .abs().max())
    # int8 weights: close to torch, not equal (the output difference is reported, not hidden)
    assert 0 < summary["max_abs_diff"] < 0.1 * max(scale, 1e-3)


def test_export_command_on_a_run_directory(tmp_path, capsys):
    torch.manual_seed(0)
    model = create_model("spanet", preset="small", **TINY)
    save_checkpoint(tmp_path / "run" / "best.pt", model, epoch=1)
    out = tmp_path / "model.onnx"
    assert main(["export", "--run", str(tmp_path / "run"), "--out", str(out)]) == 0
    assert out.is_file() and "max |diff|" in capsys.readouterr().out
    assert main(["export", "--run", str(tmp_path / "missing"), "--out", str(out)]) == 2
    assert "best.pt" in capsys.readouterr().err
