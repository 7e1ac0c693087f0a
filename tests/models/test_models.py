"""SPA-NET presets and the baselines: shapes, masking, position encoding, configs and checkpoints."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from einops import rearrange

from dqi.errors import ConfigError, DataError
from dqi.inference.preprocess import preprocess, stack
from dqi.models import PRESETS, build_model, create_model
from dqi.models.checkpoint import load_model, save_checkpoint
from dqi.models.export import sample_image

# A few layers of a few channels: enough to exercise every code path quickly.
TINY = dict(image_size=32, n_superpixels=12, patch_size=16, dim=16, heads=2, depth=1, mlp_dim=32,
            sp_dim=16, sp_heads=2, sp_depth=1, sp_mlp_dim=32)


def _batch(model, n: int = 2) -> dict[str, torch.Tensor]:
    arrays = stack([preprocess(sample_image(60, 100, seed=i), model.config.preprocess) for i in range(n)])
    return {key: torch.from_numpy(value) for key, value in arrays.items()}


@pytest.mark.parametrize("name, preset, overrides", [
    ("spanet", "paper", dict(image_size=64, n_superpixels=24)),
    ("spanet", "official", dict(image_size=64, n_superpixels=24)),
    ("spanet", "small", {}),
    ("spanet", "paper", dict(image_size=64, n_superpixels=0)),
    ("vit", None, dict(image_size=64)),
    ("hyperiqa", None, dict(image_size=32)),
    ("dbcnn", None, dict(image_size=32)),
    ("tres", None, dict(image_size=32)),
])
def test_every_model_maps_a_batch_to_one_value_per_image(name, preset, overrides):
    torch.manual_seed(0)
    model = create_model(name, preset=preset, **overrides).eval()
    batch = _batch(model, 3)
    with torch.no_grad():
        out = model(batch)
    assert out.shape == (3,) and out.dtype == torch.float32 and torch.isfinite(out).all()
    assert not torch.allclose(out[0], out[1])  # different images, different outputs


def _brightness_data(model, n: int, seed: int = 0) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """n sample images darkened by a random gain, through the model's preprocessing; target 40 + mean grey / 4."""
    rng = np.random.default_rng(seed)
    images = [(sample_image(48, 64, seed=seed * 1000 + i) * rng.uniform(0.25, 1.0)).astype(np.uint8) for i in range(n)]
    arrays = stack([preprocess(image, model.config.preprocess) for image in images])
    targets = torch.tensor([40.0 + image.mean() / 4.0 for image in images], dtype=torch.float32)
    return {key: torch.from_numpy(value) for key, value in arrays.items()}, targets


@pytest.mark.parametrize("name, preset, overrides", [
    ("spanet", "paper", TINY), ("spanet", "official", TINY),
    ("vit", "small", dict(image_size=32, patch_size=16, dim=16, heads=2, depth=1, mlp_dim=32))])
def test_models_learn_a_signal_they_see(name, preset, overrides):
    # 32 training and 16 held-out images whose target is their brightness (std ~5.5 DQI). The model starts
    # at the training mean (target_mean / target_std, as `dqi train` sets them), so its held-out loss
    # starts near the targets' variance; 40 full-batch Adam steps must take it far below: only learning
    # brightness from the pixels can. Measured: variance 30.5, before 33.9 / 32.3 / 39.9, after 4.6 / 5.8 / 7.7.
    torch.manual_seed(0)
    probe = create_model(name, preset=preset, **overrides)
    inputs, targets = _brightness_data(probe, 48)
    train = {key: value[:32] for key, value in inputs.items()}
    val = {key: value[32:] for key, value in inputs.items()}
    mean, std = float(targets[:32].mean()), float(targets[:32].std())
    model = create_model(name, preset=preset, target_mean=mean, target_std=std, **overrides)

    def val_loss() -> float:
        model.eval()
        with torch.no_grad():
            return float(((model(val) - targets[32:]) ** 2).mean())

    before, variance = val_loss(), float(targets[32:].var(unbiased=False))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    for _ in range(40):
        model.train()
        loss = (((model(train) - targets[:32]) / std) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
        optimizer.step()
    after = val_loss()
    assert before > 0.8 * variance  # it did start without the signal
    assert after < 0.4 * variance, (before, after, variance)


def test_a_baseline_fits_a_batch():
    # TReS's ResNet-50 is too slow to train on held-out data here; a few steps on one batch of 4 must still
    # pull its loss down through every parameter. Measured: 4.9 -> 0.14 (standardised units) after 6 steps.
    torch.manual_seed(0)
    model = create_model("tres", image_size=32, dropout=0.0, target_mean=50.0, target_std=5.0).train()
    inputs, targets = _brightness_data(model, 4, seed=1)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(7):
        loss = (((model(inputs) - targets) / 5.0) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
        assert not missing, missing
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0], losses


def test_presets_follow_the_paper_and_the_released_code():
    paper, official, small = PRESETS["paper"], PRESETS["official"], PRESETS["small"]
    assert (paper.preprocess.image_size, paper.patch_size, paper.heads, paper.depth, paper.dim) == (512, 32, 8, 2, 1024)
    assert paper.preprocess.n_superpixels == 500 and paper.head_hidden == 18 and paper.head == "paper"
    assert paper.preprocess.channels == 3 and paper.preprocess.size_bins == 0
    assert paper.mask_padding and paper.branch_norm and paper.preprocess.superpixels_at == "input"
    assert official.depth == 6 and official.sp_depth == 6 and official.preprocess.channels == 6
    assert official.preprocess.native_frame == (1280, 720) and official.preprocess.superpixels_at == "native"
    assert official.head == "official" and not official.mask_padding and not official.branch_norm
    assert small.preprocess.image_size <= 256 and small.dim == 192
    model = create_model("spanet", preset="paper")
    assert model.pixel.pos.shape == (1, 256 + 1, 1024)  # 256 patch tokens + class token
    # tests/models/test_official.py pins every shape of the full official network


@pytest.mark.parametrize("preset, overrides", [("paper", {}), ("official", dict(mask_padding=True))])
def test_padded_segments_do_not_change_the_output(preset, overrides):
    torch.manual_seed(0)
    model = create_model("spanet", preset=preset, **TINY, **overrides).eval()
    batch, changed = _padded_and_changed(model)
    with torch.no_grad():
        base, other = model(batch), model(changed)
        torch.testing.assert_close(base, other, atol=1e-6, rtol=0)
        changed["sp_features"][0, 0] += 1.0  # a real segment does matter
        assert not torch.allclose(base, model(changed), atol=1e-6)


def test_the_released_network_attends_to_its_padding():
    torch.manual_seed(0)
    model = create_model("spanet", preset="official", **TINY).eval()
    assert not model.config.mask_padding
    batch, changed = _padded_and_changed(model)
    with torch.no_grad():
        assert not torch.allclose(model(batch), model(changed), atol=1e-4)
        without_mask = {key: value for key, value in batch.items() if key != "sp_mask"}
        torch.testing.assert_close(model(batch), model({**without_mask, "sp_mask": ~batch["sp_mask"]}))


def _padded_and_changed(model) -> tuple[dict, dict]:
    """A one-image batch whose segments 6.. are padding, and a copy with other values in the padding."""
    batch = _batch(model, 1)
    batch["sp_mask"][0, 6:] = False  # pretend only 6 segments are real
    padded = ~batch["sp_mask"]
    changed = {key: value.clone() for key, value in batch.items()}
    changed["sp_features"][padded] = torch.rand_like(changed["sp_features"][padded]) * 5
    if changed["sp_size"].dtype.is_floating_point:
        changed["sp_size"][padded] = 9.0
        changed["sp_pos"][padded] = 0.5
    else:
        changed["sp_size"][padded] = 1
        changed["sp_pos"][padded] = 3
    return batch, changed


@pytest.mark.parametrize("preset", ["paper", "official"])
def test_position_encoding_off_changes_only_the_encoding(preset):
    torch.manual_seed(0)
    with_pe = create_model("spanet", preset=preset, **TINY).eval()
    without = create_model("spanet", preset=preset, position_encoding=False, **TINY).eval()
    missing, unexpected = without.load_state_dict(with_pe.state_dict(), strict=False)
    assert not missing and unexpected and all(k.startswith("superpixel.") for k in unexpected)
    batch = _batch(with_pe, 2)
    moved = {key: value.clone() for key, value in batch.items()}
    moved["sp_pos"] = moved["sp_pos"].flip(1)
    moved["sp_size"] = moved["sp_size"].flip(1)
    with torch.no_grad():
        assert not torch.allclose(with_pe(batch), with_pe(moved))  # the encoding sees positions
        torch.testing.assert_close(without(batch), without(moved))  # without it, nothing does
        for key in unexpected:  # zero the encoding: then both models are the same function
            with_pe.state_dict()[key].zero_()
        torch.testing.assert_close(with_pe(batch), without(batch), atol=1e-6, rtol=0)


def test_no_superpixels_is_the_vit_baseline():
    torch.manual_seed(0)
    spanet0 = create_model("spanet", preset="paper", image_size=64, n_superpixels=0)
    vit = create_model("vit", image_size=64)
    assert spanet0.superpixel is None and vit.superpixel is None
    vit.load_state_dict(spanet0.state_dict())  # the same architecture
    batch = _batch(vit, 2)
    assert set(batch) == {"pixels"}
    with torch.no_grad():
        torch.testing.assert_close(spanet0(batch), vit(batch))


def test_unknown_names_raise_config_errors_with_close_matches():
    with pytest.raises(ConfigError, match="did you mean spanet"):
        create_model("spanett")
    with pytest.raises(ConfigError, match="did you mean official"):
        create_model("spanet", preset="oficial")
    with pytest.raises(ConfigError, match="did you mean n_superpixels"):
        create_model("spanet", n_superpixel=10)
    with pytest.raises(ConfigError, match="no presets"):
        create_model("tres", preset="paper")
    with pytest.raises(ConfigError, match="multiple"):
        create_model("spanet", image_size=100)  # not a multiple of the 32-px patch


def test_config_round_trip_and_rebuild():
    for model in (create_model("spanet", preset="official", **TINY), create_model("hyperiqa", image_size=64)):
        data = model.config.to_dict()
        assert type(model.config).from_dict(data) == model.config
        assert build_model(model.config.name, data).config == model.config
        with pytest.raises(ConfigError, match="unknown key"):
            type(model.config).from_dict({**data, "depht": 3})


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    model = create_model("spanet", preset="small", **TINY).eval()
    optimizer = torch.optim.Adam(model.parameters())
    model(_batch(model)).sum().backward()
    optimizer.step()
    run = tmp_path / "run"
    save_checkpoint(run / "best.pt", model, epoch=3, optimizer=optimizer.state_dict(), metrics={"srcc": 0.5})
    assert not list(run.glob("*.tmp"))
    loaded, checkpoint = load_model(run)  # a run dir means RUN/best.pt
    assert checkpoint["epoch"] == 3 and checkpoint["metrics"] == {"srcc": 0.5}
    assert checkpoint["model_name"] == "spanet" and checkpoint["config"] == model.config.to_dict()
    assert "state" in checkpoint["optimizer"]
    batch = _batch(model)
    with torch.no_grad():
        torch.testing.assert_close(loaded(batch), model(batch), rtol=0, atol=0)
    assert not loaded.training


def test_bad_checkpoints_raise_data_errors(tmp_path):
    with pytest.raises(DataError, match="best.pt"):
        load_model(tmp_path)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match="corrupt.pt"):
        load_model(corrupt)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(DataError, match="missing model_name"):
        load_model(other)


def test_backbone_weights_load_from_a_local_file(tmp_path):
    import torchvision

    torch.manual_seed(1)
    source = torchvision.models.resnet50(weights=None)
    path = tmp_path / "resnet50.pth"
    torch.save(source.state_dict(), path)
    model = create_model("tres", image_size=64, backbone_weights=path)
    torch.testing.assert_close(model.backbone.conv1.weight, source.conv1.weight)
    torch.testing.assert_close(model.backbone.layer4[2].conv3.weight, source.layer4[2].conv3.weight)
    bad = tmp_path / "bad.pth"
    torch.save({"conv1.weight": torch.zeros(1)}, bad)
    with pytest.raises(ConfigError, match="bad.pth"):
        create_model("hyperiqa", image_size=64, backbone_weights=bad)
    with pytest.raises(ConfigError, match="not found"):
        create_model("dbcnn", image_size=64, backbone_weights=tmp_path / "absent.pth")


def test_superpixel_count_override_reaches_the_model():
    model = create_model("spanet", preset="small", **{**TINY, "n_superpixels": 7})
    batch = _batch(model, 1)
    assert batch["sp_features"].shape == (1, 7, 6)
    assert dataclasses.replace(model.config).preprocess.n_superpixels == 7
    assert np.isfinite(model(batch).detach().numpy()).all()


def _pixel_features(model, images) -> torch.Tensor:
    pixels = torch.from_numpy(stack([preprocess(image, model.config.preprocess) for image in images])["pixels"])
    with torch.no_grad():
        return model.pixel(pixels)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pixel_branch_sees_brightness_and_contrast(seed):
    # The paper's ViT embeds raw patches linearly; a LayerNorm over each raw patch ("layernorm", the old
    # embedding) removes its mean and spread, so brightness and contrast never reach the network.
    image = sample_image(60, 100, seed=seed).astype(np.float64)
    brighter = np.clip(image + 60, 0, 255).astype(np.uint8)
    darker = (image * 0.4).astype(np.uint8)  # darker and less contrast
    other = sample_image(60, 100, seed=seed + 10)
    image = image.astype(np.uint8)
    cosines = {}
    for embedding in ("linear", "layernorm"):
        torch.manual_seed(seed)
        model = create_model("vit", preset="small", patch_embedding=embedding, image_size=64, patch_size=16, dim=32,
                             heads=2, depth=1, mlp_dim=64, contrast=False).eval()  # the RGB patches alone
        features = _pixel_features(model, [image, brighter, darker, other])
        cosines[embedding] = torch.nn.functional.cosine_similarity(features[:1], features[1:]).numpy()
        # Token level, exactly: a gain and offset of the normalised pixels (within the uint8 range, no clipping)
        # leaves the old embedding's tokens unchanged and moves the linear one's by a large fraction.
        pixels = torch.from_numpy(preprocess(image, model.config.preprocess)["pixels"])[None]
        patches = rearrange(pixels, "b c (h p1) (w p2) -> b (h w) (p1 p2 c)", p1=16, p2=16)
        with torch.no_grad():
            base, moved = model.pixel.embed(patches), model.pixel.embed(0.5 * patches + 0.7)
        change = float((moved - base).norm() / base.norm())
        if embedding == "layernorm":
            assert change < 2e-3, change
        else:
            assert change > 0.3, change
    old, new = cosines["layernorm"], cosines["linear"]
    # measured (seeds 0, 1, 2): old 0.95, 0.996, 1.000; new 0.64, 0.66, 0.62 (+60); darker: old 0.84-0.98, new 0.40-0.78
    assert old[0] > 0.94  # the defect: +60 brightness leaves the old features almost where they were
    assert new[0] < 0.75 and new[0] < old[0] - 0.2, (new, old)
    assert new[1] < 0.8 and new[1] < old[1], (new, old)  # darkening moves the new features more


def test_target_scale_gives_dqi_units_and_old_configs_load(tmp_path):
    torch.manual_seed(0)
    plain = create_model("spanet", preset="small", **TINY).eval()
    scaled = create_model("spanet", preset="small", target_mean=80.0, target_std=12.5, **TINY).eval()
    scaled.load_state_dict(plain.state_dict())
    batch = _batch(plain)
    with torch.no_grad():
        torch.testing.assert_close(scaled(batch), plain(batch) * 12.5 + 80.0)
    for name in ("hyperiqa", "dbcnn", "tres"):
        torch.manual_seed(0)
        base = create_model(name, image_size=32).eval()
        shifted = create_model(name, image_size=32, target_mean=-3.0, target_std=2.0).eval()
        shifted.load_state_dict(base.state_dict())
        small = _batch(base)
        with torch.no_grad():
            torch.testing.assert_close(shifted(small), base(small) * 2.0 - 3.0)
    with pytest.raises(ConfigError, match="target_std"):
        create_model("vit", target_std=0.0)
    with pytest.raises(ConfigError, match="target_mean"):
        create_model("tres", target_mean=float("nan"))
    # A checkpoint written before these fields (and patch_embedding) existed: mean 0, std 1, the old
    # per-patch LayerNorm embedding whose weights it holds.
    torch.manual_seed(0)
    legacy = create_model("spanet", preset="small", patch_embedding="layernorm", **TINY).eval()
    save_checkpoint(tmp_path / "old.pt", legacy)
    checkpoint = torch.load(tmp_path / "old.pt", weights_only=True)
    for key in ("target_mean", "target_std", "patch_embedding"):
        del checkpoint["config"][key]
    torch.save(checkpoint, tmp_path / "old.pt")
    loaded, _ = load_model(tmp_path / "old.pt")
    assert (loaded.config.target_mean, loaded.config.target_std, loaded.config.patch_embedding) == (
        0.0, 1.0, "layernorm")
    with torch.no_grad():
        torch.testing.assert_close(loaded(batch), legacy(batch), rtol=0, atol=0)
