"""dqi predict end to end: an image, a folder, a glob and a video, against the model run by hand; workers,
Ray and resume give the same CSV byte for byte."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import cv2
import numpy as np
import pandas as pd
import pytest
import torch

from dqi.cli import main
from dqi.inference.predict import predict_to_csv, predictions_journal
from dqi.inference.preprocess import preprocess, stack
from dqi.inference.runtime import Predictor
from dqi.models.checkpoint import load_model
from dqi.training.train import train
from tests.helpers import tiny_config, write_toy_labels


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("predict")
    labels = write_toy_labels(root / "images", n=12, seed=3)
    run = train(tiny_config(labels, root / "run", epochs=1))
    return root, run


def reference(run, images_bgr) -> np.ndarray:
    """The checkpoint's network on the preprocessed frames, without dqi.inference.predict or dqi.inference.runtime."""
    model, _ = load_model(run)
    batch = stack([preprocess(cv2.cvtColor(image, cv2.COLOR_BGR2RGB), model.config.preprocess)
                   for image in images_bgr])
    with torch.no_grad():
        return model({key: torch.from_numpy(value) for key, value in batch.items()}).numpy()


def test_single_image(setup, tmp_path):
    root, run = setup
    image = root / "images" / "frame_004.png"
    out = tmp_path / "one.csv"
    assert main(["predict", "--run", str(run), str(image), "--out", str(out)]) == 0
    table = pd.read_csv(out)
    assert list(table.columns) == ["source", "frame", "timestamp", "dqi"]
    assert table["source"].tolist() == [str(image)] and table["frame"].tolist() == [0]
    assert table["timestamp"].isna().all()
    assert table["dqi"][0] == pytest.approx(float(reference(run, [cv2.imread(str(image))])[0]), abs=1e-4)


def test_folder_with_unreadable_file_goes_on(setup, tmp_path, capsys):
    root, run = setup
    folder = tmp_path / "frames"
    folder.mkdir()
    images = [cv2.imread(str(root / "images" / f"frame_{i:03d}.png")) for i in range(5)]
    for i, image in enumerate(images):
        cv2.imwrite(str(folder / f"{i:02d}.png"), image)
    (folder / "02b.png").write_bytes(b"\x89PNG truncated")
    (folder / "notes.txt").write_text("not an image, not listed")
    out = tmp_path / "folder.csv"
    assert main(["predict", "--run", str(run), str(folder), "--out", str(out), "--batch-size", "2"]) == 1
    assert "02b.png frame 0: not a readable image" in capsys.readouterr().err
    table = pd.read_csv(out)
    assert table["source"].tolist() == [str(folder / f"{i:02d}.png") for i in range(5)]
    np.testing.assert_allclose(table["dqi"], reference(run, images), atol=1e-4)


def test_glob_and_batch_size_do_not_change_results(setup, tmp_path):
    root, run = setup
    pattern = str(root / "images" / "frame_00*.png")
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    assert main(["predict", "--run", str(run), pattern, "--out", str(a), "--batch-size", "3"]) == 0
    assert main(["predict", "--run", str(run), pattern, "--out", str(b), "--batch-size", "16"]) == 0
    table_a, table_b = pd.read_csv(a), pd.read_csv(b)
    assert len(table_a) == 10 and table_a["source"].is_monotonic_increasing
    np.testing.assert_allclose(table_a["dqi"], table_b["dqi"], atol=1e-4)


def test_video(setup, tmp_path):
    root, run = setup
    video = tmp_path / "drive.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    assert writer.isOpened()
    for i in range(6):
        writer.write(cv2.imread(str(root / "images" / f"frame_{i:03d}.png")))
    writer.release()
    capture = cv2.VideoCapture(str(video))
    decoded = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        decoded.append(frame)
    capture.release()
    assert len(decoded) == 6
    out = tmp_path / "video.csv"
    assert main(["predict", "--run", str(run), str(video), "--out", str(out), "--batch-size", "4"]) == 0
    table = pd.read_csv(out)
    assert table["frame"].tolist() == list(range(6))
    np.testing.assert_allclose(table["timestamp"], np.arange(6) / 10.0, atol=1e-6)
    np.testing.assert_allclose(table["dqi"], reference(run, decoded), atol=1e-4)


def test_onnx_model_predicts_without_torch(setup, tmp_path):
    root, run = setup
    from dqi.models.export import export_onnx

    model, _ = load_model(run)
    export_onnx(model, tmp_path / "model.onnx", check=False)
    image = root / "images" / "frame_001.png"
    out = tmp_path / "onnx.csv"
    code = ("import sys; from dqi.cli import main; "
            f"status = main(['predict', '--run', {str(tmp_path / 'model.onnx')!r}, {str(image)!r}, "
            f"'--out', {str(out)!r}]); "
            "assert 'torch' not in sys.modules, 'torch was imported'; sys.exit(status)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert pd.read_csv(out)["dqi"][0] == pytest.approx(float(reference(run, [cv2.imread(str(image))])[0]), abs=1e-3)


def test_missing_input_and_model(setup, tmp_path, capsys):
    _, run = setup
    assert main(["predict", "--run", str(run), str(tmp_path / "nothing.png"), "--out", str(tmp_path / "x.csv")]) == 2
    assert "input not found" in capsys.readouterr().err
    assert main(["predict", "--run", str(tmp_path / "norun"), str(tmp_path), "--out", str(tmp_path / "x.csv")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["predict", "--run", str(run), str(tmp_path / "*.nomatch"), "--out", str(tmp_path / "x.csv")]) == 2
    assert "matches no image" in capsys.readouterr().err


# ---------------------------------------------------------------- backends and resume (dqi._util.parallel)

@pytest.fixture(scope="module")
def onnx_model(setup):
    """The tiny run exported to ONNX: workers build it in milliseconds, where a checkpoint imports torch."""
    root, run = setup
    from dqi.models.export import export_onnx

    model, _ = load_model(run)
    export_onnx(model, root / "tiny.onnx", check=False)
    return root / "tiny.onnx"


def write_frames(setup, folder, n=7, corrupt="03b.png"):
    """n of the toy images as 00.png, 01.png ... and one corrupt PNG among them."""
    root, _ = setup
    folder.mkdir()
    for i in range(n):
        cv2.imwrite(str(folder / f"{i:02d}.png"), cv2.imread(str(root / "images" / f"frame_{i:03d}.png")))
    if corrupt:
        (folder / corrupt).write_bytes(b"\x89PNG truncated")
    return folder


def write_video(setup, path, n=6):
    root, _ = setup
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    for i in range(n):
        writer.write(cv2.imread(str(root / "images" / f"frame_{i:03d}.png")))
    writer.release()
    return path


def journal_lines(out):
    return predictions_journal(out).read_text().splitlines()


def test_workers_give_the_same_bytes_and_report_unreadable_images(setup, onnx_model, tmp_path, capsys):
    run = onnx_model
    folder = write_frames(setup, tmp_path / "frames")
    one = tmp_path / "one.csv"
    assert main(["predict", "--run", str(run), str(folder), "--out", str(one), "--batch-size", "3"]) == 1
    assert "03b.png frame 0: not a readable image" in capsys.readouterr().err
    two = tmp_path / "two.csv"
    written, failed = predict_to_csv(run, str(folder), two, batch=3, workers=2, block_size=2, progress=False)
    assert written == 7 and [(item.source, item.error) for item in failed] == [
        (str(folder / "03b.png"), "not a readable image (not a known image format)")]
    assert two.read_bytes() == one.read_bytes()
    table = pd.read_csv(one)
    assert table["source"].tolist() == [str(folder / f"{i:02d}.png") for i in range(7)]
    images = [cv2.imread(str(folder / f"{i:02d}.png")) for i in range(7)]
    np.testing.assert_allclose(table["dqi"], reference(setup[1], images), atol=1e-3)
    records = [json.loads(line) for line in journal_lines(two)[1:]]
    assert sorted((r["source"], "error" in r) for r in records) == sorted(
        [(str(folder / f"{i:02d}.png"), False) for i in range(7)] + [(str(folder / "03b.png"), True)])


def test_interrupted_run_resumes_only_the_missing_frames(setup, tmp_path):
    _, run = setup
    folder = write_frames(setup, tmp_path / "frames", corrupt=None)
    want = tmp_path / "want.csv"
    assert main(["predict", "--run", str(run), str(folder), "--out", str(want), "--batch-size", "2"]) == 0
    out = tmp_path / "out.csv"
    assert main(["predict", "--run", str(run), str(folder), "--out", str(out), "--batch-size", "2",
                 "--block-size", "4"]) == 0
    assert out.read_bytes() == want.read_bytes()
    lines = journal_lines(out)
    assert len(lines) == 1 + 7
    # killed while writing: 5 frames kept (the batch of frames 4-5 half done), one of them tampered
    kept = [json.loads(line) for line in lines[1:6]]
    kept[1]["dqi"] = 123.456789
    tampered = (kept[1]["source"], kept[1]["frame"])
    predictions_journal(out).write_text("\n".join([lines[0], *map(json.dumps, kept), lines[6][:20]]))
    out.unlink()
    assert main(["predict", "--run", str(run), str(folder), "--out", str(out), "--batch-size", "2",
                 "--workers", "2"]) == 0
    after = journal_lines(out)
    assert after[:6] == [lines[0], *map(json.dumps, kept)] and len(after) == 6 + 2, "only frames 5 and 6 again"
    got, expected = pd.read_csv(out), pd.read_csv(want)
    is_tampered = (got["source"] == tampered[0]).to_numpy()
    assert got["dqi"][is_tampered].tolist() == [123.456789]  # the journal's score was reused
    pd.testing.assert_frame_equal(got[~is_tampered], expected[~is_tampered], check_exact=True)


class RecordingPredictor(Predictor):
    """The real Predictor, noting the size of every network batch."""

    def __init__(self, path):
        super().__init__(path)
        self.batches: list[int] = []

    def predict(self, images_bgr):
        self.batches.append(len(images_bgr))
        return super().predict(images_bgr)


def test_network_batches_do_not_depend_on_block_size_or_resume(setup, onnx_model, tmp_path):
    folder = write_frames(setup, tmp_path / "frames", corrupt=None)
    predictor, out = RecordingPredictor(onnx_model), tmp_path / "out.csv"
    predict_to_csv(predictor, str(folder), out, batch=3, block_size=1, progress=False)
    assert predictor.batches == [3, 3, 1]  # frames 0-2, 3-5, 6
    lines = journal_lines(out)
    predictions_journal(out).write_text("\n".join(lines[:1 + 4]) + "\n")  # frames 0-3 kept
    predictor.batches.clear()
    predict_to_csv(predictor, str(folder), out, batch=3, block_size=8, progress=False)
    assert predictor.batches == [3, 1]  # the half-done batch 3-5 is scored whole, then 6
    assert len(journal_lines(out)) == 1 + 7  # but only frames 4-6 were written


def test_changed_settings_are_refused_until_restart(setup, tmp_path, capsys):
    _, run = setup
    folder = write_frames(setup, tmp_path / "frames", n=3, corrupt=None)
    out = tmp_path / "out.csv"
    assert main(["predict", "--run", str(run), str(folder), "--out", str(out), "--batch-size", "2"]) == 0
    before = out.read_bytes()
    capsys.readouterr()
    assert main(["predict", "--run", str(run), str(folder), "--out", str(out), "--batch-size", "3"]) == 2
    err = capsys.readouterr().err
    assert f"{predictions_journal(out)} was written with other settings (batch: [2] now [3])" in err
    assert "--restart" in err
    assert main(["predict", "--run", str(run / "last.pt"), str(folder), "--out", str(out), "--batch-size", "2"]) == 2
    assert "other settings (model" in capsys.readouterr().err
    assert out.read_bytes() == before  # a refused run leaves the CSV alone
    assert main(["predict", "--run", str(run), str(folder), "--out", str(out), "--batch-size", "3", "--restart"]) == 0
    header = json.loads(journal_lines(out)[0])
    assert header["batch"] == 3 and len(journal_lines(out)) == 1 + 3
    assert header["model_file"]["sha256"] == hashlib.sha256((run / "best.pt").read_bytes()).hexdigest()


def test_malformed_journal_line_names_the_line(setup, tmp_path, capsys):
    _, run = setup
    folder = write_frames(setup, tmp_path / "frames", n=3, corrupt=None)
    out = tmp_path / "out.csv"
    assert main(["predict", "--run", str(run), str(folder), "--out", str(out)]) == 0
    lines = journal_lines(out)
    predictions_journal(out).write_text("\n".join([lines[0], lines[1], '{"source": 3}', lines[2]]) + "\n")
    capsys.readouterr()
    assert main(["predict", "--run", str(run), str(folder), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{predictions_journal(out)}:3: malformed journal line" in err and "--restart" in err
    assert main(["predict", "--run", str(run), str(folder), "--out", str(out), "--ray-address", "auto"]) == 2
    assert "--ray-address needs --backend ray" in capsys.readouterr().err
    assert main(["predict", "--run", str(run), str(folder), "--out", str(out), "--block-size", "0"]) == 2


# `ray_cluster` (tests/conftest.py): a local Ray of 2 CPUs, skipped where Ray is absent

def test_ray_gives_the_same_bytes_for_images_and_a_resumed_video(setup, onnx_model, ray_cluster, tmp_path):
    run = onnx_model
    folder = write_frames(setup, tmp_path / "frames")
    local, remote = tmp_path / "local.csv", tmp_path / "ray.csv"
    assert main(["predict", "--run", str(run), str(folder), "--out", str(local), "--batch-size", "3"]) == 1
    assert main(["predict", "--run", str(run), str(folder), "--out", str(remote), "--batch-size", "3",
                 "--backend", "ray", "--workers", "2", "--block-size", "1"]) == 1
    assert remote.read_bytes() == local.read_bytes()

    video = write_video(setup, tmp_path / "drive.avi", n=6)
    local, remote = tmp_path / "video_local.csv", tmp_path / "video_ray.csv"
    assert main(["predict", "--run", str(run), str(video), "--out", str(local), "--batch-size", "2"]) == 0
    assert main(["predict", "--run", str(run), str(video), "--out", str(remote), "--batch-size", "2",
                 "--backend", "ray"]) == 0
    assert remote.read_bytes() == local.read_bytes()
    lines = journal_lines(remote)
    predictions_journal(remote).write_text("\n".join(lines[:4]) + "\n")  # frames 0-2 kept: 3-5 to do
    remote.unlink()
    assert main(["predict", "--run", str(run), str(video), "--out", str(remote), "--batch-size", "2",
                 "--backend", "ray", "--block-size", "2"]) == 0
    assert remote.read_bytes() == local.read_bytes()
    # only the missing frames were scored; Ray's blocks finish in any order
    assert sorted(json.loads(line)["frame"] for line in journal_lines(remote)[4:]) == [3, 4, 5]
    table = pd.read_csv(local)
    np.testing.assert_allclose(table["timestamp"], np.arange(6) / 10.0, atol=1e-6)


def test_predict_block_retried_after_its_ray_worker_is_killed(setup, onnx_model, ray_cluster, tmp_path):
    from functools import partial

    from dqi.inference.predict import _score_block, _Task
    from dqi.inference.runtime import PredictorRecipe
    from tests.worker_faults import records_despite_a_kill

    root, _ = setup
    paths = sorted(str(p) for p in (root / "images").glob("frame_*.png"))[:8]
    batches = [[_Task(path, 0, float("nan"), path) for path in paths[i:i + 2]] for i in range(0, 8, 2)]
    recipe = PredictorRecipe(str(onnx_model), threads=1)
    written = records_despite_a_kill(partial(_score_block, recipe), batches, tmp_path / "killed", block_size=4)
    assert sorted(r["source"] for r in written) == paths  # none lost, none twice
    assert sorted(written, key=lambda r: r["source"]) == _score_block(recipe, batches)  # batches kept whole


def test_images_dataset_spec_is_the_same_input(setup, tmp_path):
    root, run = setup
    pattern = str(root / "images" / "frame_00*.png")
    plain, spec = tmp_path / "plain.csv", tmp_path / "spec.csv"
    assert main(["predict", "--run", str(run), pattern, "--out", str(plain)]) == 0
    assert main(["predict", "--run", str(run), f"images:{pattern}", "--out", str(spec)]) == 0
    assert main(["predict", "--run", str(run), f"images:{root / 'images'}", "--out", str(tmp_path / "folder.csv")]) == 0
    pd.testing.assert_frame_equal(pd.read_csv(plain), pd.read_csv(spec))
    assert len(pd.read_csv(tmp_path / "folder.csv")) >= 10
