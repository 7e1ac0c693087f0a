"""The `official` preset is the authors' released network (CeZh/Camera_Perception_Quality at 22a6e61).

The expected shapes below are written from the release's definitions (core/models/vit_backbone.py,
core/models/mlp_regressor.py, configs/*/super_vit_linear.yaml), in our module names; the
parameter counts are those of the release's `Perceptual_Quality_Estimation` built from its three
configs, counted with the release's code (they differ only in the native frame of the size/x/y tables).
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from dqi.errors import ConfigError, DataError
from dqi.models import PRESETS, create_model
from dqi.models.checkpoint import load_model, save_checkpoint
from tests.models.test_models import TINY, _batch

# The release's parameter counts: BDD100K 1280x720 (its default config; the 33.7 M), KITTI, nuScenes,
# and its ViT baseline (configs/*/vit_linear.yaml: 3 channels, no superpixel branch).
RELEASE_COUNTS = {(1280, 720): 33_683_225, (1242, 375): 33_226_992, (1600, 900): 34_202_125}
RELEASE_VIT_COUNT = 29_145_089


def _block_shapes(prefix: str, dim: int, inner: int, mlp: int) -> dict[str, tuple[int, ...]]:
    """One pre-norm block: LN, qkv without bias (dim -> 3 x 512), out (512 -> dim), LN, MLP dim -> mlp -> dim."""
    return {f"{prefix}.norm1.weight": (dim,), f"{prefix}.norm1.bias": (dim,),
            f"{prefix}.attn.qkv.weight": (3 * inner, dim),
            f"{prefix}.attn.out.weight": (dim, inner), f"{prefix}.attn.out.bias": (dim,),
            f"{prefix}.norm2.weight": (dim,), f"{prefix}.norm2.bias": (dim,),
            f"{prefix}.mlp.0.weight": (mlp, dim), f"{prefix}.mlp.0.bias": (mlp,),
            f"{prefix}.mlp.3.weight": (dim, mlp), f"{prefix}.mlp.3.bias": (dim,)}


def release_shapes(width: int, height: int, superpixels: bool = True) -> dict[str, tuple[int, ...]]:
    """Every parameter of the released network at 512 px, 32-px patches, 500 segments, native frame W x H."""
    channels = 6 if superpixels else 3
    shapes = {"pixel.cls": (1, 1, 1024), "pixel.pos": (1, 16 * 16 + 1, 1024),
              "pixel.embed.weight": (1024, 32 * 32 * channels), "pixel.embed.bias": (1024,)}
    for i in range(6):  # 6 layers, 1024-d, 8 heads of 64 (attention width 512), MLP 1024, no final LayerNorm
        shapes.update(_block_shapes(f"pixel.transformer.blocks.{i}", 1024, 512, 1024))
    out = 18 if superpixels else 1
    shapes.update({"pixel_head.1.weight": (512, 1024), "pixel_head.1.bias": (512,),
                   "pixel_head.4.weight": (out, 512), "pixel_head.4.bias": (out,)})
    if not superpixels:
        return shapes
    shapes.update({
        "superpixel.size_table.weight": (width * height, 1),  # one scalar per native pixel count
        "superpixel.x_table.weight": (width, 1), "superpixel.y_table.weight": (height, 1),
        "superpixel.embed.0.weight": (18, 6 + 3), "superpixel.embed.0.bias": (18,),
        "superpixel.embed.2.weight": (18, 18), "superpixel.embed.2.bias": (18,),
        "superpixel.index": (1, 500 + 1, 18), "superpixel.cls": (1, 1, 18),
        "head.0.weight": (36, 36), "head.0.bias": (36,), "head.3.weight": (1, 36), "head.3.bias": (1,)})
    for i in range(6):  # width 18, 8 heads of 64 (512), MLP 1024
        shapes.update(_block_shapes(f"superpixel.transformer.blocks.{i}", 18, 512, 1024))
    return shapes


def _shapes(model) -> dict[str, tuple[int, ...]]:
    return {name: tuple(p.shape) for name, p in model.named_parameters()}


@pytest.mark.parametrize("frame", list(RELEASE_COUNTS))
def test_official_has_the_releases_shapes_and_parameter_count(frame):
    overrides = {} if frame == (1280, 720) else {"native_frame": frame}
    with torch.device("meta"):  # shapes only: no 33 M-parameter allocation
        model = create_model("spanet", preset="official", **overrides)
    assert _shapes(model) == release_shapes(*frame)
    count = sum(p.numel() for p in model.parameters())
    assert count == RELEASE_COUNTS[frame] == sum(torch.Size(s).numel() for s in release_shapes(*frame).values())
    if frame == (1280, 720):  # the preset as it stands
        assert round(count / 1e6, 1) == 33.7


def test_official_vit_baseline_is_the_releases_vit():
    with torch.device("meta"):
        model = create_model("vit", preset="official")
    assert _shapes(model) == release_shapes(0, 0, superpixels=False)
    assert sum(p.numel() for p in model.parameters()) == RELEASE_VIT_COUNT


def test_official_layers_dropout_and_no_branch_norm():
    with torch.device("meta"):
        model = create_model("spanet", preset="official")
    for branch in (model.pixel, model.superpixel):
        assert isinstance(branch.transformer.norm, torch.nn.Identity)  # the raw class tokens
    dropouts = {name: m.p for name, m in model.named_modules() if isinstance(m, torch.nn.Dropout) and m.p > 0}
    assert dropouts == {"pixel.drop": 0.1, "superpixel.embed.1": 0.1, "superpixel.drop": 0.1,
                        "pixel_head.0": 0.2, "pixel_head.2": 0.2, "head.1": 0.2}
    kinds = [type(m).__name__ for m in model.pixel_head] + ["|"] + [type(m).__name__ for m in model.head]
    assert kinds == ["Dropout", "Linear", "Dropout", "GELU", "Linear", "|", "Linear", "Dropout", "GELU", "Linear"]


def test_official_tables_are_indexed_by_native_pixel_count_and_coordinates():
    torch.manual_seed(0)
    model = create_model("spanet", preset="official", native_frame=(100, 60), **TINY).eval()
    batch = _batch(model, 1)  # 100 x 60 frames segmented natively: sp_size is a pixel count, sp_pos a pixel
    real = batch["sp_mask"][0]
    assert int(batch["sp_size"][0, real].sum()) == 100 * 60
    used_size, used_x = int(batch["sp_size"][0, 0]), int(batch["sp_pos"][0, 0, 0])
    unused_size = sorted(set(range(100 * 60)) - set(batch["sp_size"][0].tolist()))[0]
    unused_x = sorted(set(range(100)) - set(batch["sp_pos"][0, :, 0].tolist()))[0]
    superpixel = model.superpixel
    with torch.no_grad():
        base = model(batch)
        for table, unused, used in ((superpixel.size_table, unused_size, used_size),
                                    (superpixel.x_table, unused_x, used_x)):
            table.weight[unused] += 5.0  # an entry no segment looks up: no change
            torch.testing.assert_close(model(batch), base, atol=0, rtol=0)
            saved = table.weight[used].clone()
            table.weight[used] += 5.0  # the entry of segment 0: a change
            assert not torch.allclose(model(batch), base, atol=1e-5)
            table.weight[used] = saved


def test_old_paper_and_small_checkpoints_still_load(tmp_path):
    # A checkpoint of `paper`/`small` saved before the released network's fields existed: its config
    # lacks them, and means what their defaults do.
    new_model = {"attention_dim", "sp_attention_dim", "sp_embedding", "mask_padding", "branch_norm",
                 "embedding_dropout", "head_dropout"}
    new_preprocess = {"superpixels_at", "superpixel_max_side", "native_frame"}
    for preset in ("paper", "small"):
        torch.manual_seed(0)
        model = create_model("spanet", preset=preset, **TINY).eval()
        path = save_checkpoint(tmp_path / f"{preset}.pt", model)
        checkpoint = torch.load(path, weights_only=True)
        config = checkpoint["config"]
        assert new_model <= set(config) and new_preprocess <= set(config["preprocess"])
        for key in new_model:
            del config[key]
        for key in new_preprocess:
            del config["preprocess"][key]
        torch.save(checkpoint, path)
        loaded, _ = load_model(path)
        assert loaded.config == model.config
        batch = _batch(model)
        with torch.no_grad():
            torch.testing.assert_close(loaded(batch), model(batch), rtol=0, atol=0)


def test_former_official_checkpoints_fail_with_one_clear_error(tmp_path):
    torch.manual_seed(0)
    model = create_model("spanet", preset="paper", **TINY)
    path = save_checkpoint(tmp_path / "old_official.pt", model)
    checkpoint = torch.load(path, weights_only=True)
    config = checkpoint["config"]  # what the former `official` preset saved: head "official", no new fields
    config.update(preset="official", head="official")
    del config["sp_embedding"]
    torch.save(checkpoint, path)
    with pytest.raises(DataError, match="former `official` preset") as error:
        load_model(path)
    assert "old_official.pt" in str(error.value)


def test_official_options_are_checked():
    with pytest.raises(ConfigError, match="native_frame"):
        create_model("spanet", preset="official", native_frame=(0, 0))
    with pytest.raises(ConfigError, match="native_frame"):
        create_model("spanet", preset="paper", native_frame=(1242, 375))
    with pytest.raises(ConfigError, match="attention width"):
        create_model("spanet", preset="official", sp_attention_dim=100)
    with pytest.raises(ConfigError, match="head_dropout"):
        create_model("spanet", preset="official", head_dropout=1.0)
    # without superpixels the tables and their frame go too
    assert create_model("spanet", preset="official", n_superpixels=0, **{
        k: v for k, v in TINY.items() if k != "n_superpixels"}).config.preprocess.native_frame == (0, 0)
    assert dataclasses.replace(PRESETS["official"]).preprocess.superpixel_max_side == 1280
