"""dqi predict end to end: an image, a folder, a glob and a video, against the model run by hand."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pandas as pd
import pytest
import torch

from dqi.cli import main
from dqi.models.checkpoint import load_model
from dqi.preprocess import preprocess, stack
from dqi.train import train
from test_train import tiny_config, write_toy_labels


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("predict")
    labels = write_toy_labels(root / "images", n=12, seed=3)
    run = train(tiny_config(labels, root / "run", epochs=1))
    return root, run


def reference(run, images_bgr) -> np.ndarray:
    """The checkpoint's network on the preprocessed frames, without dqi.predict or dqi.runtime."""
    model, _ = load_model(run)
    batch = stack([preprocess(cv2.cvtColor(image, cv2.COLOR_BGR2RGB), model.config.preprocess)
                   for image in images_bgr])
    with torch.no_grad():
        return model({key: torch.from_numpy(value) for key, value in batch.items()}).numpy()


def test_single_image(setup, tmp_path):
    root, run = setup
    image = root / "images" / "frame_004.png"
    out = tmp_path / "one.csv"
    assert main(["predict", str(run), str(image), "--out", str(out)]) == 0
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
    assert main(["predict", str(run), str(folder), "--out", str(out), "--batch", "2"]) == 1
    assert "02b.png frame 0: not a readable image" in capsys.readouterr().err
    table = pd.read_csv(out)
    assert table["source"].tolist() == [str(folder / f"{i:02d}.png") for i in range(5)]
    np.testing.assert_allclose(table["dqi"], reference(run, images), atol=1e-4)


def test_glob_and_batch_size_do_not_change_results(setup, tmp_path):
    root, run = setup
    pattern = str(root / "images" / "frame_00*.png")
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    assert main(["predict", str(run), pattern, "--out", str(a), "--batch", "3"]) == 0
    assert main(["predict", str(run), pattern, "--out", str(b), "--batch", "16"]) == 0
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
    assert main(["predict", str(run), str(video), "--out", str(out), "--batch", "4"]) == 0
    table = pd.read_csv(out)
    assert table["frame"].tolist() == list(range(6))
    np.testing.assert_allclose(table["timestamp"], np.arange(6) / 10.0, atol=1e-6)
    np.testing.assert_allclose(table["dqi"], reference(run, decoded), atol=1e-4)


def test_onnx_model_predicts_without_torch(setup, tmp_path):
    root, run = setup
    from dqi.export import export_onnx

    model, _ = load_model(run)
    export_onnx(model, tmp_path / "model.onnx", check=False)
    image = root / "images" / "frame_001.png"
    out = tmp_path / "onnx.csv"
    code = ("import sys; from dqi.cli import main; "
            f"status = main(['predict', {str(tmp_path / 'model.onnx')!r}, {str(image)!r}, '--out', {str(out)!r}]); "
            "assert 'torch' not in sys.modules, 'torch was imported'; sys.exit(status)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert pd.read_csv(out)["dqi"][0] == pytest.approx(float(reference(run, [cv2.imread(str(image))])[0]), abs=1e-3)


def test_missing_input_and_model(setup, tmp_path, capsys):
    _, run = setup
    assert main(["predict", str(run), str(tmp_path / "nothing.png"), "--out", str(tmp_path / "x.csv")]) == 2
    assert "input not found" in capsys.readouterr().err
    assert main(["predict", str(tmp_path / "norun"), str(tmp_path), "--out", str(tmp_path / "x.csv")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["predict", str(run), str(tmp_path / "*.nomatch"), "--out", str(tmp_path / "x.csv")]) == 2
    assert "matches no image" in capsys.readouterr().err
