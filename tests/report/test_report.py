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


def _monitor_records(path, *, summary=True):
    """A `dqi monitor` records file: 20 frames at 10 frames/s, low from frame 8 to 13, one alarm."""
    lines = []
    for i in range(20):
        raw = 0.2 if 8 <= i <= 13 else 0.8
        lines.append({"type": "frame", "frame": i, "timestamp": i / 10, "raw": raw, "ema": raw, "window_mean": raw,
                      "alarm": 10 <= i <= 15})
    lines.append({"type": "alarm", "start_frame": 8, "start_time": 0.8, "end_frame": 13, "end_time": 1.3,
                  "min_score": 0.2})
    if summary:
        lines.append({"type": "summary", "status": "ok", "frames_processed": 20, "frames_dropped": 0, "fps": 9.5,
                      "alarm_events": 1, "alarmed_s": 0.6, "threshold": 0.5, "target": "f1",
                      "flagger": "detection_summary_f1", "latency_ms": {}})
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))
    return path


def test_paths_are_relative_to_the_reports_folder(tmp_path):
    run, _ = make_folders(tmp_path / "work")
    (run / "config.yaml").write_text(f"model:\n  name: spanet\n  preset: small\n"
                                     f"labels: {tmp_path}/work/data/l.parquet\ndataset: kitti:{tmp_path}/work/world\n")
    out = tmp_path / "work" / "reports" / "report.html"
    page = write_report([tmp_path / "work" / "runs", tmp_path / "work" / "study"], out).read_text()
    assert str(tmp_path) not in page  # nothing of this machine's absolute paths
    assert "from ../runs, ../study" in page and "training curves of ../runs/spanet_small" in page
    assert "config of ../runs/spanet_small" in page
    assert "labels: ../data/l.parquet" in page and "dataset: kitti:../world" in page  # inside the config too


def test_a_closed_form_fit_shows_its_table_not_training_curves(tmp_path):
    run = tmp_path / "runs" / "confidence"
    run.mkdir(parents=True)
    (run / "config.yaml").write_text("model: confidence\ntarget: f1\n")
    (run / "metrics.csv").write_text("split,n,r2,srcc,plcc,krcc,rmse\ntrain,33,0.84,0.7961,0.91,0.64,0.088\n"
                                     "val,7,-1.12,0.5714,0.56,0.43,0.145\n")
    (run / "linear.json").write_text(json.dumps({"name": "confidence", "features": ["mean_score"], "coef": [0.9123],
                                                 "intercept": 0.05, "target": "f1"}))
    page = write_report([tmp_path / "runs"], tmp_path / "report.html").read_text()
    assert "training curves" not in page and "data:image/png" not in page  # no figure: nothing to draw
    assert "a closed-form fit (least squares, no epochs)" in page and "0.7961" in page and "0.9123" in page
    row = next(r for r in re.findall(r"<tr>(.*?)</tr>", page) if ">confidence" in r)
    assert "0.5714" in row and "the fit (validation)" in row  # its validation row, not a "best epoch"


def test_each_figure_says_what_good_looks_like(tmp_path):
    make_folders(tmp_path)
    page = write_report([tmp_path], tmp_path / "report.html").read_text()
    captions = re.findall(r"<figcaption>(.*?)</figcaption>", page)
    assert len(captions) == 3 and all("<br>" in caption for caption in captions), captions
    assert any("validation loss falls" in c for c in captions)  # the training curves
    assert any("falls steadily as each artifact strengthens" in c for c in captions)  # the artifacts study's
    assert any("heavy overlap" in c for c in captions)  # the histogram
    from dqi.report.page import figure_guide

    assert figure_guide("roc.png").startswith("Good: the curve hugs the top-left")
    assert figure_guide("frames.png", "show").startswith("Frames with their boxes")
    assert figure_guide("scatter_ap50.png") and figure_guide("unknown.png") == ""


def test_a_monitored_stream_gets_its_section(tmp_path):
    _monitor_records(tmp_path / "drive" / "records.jsonl")
    _monitor_records(tmp_path / "drive" / "killed.jsonl", summary=False)
    (tmp_path / "drive" / "other.jsonl").write_text('{"dqi_predict_journal": 1}\n')  # a journal, not records
    page = write_report([tmp_path / "drive"], tmp_path / "report.html").read_text()
    assert "Monitored streams (dqi monitor)" in page
    assert "<h3>drive/records.jsonl</h3>" in page and "<h3>drive/killed.jsonl</h3>" in page and "other" not in page
    assert "predicted F1 over time, drive/records.jsonl" in page and "threshold" in page
    assert "detection_summary_f1" in page and "seconds alarmed" in page and "0.6" in page
    assert "no summary record: the stream was cut short" in page.lower()
    alarm_rows = [r for r in re.findall(r"<tr>(.*?)</tr>", page) if r.startswith("<td>1</td><td>8</td>")]
    assert len(alarm_rows) == 2 and "1.3" in alarm_rows[0]  # start frame 8, end 1.3 s, in both files
    links = re.findall(r"src='(data:image/png;base64,[^']*)'", page)
    assert len(links) == 2
    import base64

    png = cv2.imdecode(np.frombuffer(base64.b64decode(links[0].split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
    reddish = (png[:, :, 2].astype(int) - png[:, :, 1] > 20) & (png[:, :, 2] > 200)
    assert reddish.mean() > 0.01  # the shaded alarm


def test_a_stream_with_its_annotated_video_links_it_and_shows_its_frames(tmp_path):
    from dqi.monitor.video import AnnotatedWriter

    records = _monitor_records(tmp_path / "drive" / "drive.jsonl")
    writer = AnnotatedWriter(tmp_path / "drive" / "drive.avi", 10.0, threshold=0.5, target="f1")
    for i in range(20):  # frame i carries i as its brightness, so a shown tile says which frame it is
        writer.write(np.full((60, 160, 3), 10 * i, np.uint8), 0.8, 0.8, 10 <= i <= 15)
    writer.close()
    _monitor_records(tmp_path / "drive" / "no_video.jsonl")
    page = write_report([tmp_path / "drive"], tmp_path / "report.html").read_text()
    assert page.count("The annotated video: <a href='drive/drive.avi'>") == 1  # relative, only beside its records
    assert "frames of drive/drive.avi" in page
    assert len(re.findall(r"src='data:image/png", page)) == 3  # two timelines and one strip
    from dqi.report.monitor import filmstrip_frames, read_records

    frames, _, _ = read_records(records)
    assert filmstrip_frames(frames, 10.0) == [0, 10, 16]  # a second before the alarm, its first frame, cleared
    assert filmstrip_frames([{"alarm": False}] * 3, 10.0) == [0, 1, 2]


def test_a_broken_monitor_record_names_the_file_and_line(tmp_path):
    path = _monitor_records(tmp_path / "drive" / "records.jsonl")
    lines = path.read_text().splitlines()
    lines[3] = '{"type": "frame", "frame": 3, "timestamp": "soon"}'
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"records\.jsonl:4.*timestamp"):
        write_report([tmp_path / "drive"], tmp_path / "report.html")
