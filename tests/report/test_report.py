from __future__ import annotations

import json
import re
import shutil
import subprocess

import cv2
import numpy as np
import pytest

from dqi.cli import main
from dqi.errors import DataError
from dqi.report import plots
from dqi.report.html import write_report

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def make_folders(root):
    """A training run and an artifact study folder, as `dqi train` / `dqi artifacts` lay them out."""
    run = root / "runs" / "spanet_small"
    run.mkdir(parents=True)
    (run / "config.yaml").write_text("model:\n  name: spanet\n  preset: small\nepochs: 3\n")
    (run / "metrics.csv").write_text("epoch,train_loss,val_loss,val_srcc,val_plcc,val_r2\n"
                                     "1,5.0,4.0,0.30,0.35,0.10\n2,3.0,3.5,0.55,0.50,0.31\n3,2.0,3.6,0.52,0.49,0.29\n")
    (run / "eval.json").write_text(json.dumps({"metrics": {"r2": 0.4321, "srcc": 0.7654, "plcc": 0.7012,
                                                           "krcc": 0.6, "rmse": 3.2}, "n": 40}))
    (root / "runs" / "ablation_superpixels.csv").write_text("superpixels,r2,plcc,srcc\n0,0.61,0.88,0.87\n"
                                                            "100,0.7,0.9,0.88\n")
    study = root / "study"
    study.mkdir()
    (study / "study.json").write_text(json.dumps({"study": "artifacts", "summary": "DQI falls with fog"}))
    (study / "levels.csv").write_text("artifact,level,dqi_mean\nfog,0.0,20.5\nfog,0.5,12.25\n")
    plots.artifact_trends({"fog": {"level": [0, 0.5, 1], "dqi_mean": [20, 12, 8], "dqi_std": [2, 2, 1],
                                   "map50": [0.8, 0.5, 0.2]}}, study / "trend.png")
    plots.histograms({"a": np.random.default_rng(0).normal(20, 5, 200)}, root / "loose" / "hist.png")
    return run, study


def test_report_is_self_contained_and_holds_tables_and_plots(tmp_path):
    make_folders(tmp_path)
    out = write_report([tmp_path / "runs", tmp_path / "study", tmp_path / "loose"], tmp_path / "report.html")
    page = out.read_text()
    assert page.startswith("<!DOCTYPE html>")
    # Nothing loads from elsewhere: every src/href is a data URI, no http(s) or protocol-relative URL.
    links = re.findall(r"""(?:src|href)\s*=\s*['"]([^'"]*)""", page)
    assert links and all(link.startswith("data:image/png;base64,") for link in links)
    assert not re.search(r"(?:src|href|url)\s*[=(]\s*['\"]?\s*(?:https?:)?//", page)
    # The training curve, the trend plot and the loose histogram.
    assert len(links) == 3
    for number in ("0.4321", "0.7654", "0.7012", "20.5", "12.25", "0.61"):
        assert number in page
    assert "spanet small" in page and "DQI falls with fog" in page and "DQI definition" in page
    for link in links:  # embedded images decode to real pictures
        import base64

        png = cv2.imdecode(np.frombuffer(base64.b64decode(link.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
        assert png is not None and png.shape[0] > 100 and png.std() > 5


def test_report_command_and_bad_input(tmp_path, capsys):
    make_folders(tmp_path)
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "r.html")]) == 0
    assert (tmp_path / "r.html").stat().st_size > 10_000
    assert main(["report", str(tmp_path / "missing"), "--out", str(tmp_path / "x.html")]) == 2
    assert "not a folder" in capsys.readouterr().err
    (tmp_path / "runs" / "spanet_small" / "metrics.csv").write_text("epoch,val_srcc\n1,0.5,7\n")
    with pytest.raises(DataError, match="metrics.csv:2"):
        write_report([tmp_path], tmp_path / "y.html")


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)")
def test_report_renders_in_headless_chromium(tmp_path):
    make_folders(tmp_path)
    out = write_report([tmp_path], tmp_path / "report.html")
    screenshot = tmp_path / "shot.png"
    profile = tmp_path / "profile"
    command = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
               "--disable-component-update", "--no-first-run", f"--user-data-dir={profile}",
               "--window-size=1200,1600", "--hide-scrollbars", f"--screenshot={screenshot}", out.as_uri()]
    result = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert screenshot.is_file(), result.stderr[-2000:]
    image = cv2.imread(str(screenshot))
    assert image is not None and image.shape[:2] == (1600, 1200)
    # A rendered page: mostly white background with text, tables and plots in many colours.
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    assert 0.3 < (gray > 240).mean() < 0.99
    assert (gray < 100).mean() > 0.005
    colourful = (image.max(axis=2).astype(int) - image.min(axis=2)) > 60
    assert colourful.mean() > 0.002


def test_a_run_says_what_its_model_predicts(tmp_path):
    # a network's config.yaml holds its TrainConfig under "train"; a closed form's is the TrainConfig itself
    for name, config in (("spanet_f1", "model_name: spanet\ntrain:\n  model: spanet\n  target: f1\n"),
                         ("confidence", "model: confidence\ntarget: recall\n"), ("old", "model: spanet\n")):
        run = tmp_path / "runs" / name
        run.mkdir(parents=True)
        (run / "config.yaml").write_text(config)
        (run / "metrics.csv").write_text("epoch,val_srcc\n1,0.5\n")
    page = write_report([tmp_path / "runs"], tmp_path / "report.html").read_text()
    rows = {name: row for row in re.findall(r"<tr>(.*?)</tr>", page) for name in ("spanet_f1", "confidence", "old")
            if f">{name}" in row}
    assert "predicted F1" in rows["spanet_f1"] and "predicted recall" in rows["confidence"]
    assert "predicted DQI" in rows["old"] and "<th>predicts</th>" in page
