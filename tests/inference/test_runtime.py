"""The torch-free runtime: same predictions as torch, no torch import, clear errors for bad models."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import onnx
import pytest
import torch

from dqi.errors import DataError
from dqi.inference.preprocess import preprocess, stack
from dqi.inference.runtime import STAGES, Predictor
from dqi.models import create_model
from dqi.models.checkpoint import save_checkpoint
from dqi.models.export import export_onnx, sample_image

TINY = dict(image_size=32, n_superpixels=12, patch_size=16, dim=16, heads=2, depth=1, mlp_dim=32,
            sp_dim=16, sp_heads=2, sp_depth=1, sp_mlp_dim=32)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """(model, onnx path, run dir) of a tiny official-preset SPA-NET."""
    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("runtime")
    model = create_model("spanet", preset="official", **TINY).eval()
    path = folder / "model.onnx"
    export_onnx(model, path, check=False)
    save_checkpoint(folder / "run" / "best.pt", model)
    return model, path, folder / "run"


def _frames_bgr(n: int = 3) -> list[np.ndarray]:
    return [np.ascontiguousarray(sample_image(80, 200, seed=i)[..., ::-1]) for i in range(n)]


def _torch_reference(model, frames_bgr) -> np.ndarray:
    batch = stack([preprocess(np.ascontiguousarray(f[..., ::-1]), model.config.preprocess) for f in frames_bgr])
    with torch.no_grad():
        return model({k: torch.from_numpy(v) for k, v in batch.items()}).numpy()


def test_predictions_equal_torch(exported):
    model, path, run = exported
    frames = _frames_bgr()
    predictor = Predictor(path)
    assert predictor.model_name == "spanet" and predictor.preset == "official"
    assert predictor.preprocess_config == model.config.preprocess
    reference = _torch_reference(model, frames)
    out = predictor.predict(frames)
    assert out.shape == (3,) and out.dtype == np.float32
    np.testing.assert_allclose(out, reference, atol=1e-4, rtol=0)
    np.testing.assert_allclose(Predictor(run).predict(frames), reference, atol=1e-6, rtol=0)  # via torch


def test_the_target_the_model_learned_is_read_from_a_checkpoint_and_an_export(exported, tmp_path):
    # a run trained on F1 says so wherever its scores are shown (`dqi.registry.score_label(predictor.target)`)
    model, path, run = exported
    assert Predictor(run).target == "dqi" and Predictor(path).target == "dqi"  # a checkpoint without a train config
    save_checkpoint(tmp_path / "best.pt", model, train_config={"target": "f1"})
    export_onnx(model, tmp_path / "f1.onnx", check=False, target="f1")
    assert Predictor(tmp_path / "best.pt").target == "f1" and Predictor(tmp_path / "f1.onnx").target == "f1"


def test_predict_timed_reports_every_stage(exported):
    _, path, _ = exported
    predictor = Predictor(path, threads=1)
    frames = _frames_bgr(2)
    out, seconds = predictor.predict_timed(frames)
    assert tuple(seconds) == STAGES and all(value > 0 for value in seconds.values())
    np.testing.assert_array_equal(out, predictor.predict(frames))


def test_runtime_never_imports_torch(exported):
    _, path, _ = exported
    code = (
        "import sys, numpy as np\n"
        "from dqi.inference.runtime import Predictor\n"
        f"p = Predictor({str(path)!r})\n"
        "frame = np.random.default_rng(0).integers(0, 256, (60, 160, 3), dtype=np.uint8)\n"
        "out, seconds = p.predict_timed([frame, frame])\n"
        "assert out.shape == (2,) and np.isfinite(out).all()\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "print('ok')\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"


def _rewrite_metadata(source, target, **changes) -> None:
    proto = onnx.load(str(source))
    meta = {entry.key: entry.value for entry in proto.metadata_props}
    meta.update(changes)
    del proto.metadata_props[:]
    for key, value in meta.items():
        if value is not None:
            entry = proto.metadata_props.add()
            entry.key, entry.value = key, value
    onnx.save(proto, str(target))


def test_bad_models_raise_data_errors_naming_the_file(exported, tmp_path):
    model, path, _ = exported
    with pytest.raises(DataError, match="absent.onnx"):
        Predictor(tmp_path / "absent.onnx")
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(path.read_bytes()[:500])
    with pytest.raises(DataError, match="corrupt.onnx"):
        Predictor(corrupt)
    bare = tmp_path / "bare.onnx"
    _rewrite_metadata(path, bare, **{"dqi.preprocess": None})
    with pytest.raises(DataError, match="bare.onnx.*lacks dqi metadata dqi.preprocess"):
        Predictor(bare)
    other_size = tmp_path / "other_size.onnx"
    _rewrite_metadata(path, other_size, **{"dqi.preprocess": json.dumps(
        {**model.config.preprocess.to_dict(), "image_size": 64})})
    with pytest.raises(DataError, match="other_size.onnx.*pixels"):
        Predictor(other_size)
    other_version = tmp_path / "other_version.onnx"
    _rewrite_metadata(path, other_version, **{"dqi.definition_version": "999"})
    with pytest.raises(DataError, match="other_version.onnx.*version 999"):
        Predictor(other_version)
    bad_json = tmp_path / "bad_json.onnx"
    _rewrite_metadata(path, bad_json, **{"dqi.preprocess": "{not json"})
    with pytest.raises(DataError, match="bad_json.onnx"):
        Predictor(bad_json)


def test_bad_frames_raise_data_errors(exported):
    _, path, _ = exported
    predictor = Predictor(path)
    with pytest.raises(DataError, match="image 1"):
        predictor.predict([_frames_bgr(1)[0], np.zeros((10, 10), np.uint8)])
    with pytest.raises(DataError, match="no images"):
        predictor.predict([])
