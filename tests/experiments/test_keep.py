"""dqi.experiments.keep: what a repository keeps of a run (`dqi assess --keep`), merged runs, and `--rescore`."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest

from dqi.cli import main
from dqi.errors import DQIError
from dqi.experiments.keep import keep
from dqi.experiments.layout import TEST_SETS, RunLayout
from dqi.experiments.paired import PAIRS, compare, seed_sweep
from dqi.experiments.predictors import Predictor
from dqi.experiments.scoring import markdown, score
from dqi.experiments.settings import Settings
from tests.experiments.test_scoring import write_test_sets


def test_keep_copies_what_paired_fit_reads_and_no_model(tmp_path):
    run, dest, rng = tmp_path / "run", tmp_path / "kept", np.random.default_rng(3)
    layout = RunLayout(run)
    (run / "data").mkdir(parents=True)
    (run / "self_assessment.json").write_text("{}\n")
    (run / "results.csv").write_text("predictor\nclose\n")
    ids = [f"{i:06d}" for i in range(40)]
    for test_set in ("train", *TEST_SETS):
        dqi = rng.normal(60, 12, 40)
        pd.DataFrame({"frame_id": ids, "image_path": [f"/x/{i}.png" for i in ids], "dqi": dqi}).to_parquet(
            layout.labels(test_set))
        if test_set == "train":
            continue
        for name, noise in (("close", 2.0), ("far", 10.0)):
            layout.run(name).mkdir(parents=True, exist_ok=True)
            pd.DataFrame({"frame_id": ids, "dqi": dqi, "pred": dqi + rng.normal(0, noise, 40)}).to_csv(
                layout.predictions(name, test_set), index=False)
            layout.eval(name, test_set).write_text("{}\n")
    for name in ("close", "far"):
        (layout.run(name) / "best.pt").write_bytes(b"model")
    layout.run("untested").mkdir()
    (layout.run("untested") / "summary.json").write_text("{}\n")
    written = keep(run, dest)
    kept = sorted(str(p.relative_to(dest)) for p in dest.rglob("*") if p.is_file())
    assert kept == sorted(str(p.relative_to(dest)) for p in written)
    assert "self_assessment.json" in kept and "results.csv" in kept
    assert {f"data/{s}.labels.parquet" for s in TEST_SETS} <= set(kept)
    assert "data/train.labels.parquet" not in kept and not any(k.endswith(".pt") for k in kept)
    assert not (dest / "runs" / "untested").exists()  # no test predictions: nothing to pair
    before = compare(run, [("close", "far", "x")], resamples=100)
    after = compare(dest, [("close", "far", "x")], resamples=100)
    pd.testing.assert_frame_equal(before, after)
    with pytest.raises(DQIError, match="inside the run"):
        keep(run, run / "copy")
    with pytest.raises(DQIError, match="not a self-assessment folder"):
        keep(tmp_path / "absent", tmp_path / "elsewhere")


def test_keep_into_a_kept_run_of_the_same_world_adds_the_predictors_and_scores_them_all(tmp_path):
    first, later, dest = tmp_path / "first", tmp_path / "later", tmp_path / "kept"
    settings = Settings(out=str(first), resamples=50)
    predictors = write_test_sets(first)  # "good" (dqi) and "mixed" (f1)
    for folder in (first, later):
        folder.mkdir(exist_ok=True)
        (folder / "self_assessment.json").write_text('{"seed": 0}\n')
    score(settings, predictors)
    pd.DataFrame({"stage": ["detect train", "train good", "total this session"], "seconds": [400.0, 9.0, 409.0]}) \
        .to_csv(first / "timings.csv", index=False)
    keep(first, dest, settings)
    alone = pd.read_csv(dest / "results.csv")
    # a later session made the same world again and trained one predictor more, a copy of "mixed" under a new name
    a, b = RunLayout(first), RunLayout(later)
    (later / "data").mkdir()
    for test_set in TEST_SETS:
        b.labels(test_set).write_bytes(a.labels(test_set).read_bytes())
        b.run("late").mkdir(parents=True, exist_ok=True)
        b.predictions("late", test_set).write_bytes(a.predictions("mixed", test_set).read_bytes())
    score(dataclasses.replace(settings, out=str(later)), [Predictor("late", "f1")])
    pd.DataFrame({"stage": ["detect train", "train late", "total this session"], "seconds": [420.0, 30.0, 450.0]}) \
        .to_csv(later / "timings.csv", index=False)
    keep(later, dest, settings)
    merged = pd.read_csv(dest / "results.csv")
    assert merged["predictor"].drop_duplicates().tolist() == ["good", "mixed", "late"]  # the kept order, then new
    pd.testing.assert_frame_equal(merged[merged["predictor"] != "late"].reset_index(drop=True), alone)
    late = merged[merged["predictor"] == "late"].drop(columns="predictor").reset_index(drop=True)
    same = merged[merged["predictor"] == "mixed"].drop(columns="predictor").reset_index(drop=True)
    pd.testing.assert_frame_equal(late, same)  # the same predictions score the same on the same frames
    assert set(pd.read_csv(dest / "target_fit.csv")["predictor"]) == {"good", "mixed", "late"}
    assert "| late | f1 | clean |" in (dest / "results.md").read_text()
    assert pd.read_csv(dest / "timings.csv").values.tolist() == [
        ["detect train", 400.0], ["train good", 9.0], ["train late", 30.0], ["total this session", 409.0]]
    assert not (dest / "roc").exists()  # a kept folder holds no figure
    provenance = json.loads((dest / "manifest.json").read_text())  # one entry per keep: what, when, by which code
    assert [entry["predictors"] for entry in provenance["keeps"]] == [["good", "mixed"], ["late"]]
    assert all(entry["code_commit"] and entry["date"] for entry in provenance["keeps"])
    # another world is refused, and nothing of the kept one changes
    before = (dest / "results.csv").read_bytes()
    (later / "self_assessment.json").write_text('{"seed": 1}\n')
    with pytest.raises(DQIError, match="another world.*seed"):
        keep(later, dest, settings)
    (later / "self_assessment.json").write_text('{"seed": 0}\n')
    labels = pd.read_parquet(b.labels("unseen"))
    labels.loc[0, "dqi"] += 1e-2  # past float rounding of the boxes (DQI_TOLERANCE): another world
    labels.to_parquet(b.labels("unseen"))
    with pytest.raises(DQIError, match="labels of .*unseen.labels.parquet differ"):
        keep(later, dest, settings)
    labels.loc[0, "dqi"] -= 1e-2
    labels.loc[0, "f1"] = 0.99
    labels.to_parquet(b.labels("unseen"))
    with pytest.raises(DQIError, match="labels of .*unseen.labels.parquet differ"):
        keep(later, dest, settings)
    assert (dest / "results.csv").read_bytes() == before
    labels.loc[0, "f1"] = pd.read_parquet(dest / "data" / "unseen.labels.parquet").loc[0, "f1"]
    labels.loc[0, "dqi"] += 3e-5  # another CPU's float rounding of the boxes: the same world
    labels.to_parquet(b.labels("unseen"))
    keep(later, dest, settings)


def _kept_run(root, rng):
    """A kept folder as `dqi assess --keep` and `--paired` leave it: 40 frames a test set, a pair of PAIRS and
    its seed sweep (spanet_small and vit_small at the run's seed and seed 1) and the baseline."""
    layout = RunLayout(root)
    (root / "data").mkdir(parents=True)
    layout.manifest.write_text('{"seed": 0}\n')
    ids = [f"{i:06d}" for i in range(40)]
    noises = {"confidence": 15.0, "spanet_small": 4.0, "spanet_small_seed1": 5.0, "vit_small": 9.0,
              "vit_small_seed1": 8.0}
    for test_set in TEST_SETS:
        dqi = rng.uniform(0, 100, 40)
        f1 = np.clip(dqi / 100 + rng.normal(0, 0.1, 40), 0, 1)
        pd.DataFrame({"frame_id": ids, "image_path": [f"/x/{i}.png" for i in ids], "dqi": dqi, "f1": f1,
                      "recall": f1}).to_parquet(layout.labels(test_set))
        for name, noise in noises.items():
            layout.run(name).mkdir(parents=True, exist_ok=True)
            pd.DataFrame({"frame_id": ids, "dqi": dqi, "pred": dqi + rng.normal(0, noise, 40)}).to_csv(
                layout.predictions(name, test_set), index=False)
    settings = Settings(out=str(root), resamples=50)
    table, _ = score(settings, [Predictor(name, "f1" if name == "confidence" else "dqi") for name in noises],
                     figures=False)
    layout.results_md.write_text(markdown(table) + "\n")
    compare(root, PAIRS, resamples=50)  # as `dqi assess --paired` writes them
    seed_sweep(root)
    return layout


def test_rescore_writes_a_kept_folders_tables_again_byte_for_byte(tmp_path, capsys):
    layout = _kept_run(tmp_path / "kept", np.random.default_rng(5))
    files = [layout.results, layout.results_md, layout.target_fit, *layout.table("paired_fit"),
             *layout.table("seed_sweep")]
    before = {path: path.read_bytes() for path in files}
    assert b"spanet_small - vit_small" in before[layout.table("seed_sweep")[1]]
    for path in files[1:]:  # results.csv names the predictors to score: the others are made from nothing
        path.write_text("stale\n")
    assert main(["assess", "--rescore", str(layout.root), "--resamples", "50"]) == 0
    assert {path: path.read_bytes() for path in files} == before
    assert "rescored" in capsys.readouterr().out
    assert not (layout.root / "roc").exists()
    assert main(["assess", "--rescore", str(tmp_path / "absent")]) == 2
    assert "not a kept self-assessment folder" in capsys.readouterr().err
