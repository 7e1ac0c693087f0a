"""dqi ablate (dqi.experiments.ablate): Tables 4 and 5 of the paper from real (tiny) training runs, resumable."""

from __future__ import annotations

import json

import pandas as pd
import pytest
import torch

from dqi.cli import main
from dqi.metrics import evaluate
from tests.helpers import TINY_SPANET as TINY
from tests.helpers import write_toy_labels


def test_ablation_tables_and_resume(tmp_path, capsys):
    labels = write_toy_labels(tmp_path / "images", n=20, seed=1)
    out = tmp_path / "ablation"
    overrides = tmp_path / "tiny.yaml"
    overrides.write_text("overrides: " + json.dumps(TINY) + "\n")
    argv = ["ablate", "--labels", str(labels), "--out", str(out), "--preset", "small", "--config", str(overrides),
            "--epochs", "1", "--batch-size", "4", "--lr", "3e-3", "--loader-workers", "0", "--image-size", "32",
            "--superpixels", "0,6", "--position-encoding", "on,off", "--n-superpixels", "6"]
    assert main(argv) == 0
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["sp0_poson", "sp6_posoff", "sp6_poson"]

    table4 = pd.read_csv(out / "ablation_superpixels.csv")
    assert list(table4.columns[:4]) == ["Superpixel Size", "R2", "PLCC", "SRCC"]
    assert table4["Superpixel Size"].tolist() == [0, 6]
    # each row is its best checkpoint scored on the run's test frames: the figures of predictions.csv
    for row, run in zip(table4.itertuples(), ["sp0_poson", "sp6_poson"]):
        predictions = pd.read_csv(out / run / "predictions.csv")
        scored = evaluate(predictions["pred"], predictions["dqi"])
        assert (row.R2, row.PLCC, row.SRCC) == pytest.approx((scored["r2"], scored["plcc"], scored["srcc"]))
        assert row.split == "test" and row.n == len(predictions)
        assert json.loads((out / run / "eval.json").read_text())["epoch"] == \
            json.loads((out / run / "summary.json").read_text())["best_epoch"]
        for column in ("R2", "PLCC", "SRCC"):
            assert getattr(row, f"{column}_lo") <= getattr(row, f"{column}_hi")
    sp6 = table4.iloc[1]
    # the paired difference from the reference row (no superpixels) on the same test frames
    assert pd.isna(table4["d_SRCC"][0]) and (table4["reference"] == 0).all()
    assert sp6.d_SRCC == pytest.approx(sp6.SRCC - table4["SRCC"][0])
    assert sp6.d_R2 == pytest.approx(sp6.R2 - table4["R2"][0])
    assert sp6.d_SRCC_lo <= sp6.d_SRCC_hi
    markdown = (out / "ablation_superpixels.md").read_text().splitlines()
    assert markdown[0] == "| Superpixel Size | R2 | PLCC | SRCC | SRCC vs 0 (paired) | frames |"
    assert markdown[2].split(" | ")[4] == "(reference)"
    assert markdown[3] == f"| 6 | {sp6.R2:.3f} [{sp6.R2_lo:.3f}, {sp6.R2_hi:.3f}] | " \
                          f"{sp6.PLCC:.3f} [{sp6.PLCC_lo:.3f}, {sp6.PLCC_hi:.3f}] | " \
                          f"{sp6.SRCC:.3f} [{sp6.SRCC_lo:.3f}, {sp6.SRCC_hi:.3f}] | " \
                          f"{sp6.d_SRCC:+.3f} [{sp6.d_SRCC_lo:+.3f}, {sp6.d_SRCC_hi:+.3f}] | {sp6.n} test |"

    table5 = pd.read_csv(out / "ablation_position_encoding.csv")
    assert table5["Position Encoding"].tolist() == ["No Pos-Encoding", "With Pos-Encoding"]
    assert table5["run"].tolist() == ["sp6_posoff", "sp6_poson"]  # the "on" row is Table 4's run
    assert table5["SRCC"][1] == table4["SRCC"][1]
    assert table5["d_SRCC"][1] == pytest.approx(table5["SRCC"][1] - table5["SRCC"][0])  # on minus off

    configs = {run: torch.load(out / run / "best.pt", weights_only=True)["config"]
               for run in ("sp0_poson", "sp6_poson", "sp6_posoff")}
    assert configs["sp0_poson"]["preprocess"]["n_superpixels"] == 0
    assert configs["sp6_poson"]["preprocess"]["n_superpixels"] == 6 and configs["sp6_poson"]["position_encoding"]
    assert not configs["sp6_posoff"]["position_encoding"]

    # A second call trains nothing: every run is finished.
    stamps = {run: (out / run / "last.pt").stat().st_mtime_ns for run in configs}
    capsys.readouterr()
    assert main(argv) == 0
    # the train and eval stages of four rows (Table 5's "on" row is looked up again)
    assert capsys.readouterr().out.count(": done before, skipped") == 8
    # commands.txt: the line of each stage that ran, one train and one eval per run
    assert [line.split()[1] for line in (out / "commands.txt").read_text().splitlines()] == ["train", "eval"] * 3
    assert stamps == {run: (out / run / "last.pt").stat().st_mtime_ns for run in configs}
    # --restart trains the runs it is asked for again, and only those.
    only_sp0 = [*argv[:argv.index("--superpixels")], "--superpixels", "0", "--position-encoding", "", "--restart"]
    assert main(only_sp0) == 0
    after = {run: (out / run / "last.pt").stat().st_mtime_ns for run in configs}
    assert after["sp0_poson"] != stamps["sp0_poson"]
    assert {k: after[k] for k in ("sp6_poson", "sp6_posoff")} == {k: stamps[k] for k in ("sp6_poson", "sp6_posoff")}


def test_bad_lists_are_rejected(tmp_path, capsys):
    argv = ["ablate", "--labels", str(tmp_path / "x.parquet"), "--out", str(tmp_path / "o")]
    assert main([*argv, "--superpixels", "0,a"]) == 2
    assert "--superpixels" in capsys.readouterr().err
    assert main([*argv, "--position-encoding", "on,maybe"]) == 2
    assert "expected on or off, got 'maybe'" in capsys.readouterr().err
