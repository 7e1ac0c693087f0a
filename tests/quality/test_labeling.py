"""`dqi label` end to end on a tiny KITTI dataset the tests write: rows, resume, failures, refusals."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from dqi.cli import main
from dqi.datasets import open_dataset, read_detections
from dqi.datasets.classmap import ClassMap
from dqi.errors import DataError
from dqi.quality.index import compute_dqi
from dqi.quality.labeling import COLUMNS, label_dataset
from tests.helpers import HEIGHT, WIDTH, png_claiming, write_dataset


@pytest.fixture
def kitti(tmp_path):
    return write_dataset(tmp_path / "kitti")


def expected_rows(root: Path, detections_path: Path, mode: str = "tp") -> dict[str, dict]:
    """The row values computed directly with compute_dqi, frame by frame."""
    dataset = open_dataset(f"kitti:{root}")
    detections = read_detections(detections_path, dataset)
    rows = {}
    for frame in dataset.frames:
        record = compute_dqi(cv2.imread(frame.image_path), detections[frame.frame_id], dataset.ground_truth(frame),
                             mode=mode)
        rows[frame.frame_id] = {"dqi": record.dqi, "saliency_term": record.saliency_term,
                                "object_term": record.object_term, "n_counted": record.n_counted,
                                "tp": record.stats.tp, "fp": record.stats.fp, "ap50": record.stats.ap50}
    return rows


def check_rows(table: pd.DataFrame, want: dict[str, dict]) -> None:
    assert table["frame_id"].tolist() == sorted(want)
    for row in table.to_dict("records"):
        for key, value in want[row["frame_id"]].items():
            assert row[key] == pytest.approx(value, rel=1e-12, abs=1e-12), (row["frame_id"], key)


def test_label_writes_one_row_per_frame_with_the_design_columns(kitti, tmp_path):
    root, results, _ = kitti
    out = tmp_path / "labels.parquet"
    labels_json = tmp_path / "labels.json"
    status = main(["label", "--dataset", f"kitti:{root}", "--detections", str(results), "--out", str(out),
                   "--workers", "1", "--json", str(labels_json), "--no-progress"])
    assert status == 0
    table = pd.read_parquet(out)
    assert list(table.columns) == [*COLUMNS, "attr_weather", "attr_timeofday", "settings_hash", "dqi_version"]
    check_rows(table, expected_rows(root, results))
    first = table.iloc[0]
    assert first["image_path"] == str((root / "image_2" / "000000.png").resolve())
    assert first["relative_path"] == "000000.png" and first["dataset"] == "kitti"
    assert first["attr_weather"] == "clear" and first["attr_timeofday"] == "night"
    assert table["n_gt"].tolist() == [2] * 6 and table["n_det"].tolist() == [3] * 6
    assert (table["tp"] + table["fn"] == table["n_gt"]).all()
    assert table["settings_hash"].nunique() == 1 and (table["dqi_version"] == "1").all()
    assert (table["dqi"] > table["saliency_term"]).any()  # some true positives add an object term
    authors = json.loads(labels_json.read_text())
    assert authors == [{"image_id": r, "perceptual_score": pytest.approx(d)}
                       for r, d in zip(table["relative_path"], table["dqi"])]
    assert not (tmp_path / "labels.parquet.partial").exists()
    assert not (tmp_path / "labels.errors.csv").exists()  # no failed frame, no errors file (issue 40, row 12)


def test_coco_results_and_two_workers_give_the_same_rows(kitti, tmp_path):
    root, results, coco = kitti
    one = label_dataset(f"kitti:{root}", results, tmp_path / "a.parquet", workers=1, progress=False, block_size=2)
    two = label_dataset(f"kitti:{root}", coco, tmp_path / "b.parquet", workers=2, progress=False, block_size=2)
    a, b = pd.read_parquet(one.out), pd.read_parquet(two.out)
    # the same detections written two ways: equal up to the KITTI files' 2-decimal boxes
    assert a["tp"].tolist() == b["tp"].tolist()
    np.testing.assert_allclose(a["dqi"], b["dqi"], rtol=2e-2)
    check_rows(b, expected_rows(root, coco))
    mode_all = label_dataset(f"kitti:{root}", coco, tmp_path / "c.parquet", mode="all", workers=2, progress=False)
    c = pd.read_parquet(mode_all.out)
    assert (c["n_counted"] == c["n_det"]).all() and (c["object_term"] >= b["object_term"]).all()
    assert c["settings_hash"].iloc[0] != b["settings_hash"].iloc[0]


def test_resume_after_a_limit_computes_only_the_rest(kitti, tmp_path):
    root, results, _ = kitti
    out = tmp_path / "labels.parquet"
    # once through the installed command in a subprocess: stops after 2 frames, output not written
    command = [sys.executable, "-m", "dqi.cli", "label", "--dataset", f"kitti:{root}", "--detections", str(results),
               "--out", str(out), "--workers", "1", "--stop-after", "2", "--block-size", "1"]
    first = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert first.returncode == 0, first.stderr
    assert "run again to finish" in first.stderr
    assert not out.exists()
    journal = pd.concat([pd.read_parquet(p) for p in sorted((tmp_path / "labels.parquet.partial").glob("*.parquet"))])
    assert journal["frame_id"].tolist() == ["000000", "000001"]
    result = label_dataset(f"kitti:{root}", results, out, workers=2, progress=False)
    assert (result.n_resumed, result.n_computed, result.complete) == (2, 4, True)
    check_rows(pd.read_parquet(out), expected_rows(root, results))
    again = label_dataset(f"kitti:{root}", results, out, workers=1, progress=False)  # all in the output already
    assert (again.n_resumed, again.n_computed) == (6, 0)


def test_resume_after_kill(tmp_path):
    root, results, _ = write_dataset(tmp_path / "kitti", n=24, size=(320, 240))
    out = tmp_path / "labels.parquet"
    journal = tmp_path / "labels.parquet.partial"
    command = [sys.executable, "-m", "dqi.cli", "label", "--dataset", f"kitti:{root}", "--detections", str(results),
               "--out", str(out), "--workers", "1", "--block-size", "1", "--journal-every", "2", "--no-progress"]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while not list(journal.glob("rows-*.parquet")) and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    process.send_signal(signal.SIGKILL)
    process.wait()
    killed_early = not out.exists()
    before = len(pd.concat([pd.read_parquet(p) for p in journal.glob("rows-*.parquet")])) if killed_early else 24
    result = label_dataset(f"kitti:{root}", results, out, workers=1, progress=False)
    assert result.n_resumed == before and result.n_computed == 24 - before
    table = pd.read_parquet(out)
    assert table["frame_id"].tolist() == [f"{i:06d}" for i in range(24)]  # nothing lost, nothing twice
    assert killed_early, "the run finished before it could be killed; make the dataset larger"


def test_failed_frames_are_listed_and_the_others_go_on(kitti, tmp_path):
    root, results, _ = kitti
    (root / "image_2" / "000002.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    label = root / "label_2" / "000004.txt"
    label.write_text(label.read_text() + "Car 0.0 0 -1.57 10 10 20\n")  # 7 fields
    out = tmp_path / "labels.parquet"
    errors = tmp_path / "failed.csv"
    status = main(["label", "--dataset", f"kitti:{root}", "--detections", str(results), "--out", str(out),
                   "--errors", str(errors), "--workers", "2", "--no-progress"])
    assert status == 1
    table = pd.read_parquet(out)
    assert table["frame_id"].tolist() == ["000000", "000001", "000003", "000005"]
    failed = list(csv.DictReader(errors.open()))
    assert [row["frame_id"] for row in failed] == ["000002", "000004"]
    assert failed[0]["file"].endswith("000002.png") and "not a readable image" in failed[0]["reason"]
    assert failed[1]["file"].endswith("000004.txt") and ":4:" in failed[1]["reason"]
    assert "expected 15 or 16" in failed[1]["reason"]
    # fixed, the next run computes only the two failed frames
    label.write_text("\n".join(label.read_text().splitlines()[:3]) + "\n")
    cv2.imwrite(str(root / "image_2" / "000002.png"), np.full((HEIGHT, WIDTH, 3), 128, np.uint8))
    result = label_dataset(f"kitti:{root}", results, out, errors_path=errors, workers=1, progress=False)
    assert (result.n_resumed, result.n_computed, len(result.errors)) == (4, 2, 0)
    assert len(pd.read_parquet(out)) == 6 and not errors.exists()  # the earlier failures are labelled now


def test_other_settings_refuse_to_mix_unless_restart(kitti, tmp_path, capsys):
    root, results, _ = kitti
    out = tmp_path / "labels.parquet"
    label_dataset(f"kitti:{root}", results, out, workers=1, progress=False, stop_after=3)
    args = ["label", "--dataset", f"kitti:{root}", "--detections", str(results), "--out", str(out), "--workers", "1",
            "--no-progress", "--iou", "0.7"]
    assert main(args) == 2
    assert "other settings" in capsys.readouterr().err
    assert main([*args, "--restart"]) == 0
    assert pd.read_parquet(out)["settings_hash"].nunique() == 1
    assert main(args[:-2] + ["--class-agnostic"]) == 2  # now the finished output refuses
    assert "other settings" in capsys.readouterr().err


def test_class_map_changes_what_matches(kitti, tmp_path):
    root, results, _ = kitti
    yaml_path = tmp_path / "map.yaml"
    yaml_path.write_text("kitti: {Pedestrian: null}\n")
    out = tmp_path / "labels.parquet"
    assert main(["label", "--dataset", f"kitti:{root}", "--detections", str(results), "--out", str(out),
                 "--class-map", str(yaml_path), "--workers", "1", "--no-progress"]) == 0
    table = pd.read_parquet(out)
    assert table["n_gt"].tolist() == [1] * 6 and table["n_det"].tolist() == [2] * 6
    assert ClassMap.from_yaml(yaml_path).map("kitti", "Pedestrian") is None


def test_kitti_difficulty_is_a_setting_and_leaves_low_objects_neither_found_nor_missed(kitti, tmp_path, capsys):
    from dqi.detectors.metrics import kitti_rules

    root, results, _ = kitti
    default, moderate = tmp_path / "default.parquet", tmp_path / "moderate.parquet"
    base = ["label", "--dataset", f"kitti:{root}", "--detections", str(results), "--workers", "1", "--no-progress"]
    assert main([*base, "--out", str(default)]) == 0
    assert main([*base, "--out", str(moderate), "--kitti-difficulty", "moderate", "--stop-after", "2"]) == 0
    settings = json.loads((tmp_path / "moderate.parquet.partial" / "settings.json").read_text())
    assert settings["kitti_difficulty"] == "moderate" and settings["stats_version"] == 2
    assert main([*base, "--out", str(moderate), "--stop-after", "2"]) == 2  # the journal's difficulty differs
    assert "other settings" in capsys.readouterr().err
    assert main([*base, "--out", str(moderate), "--kitti-difficulty", "moderate"]) == 0
    plain, levelled = pd.read_parquet(default), pd.read_parquet(moderate)
    assert plain["settings_hash"].iloc[0] != levelled["settings_hash"].iloc[0]
    # every object of these frames is under 25 px: at "moderate" none counts, no detection is TP or FP
    assert (plain["n_gt"] == 2).all() and (plain["tp"] > 0).any()
    assert (levelled[["n_gt", "tp", "fp", "fn", "n_counted"]] == 0).all().all()
    assert (levelled["dqi"] == levelled["saliency_term"]).all()
    dataset = open_dataset(f"kitti:{root}")
    detections = read_detections(results, dataset)
    for row in levelled.to_dict("records"):
        frame = dataset.frame(row["frame_id"])
        record = compute_dqi(cv2.imread(frame.image_path), detections[frame.frame_id], dataset.ground_truth(frame),
                             rules=kitti_rules("moderate"))
        assert row["dqi"] == pytest.approx(record.dqi, rel=1e-12)


def test_kitti_difficulty_needs_a_kitti_dataset(tmp_path, capsys):
    from tests.helpers import write_image

    write_image(tmp_path / "images" / "a.jpg", 64, 48)
    labels, predictions = tmp_path / "labels.json", tmp_path / "preds.json"
    labels.write_text(json.dumps([{"name": "a.jpg", "labels": []}]))
    predictions.write_text("[]")
    assert main(["label", "--dataset", f"bdd100k:{labels}@{tmp_path / 'images'}", "--detections", str(predictions),
                 "--out",
                 str(tmp_path / "l.parquet"), "--kitti-difficulty", "easy", "--no-progress"]) == 2
    assert "needs a kitti: dataset" in capsys.readouterr().err


def test_bad_flags_and_inputs_exit_2(kitti, tmp_path, capsys):
    root, results, _ = kitti
    out = str(tmp_path / "labels.parquet")
    assert main(["label", "--dataset", f"kitty:{root}", "--detections", str(results), "--out", out]) == 2
    assert "did you mean kitti" in capsys.readouterr().err
    assert main(["label", "--dataset", f"kitti:{root}", "--detections", str(results), "--out", out,
                 "--iou", "0"]) == 2
    assert "--iou" in capsys.readouterr().err
    # A bad detection entry fails its frame (errors file, exit 1), not the run.
    bad = results / "000001.txt"
    bad.write_text(bad.read_text() + "Car 0 0 0 1 1 5 5 1 1 1 1 1 1 1 nan\n")
    assert main(["label", "--dataset", f"kitti:{root}", "--detections", str(results), "--out", out,
                 "--workers", "1", "--no-progress"]) == 1
    failed = list(csv.DictReader(open(tmp_path / "labels.errors.csv", encoding="utf-8")))
    assert [row["frame_id"] for row in failed] == ["000001"]
    assert failed[0]["file"].endswith("000001.txt") and "000001.txt:4" in failed[0]["reason"] \
        and "nan" in failed[0]["reason"]
    assert "000001" not in pd.read_parquet(out)["frame_id"].tolist() and len(pd.read_parquet(out)) == 5


def test_a_forged_image_header_fails_its_frame_not_the_dataset(kitti, tmp_path):
    """A PNG claiming 40000 x 40000 pixels (PIL's DecompressionBombError) is one failed frame."""
    root, results, _ = kitti
    (root / "image_2" / "000003.png").write_bytes(png_claiming(40000, 40000))
    dataset = open_dataset(f"kitti:{root}")
    assert len(dataset.frames) == 6 and (dataset.frame("000003").width, dataset.frame("000003").height) == (0, 0)
    out = tmp_path / "labels.parquet"
    assert main(["label", "--dataset", f"kitti:{root}", "--detections", str(results), "--out", str(out),
                 "--workers", "2", "--no-progress"]) == 1
    failed = list(csv.DictReader(open(tmp_path / "labels.errors.csv", encoding="utf-8")))
    assert [row["frame_id"] for row in failed] == ["000003"]
    assert failed[0]["file"].endswith("000003.png") and "decompression bomb" in failed[0]["reason"]
    assert pd.read_parquet(out)["frame_id"].tolist() == ["000000", "000001", "000002", "000004", "000005"]


def test_a_bad_detection_entry_fails_its_frame_on_a_1x1_image(kitti, tmp_path):
    """A box wholly outside a 1x1 image fails that frame only; a box covering the pixel is labelled."""
    root, _, coco_path = kitti
    for frame_id in ("000006", "000007"):
        cv2.imwrite(str(root / "image_2" / f"{frame_id}.png"), np.full((1, 1, 3), 200, np.uint8))
        (root / "label_2" / f"{frame_id}.txt").write_text("")
    entries = json.loads(coco_path.read_text())
    entries += [{"image_id": 6, "category_id": 3, "bbox": [1.0, 0.0, 0.5, 1.0], "score": 0.9},
                {"image_id": 7, "category_id": 3, "bbox": [0.0, 0.0, 1.0, 1.0], "score": 0.8}]
    detections = tmp_path / "detections.json"
    detections.write_text(json.dumps(entries))
    out = tmp_path / "labels.parquet"
    assert main(["label", "--dataset", f"kitti:{root}", "--detections", str(detections), "--out", str(out),
                 "--mode", "all", "--workers", "1", "--no-progress"]) == 1
    failed = list(csv.DictReader(open(tmp_path / "labels.errors.csv", encoding="utf-8")))
    assert [row["frame_id"] for row in failed] == ["000006"]
    assert failed[0]["file"] == str(detections) and "lies wholly outside the 1x1 image" in failed[0]["reason"]
    table = pd.read_parquet(out).set_index("frame_id")
    assert sorted(table.index) == [f"{i:06d}" for i in range(6)] + ["000007"]
    assert table.loc["000007", "n_det"] == 1 and table.loc["000007", "n_counted"] == 1
    # Without a caller that can fail one frame, the file as a whole is refused, naming the entry.
    with pytest.raises(DataError, match=r"detections.json: entry \d+: box .* lies wholly outside the 1x1 image"):
        read_detections(detections, open_dataset(f"kitti:{root}"))
