"""The training recipes (`--recipe paper|authors|fast`): their settings, flips, weight decay, warm-up, best by loss."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pandas as pd
import pytest
import torch
import yaml

from dqi.errors import ConfigError
from dqi.inference.preprocess import PreprocessConfig
from dqi.training import data as dqi_data
from dqi.training.config import RECIPE_FIELDS, TrainConfig
from dqi.training.train import Trainer, add_training_arguments, config_from_args, train
from tests.helpers import tiny_config, write_toy_labels

# What docs/spanet.md's recipe table says each recipe sets.
DOCUMENTED = {
    "paper": {"epochs": 50, "batch_size": 16, "lr": 2e-5, "lr_min": 1e-6, "grad_clip": 1.0, "optimizer": "adam",
              "weight_decay": 0.0, "warmup_epochs": 0.0, "flip": False, "best_by": "val_srcc"},
    "authors": {"epochs": 50, "batch_size": 16, "lr": 2e-5, "lr_min": 1e-6, "grad_clip": 100.0, "optimizer": "adam",
                "weight_decay": 5e-4, "warmup_epochs": 0.0, "flip": True, "best_by": "val_loss"},
    "fast": {"epochs": 6, "batch_size": 16, "lr": 1e-3, "lr_min": 1e-5, "grad_clip": 1.0, "optimizer": "adamw",
             "weight_decay": 0.05, "warmup_epochs": 1.0, "flip": True, "best_by": "val_srcc"},
}
DOCUMENTED_MODEL = {"paper": {}, "authors": {"embedding_dropout": 0.1, "head_dropout": 0.2}, "fast": {}}


@pytest.fixture(scope="module")
def toy_labels(tmp_path_factory):
    return write_toy_labels(tmp_path_factory.mktemp("toy"), n=40)


def _recipe_free(**changes) -> dict:
    """tiny_config's values without the fields a recipe sets, so that the recipe's show."""
    config = tiny_config("labels.parquet", "out").to_dict()
    return {**{key: value for key, value in config.items() if key not in RECIPE_FIELDS}, **changes}


@pytest.mark.parametrize("name", list(DOCUMENTED))
def test_each_recipe_gives_its_documented_settings(name):
    config = TrainConfig(labels="l.parquet", out="o", recipe=name)
    assert {key: getattr(config, key) for key in RECIPE_FIELDS} == DOCUMENTED[name]
    assert config.recipe == name
    assert config.model_overrides() == DOCUMENTED_MODEL[name]
    assert TrainConfig(labels="l", out="o", recipe=name, model="hyperiqa").model_overrides() == {}  # not SPA-NET's
    assert TrainConfig() == TrainConfig(recipe="paper")  # paper is the default


def test_the_docs_table_lists_what_the_recipes_set():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "docs" / "spanet.md").read_text()
    rows = {}
    for line in text.splitlines():
        cells = [cell.strip().strip("`") for cell in line.strip().strip("|").split("|")]
        if cells and cells[0] in RECIPE_FIELDS:
            rows[cells[0]] = cells[1:4]
    assert set(rows) == set(RECIPE_FIELDS)
    for column, name in enumerate(DOCUMENTED):
        for key, value in DOCUMENTED[name].items():
            shown = rows[key][column].split(" ")[0]
            assert yaml.safe_load(shown.replace("e-", ".0e-") if "e-" in shown and "." not in shown else shown) \
                == value, (name, key, rows[key][column])


def test_given_values_win_over_the_recipe_from_python_yaml_and_flags(tmp_path):
    config = TrainConfig(labels="l", out="o", recipe="fast", lr=3e-4, flip=False, overrides={"head_dropout": 0.0})
    assert (config.lr, config.flip, config.optimizer, config.epochs) == (3e-4, False, "adamw", 6)
    authors = TrainConfig(labels="l", out="o", recipe="authors", overrides={"head_dropout": 0.0})
    assert authors.model_overrides() == {"embedding_dropout": 0.1, "head_dropout": 0.0}
    path = tmp_path / "train.yaml"
    path.write_text("recipe: authors\nepochs: 3\nweight_decay: 0.001\n")
    from_file = TrainConfig.from_yaml(path)
    assert (from_file.epochs, from_file.weight_decay, from_file.grad_clip, from_file.best_by) == (3, 1e-3, 100.0,
                                                                                                  "val_loss")
    parser = argparse.ArgumentParser()
    add_training_arguments(parser)
    args = parser.parse_args(["--labels", "l", "--recipe", "fast", "--lr", "1e-4", "--no-flip", "--best-by",
                              "val_loss"])
    args.out = "o"
    flags = config_from_args(args)
    assert (flags.recipe, flags.lr, flags.flip, flags.best_by, flags.warmup_epochs) == ("fast", 1e-4, False,
                                                                                        "val_loss", 1.0)
    args = parser.parse_args(["--labels", "l", "--config", str(path), "--epochs", "2"])
    args.out = "o"
    assert (config_from_args(args).recipe, config_from_args(args).epochs) == ("authors", 2)  # the flag wins


def test_bad_recipe_values_are_config_errors():
    with pytest.raises(ConfigError, match="unknown recipe 'fats'.*did you mean fast"):
        TrainConfig(recipe="fats")
    with pytest.raises(ConfigError, match="optimizer must be one of adam, adamw"):
        TrainConfig(optimizer="sgd")
    with pytest.raises(ConfigError, match="best_by must be one of"):
        TrainConfig(best_by="srcc")
    with pytest.raises(ConfigError, match="weight_decay must be >= 0"):
        TrainConfig(weight_decay=-1.0)


def test_the_recipe_is_recorded_in_config_checkpoint_and_summary(toy_labels, tmp_path):
    run = train(TrainConfig(**_recipe_free(labels=str(toy_labels), out=str(tmp_path / "run"), recipe="fast",
                                           epochs=1, batch_size=4)))
    saved = yaml.safe_load((run / "config.yaml").read_text())["train"]
    assert saved["recipe"] == "fast" and saved["optimizer"] == "adamw" and saved["lr"] == 1e-3
    assert torch.load(run / "last.pt", weights_only=True)["train_config"]["recipe"] == "fast"
    assert json.loads((run / "summary.json").read_text())["recipe"] == "fast"
    # a rerun with another recipe is another run, not a resume of this one
    with pytest.raises(ConfigError, match="recipe 'fast' -> 'paper'"):
        train(TrainConfig(**{**saved, "recipe": "paper", **{key: None for key in RECIPE_FIELDS}, "resume": True,
                             "epochs": 1, "batch_size": 4}))


def test_weight_decay_and_the_optimizer_reach_torch(toy_labels, tmp_path):
    with Trainer(tiny_config(toy_labels, tmp_path / "authors", recipe="authors", weight_decay=None)) as trainer:
        assert type(trainer.optimizer) is torch.optim.Adam
        assert [group["weight_decay"] for group in trainer.optimizer.param_groups] == [5e-4]
        assert trainer.model.config.embedding_dropout == 0.1 and trainer.model.config.head_p == 0.2
    with Trainer(tiny_config(toy_labels, tmp_path / "fast", recipe="fast", optimizer=None,
                             weight_decay=None)) as trainer:
        assert type(trainer.optimizer) is torch.optim.AdamW
        decayed, kept = trainer.optimizer.param_groups
        assert (decayed["weight_decay"], kept["weight_decay"]) == (0.05, 0.0)
        names = {id(param): name for name, param in trainer.model.named_parameters()}
        decayed_names = {names[id(p)] for p in decayed["params"]}
        assert {"pixel.embed.0.weight", "head.0.weight", "superpixel.embed.weight"} <= decayed_names  # small's stem
        kept_names = {names[id(p)] for p in kept["params"]}
        assert {"pixel.embed.1.weight", "pixel.embed.12.bias", "pixel.cls", "pixel.pos",
                "pixel.transformer.norm.weight"} <= kept_names  # BatchNorm, bias, tokens, LayerNorm
        assert len(decayed["params"]) + len(kept["params"]) == len(names)


def test_warmup_rises_then_the_cosine_falls(toy_labels, tmp_path):
    config = tiny_config(toy_labels, tmp_path / "warm", epochs=3, lr=1e-3, lr_min=1e-5, warmup_epochs=1.0)
    with Trainer(config) as trainer:
        assert (trainer.steps_per_epoch, trainer.warmup_steps) == (5, 5)  # 19 train frames, batch 4
        rates = []
        for _ in range(trainer.total_steps):
            rates.append(trainer.optimizer.param_groups[0]["lr"])
            trainer.optimizer.step()
            trainer.scheduler.step()
    assert rates[:5] == pytest.approx([1e-3 * k / 6 for k in range(1, 6)])
    assert rates[5] == pytest.approx(1e-3) and rates[-1] == pytest.approx(1e-5)
    assert all(a < b for a, b in zip(rates[:6], rates[1:6])) and all(a > b for a, b in zip(rates[5:], rates[6:]))


def _halves(height: int = 48, width: int = 64) -> np.ndarray:
    """Left half red, right half blue, with some texture so SLIC has something to do (RGB)."""
    rng = np.random.default_rng(0)
    image = np.zeros((height, width, 3), np.int16)
    image[:, : width // 2] = (200, 30, 30)
    image[:, width // 2:] = (30, 30, 200)
    image[: height // 3, : width // 4] = (230, 90, 60)  # a patch that breaks the left-right symmetry
    return np.clip(image + rng.integers(-10, 11, image.shape), 0, 255).astype(np.uint8)


def _red_centroid_x(item) -> float:
    """Size-weighted mean x (0..1) of the segments whose mean colour is red."""
    features, size, pos = item["sp_features"].numpy(), item["sp_size"].numpy(), item["sp_pos"].numpy()
    red = item["sp_mask"].numpy() & (features[:, 0] > features[:, 2])
    return float((size[red] * pos[red, 0]).sum() / size[red].sum())


def test_flip_mirrors_the_image_and_its_superpixels_together(tmp_path):
    import cv2

    cv2.imwrite(str(tmp_path / "a.png"), _halves()[..., ::-1])
    labels = pd.DataFrame({"frame_id": ["a"], "image_path": [str(tmp_path / "a.png")], "dqi": [50.0]})
    config = PreprocessConfig(image_size=32, n_superpixels=16)
    dataset = dqi_data.DQIDataset(labels, config)
    plain, flipped = dataset[0], dataset[(0, True)]
    assert torch.equal(dataset[(0, False)]["pixels"], plain["pixels"])
    # a bilinear resize commutes with a mirror, to float rounding
    torch.testing.assert_close(flipped["pixels"], plain["pixels"].flip(-1), atol=2e-2, rtol=0)
    assert not torch.allclose(flipped["pixels"], plain["pixels"], atol=0.5)
    # the superpixels were computed on the mirrored frame: red, on the left, is on the right
    assert _red_centroid_x(plain) < 0.35 and _red_centroid_x(flipped) > 0.65
    assert _red_centroid_x(flipped) == pytest.approx(1.0 - _red_centroid_x(plain), abs=0.03)
    # the native-frame integer columns of the release's encoding are mirrored as well
    native = dqi_data.DQIDataset(labels, PreprocessConfig(image_size=32, n_superpixels=16, superpixels_at="native",
                                                          native_frame=(64, 48)))
    a, b = native[0], native[(0, True)]
    assert _red_centroid_x(b) == pytest.approx(63.0 - _red_centroid_x(a), abs=2.0)


def test_flip_sampler_flips_half_the_frames_the_same_way_every_time():
    sampler = torch.utils.data.DistributedSampler(range(200), num_replicas=1, rank=0, shuffle=True, seed=3)
    flips = dqi_data.FlipSampler(sampler, seed=3)
    flips.set_epoch(4)
    first = list(flips)
    assert [index for index, _ in first] == list(sampler) and len(flips) == 200
    assert 70 < sum(flip for _, flip in first) < 130
    assert list(flips) == first  # drawn from (seed, epoch) alone: a resumed run flips the same frames
    flips.set_epoch(5)
    assert [flip for _, flip in flips] != [flip for _, flip in first]


def test_a_run_with_flip_uses_the_flip_sampler(toy_labels, tmp_path):
    with Trainer(tiny_config(toy_labels, tmp_path / "flip", flip=True)) as trainer:
        assert isinstance(trainer.train_sampler, dqi_data.FlipSampler)
        batch = next(iter(trainer.train_loader))
        assert batch["pixels"].shape[0] == 4
    with Trainer(tiny_config(toy_labels, tmp_path / "plain")) as trainer:
        assert not isinstance(trainer.train_sampler, dqi_data.FlipSampler)


def test_best_by_validation_loss_keeps_the_epoch_of_the_lowest_loss(toy_labels, tmp_path):
    run = train(tiny_config(toy_labels, tmp_path / "by_loss", epochs=5, best_by="val_loss"))
    history = pd.read_csv(run / "metrics.csv")
    lowest = int(history.loc[history["val_loss"].idxmin(), "epoch"])
    assert torch.load(run / "best.pt", weights_only=True)["epoch"] == lowest
    summary = json.loads((run / "summary.json").read_text())
    assert summary["best_epoch"] == lowest and summary["best_by"] == "val_loss"
    # val_loss is the mean absolute error of the validation frames, in DQI units, as the release's
    best = torch.load(run / "best.pt", weights_only=True)
    assert best["val_metrics"]["loss"] == pytest.approx(history["val_loss"].min())
    assert best["best_val_loss"] == pytest.approx(history["val_loss"].min())
