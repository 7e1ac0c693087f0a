"""dqi train / dqi eval on a tiny generated dataset whose DQI is a learnable function of the image.

The toy target is the image brightness (40 + mean grey / 8: about the spread of real DQI labels,
standard deviation ~7); SPA-NET sees it through the superpixel colour features. The helpers
`write_toy_labels`, `TINY` and `tiny_config` are shared with the other training-related tests.
"""

from __future__ import annotations

import json
import math
import os
import random
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
import yaml

from dqi.cli import main
from dqi.datasets import split_frames
from dqi.errors import ConfigError, DataError
from dqi.metrics import METRIC_NAMES
from dqi.training.train import Trainer, cosine_lr, train
from tests.helpers import TINY_SPANET as TINY
from tests.helpers import tiny_config, write_toy_labels

TOY_SPLIT = split_frames([f"{i:03d}" for i in range(40)])  # the default 0.6 / 0.2 / 0.2: 19 / 11 / 10 frames


@pytest.fixture(scope="module")
def toy_labels(tmp_path_factory) -> Path:
    return write_toy_labels(tmp_path_factory.mktemp("toy"), n=40)


@pytest.fixture(scope="module")
def trained_run(toy_labels, tmp_path_factory) -> Path:
    """6 epochs on the toy target, shared by the tests that inspect a finished run.

    The linear RGB embedding these figures were measured with: `small`'s conv stem, 2 x 2 tokens of a
    32-px toy frame, learns it slower (training loss 11.6 -> 9.2 in the 30 steps).
    """
    out = tmp_path_factory.mktemp("runs") / "toy"
    return train(tiny_config(toy_labels, out, epochs=6,
                             overrides={**TINY, "patch_embedding": "linear", "contrast": False}))


def test_learns_brightness(trained_run):
    metrics = pd.read_csv(trained_run / "metrics.csv")
    assert list(metrics["epoch"]) == [1, 2, 3, 4, 5, 6]
    assert list(metrics.columns) == ["epoch", "lr", "train_loss", *[f"val_{m}" for m in METRIC_NAMES], "val_loss",
                                     "seconds"]
    # Measured on a 2-core CPU: loss 6.2 -> 1.5, best validation SRCC 0.95, R2 0.80 (11 frames; test SRCC 0.93).
    assert metrics["train_loss"].iloc[-1] < 0.7 * metrics["train_loss"].iloc[0]
    assert metrics["val_srcc"].max() > 0.75
    assert metrics["val_r2"].max() > 0.2
    summary = json.loads((trained_run / "summary.json").read_text())
    best = metrics.loc[metrics["val_srcc"].idxmax()]
    assert summary["best_epoch"] == best["epoch"]
    assert summary["best_val"]["srcc"] == pytest.approx(best["val_srcc"])
    assert (summary["n_train"], summary["n_val"], summary["n_test"]) == tuple(map(len, TOY_SPLIT)) == (19, 11, 10)


def test_run_folder_contents(trained_run, toy_labels):
    from dqi.models.checkpoint import load_model

    split = pd.read_csv(trained_run / "split.csv", dtype=str)
    assert split["split"].unique().tolist() == ["train", "val", "test"]
    for name in ("train", "val", "test"):
        assert split.loc[split["split"] == name, "frame_id"].tolist() == list(getattr(TOY_SPLIT, name))
    for name in ("last.pt", "best.pt"):
        checkpoint = torch.load(trained_run / name, map_location="cpu", weights_only=True)
        for key in ("state_dict", "config", "optimizer", "scheduler", "rng", "epoch", "train_config"):
            assert key in checkpoint, (name, key)
        assert checkpoint["config"]["preprocess"]["image_size"] == 32
        assert checkpoint["train_config"]["lr"] == 3e-3
    assert torch.load(trained_run / "last.pt", weights_only=True)["epoch"] == 6
    config = yaml.safe_load((trained_run / "config.yaml").read_text())
    assert config["model"]["name"] == "spanet" and config["model"]["dim"] == 32
    assert config["train"]["epochs"] == 6
    model, checkpoint = load_model(trained_run)
    assert not model.training
    assert checkpoint["epoch"] == pd.read_csv(trained_run / "metrics.csv")["val_srcc"].idxmax() + 1


def test_eval_command_reports_test_frames_and_matches_the_best_epoch_on_val(trained_run, toy_labels, capsys, tmp_path):
    predictions = tmp_path / "test_preds.csv"
    assert main(["eval", "--run", str(trained_run), "--labels", str(toy_labels),
                 "--predictions", str(predictions)]) == 0
    printed = capsys.readouterr().out
    assert "| | R2 | SRCC | PLCC | KRCC | RMSE |" in printed and "| spanet (small) |" in printed
    result = json.loads((trained_run / "eval.json").read_text())
    assert result["split"] == "test" and result["n"] == 10 and result["model"] == "spanet" and "note" not in result
    assert pd.read_csv(predictions, dtype={"frame_id": str})["frame_id"].tolist() == list(TOY_SPLIT.test)
    out = trained_run.parent / "val.json"
    assert main(["eval", "--run", str(trained_run), "--labels", str(toy_labels), "--split", "val",
                 "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    metrics = pd.read_csv(trained_run / "metrics.csv")
    best = metrics.loc[metrics["val_srcc"].idxmax()]
    assert result["n"] == 11 and result["split"] == "val"
    for name in METRIC_NAMES:  # the same checkpoint on the same frames: the same numbers
        assert result["metrics"][name] == pytest.approx(best[f"val_{name}"], abs=1e-5)
    out = trained_run.parent / "all.json"
    assert main(["eval", "--run", str(trained_run), "--labels", str(toy_labels), "--split", "all",
                 "--out", str(out)]) == 0
    assert json.loads(out.read_text())["n"] == 40


def test_eval_reads_a_run_with_a_two_way_split(trained_run, toy_labels, capsys, tmp_path):
    # A run folder from before the three-way split: split.csv holds train and val rows only.
    old = tmp_path / "old_run"
    old.mkdir()
    shutil.copy(trained_run / "best.pt", old / "best.pt")
    split = pd.read_csv(trained_run / "split.csv", dtype=str)
    split[split["split"] != "test"].to_csv(old / "split.csv", index=False)
    assert main(["eval", "--run", str(old), "--labels", str(toy_labels)]) == 0
    assert "has no test frames (a two-way train/val split)" in capsys.readouterr().err
    result = json.loads((old / "eval.json").read_text())
    assert result["split"] == "val" and result["n"] == 11 and "two-way" in result["note"]
    assert main(["eval", "--run", str(old), "--labels", str(toy_labels), "--split", "test"]) == 2
    assert "split.csv: no test frames" in capsys.readouterr().err


def test_a_session_leaves_the_callers_rngs_alone(toy_labels, tmp_path):
    def draws():
        return torch.rand(4).tolist(), np.random.random_sample(3).tolist(), [random.random() for _ in range(3)]

    def seed_all():
        torch.manual_seed(123)
        np.random.seed(5)
        random.seed(7)

    seed_all()
    expected = draws()
    seed_all()
    trainer = Trainer(tiny_config(toy_labels, tmp_path / "rng", epochs=1, seed=11))
    assert not (tmp_path / "rng").exists()  # building one touches nothing
    with trainer:
        assert torch.initial_seed() == 11  # the session's own seed, whatever the caller's
        trainer.run()
    assert draws() == expected
    # A setup that fails (after the RNGs were seeded) gives the caller's states back the same way.
    seed_all()
    failing = Trainer(tiny_config(tmp_path / "missing.parquet", tmp_path / "failed"))
    with pytest.raises(DataError, match="missing.parquet: label file not found"), failing:
        pass
    assert failing._session is None and draws() == expected


def test_run_twice_in_one_session_continues(toy_labels, tmp_path):
    straight = train(tiny_config(toy_labels, tmp_path / "straight", epochs=2))
    with Trainer(tiny_config(toy_labels, tmp_path / "twice", epochs=2)) as trainer:
        trainer.run(stop_after_epochs=1)
        assert torch.load(tmp_path / "twice" / "last.pt", weights_only=True)["epoch"] == 1
        trainer.run()
    a = torch.load(straight / "last.pt", weights_only=True)["state_dict"]
    b = torch.load(tmp_path / "twice" / "last.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(a[key], b[key]) for key in a)
    assert pd.read_csv(tmp_path / "twice" / "metrics.csv")["epoch"].tolist() == [1, 2]


def test_killed_run_resumes_to_the_uninterrupted_result(toy_labels, tmp_path):
    straight = train(tiny_config(toy_labels, tmp_path / "straight", epochs=2))
    # The same run as a `dqi train` process, killed (SIGKILL) as soon as its first epoch is saved.
    config = tiny_config(toy_labels, tmp_path / "killed", epochs=2).to_dict()
    (tmp_path / "run.yaml").write_text(yaml.safe_dump({k: v for k, v in config.items() if k not in ("labels", "out")}))
    # torch's threads as here: another count rounds differently, and the weights would not be bit-identical
    threads = {**os.environ, "OMP_NUM_THREADS": str(torch.get_num_threads())}
    process = subprocess.Popen([sys.executable, "-m", "dqi.cli", "train", "--labels", str(toy_labels), "--out",
                                str(tmp_path / "killed"), "--config", str(tmp_path / "run.yaml")],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=threads)
    last = tmp_path / "killed" / "last.pt"
    deadline = time.monotonic() + 300  # generous: a loaded machine starts torch slowly
    while not last.is_file() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    process.kill()
    process.wait()
    assert last.is_file(), "the training process ended or timed out before its first checkpoint"
    killed_at = torch.load(last, weights_only=True)["epoch"]
    assert killed_at == 1
    # Resume with a DataLoader worker: superpixels then come from a worker process; same result.
    train(tiny_config(toy_labels, tmp_path / "killed", epochs=2, resume=True, workers=1))
    a = torch.load(straight / "last.pt", weights_only=True)
    b = torch.load(last, weights_only=True)
    assert a["state_dict"].keys() == b["state_dict"].keys()
    for key in a["state_dict"]:
        assert torch.equal(a["state_dict"][key], b["state_dict"][key]), key
    assert a["scheduler"]["last_epoch"] == b["scheduler"]["last_epoch"] == 10  # 2 epochs of 5 steps (19 frames)
    columns = ["epoch", "lr", "train_loss", "val_srcc", "val_rmse"]
    pd.testing.assert_frame_equal(pd.read_csv(straight / "metrics.csv")[columns],
                                  pd.read_csv(tmp_path / "killed" / "metrics.csv")[columns])


def test_a_run_cut_short_while_writing_its_summary_does_not_look_finished(toy_labels, tmp_path, monkeypatch):
    """`dqi ablate` takes a run with summary.json for finished: a write of it that fails half-way leaves
    none, and the resumed run, whose epochs are all done, writes it."""
    from tests.helpers import cut_writes_short

    out = tmp_path / "run"
    cut_writes_short(monkeypatch, "summary.json")
    with pytest.raises(OSError, match="No space left"):
        train(tiny_config(toy_labels, out, epochs=1))
    assert (out / "last.pt").is_file() and not (out / "summary.json").exists()
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == [], "no temporary file left behind"
    monkeypatch.undo()
    train(tiny_config(toy_labels, out, epochs=1, resume=True))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["best_epoch"] == 1 and summary["epochs"] == 1


def test_lr_schedule_start_and_end(toy_labels, tmp_path):
    assert cosine_lr(0, 11, 2e-5, 1e-6) == pytest.approx(2e-5)
    assert cosine_lr(5, 11, 2e-5, 1e-6) == pytest.approx((2e-5 + 1e-6) / 2)
    assert cosine_lr(10, 11, 2e-5, 1e-6) == pytest.approx(1e-6)
    with Trainer(tiny_config(toy_labels, tmp_path / "lr", epochs=3, lr=2e-5, lr_min=1e-6)) as trainer:
        assert trainer.total_steps == 3 * 5  # 19 train frames, batch 4
        rates = []
        for _ in range(trainer.total_steps):
            rates.append(trainer.optimizer.param_groups[0]["lr"])
            trainer.optimizer.step()
            trainer.scheduler.step()
    expected = [1e-6 + (2e-5 - 1e-6) * 0.5 * (1 + math.cos(math.pi * t / 14)) for t in range(15)]
    assert rates == pytest.approx(expected, rel=1e-9)
    assert rates[0] == pytest.approx(2e-5) and rates[-1] == pytest.approx(1e-6)
    assert all(a > b for a, b in zip(rates, rates[1:]))  # it moves, unlike the released code's


def test_cli_config_file_and_errors(toy_labels, tmp_path, capsys):
    config = {"preset": "small", "epochs": 1, "batch_size": 8, "lr": 1e-3, "workers": 0, "image_size": 32,
              "n_superpixels": 4, "overrides": TINY}
    (tmp_path / "train.yaml").write_text(yaml.safe_dump(config))
    out = tmp_path / "run"
    args = ["train", "--labels", str(toy_labels), "--out", str(out), "--config", str(tmp_path / "train.yaml")]
    capsys.readouterr()
    assert main([*args, "--lr", "2e-3"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    printed = capsys.readouterr().out  # the summary a network run ends with (issue 38, item 7)
    assert (f"trained spanet on dqi: {summary['n_train']} train, {summary['n_val']} validation, "
            f"{summary['n_test']} test frames") in printed
    assert f"validation (best epoch 1): r2 {summary['best_val']['r2']:.3f}" in printed
    assert "best.pt" in printed and "metrics.csv" in printed and "summary.json" in printed
    saved = torch.load(out / "last.pt", weights_only=True)["train_config"]
    assert saved["lr"] == 2e-3 and saved["batch_size"] == 8 and saved["n_superpixels"] == 4  # flag > YAML > default
    assert main(args) == 2  # a rerun resumes, and the YAML's rate is not the run's
    assert "lr 0.002 -> 0.001" in capsys.readouterr().err
    assert main([*args, "--lr", "5e-3"]) == 2  # a resume must not change the recipe
    assert "lr 0.002 -> 0.005" in capsys.readouterr().err
    assert main([*args, "--lr", "2e-3", "--loader-workers", "1"]) == 0  # finished: nothing to do
    (out / "last.pt").write_bytes(b"truncated")
    assert main([*args, "--lr", "2e-3"]) == 2
    assert "last.pt: not a readable checkpoint" in capsys.readouterr().err
    assert main([*args, "--lr", "5e-3", "--restart"]) == 0  # starts over: other settings are welcome
    assert torch.load(out / "last.pt", weights_only=True)["train_config"]["lr"] == 5e-3
    (tmp_path / "bad.yaml").write_text("epochs: 1\nlearning_rate: 0.1\n")
    assert main(["train", "--labels", str(toy_labels), "--out", str(tmp_path / "r2"),
                 "--config", str(tmp_path / "bad.yaml")]) == 2
    assert "unknown key 'learning_rate'" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="amp"):
        Trainer(tiny_config(toy_labels, tmp_path / "amp", device="cpu", amp=True))


def test_bad_labels_are_reported(tmp_path, toy_labels):
    table = pd.read_parquet(toy_labels)
    table.drop(columns=["dqi"]).to_parquet(tmp_path / "nodqi.parquet")
    with pytest.raises(DataError, match="lacks the column.*dqi"):
        train(tiny_config(tmp_path / "nodqi.parquet", tmp_path / "a"))
    table.loc[3, "dqi"] = float("nan")
    table.to_parquet(tmp_path / "nan.parquet")
    with pytest.raises(DataError, match=r"nan.parquet:4: 1 row\(s\) have a missing or non-finite dqi, the first row 4"):
        train(tiny_config(tmp_path / "nan.parquet", tmp_path / "b"))
    table = pd.read_parquet(toy_labels)
    Path(table.loc[0, "image_path"]).with_name("broken.png").write_bytes(b"not a png")
    table.loc[0, "image_path"] = str(Path(table.loc[0, "image_path"]).with_name("broken.png"))
    table.to_parquet(tmp_path / "broken.parquet")
    with pytest.raises(DataError, match="broken.png: not a readable image"):
        train(tiny_config(tmp_path / "broken.parquet", tmp_path / "c", epochs=1))


def test_standardised_target_learns_the_spread_and_predicts_dqi_units(toy_labels, tmp_path, trained_run):
    from dqi.models.checkpoint import load_model

    labels = pd.read_parquet(toy_labels).set_index("frame_id")
    split = pd.read_csv(trained_run / "split.csv", dtype=str)
    train_dqi = labels.loc[split.loc[split["split"] == "train", "frame_id"], "dqi"].to_numpy()
    model, _ = load_model(trained_run)  # the scale is in the checkpoint, so it reaches export and predict
    assert model.config.target_mean == pytest.approx(train_dqi.mean(), rel=1e-12)
    assert model.config.target_std == pytest.approx(train_dqi.std(), rel=1e-12)
    # The loss on standardised values, delta = huber_delta / std, is the DQI-unit Huber over std ** 2.
    with Trainer(tiny_config(toy_labels, tmp_path / "loss", epochs=1, lr=2e-5, lr_min=1e-6)) as trainer:
        pred, target = torch.tensor([50.0, 60.0, 80.0]), torch.tensor([52.0, 50.0, 61.0])
        std = trainer.target_std
        expected = torch.nn.functional.huber_loss(pred, target, delta=5.0, reduction="none") / std ** 2
        torch.testing.assert_close(trainer._loss(pred, target), expected)
        # At the paper's rate of 2e-5 the raw-DQI network barely leaves its constant start in 5 steps; the
        # standardised one spreads its predictions several times as fast (measured: 0.26 vs 0.047 DQI std).
        trainer.run()
        spread = trainer.predict(trainer.val_loader)[0].std()
        mean = trainer.predict(trainer.val_loader)[0].mean()
    with Trainer(tiny_config(toy_labels, tmp_path / "raw", epochs=1, lr=2e-5, lr_min=1e-6,
                             standardize_target=False)) as raw:
        assert (raw.model.config.target_mean, raw.model.config.target_std) == (0.0, 1.0)
        raw.run()
        raw_pred, val_target = raw.predict(raw.val_loader)
    assert spread > 4 * raw_pred.std(), (spread, raw_pred.std())
    assert abs(mean - val_target.mean()) < val_target.std()  # DQI units
