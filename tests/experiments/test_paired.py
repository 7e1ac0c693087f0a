"""dqi.experiments.paired (`dqi assess --paired`) on a tiny folder the test writes: two predictors, the same frames."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from dqi.cli import main
from dqi.experiments import paired
from dqi.metrics import evaluate


def _run(root, rng, noises=(("close", 2.0), ("far", 10.0))):
    """Labels of 60 frames a test set; `close` follows DQI with error 2, `far` with error 10 (in shuffled rows)."""
    (root / "data").mkdir(parents=True)
    ids = [f"{i:06d}" for i in range(60)]
    for test_set in ("clean", "degraded", "unseen"):
        dqi = rng.normal(60, 12, 60)
        pd.DataFrame({"frame_id": ids, "image_path": [f"/x/{i}.png" for i in ids], "dqi": dqi}).to_parquet(
            root / "data" / f"{test_set}.labels.parquet")
        for name, noise in noises:
            folder = root / "runs" / name
            folder.mkdir(parents=True, exist_ok=True)
            order = rng.permutation(60)  # joined by frame id, not by row
            pd.DataFrame({"frame_id": np.array(ids)[order], "dqi": dqi[order],
                          "pred": (dqi + rng.normal(0, noise, 60))[order]}).to_csv(
                folder / f"pred_{test_set}.csv", index=False)
    return root


def test_a_pair_is_scored_on_the_same_frames_and_a_missing_one_skipped(tmp_path, capsys):
    run = _run(tmp_path / "run", np.random.default_rng(0))
    table = paired.compare(run, [("close", "far", "x"), ("close", "absent", "y")], resamples=200)
    assert "close - absent on clean: skipped" in capsys.readouterr().out
    assert len(table) == 3 and set(table["test_set"]) == {"clean", "degraded", "unseen"} and (table["n"] == 60).all()
    row = table.set_index("test_set").loc["degraded"]
    truth = pd.read_parquet(run / "data" / "degraded.labels.parquet").set_index("frame_id")["dqi"]
    preds = {name: pd.read_csv(run / "runs" / name / "pred_degraded.csv", dtype={"frame_id": str})
             .set_index("frame_id")["pred"].loc[truth.index] for name in ("close", "far")}
    expected = evaluate(preds["close"], truth)["srcc"] - evaluate(preds["far"], truth)["srcc"]
    assert row["d_srcc"] == pytest.approx(expected)
    assert (table["d_srcc_lo"] > 0).all() and (table["d_r2_lo"] > 0).all()  # error 2 beats error 10, every set
    written = pd.read_csv(run / "paired_fit.csv")
    assert list(written.columns[:5]) == ["a", "b", "test_set", "n", "what"] and len(written) == 3
    assert "| close - far | clean | 60 |" in (run / "paired_fit.md").read_text()


def test_the_seed_sweep_summarises_each_swept_row_and_difference_over_its_seeds(tmp_path, capsys):
    seeds = ["", "_seed1", "_seed2"]
    noises = [(f"spanet_small_sp300{s}", 2.0) for s in seeds] + [(f"vit_small{s}", 10.0) for s in seeds]
    noises.append(("spanet_small", 2.0))  # one seed only: no row of its own, no difference
    run = _run(tmp_path / "run", np.random.default_rng(1), noises)
    table = paired.seed_sweep(run)
    assert set(table["row"]) == {"spanet_small_sp300", "vit_small", "spanet_small_sp300 - vit_small"}
    assert (table["seeds"] == 3).all() and len(table) == 9
    truth = pd.read_parquet(run / "data" / "unseen.labels.parquet").set_index("frame_id")["dqi"]
    srcc = [evaluate(pd.read_csv(run / "runs" / f"vit_small{s}" / "pred_unseen.csv", dtype={"frame_id": str})
                     .set_index("frame_id")["pred"].loc[truth.index], truth)["srcc"] for s in seeds]
    row = table.set_index(["row", "test_set"]).loc[("vit_small", "unseen")]
    assert row["srcc_mean"] == pytest.approx(np.mean(srcc)) and row["srcc_sd"] == pytest.approx(np.std(srcc, ddof=1))
    assert row["srcc_min"] == pytest.approx(min(srcc)) and row["srcc_sd"] > 0
    mean = np.mean([pd.read_csv(run / "runs" / f"vit_small{s}" / "pred_unseen.csv", dtype={"frame_id": str})
                    .set_index("frame_id")["pred"].loc[truth.index] for s in seeds], axis=0)
    assert row["ensemble_srcc"] == pytest.approx(evaluate(mean, truth)["srcc"])
    assert row["ensemble_srcc"] > row["srcc_mean"]  # three independent errors averaged: closer to the truth
    gaps = table[table["row"] == "spanet_small_sp300 - vit_small"]
    assert (gaps["srcc_min"] > 0).all()  # error 2 beats error 10 at every seed
    assert "| spanet_small_sp300 - vit_small | clean | 3 |" in (run / "seed_sweep.md").read_text()
    assert main(["assess", "--out", str(run), "--paired", "--resamples", "50"]) == 0
    assert "over training seeds" in capsys.readouterr().out


def test_bad_arguments_are_refused(tmp_path, capsys):
    assert main(["assess", "--out", str(tmp_path), "--paired", "--pair", "only_one"]) == 2
    assert "a pair is A:B" in capsys.readouterr().err
    assert main(["assess", "--out", str(tmp_path), "--paired"]) == 2
    assert "no data/ folder" in capsys.readouterr().err
    assert main(["assess", "--out", str(tmp_path), "--pair", "a:b"]) == 2
    assert "--pair is an option of --paired" in capsys.readouterr().err


def test_out_writes_the_tables_there_and_leaves_the_run_as_it_was(tmp_path, capsys):
    seeds = ["", "_seed1"]
    noises = [(f"spanet_small{s}", 2.0) for s in seeds] + [(f"spanet_small_no_pe{s}", 10.0) for s in seeds]
    run = _run(tmp_path / "run", np.random.default_rng(2), noises)
    before = sorted(p.relative_to(run) for p in run.rglob("*"))
    out = tmp_path / "elsewhere" / "pairs"
    assert main(["assess", "--out", str(run), "--paired", "--resamples", "50", "--paired-out", str(out)]) == 0
    assert sorted(p.relative_to(run) for p in run.rglob("*")) == before  # nothing written into the run
    assert {p.name for p in out.iterdir()} == {"paired_fit.csv", "paired_fit.md", "seed_sweep.csv", "seed_sweep.md"}
    table = pd.read_csv(out / "paired_fit.csv")
    assert set(table["b"]) == {"spanet_small_no_pe", "spanet_small_no_pe_seed1"} and (table["d_srcc_lo"] > 0).all()
    assert str(out / "seed_sweep.md") in capsys.readouterr().out
    (tmp_path / "a_file").write_text("x")
    assert main(["assess", "--out", str(run), "--paired", "--paired-out", str(tmp_path / "a_file")]) == 2
    assert "--paired-out" in capsys.readouterr().err
