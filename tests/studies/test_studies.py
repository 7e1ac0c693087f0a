from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pandas as pd
import pytest
from scipy import stats as scipy_stats

from dqi.cli import main
from dqi.datasets import open_dataset
from dqi.detectors import create_detector
from dqi.errors import ConfigError, DataError
from dqi.quality.index import compute_dqi
from dqi.studies.artifact_study import parse_levels, run_artifact_study
from dqi.studies.show import run_show
from dqi.studies.stats import run_stats
from dqi.studies.validate import run_validate
from dqi.synth import artifacts, generate
from dqi.types import Boxes, GroundTruth

N_FRAMES = 16
N_SCENES = 5


def frame_image(index: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A small BGR road-like image with 1-4 box 'vehicles'; returns the image and their boxes."""
    height, width = 48, 128
    level = 40 + 12 * index  # darker to brighter frames
    image = np.full((height, width, 3), level, np.uint8)
    image[height // 2:] = level // 2
    boxes = []
    for _ in range(1 + index % 4):
        w, h = rng.integers(14, 30), rng.integers(10, 20)
        x, y = rng.integers(0, width - w), rng.integers(height // 3, height - h)
        cv2.rectangle(image, (int(x), int(y)), (int(x + w), int(y + h)), tuple(int(v) for v in rng.integers(0, 255, 3)),
                      -1)
        boxes.append([x, y, x + w, y + h])
    image = np.clip(image + rng.normal(0, 4, image.shape), 0, 255).astype(np.uint8)
    return image, np.asarray(boxes, np.float32)


@pytest.fixture(scope="module")
def label_file(tmp_path_factory):
    """Label rows as `dqi label` writes them, from real images, detections and `compute_dqi`."""
    root = tmp_path_factory.mktemp("labels")
    (root / "image_2").mkdir()
    (root / "dets").mkdir()
    rng = np.random.default_rng(0)
    rows = []
    for index in range(N_FRAMES):
        image, gt_boxes = frame_image(index, rng)
        path = root / "image_2" / f"{index:06d}.png"
        cv2.imwrite(str(path), image)
        keep = rng.random(len(gt_boxes)) < 0.3 + 0.7 * index / N_FRAMES  # brighter frames: more found
        det = gt_boxes[keep] + rng.normal(0, 1.0, (int(keep.sum()), 4)).astype(np.float32)
        det = np.concatenate([det, [[0, 0, 10, 10]]]).astype(np.float32) if index % 3 == 0 else det
        scores = rng.uniform(0.5, 1.0, len(det)).astype(np.float32)
        detections = Boxes(det, scores, ("car",) * len(det))
        ground_truth = GroundTruth(gt_boxes, ("car",) * len(gt_boxes))
        with open(root / "dets" / f"{index:06d}.txt", "w") as handle:
            for (x1, y1, x2, y2), score in zip(det, scores):
                handle.write(f"Car 0 0 0 {x1:.2f} {y1:.2f} {x2:.2f} {y2:.2f} 0 0 0 0 0 0 0 {score:.4f}\n")
        record = compute_dqi(image, detections, ground_truth)
        s = record.stats
        rows.append({"frame_id": f"{index:06d}", "image_path": str(path), "relative_path": path.name,
                     "dataset": "kitti", "dqi": record.dqi, "saliency_term": record.saliency_term,
                     "object_term": record.object_term, "n_counted": record.n_counted, "n_gt": s.n_gt,
                     "n_det": s.n_det, "tp": s.tp, "fp": s.fp, "fn": s.fn, "precision": s.precision,
                     "recall": s.recall, "f1": s.f1, "ap50": s.ap50,
                     "attr_timeofday": "night" if index < 6 else "day", "attr_exposure": float(index) / 10,
                     "settings_hash": "x", "dqi_version": "1"})
    table = pd.DataFrame(rows)
    table.to_parquet(root / "labels.parquet", index=False)
    return root / "labels.parquet"


def test_stats_match_pandas_reference(label_file, tmp_path):
    summary = pd.read_csv(run_stats([label_file], tmp_path))
    labels = pd.read_parquet(label_file)
    dataset = summary[summary.grouping == "dataset"].iloc[0]
    assert dataset.n == N_FRAMES
    assert dataset["mean"] == pytest.approx(labels.dqi.mean(), rel=1e-5)
    assert dataset["std"] == pytest.approx(labels.dqi.std(ddof=1), rel=1e-5)
    by_time = summary[summary.grouping == "attr_timeofday"].set_index("group")
    reference = labels.groupby("attr_timeofday").dqi.agg(["mean", "std", "count"])
    for name in ("day", "night"):
        assert by_time.loc[name, "mean"] == pytest.approx(reference.loc[name, "mean"], rel=1e-5)
        assert by_time.loc[name, "std"] == pytest.approx(reference.loc[name, "std"], rel=1e-5)
        assert by_time.loc[name, "n"] == reference.loc[name, "count"]
    # 16 distinct exposures: grouped into quintiles that cover every frame.
    exposure = summary[summary.grouping == "attr_exposure"]
    assert len(exposure) == 5 and exposure.n.sum() == N_FRAMES
    for name in ("hist_datasets", "hist_timeofday", "means_timeofday", "hist_exposure"):
        image = cv2.imread(str(tmp_path / f"{name}.png"))
        assert image is not None and image.std() > 5
    study = json.loads((tmp_path / "study.json").read_text())
    assert study["study"] == "stats" and "kitti" in study["summary"]


def test_a_study_cut_short_while_writing_leaves_no_done_marker(label_file, tmp_path, monkeypatch):
    """`dqi demo` skips a study whose study.json exists: a write of it that fails half-way leaves none."""
    from tests.helpers import cut_writes_short

    out = tmp_path / "stats"
    cut_writes_short(monkeypatch, "study.json")
    with pytest.raises(OSError, match="No space left"):
        main(["stats", "--labels", str(label_file), "--out", str(out)])
    assert not (out / "study.json").exists()
    assert (out / "summary.csv").is_file()  # the tables before it are whole
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == [], "no temporary file left behind"
    monkeypatch.undo()
    assert main(["stats", "--labels", str(label_file), "--out", str(out)]) == 0
    assert json.loads((out / "study.json").read_text())["study"] == "stats"


def test_stats_of_several_label_files(label_file, tmp_path):
    other = pd.read_parquet(label_file).head(10).assign(dataset="bdd100k", dqi=lambda t: t.dqi / 2)
    other.to_parquet(tmp_path / "bdd.parquet")
    same = pd.read_parquet(label_file).head(4)
    same.to_parquet(tmp_path / "kitti_part.parquet")
    summary = pd.read_csv(run_stats([label_file, tmp_path / "bdd.parquet", tmp_path / "kitti_part.parquet"],
                                    tmp_path / "out", by=["timeofday"]))
    datasets = summary[summary.grouping == "dataset"].set_index("group")
    # Two files of the same dataset name are told apart by their file names.
    assert set(datasets.index) == {"bdd100k", "kitti/labels", "kitti/kitti_part"}
    assert datasets.loc["bdd100k", "mean"] == pytest.approx(other.dqi.mean(), rel=1e-5)
    assert datasets.loc["kitti/kitti_part", "n"] == 4


def test_stats_bad_input(label_file, tmp_path):
    with pytest.raises(ConfigError, match="weather"):
        run_stats([label_file], tmp_path, by=["weather"])
    bad = pd.read_parquet(label_file)
    bad.loc[3, "dqi"] = np.nan
    bad.to_parquet(tmp_path / "bad.parquet")
    with pytest.raises(DataError, match=r"bad.parquet:4: 1 row\(s\) have a missing or non-finite dqi, the first row 4"):
        run_stats([tmp_path / "bad.parquet"], tmp_path / "out")
    (tmp_path / "corrupt.parquet").write_bytes(b"PAR1 not really")
    with pytest.raises(DataError, match="corrupt.parquet: cannot read label file"):
        run_stats([tmp_path / "corrupt.parquet"], tmp_path / "out")
    assert main(["stats", "--labels", str(tmp_path / "missing.parquet"), "--out", str(tmp_path / "o")]) == 2


def test_validate_matches_scipy(label_file, tmp_path):
    table = pd.read_csv(run_validate([label_file], tmp_path)).set_index(["score", "accuracy"])
    labels = pd.read_parquet(label_file)
    labels = labels[labels.n_gt >= 1]
    for metric in ("f1", "recall", "precision", "ap50"):
        row = table.loc[("dqi", metric)]
        srcc, srcc_p = scipy_stats.spearmanr(labels.dqi, labels[metric])
        plcc, plcc_p = scipy_stats.pearsonr(labels.dqi, labels[metric])
        assert row.srcc == pytest.approx(srcc, abs=1e-6) and row.plcc == pytest.approx(plcc, abs=1e-6)
        assert row.srcc_p == pytest.approx(srcc_p, rel=1e-4) and row.plcc_p == pytest.approx(plcc_p, rel=1e-4)
        assert row.n == len(labels)
        assert (tmp_path / f"scatter_{metric}.png").stat().st_size > 5_000
    object_row = table.loc[("object_term", "recall")]
    assert object_row.srcc == pytest.approx(scipy_stats.spearmanr(labels.object_term, labels.recall)[0], abs=1e-6)
    binned = pd.read_csv(tmp_path / "binned.csv")
    f1 = binned[binned.accuracy == "f1"]
    assert f1.n.sum() == len(labels) and list(f1.dqi_quintile) == [1, 2, 3, 4, 5]
    assert (f1.dqi_min.diff().dropna() > 0).all()
    with pytest.raises(ConfigError, match="against"):
        run_validate([label_file], tmp_path, against=["mAP"])


def test_show_draws_highest_lowest_and_random(label_file, tmp_path):
    selection = pd.read_csv(run_show([label_file], tmp_path, n=3, detections=label_file.parent / "dets"),
                            dtype={"frame_id": str})
    labels = pd.read_parquet(label_file)
    top = labels.sort_values("dqi", ascending=False).frame_id.head(3).tolist()
    bottom = labels.sort_values("dqi").frame_id.head(3).tolist()
    assert selection[selection.grid == "highest"].frame_id.tolist() == top
    assert selection[selection.grid == "lowest"].frame_id.tolist() == bottom
    assert len(selection[selection.grid == "random"]) == 3
    for name in ("highest", "lowest", "random"):
        image = cv2.imread(str(tmp_path / f"{name}.png"))
        assert image is not None and image.shape[0] > 200 and image.std() > 10
        # Boxes are drawn in green (0, 255, 102).
        green = (image[:, :, 1] > 200) & (image[:, :, 0] > 60) & (image[:, :, 0] < 150) & (image[:, :, 2] < 60)
        assert green.sum() > 20


def test_study_commands_run_from_the_cli(label_file, tmp_path, capsys):
    assert main(["stats", "--labels", str(label_file), "--out", str(tmp_path / "stats"), "--by", "timeofday"]) == 0
    assert "night" in capsys.readouterr().out
    assert main(["validate", "--labels", str(label_file), "--out", str(tmp_path / "validate"), "--against", "f1"]) == 0
    assert "srcc" in capsys.readouterr().out
    assert main(["show", "--labels", str(label_file), "--out", str(tmp_path / "show"), "--n", "2"]) == 0
    assert (tmp_path / "show" / "random.png").is_file()


# --- dqi artifacts -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A tiny synthetic KITTI dataset and a detections folder (ground truth jittered, some boxes missed)."""
    root = tmp_path_factory.mktemp("world")
    generate(root / "kitti", N_SCENES, seed=3, size=(192, 64), progress=False)
    dataset = open_dataset(f"kitti:{root / 'kitti'}")
    rng = np.random.default_rng(1)
    (root / "dets").mkdir()
    for frame in dataset.frames:
        truth = dataset.ground_truth(frame)
        lines = []
        for box, label, ignore in zip(truth.xyxy, truth.labels, truth.ignore):
            if ignore or rng.random() < 0.3:
                continue
            x1, y1, x2, y2 = box + rng.normal(0, 0.5, 4)
            lines.append(f"{label.capitalize()} 0 0 0 {max(0, x1):.2f} {max(0, y1):.2f} {x2:.2f} {y2:.2f} "
                         f"0 0 0 0 0 0 0 {rng.uniform(0.3, 1):.3f}")
        lines.append(f"Car 0 0 0 1 1 20 15 0 0 0 0 0 0 0 {rng.uniform(0.3, 1):.3f}")  # a false positive
        (root / "dets" / f"{frame.frame_id}.txt").write_text("\n".join(lines) + "\n")
    return root, dataset


def plain_map50(detections: dict, dataset, frames) -> float:
    """mAP@0.5 over frames by a plain loop: greedy matching by score, 101-point interpolated AP per class."""
    from dqi.quality.index import IGNORED, match_detections

    per_class: dict[str, list[tuple[float, bool]]] = {}
    n_gt: dict[str, int] = {}
    for frame in frames:
        truth = dataset.ground_truth(frame)
        for label, ignore in zip(truth.labels, truth.ignore):
            if not ignore:
                n_gt[label] = n_gt.get(label, 0) + 1
        boxes = detections[frame.frame_id]
        matching = match_detections(boxes, truth)
        for i in range(len(boxes)):
            if matching.outcome[i] != IGNORED:
                per_class.setdefault(boxes.labels[i], []).append((float(boxes.scores[i]), bool(matching.tp[i])))
    aps = []
    for label, count in n_gt.items():
        ranked = sorted(per_class.get(label, []), key=lambda item: -item[0])
        tp = fp = 0
        points = []
        for _, hit in ranked:
            tp, fp = tp + hit, fp + (not hit)
            points.append((tp / count, tp / (tp + fp)))
        samples = []
        for r in np.linspace(0, 1, 101):
            precisions = [p for rec, p in points if rec >= r]
            samples.append(max(precisions) if precisions else 0.0)
        aps.append(np.mean(samples))
    return float(np.mean(aps))


def test_parse_levels():
    assert parse_levels("0:1:0.25") == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert len(parse_levels("0:1:0.1")) == 11 and parse_levels("0:1:0.1")[-1] == 1.0
    assert parse_levels("1, 0.5,0") == [0.0, 0.5, 1.0]
    for bad in ("0:2:0.5", "0:1:0", "a,b", "-0.1"):
        with pytest.raises(ConfigError, match="--levels"):
            parse_levels(bad)


def test_study_tables_replay_and_resume(world, tmp_path):
    root, dataset = world
    detector = create_detector(f"file:{root / 'dets'}", dataset=dataset)
    out = tmp_path / "study"
    levels_path = run_artifact_study(dataset, detector, out, artifacts=["fog", "darken"], levels=[0, 0.5, 1],
                                     limit=4, settings={"detector": "file"}, progress=False)
    frames = pd.read_csv(out / "frames.csv", dtype={"frame_id": str})
    assert len(frames) == 2 * 3 * 4
    levels = pd.read_csv(levels_path)
    reference = frames.groupby(["artifact", "level"]).dqi.agg(["mean", "std"]).reset_index()
    merged = levels.merge(reference, on=["artifact", "level"])
    assert np.allclose(merged.dqi_mean, merged["mean"], rtol=1e-5) and np.allclose(merged.dqi_std, merged["std"],
                                                                                   rtol=1e-4)
    # Level 0 is the identity: the same DQI for both artifacts, and the plain DQI of the untouched frame.
    zero = frames[frames.level == 0].pivot(index="frame_id", columns="artifact", values="dqi")
    assert np.allclose(zero.fog, zero.darken)
    chosen = dataset.frames[:4]
    for frame in chosen:
        plain = compute_dqi(cv2.imread(frame.image_path), detector.detect([], [frame])[0], dataset.ground_truth(frame))
        assert zero.loc[frame.frame_id, "fog"] == pytest.approx(plain.dqi, rel=1e-5)
    # A fully dark frame has no saliency left: DQI 0; fog raises the lightness and changes DQI.
    assert np.allclose(frames[(frames.artifact == "darken") & (frames.level == 1)].dqi, 0.0, atol=1e-6)
    # The recorded parameters replay the altered frame and its DQI exactly.
    records = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    foggy = next(r for r in records if r["artifact"] == "fog" and r["level"] == 1.0)
    frame = dataset.frame(foggy["frame_id"])
    bgr = cv2.imread(frame.image_path)
    replayed = artifacts.apply("fog", bgr[:, :, ::-1].copy(), foggy["params"])[:, :, ::-1].copy()
    again = compute_dqi(replayed, detector.detect([], [frame])[0], dataset.ground_truth(frame))
    assert foggy["dqi"] == pytest.approx(again.dqi, rel=1e-9)
    # mAP@0.5 of each level against a plain implementation (file detections do not change with the image).
    expected_map = plain_map50(detector.detections, dataset, chosen)
    assert np.allclose(levels.map50, expected_map, atol=1e-9)
    summary = pd.read_csv(out / "summary.csv")
    darken = summary.set_index("artifact").loc["darken"]
    assert darken.measured == "falls" and darken.paper == "falls" and bool(darken.agrees)
    assert (out / "artifact_trends.png").stat().st_size > 10_000
    assert json.loads((out / "study.json").read_text())["study"] == "artifacts"

    # Resume: a finished record is kept as it is (marked here), a line cut short by a kill is redone.
    lines = (out / "frames.jsonl").read_text().splitlines()
    marked = json.loads(lines[0])
    marked["dqi"] = 999.0
    lines[0] = json.dumps(marked)
    (out / "frames.jsonl").write_text("\n".join(lines[:-1]) + "\n" + lines[-1][: len(lines[-1]) // 2])
    run_artifact_study(dataset, detector, out, artifacts=["fog", "darken"], levels=[0, 0.5, 1], limit=4,
                       settings={"detector": "file"}, progress=False)
    resumed = pd.read_csv(out / "frames.csv", dtype={"frame_id": str})
    assert len(resumed) == 24 and (resumed.dqi == 999.0).sum() == 1
    last = json.loads(lines[-1])
    redone = resumed[(resumed.artifact == last["artifact"]) & (resumed.level == last["level"])
                     & (resumed.frame_id == last["frame_id"])]
    assert redone.dqi.iloc[0] == pytest.approx(last["dqi"], rel=1e-9)
    with pytest.raises(ConfigError, match="other settings"):
        run_artifact_study(dataset, detector, out, artifacts=["fog"], levels=[0], settings={"detector": "other"},
                           progress=False)


def test_unreadable_frames_are_reported(world, tmp_path):
    root, _ = world
    broken = tmp_path / "broken"
    (broken / "image_2").mkdir(parents=True)
    (broken / "label_2").mkdir()
    for index in range(2):
        (broken / "image_2" / f"{index:06d}.png").write_bytes(b"not a png")
        (broken / "label_2" / f"{index:06d}.txt").write_text("Car 0 0 0 1 1 20 15 0 0 0 0 0 0 0\n")
    dataset = open_dataset(f"kitti:{broken}")
    detector = create_detector(f"file:{root / 'dets'}", dataset=open_dataset(f"kitti:{root / 'kitti'}"))
    with pytest.raises(DataError, match="no frame could be studied"):
        run_artifact_study(dataset, detector, tmp_path / "out", artifacts=["fog"], levels=[0, 1], progress=False)
    errors = pd.read_csv(tmp_path / "out" / "errors.csv", dtype=str)
    assert sorted(errors.frame_id) == ["000000", "000001"] and errors.error.str.contains("not a readable image").all()


def test_a_study_with_unreadable_frames_counts_the_frames_studied_and_exits_1(world, tmp_path, capsys):
    """Issue 40, row 3: 1 of 3 frames studied is `frames: 1` in study.json, one line naming the count, exit 1."""
    root, _ = world
    mixed = shutil.copytree(root / "kitti", tmp_path / "mixed", ignore=shutil.ignore_patterns("*.json"))
    frames = sorted((mixed / "image_2").glob("*.png"))
    for path in frames[1:]:
        path.write_bytes(b"not a png")
    argv = ["artifacts", "--dataset", f"kitti:{mixed}", "--detector", f"file:{root / 'dets'}", "--artifacts", "fog",
            "--levels", "0,1", "--out", str(tmp_path / "out"), "--workers", "1"]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert f"{len(frames) - 1} of {len(frames)} frames could not be studied" in err and "errors.csv" in err
    study = json.loads((tmp_path / "out" / "study.json").read_text())["settings"]
    assert study["frames"] == 1 and study["frames_failed"] == len(frames) - 1
    assert len(pd.read_csv(tmp_path / "out" / "errors.csv")) == len(frames) - 1
    for path in frames[1:]:  # the frames readable again: a rerun studies them all, and the errors file goes
        shutil.copy(root / "kitti" / "image_2" / path.name, path)
    assert main(argv) == 0
    assert json.loads((tmp_path / "out" / "study.json").read_text())["settings"]["frames"] == len(frames)
    assert not (tmp_path / "out" / "errors.csv").exists()


def test_artifacts_command(world, tmp_path, capsys):
    root, _ = world
    out = tmp_path / "cli"
    code = main(["artifacts", "--dataset", f"kitti:{root / 'kitti'}", "--detector", f"file:{root / 'dets'}",
                 "--artifacts", "brighten,speed", "--levels", "0,1", "--out", str(out), "--limit", "2"])
    assert code == 0
    text = capsys.readouterr().out
    assert "brighten" in text and "speed" in text
    assert len(pd.read_csv(out / "frames.csv")) == 2 * 2 * 2
    assert main(["artifacts", "--dataset", f"kitti:{root / 'kitti'}", "--detector", f"file:{root / 'dets'}",
                 "--artifacts", "fgo", "--out", str(tmp_path / "x")]) == 2
    assert "did you mean fog" in capsys.readouterr().err


def test_artifacts_kitti_difficulty_reaches_the_matching(world, tmp_path):
    from dqi.detectors.metrics import kitti_rules, match_detections

    root, dataset = world
    out = tmp_path / "hard"
    assert main(["artifacts", "--dataset", f"kitti:{root / 'kitti'}", "--detector", f"file:{root / 'dets'}",
                 "--artifacts", "fog", "--levels", "0", "--out", str(out), "--limit", "4",
                 "--kitti-difficulty", "hard"]) == 0
    assert json.loads((out / "settings.json").read_text())["kitti_difficulty"] == "hard"
    frames = pd.read_csv(out / "frames.csv", dtype={"frame_id": str}).set_index("frame_id")
    detector = create_detector(f"file:{root / 'dets'}", dataset=dataset)
    fewer = 0
    for frame in dataset.frames[:4]:
        truth, found = dataset.ground_truth(frame), detector.detect([], [frame])[0]
        hard = match_detections(found, truth, rules=kitti_rules("hard"))
        assert (frames.loc[frame.frame_id, "n_gt"], frames.loc[frame.frame_id, "tp"]) == (hard.n_gt, hard.tp.sum())
        fewer += hard.n_gt < match_detections(found, truth).n_gt
    assert fewer > 0  # the synthetic world has small and occluded objects that "hard" leaves out


def test_artifacts_with_workers_and_ray_write_the_same_tables(world, tmp_path, ray_cluster):
    """2 local processes, and Ray resuming a journal the local backend began, give byte-identical tables."""
    root, _ = world
    args = ["artifacts", "--dataset", f"kitti:{root / 'kitti'}", "--detector", f"file:{root / 'dets'}",
            "--artifacts", "fog,darken", "--levels", "0,0.5,1", "--limit", "3", "--batch-size", "2"]
    tables = ("frames.csv", "levels.csv", "summary.csv")
    assert main([*args, "--out", str(tmp_path / "one")]) == 0
    want = {name: (tmp_path / "one" / name).read_bytes() for name in tables}
    assert main([*args, "--out", str(tmp_path / "two"), "--workers", "2"]) == 0
    assert {name: (tmp_path / "two" / name).read_bytes() for name in tables} == want

    ray_out = tmp_path / "ray"
    ray_out.mkdir()
    for name in ("settings.json", "frames.jsonl"):
        (ray_out / name).write_bytes((tmp_path / "one" / name).read_bytes())
    journal = (ray_out / "frames.jsonl").read_text().splitlines(keepends=True)
    assert len(journal) == 2 * 3 * 3
    (ray_out / "frames.jsonl").write_text("".join(journal[:5]) + journal[5][:30])  # killed mid-line
    assert main([*args, "--out", str(ray_out), "--backend", "ray", "--workers", "2"]) == 0
    assert {name: (ray_out / name).read_bytes() for name in tables} == want
    keys = [tuple(json.loads(line)[k] for k in ("artifact", "level", "frame_id"))
            for line in (ray_out / "frames.jsonl").read_text().splitlines()]
    assert len(keys) == len(set(keys)) == 2 * 3 * 3, "every record once: none lost, none written twice"


def test_study_block_retried_after_its_ray_worker_is_killed(world, tmp_path, ray_cluster):
    from functools import partial
    from operator import itemgetter

    from dqi.detectors import DetectorRecipe
    from dqi.studies.artifact_study import StudyJob, study_block
    from tests.worker_faults import records_despite_a_kill

    root, dataset = world
    job = StudyJob(DetectorRecipe(f"file:{root / 'dets'}", dataset=f"kitti:{root / 'kitti'}"), None, seed=0)
    items = [(artifact, level, frame, dataset.ground_truth(frame))
             for artifact in ("fog", "speed") for level in (0.5, 1.0) for frame in dataset.frames[:3]]
    written = records_despite_a_kill(partial(study_block, job), items, tmp_path / "killed", block_size=4)
    key = itemgetter("artifact", "level", "frame_id")
    assert sorted(map(key, written)) == sorted((a, v, f.frame_id) for a, v, f, _ in items)  # none lost or twice
    assert sorted(written, key=key) == sorted(study_block(job, items), key=key)
