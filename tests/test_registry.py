"""`dqi.registry`: every predictor once, agreeing with the code that builds and fits it; torch-free."""

from __future__ import annotations

import subprocess
import sys

import pytest

from dqi.errors import ConfigError
from dqi.registry import (
    FAMILIES,
    INPUTS,
    checkpoint_runner,
    get_predictor,
    list_predictors,
    predictor_help,
    score_label,
    target_info,
    trainable_predictors,
)


def test_the_networks_are_the_models_of_create_model():
    from dqi.models import _MODELS, MODEL_NAMES

    assert list_predictors(family="network") == MODEL_NAMES == tuple(_MODELS)


def test_the_closed_forms_are_those_linear_fits():
    from dqi.inference.linear import CLOSED_FORM

    assert list_predictors(family="closed-form") == tuple(CLOSED_FORM)
    for name, features in CLOSED_FORM.items():  # what the registry says a closed form reads, its features need
        from dqi.inference.features import needs_detections

        assert get_predictor(name).reads("detections") == needs_detections(features), name
        assert get_predictor(name).reads("image") == bool({"saliency_term", "object_term_all"} & set(features)), name


def test_every_predictor_is_of_one_family_and_only_the_oracle_needs_ground_truth():
    names = list_predictors()
    assert sorted(names) == sorted(n for family in FAMILIES for n in list_predictors(family=family))
    assert len(set(names)) == len(names)
    assert list_predictors(family="oracle") == ("oracle",)
    assert [n for n in names if get_predictor(n).needs_ground_truth] == ["oracle"]
    assert trainable_predictors() == tuple(n for n in names if n != "oracle")
    assert all(get_predictor(n).target == "dqi" for n in names)  # what `dqi train` fits without --target


def test_spanet_presets_are_the_models_presets():
    from dqi.models.spanet import PRESETS

    for name in ("spanet", "vit", "hybrid"):
        info = get_predictor(name)
        assert info.presets == tuple(PRESETS) and info.default_preset == "paper", name
    assert all(not get_predictor(n).presets for n in ("hyperiqa", "dbcnn", "tres", *list_predictors("closed-form")))


def test_fits_and_exports_by_family():
    for name in list_predictors(family="network"):
        info = get_predictor(name)
        assert info.needs_torch and info.exported == ("onnx",) and "gradient" in info.fitted
    for name in list_predictors(family="closed-form"):
        info = get_predictor(name)
        assert not info.needs_torch and info.fitted == "least squares" and info.exported == ("linear.json", "onnx")


def test_filter_by_input():
    assert set(list_predictors(inputs="detections")) == {"hybrid", "online-dqi", "confidence", "detection-summary"}
    assert list_predictors(family="closed-form", inputs="image") == ("saliency", "online-dqi")
    assert list_predictors(inputs="ground-truth") == ("oracle",)
    assert set(INPUTS) == {i for n in list_predictors() for i in get_predictor(n).inputs}
    with pytest.raises(ConfigError, match="unknown predictor family 'networks'"):
        list_predictors(family="networks")


def test_unknown_names_suggest_close_matches_and_list_every_kind():
    with pytest.raises(ConfigError, match="did you mean spanet") as raised:
        get_predictor("spanett")
    for name in list_predictors():  # networks, closed forms and the oracle
        assert name in str(raised.value)
    with pytest.raises(ConfigError, match="did you mean online-dqi"):
        get_predictor("online_dqi")


def test_create_model_reads_the_registry():
    from dqi.models import create_model

    with pytest.raises(ConfigError, match="did you mean hyperiqa") as raised:
        create_model("hyperiq")
    assert "detection-summary" in str(raised.value)  # the closed forms are named too
    with pytest.raises(ConfigError, match="'saliency' is not a network but a closed-form predictor"):
        create_model("saliency")


def test_train_config_takes_what_train_fits():
    from dqi.training.config import TrainConfig

    assert TrainConfig(model="confidence").model == "confidence"
    with pytest.raises(ConfigError, match="did you mean tres"):
        TrainConfig(model="tress")
    with pytest.raises(ConfigError, match="no model to train"):
        TrainConfig(model="oracle")


def test_train_help_lists_every_predictor_it_fits():
    from dqi.cli import command_parser

    text = command_parser("train").format_help()
    for name in trainable_predictors():
        assert f"\n  {name} " in text and name in predictor_help()
    assert "oracle" not in predictor_help()
    action = next(a for a in command_parser("train")._actions if a.dest == "model")
    assert tuple(action.choices) == trainable_predictors()


def test_targets_name_the_score():
    assert score_label("dqi") == "predicted DQI" and score_label("f1") == "predicted F1"
    assert target_info("f1").high == 1.0 and target_info("dqi").high is None
    assert score_label("my_column") == "predicted my_column"  # a label column the registry does not know


def test_the_checkpoint_runner_is_the_models_and_the_registry_imports_no_torch():
    from dqi.models.checkpoint import CheckpointNetwork

    assert checkpoint_runner() is CheckpointNetwork
    code = ("import sys\n"
            "import dqi.registry as registry\n"
            "registry.get_predictor('spanet'); registry.list_predictors(inputs='image'); registry.predictor_help()\n"
            "heavy = [m for m in ('torch', 'dqi.models', 'dqi.training', 'dqi.inference') if m in sys.modules]\n"
            "assert not heavy, heavy\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
