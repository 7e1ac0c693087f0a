"""TrainConfig loading: unknown keys and ill-typed values get one ConfigError naming the key, the file and the type."""

from __future__ import annotations

import pytest
import yaml

from dqi.cli import main
from dqi.errors import ConfigError
from dqi.training.config import TrainConfig, read_config_file

CASES = [  # (YAML line, fragment of the message after "FILE: "); null: the recipe's value
    ('epochs: "three"', "epochs must be an integer (or null), got the string 'three'"),
    ('seed: "0"', "seed must be an integer, got the string '0' (write it without quotes)"),
    ("epochs: 2.5", "epochs must be an integer (or null), got 2.5 (float)"),
    ("epochs: true", "epochs must be an integer (or null), got True (bool)"),
    ('lr: "fast"', "lr must be a number (or null), got the string 'fast'"),
    ("lr: 2e-5", "lr must be a number (or null), got the string '2e-5' (YAML reads 2e-5 as text; write 2.0e-05)"),
    ('lr: "0.001"', "lr must be a number (or null), got the string '0.001' (write it without quotes)"),
    ("lr: false", "lr must be a number (or null), got False (bool)"),
    ('lds: "false"', "lds must be true or false, got the string 'false' (write it without quotes)"),
    ("lds: 0", "lds must be true or false, got 0 (int)"),
    ("amp: null", "amp must be true or false, got None (NoneType)"),
    ("position_encoding: off_please", "position_encoding must be true or false (or null), got the string"),
    ("n_superpixels: 12.0", "n_superpixels must be an integer (or null), got 12.0 (float)"),
    ("preset: 3", "preset must be a string (or null), got 3 (int)"),
    ("overrides: [1, 2]", "overrides must be a mapping, got [1, 2] (list)"),
    ("learning_rate: 0.1", "unknown key 'learning_rate'"),
]


@pytest.mark.parametrize("line, message", CASES, ids=[line for line, _ in CASES])
def test_ill_typed_yaml_values_name_key_file_and_type(tmp_path, line, message):
    path = tmp_path / "train.yaml"
    path.write_text(f"{line}\n" if line.startswith("epochs:") else f"epochs: 1\n{line}\n")  # a key once
    with pytest.raises(ConfigError) as error:
        read_config_file(path)
    assert message in str(error.value) and str(path) in str(error.value), str(error.value)
    with pytest.raises(ConfigError, match="train.yaml"):
        TrainConfig.from_yaml(path)


def test_good_values_load_and_integers_become_floats(tmp_path):
    path = tmp_path / "train.yaml"
    path.write_text("epochs: 3\nlr: 1\nlr_min: 0\nhuber_delta: 20\nlds: true\npreset: null\nn_superpixels: 12\n"
                    "position_encoding: false\nval_fraction: 0.25\ntest_fraction: 0\noverrides: {dim: 64}\n")
    config = TrainConfig.from_yaml(path)
    assert (config.epochs, config.lds, config.preset, config.n_superpixels, config.position_encoding) == (
        3, True, None, 12, False)
    for key, value in (("lr", 1.0), ("lr_min", 0.0), ("huber_delta", 20.0), ("test_fraction", 0.0)):
        assert getattr(config, key) == value and type(getattr(config, key)) is float, key
    assert config.overrides == {"dim": 64}
    assert yaml.safe_load(yaml.safe_dump(config.to_dict()))["lr"] == 1.0  # what a run folder's config.yaml holds


def test_null_takes_the_recipes_value(tmp_path):
    path = tmp_path / "train.yaml"
    path.write_text("recipe: fast\nepochs: null\nlr: null\n")
    config = TrainConfig.from_yaml(path)
    assert (config.epochs, config.lr) == (6, 1e-3)


def test_python_callers_get_the_same_checks():
    with pytest.raises(ConfigError, match="train config: lds must be true or false, got the string 'false'"):
        TrainConfig(lds="false")
    with pytest.raises(ConfigError, match="train config: workers must be an integer"):
        TrainConfig(workers=1.5)
    assert type(TrainConfig(grad_clip=100).grad_clip) is float


def test_split_fractions_are_checked():
    with pytest.raises(ConfigError, match="val_fraction \\+ test_fraction must be < 1"):
        TrainConfig(val_fraction=0.5, test_fraction=0.5)
    with pytest.raises(ConfigError, match="test_fraction must be in"):
        TrainConfig(test_fraction=-0.1)
    assert (TrainConfig().val_fraction, TrainConfig().test_fraction) == (0.2, 0.2)


def test_the_split_follows_the_settings():
    ids = [f"{i:04d}" for i in range(400)]
    default, two_way = TrainConfig().split(ids), TrainConfig(test_fraction=0.0, split_seed=3).split(ids)
    assert sorted(default.train + default.val + default.test) == ids and not two_way.test
    assert 200 < len(default.train) < 280 and 280 < len(two_way.train) < 360
    assert TrainConfig(split_seed=3).split(ids).train != default.train  # the seed moves frames between parts


def test_the_command_prints_one_line_and_exits_2(tmp_path, capsys):
    path = tmp_path / "train.yaml"
    path.write_text('epochs: 1\nlds: "false"\n')
    out = tmp_path / "run"
    assert main(["train", "--labels", str(tmp_path / "labels.parquet"), "--out", str(out), "--config", str(path)]) == 2
    error = capsys.readouterr().err
    assert f"{path}: lds must be true or false, got the string 'false'" in error
    assert "Traceback" not in error and len(error.strip().splitlines()) == 1 and not out.exists()


def test_changes_from_names_what_would_change_the_result():
    config = TrainConfig(labels="a.parquet", epochs=3, lr=1e-3, device="cpu", flip=False)
    saved = config.to_dict()
    assert config.changes_from(saved) == {}
    moved = {**saved, "labels": "elsewhere/a.parquet", "out": "other", "device": "cuda", "workers": 7}
    assert config.changes_from(moved) == {}  # where things are and what runs them do not change the result
    assert config.changes_from({**saved, "lr": 5e-4, "epochs": 4}) == {"lr": (5e-4, 1e-3), "epochs": (4, 3)}
    older = {key: value for key, value in saved.items() if key not in ("flip", "optimizer")}
    assert config.changes_from(older) == {}  # written before the fields existed: what that run did
    assert TrainConfig(labels="a.parquet", epochs=3, lr=1e-3, flip=True).changes_from(older) == {"flip": (False, True)}
