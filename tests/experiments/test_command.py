"""`dqi assess`: its flags (generated from Settings) and the real command on a tiny world, end to end."""

from __future__ import annotations

import dataclasses
import json
import shlex

import pandas as pd
import pytest

from dqi.cli import build_parser, command_parser, main
from dqi.experiments.command import settings_from_args
from dqi.experiments.layout import TEST_SETS, RunLayout
from dqi.experiments.settings import QUICK, Settings


def test_the_flags_are_the_settings_fields_and_quick_changes_only_their_defaults():
    parser = command_parser("assess")
    flags = {action.dest: action for action in parser._actions if action.option_strings}
    for item in dataclasses.fields(Settings):  # each field's flag, its help on the field (workers: the grammar's)
        assert flags[item.name].help.startswith(item.metadata.get("help", "processes")), item.name
    assert settings_from_args(parser.parse_args([])) == Settings()
    quick = settings_from_args(parser.parse_args(["--quick", "--epochs", "3", "--workers", "auto", "--out", "o"]))
    assert quick == Settings(out="o", **{**QUICK, "epochs": 3})
    assert settings_from_args(parser.parse_args(["--workers", "2"])).workers == 2


def test_bad_combinations_are_refused_before_any_work(tmp_path, capsys):
    out = str(tmp_path / "run")
    assert main(["assess", "--out", out, "--ceiling", "--paired"]) == 2
    assert "not allowed with argument" in capsys.readouterr().err
    assert main(["assess", "--out", out, "--second", "default"]) == 2
    assert "--second is an option of --flip" in capsys.readouterr().err
    assert main(["assess", "--out", out, "--flip", "--train-limit", "5"]) == 2
    assert "--train-limit must be >= 10" in capsys.readouterr().err
    assert main(["assess", "--out", out, "--table2"]) == 2
    assert "target_fit.csv is missing" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


# a --quick world smaller still: 60 frames to detect (the slow part on a CPU), four predictors
TINY = ["--quick", "--train-frames", "24", "--test-frames", "12", "--workers", "1", "--device", "cpu",
        "--predictors", "oracle_dqi,confidence,saliency,spanet_small"]


@pytest.mark.slow
def test_assess_quick_runs_end_to_end_resumes_and_keeps(tmp_path, capsys):
    out = tmp_path / "run"
    layout = RunLayout(out)
    assert main(["assess", "--out", str(out), *TINY]) == 0
    results = pd.read_csv(layout.results)
    assert results["predictor"].drop_duplicates().tolist() == ["oracle_dqi", "confidence", "saliency", "spanet_small"]
    assert set(results["test_set"]) == set(TEST_SETS) and (results["n"] == 12).all()
    assert json.loads(layout.manifest.read_text())["train_frames"] == 24
    assert set(pd.read_csv(layout.target_fit)["predictor"]) == set(results["predictor"])
    # every stage that is a command left its line, and the line parses under today's grammar
    commands = layout.commands.read_text().splitlines()
    assert [line.split()[1] for line in commands[:5]] == ["synth", "synth", "augment", "augment", "augment"]
    assert sum(line.split()[1] == "detect" for line in commands) == 4
    assert sum(line.split()[1] == "train" for line in commands) == 3  # the oracle trains nothing
    for line in commands:
        words = shlex.split(line)
        assert build_parser(words[1]).parse_args(words[1:])._run is not None
    timings = pd.read_csv(layout.timings)
    assert timings["stage"].iloc[-1] == "total this session" and "train spanet_small" in set(timings["stage"])
    # a second run finds every stage done
    capsys.readouterr()
    assert main(["assess", "--out", str(out), *TINY]) == 0
    printed = capsys.readouterr().out
    assert printed.count("done before, skipped") == 2 + 3 + 4 * 3 + 3 + 4 * 3 and " s\n" not in printed
    assert main(["assess", "--out", str(out), "--table2"]) == 0
    assert "| SPA-NET (small) |" in capsys.readouterr().out
    # what a repository keeps of it, rescored from its predictions: the same tables
    kept = tmp_path / "kept"
    assert main(["assess", "--out", str(out), "--keep", str(kept)]) == 0
    assert not (kept / "world").exists() and RunLayout(kept).predictions("spanet_small", "unseen").is_file()
    before = {name: (kept / name).read_bytes() for name in ("results.csv", "results.md", "target_fit.csv")}
    assert main(["assess", "--rescore", str(kept), "--resamples", str(QUICK["resamples"])]) == 0
    assert {name: (kept / name).read_bytes() for name in before} == before
    assert (kept / "paired_fit.csv").is_file()  # spanet_small - saliency, a pair of PAIRS
    # a closed form of the run exported as the flagger that ships: its graph and manifest
    ship = tmp_path / "ship"
    assert main(["assess", "--out", str(out), "--export-flagger", str(ship), "--flagger", "confidence"]) == 0
    manifest = json.loads((ship / "flagger.json").read_text())
    assert manifest["predictor"] == "confidence" and manifest["target"] == "f1"
    assert manifest["detector"]["preset"] == "yolov4" and set(manifest["test_auroc"]) == set(TEST_SETS)
    point = manifest["operating_point"]
    assert point["false_alarm_rate"] <= 0.05 and point["frames"] == len(pd.read_csv(
        RunLayout(out).run("confidence") / "split.csv").query("split == 'val'"))
    from dqi.inference.runtime import Predictor

    assert Predictor(ship / "flagger.onnx").features == ("mean_score",)
    assert main(["assess", "--out", str(out), "--export-flagger", str(ship), "--flagger", "spanet_small"]) == 2
    assert "is a network" in capsys.readouterr().err
    # the trained predictors on drives in time: two tiny validation and two test drives, scored and tuned
    assert main(["assess", "--out", str(out), "--drives", "--drive-count", "2", "--drive-seconds", "2:3"]) == 0
    drives = pd.read_csv(out / "drives" / "results.csv")
    per_frame = drives[drives["table"] == "per_frame"]
    assert set(per_frame["predictor"]) == set(results["predictor"])
    assert (per_frame["drives"] == 2).all() and per_frame["frames"].between(40, 60).all()
    assert set(drives.loc[drives["table"] == "monitor", "predictor"]) == set(per_frame["predictor"])
    assert sorted(p.name for p in (out / "drives" / "figures").iterdir()) == ["drive_0000.png", "drive_0001.png"]
    commands = [shlex.split(line) for line in (out / "drives" / "commands.txt").read_text().splitlines()]
    assert [words[1] for words in commands[:2]] == ["synth", "detect"]
    assert main(["assess", "--out", str(out), "--drives", "--drive-count", "2", "--drive-seconds", "2:3"]) == 0
    assert "done before, skipped" in capsys.readouterr().out
    # more drives into the same folder would reuse the two drives' detections: refused, naming both
    assert main(["assess", "--out", str(out), "--drives", "--drive-count", "3", "--drive-seconds", "2:3"]) == 2
    error = capsys.readouterr().err
    assert "--drive-count 2" in error and "--drive-count 3" in error and str(out / "drives") in error
