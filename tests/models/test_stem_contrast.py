"""SPA-NET's convolution stem and the centre-surround contrast channel: shapes, meaning, and the same inputs in
torch, ONNX and the torch-free runtime."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch
from scipy.stats import spearmanr

from dqi.errors import ConfigError
from dqi.inference.preprocess import PreprocessConfig, contrast_map, preprocess, stack
from dqi.inference.runtime import Predictor
from dqi.models import create_model
from dqi.models.export import export_onnx, sample_image
from dqi.quality.saliency import NEIGHBOURHOODS, fine_grained

TINY = dict(image_size=32, n_superpixels=12, patch_size=16, dim=16, heads=2, depth=1, mlp_dim=32,
            sp_dim=16, sp_heads=2, sp_depth=1, sp_mlp_dim=32)


def test_conv_stem_gives_one_token_per_patch():
    model = create_model("spanet", preset="small", image_size=64, n_superpixels=0, contrast=False)
    assert model.config.patch_embedding == "conv"  # small's
    stem = model.pixel.embed
    strides = [layer.stride[0] for layer in stem if isinstance(layer, torch.nn.Conv2d)]
    assert strides == [2, 2, 2, 2, 1]  # log2(16) stride-2 3x3 convolutions, then the 1x1 to dim
    out = stem(torch.zeros(2, 3, 64, 64))
    assert out.shape == (2, 192, 4, 4)
    assert model({"pixels": torch.randn(2, 3, 64, 64)}).shape == (2,)
    with pytest.raises(ConfigError, match="power-of-2 patch_size"):
        create_model("spanet", preset="small", patch_embedding="conv", patch_size=24, image_size=96)


def test_contrast_is_one_more_channel_in_zero_one():
    config = PreprocessConfig(image_size=32, n_superpixels=8, contrast=True)
    assert config.channels == 4
    assert PreprocessConfig(image_size=32, n_superpixels=8, superpixel_image=True, contrast=True).channels == 7
    image = sample_image(60, 150, seed=1)
    pixels = preprocess(image, config)["pixels"]
    plain = preprocess(image, PreprocessConfig(image_size=32, n_superpixels=8))["pixels"]
    assert pixels.shape == (4, 32, 32) and np.array_equal(pixels[:3], plain)
    assert 0.0 <= pixels[3].min() and pixels[3].max() == pytest.approx(1.0)
    flat = np.full((60, 150, 3), 120, np.uint8)
    assert np.array_equal(preprocess(flat, config)["pixels"][3], np.zeros((32, 32), np.float32))


def test_contrast_scales_are_the_saliency_terms():
    from dqi.inference.preprocess import CONTRAST_NEIGHBOURHOODS

    assert sorted(CONTRAST_NEIGHBOURHOODS) == sorted(NEIGHBOURHOODS)


def _scene(seed: int) -> np.ndarray:
    """A 120 x 400 RGB frame: a grey background with 1 to 22 boxes of random colour (more boxes, more saliency)."""
    rng = np.random.default_rng(seed)
    image = np.full((120, 400, 3), 110, np.uint8)
    for _ in range(3 * seed + 1):
        x, y = rng.integers(0, 360), rng.integers(0, 90)
        image[y:y + 25, x:x + 35] = rng.integers(0, 256, 3)
    return image


def test_the_mean_contrast_follows_the_saliency_term_at_any_resize():
    import cv2

    frames = [_scene(seed) for seed in range(8)]
    saliency = [float(fine_grained(np.ascontiguousarray(frame[..., ::-1]), threads=1).mean()) for frame in frames]
    means = {}
    for size in (64, 128):
        means[size] = [float(contrast_map(cv2.cvtColor(cv2.resize(frame, (size, size)), cv2.COLOR_RGB2GRAY),
                                          400, 120).mean()) for frame in frames]
        assert spearmanr(means[size], saliency)[0] > 0.8, size
    # the boxes are scaled to the resize, so the map means about the same at either input size
    assert np.corrcoef(means[64], means[128])[0, 1] > 0.95
    np.testing.assert_allclose(means[64], means[128], rtol=0.25)


@pytest.mark.parametrize("overrides", [dict(TINY, patch_embedding="conv", contrast=True),
                                       dict(TINY, contrast=True, superpixel_image=True)])
def test_onnx_and_runtime_agree_with_torch(tmp_path, overrides):
    torch.manual_seed(0)
    model = create_model("spanet", preset="small", **overrides).eval()
    if overrides.get("patch_embedding") == "conv":  # running statistics that are not the identity
        for module in model.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                module.running_mean.uniform_(-0.2, 0.2)
                module.running_var.uniform_(0.5, 2.0)
    path = tmp_path / "model.onnx"
    assert export_onnx(model, path)["max_abs_diff"] < 1e-4
    frames_bgr = [np.ascontiguousarray(sample_image(80, 200, seed=10 + i)[..., ::-1]) for i in range(3)]
    batch = stack([preprocess(np.ascontiguousarray(f[..., ::-1]), model.config.preprocess) for f in frames_bgr])
    assert batch["pixels"].shape[1] == model.config.preprocess.channels
    with torch.no_grad():
        reference = model({k: torch.from_numpy(v) for k, v in batch.items()}).numpy()
    predictor = Predictor(path, threads=1)
    assert predictor.preprocess_config.contrast
    np.testing.assert_allclose(predictor.predict(frames_bgr), reference, atol=1e-4, rtol=0)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    pixels = [item for item in session.get_inputs() if item.name == "pixels"][0]
    assert pixels.shape[1] == model.config.preprocess.channels
