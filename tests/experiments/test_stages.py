"""dqi.experiments.stages: the one stage runner (skip, marker, commands.txt, timings) and `dqi train` lines."""

from __future__ import annotations

import dataclasses
import shlex

import pandas as pd
import pytest

from dqi.cli import command_parser
from dqi.errors import DQIError
from dqi.experiments.stages import Stages, merged_timings, train_options


def test_a_stage_with_its_output_is_skipped_and_one_without_is_an_error(tmp_path, capsys):
    stages = Stages(tmp_path, "test", "the test")
    marker = tmp_path / "done.txt"
    calls = []
    for _ in range(2):  # the second run finds the marker: a killed run picks up after it
        stages.run("make", marker.is_file, lambda: (calls.append(1), marker.write_text("x")))
    assert len(calls) == 1 and stages.ran[0][0] == "make"
    assert [status for _, _, status in stages.timings] == ["ran", "done before"]
    assert "[test] make: done before, skipped" in capsys.readouterr().out
    with pytest.raises(DQIError, match="'broken' did not finish its output\nFinished steps are kept.*run the test"):
        stages.run("broken", lambda: False, lambda: None)
    assert not (tmp_path / "commands.txt").exists()  # no stage was a command


def test_a_command_stage_logs_the_line_it_runs_from_the_same_options(tmp_path):
    stages = Stages(tmp_path, "test", "the test")
    seen = []
    options = {"dataset": "kitti:a b", "detections": tmp_path / "d.json", "out": tmp_path / "l.parquet",
               "workers": 2, "no_progress": True}
    stages.run("label", lambda: bool(seen), seen.append, command="label", options=options)
    assert seen == [{**options, "detections": str(tmp_path / "d.json"), "out": str(tmp_path / "l.parquet")}]
    line = (tmp_path / "commands.txt").read_text().splitlines()
    assert len(line) == 1 and line[0].startswith("dqi label --dataset 'kitti:a b' --detections")
    args = command_parser("label").parse_args(shlex.split(line[0])[2:])
    assert (args.out, args.workers, args.no_progress) == (str(tmp_path / "l.parquet"), 2, True)
    stages.run("label", lambda: bool(seen), seen.append, command="label", options=options)  # done: no line
    assert len((tmp_path / "commands.txt").read_text().splitlines()) == 1

    def fails(_):
        raise DQIError("3 frames could not be read")

    with pytest.raises(DQIError, match="step 'again' failed: 3 frames could not be read\n  dqi label"):
        stages.run("again", lambda: False, fails, command="label", options=options)


def test_timings_of_earlier_invocations_are_kept(tmp_path):
    path = tmp_path / "timings.csv"
    pd.DataFrame({"stage": ["detect train", "train a", "total this session"], "seconds": [400.0, 9.0, 409.0]}) \
        .to_csv(path, index=False)
    merged = merged_timings(path, [("train a", 12.0), ("train b", 30.0)], 45.0)
    assert merged.values.tolist() == [["detect train", 400.0], ["train a", 12.0], ["train b", 30.0],
                                      ["total this session", 45.0]]
    assert merged_timings(tmp_path / "none.csv", [], 1.0).values.tolist() == [["total this session", 1.0]]


@pytest.mark.parametrize("changes", [
    {"model": "vit", "preset": "small", "epochs": 3, "recipe": "fast", "test_fraction": 0.0, "workers": 1},
    {"model": "spanet", "preset": "small", "position_encoding": False, "n_superpixels": 300, "seed": 2},
    {"model": "spanet", "preset": "paper", "overrides": {"patch_size": 16}, "image_size": 64, "flip": True},
    {"model": "confidence", "target": "f1", "detections": "d.json", "dataset": "kitti:w", "device": "cpu"},
])
def test_a_train_line_replays_its_config(tmp_path, changes):
    from dqi.training.config import TrainConfig
    from dqi.training.train import config_from_args

    config = TrainConfig.from_dict({"labels": "l.parquet", "out": str(tmp_path / "run"), "resume": True, **changes})
    extra = tmp_path / "run" / "replay.yaml"
    options = train_options(config, extra)
    stages = Stages(tmp_path, "test", "the test")
    stages.run("train", lambda: True, lambda _: None, command="train", options=options, always=True)
    words = shlex.split((tmp_path / "commands.txt").read_text())
    replayed = config_from_args(command_parser("train").parse_args(words[2:]), resume=True)
    assert replayed == config
    assert extra.is_file() == any(key in changes for key in ("position_encoding", "overrides", "flip"))
    assert dataclasses.replace(replayed, epochs=99) != config  # the comparison sees a difference
