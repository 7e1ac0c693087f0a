"""Data-writing helpers shared by test modules (fixtures live in conftest.py)."""

from __future__ import annotations

import csv
import errno
import json
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from PIL import Image

LINES_000001 = [
    "Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59",
    "Pedestrian 0.30 2 0.21 -5.50 120.00 30.25 250.75 1.72 0.56 0.84 -7.50 1.60 12.00 -0.38",
    "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10",
    "Misc 0.00 1 1.00 10.00 20.00 30.00 40.00 1.0 1.0 1.0 1.0 1.0 10.0 0.0",
    "Person_sitting 0.00 1 1.00 100.00 150.00 120.00 170.00 1.0 1.0 1.0 1.0 1.0 10.0 0.0",
]


def cut_writes_short(monkeypatch, name: str) -> None:
    """Every later `Path.write_text` of a file whose name contains `name` (its temporary twin included)
    writes half its text, then fails as a full disk does: what a kill in the middle of the write leaves."""
    real = Path.write_text

    def half_then_fail(self, data, *args, **kwargs):
        if name not in self.name:
            return real(self, data, *args, **kwargs)
        real(self, data[: len(data) // 2], *args, **kwargs)
        raise OSError(errno.ENOSPC, "No space left on device", str(self))

    monkeypatch.setattr(Path, "write_text", half_then_fail)


def png_claiming(width: int, height: int) -> bytes:
    """A PNG whose IHDR claims width x height RGB pixels, with one tiny IDAT: a few dozen bytes.

    Built chunk by chunk (PNG spec 5.3: length, type, data, CRC-32 of type + data), so a test can forge
    a decompression bomb's header without allocating its pixels.
    """
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)  # 8-bit RGB, no interlace
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\0" * 16))
            + chunk(b"IEND", b""))


def write_image(path, width, height):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.zeros((height, width, 3), np.uint8)).save(path)


def make_kitti(root, labels=None, attributes=None):
    """ROOT/image_2 with frames 000000 (32x24) and 000001 (640x300), and their label files."""
    write_image(root / "image_2" / "000001.png", 640, 300)
    write_image(root / "image_2" / "000000.png", 32, 24)
    (root / "label_2").mkdir(parents=True, exist_ok=True)
    labels = labels if labels is not None else {"000000": "", "000001": "\n".join(LINES_000001) + "\n"}
    for frame_id, text in labels.items():
        (root / "label_2" / f"{frame_id}.txt").write_text(text)
    if attributes is not None:
        (root / "attributes.csv").write_text(attributes)
    return root


def ground_truth_in_worker(dataset, frame_id):
    """What a worker process sees of a dataset sent to it (datasets, frames and class maps cross processes)."""
    frame = dataset.frame(frame_id)
    return dataset.ground_truth(frame).labels, dict(frame.attributes), dict(dataset.categories or {})


def in_worker_process(dataset, frame_id):
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context(method)) as pool:
        return pool.submit(ground_truth_in_worker, dataset, frame_id).result()


# A SPA-NET small enough to train in a second on two cores: 32 px input, 4 patches, 8 segments.
TINY_SPANET = {"patch_size": 16, "dim": 32, "depth": 1, "heads": 2, "mlp_dim": 64,
               "sp_dim": 16, "sp_depth": 1, "sp_heads": 2, "sp_mlp_dim": 32}


def write_toy_labels(root: Path, n: int = 40, seed: int = 0) -> Path:
    """n noisy 64x48 images of random brightness; labels.parquet with dqi = 40 + mean grey / 8."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(n):
        image = np.clip(rng.uniform(30, 220) + rng.normal(0, 20, (48, 64, 3)), 0, 255).astype(np.uint8)
        path = root / f"frame_{i:03d}.png"
        cv2.imwrite(str(path), image)
        rows.append({"frame_id": f"{i:03d}", "image_path": str(path), "relative_path": path.name,
                     "dqi": 40.0 + float(image.mean()) / 8.0})
    labels = root / "labels.parquet"
    pd.DataFrame(rows).to_parquet(labels)
    return labels


def tiny_config(labels: Path, out: Path, **changes):
    from dqi.training.train import TrainConfig

    values = {"labels": str(labels), "out": str(out), "preset": "small", "epochs": 2, "batch_size": 4,
              "lr": 3e-3, "lr_min": 3e-5, "huber_delta": 5.0, "workers": 0, "image_size": 32, "n_superpixels": 8,
              "overrides": dict(TINY_SPANET)}
    values.update(changes)
    return TrainConfig(**values)


WIDTH, HEIGHT = 96, 64


def kitti_line(kind: str, box, score: float | None = None) -> str:
    x1, y1, x2, y2 = box
    line = f"{kind} 0.00 0 -1.57 {x1:.2f} {y1:.2f} {x2:.2f} {y2:.2f} 1.5 1.6 3.9 1.0 1.5 20.0 -1.5"
    return line if score is None else f"{line} {score:.4f}"


def write_dataset(root: Path, n: int = 6, seed: int = 0, size=(WIDTH, HEIGHT)) -> tuple[Path, Path, Path]:
    """KITTI layout with n frames of gradients and rectangles; KITTI result folder and COCO results JSON.

    Returns (root, kitti results folder, coco results json).
    """
    rng = np.random.default_rng(seed)
    width, height = size
    (root / "image_2").mkdir(parents=True)
    (root / "label_2").mkdir()
    results = root / "results"
    results.mkdir()
    coco = []
    attributes = [["frame_id", "weather", "timeofday"]]
    for i in range(n):
        frame_id = f"{i:06d}"
        y, x = np.mgrid[0:height, 0:width]
        image = np.stack([x * 255 // width, y * 255 // height, np.full_like(x, 40 + 30 * i)], -1).astype(np.uint8)
        objects, detections = [], []
        for k in range(3):
            x1, y1 = int(rng.integers(0, width - 24)), int(rng.integers(0, height - 20))
            box = (x1, y1, x1 + int(rng.integers(10, 24)), y1 + int(rng.integers(8, 20)))
            image[box[1]:box[3], box[0]:box[2]] = rng.integers(0, 256, 3)
            kind = ("Car", "Pedestrian", "DontCare")[k]
            objects.append(kitti_line(kind, box))
            if kind != "DontCare":
                jitter = np.array(box, float) + rng.uniform(-1.5, 1.5, 4)
                detections.append((kind, jitter, round(float(rng.uniform(0.3, 1.0)), 3)))
        detections.append(("Car", np.array([2.0, 2.0, 20.0, 14.0]), 0.35))  # usually a false positive
        cv2.imwrite(str(root / "image_2" / f"{frame_id}.png"), image)
        (root / "label_2" / f"{frame_id}.txt").write_text("\n".join(objects) + "\n")
        (results / f"{frame_id}.txt").write_text("".join(kitti_line(kind, box, score) + "\n"
                                                         for kind, box, score in detections))
        for kind, (x1, y1, x2, y2), score in detections:
            coco.append({"image_id": i, "category_id": 3 if kind == "Car" else 1,
                         "bbox": [float(x1), float(y1), float(x2 - x1), float(y2 - y1)], "score": score})
        attributes.append([frame_id, ("clear", "rainy")[i % 2], ("day", "night")[i % 3 == 0]])
    with open(root / "attributes.csv", "w", newline="") as handle:
        csv.writer(handle).writerows(attributes)
    coco_path = root / "coco_results.json"
    coco_path.write_text(json.dumps(coco))
    return root, results, coco_path


# A DBCNN small enough for a unit test: VGG-16 at 32 px and a 2-layer S-CNN (conv-BN-ReLU, 8 channels).
# A global batch of 10 holds all 6 training frames of 16 (the default split): one step per epoch, 3 frames on each rank.
def bn_config(labels: Path, out: Path, **changes):
    from dqi.training.train import TrainConfig

    values = {"labels": str(labels), "out": str(out), "model": "dbcnn", "epochs": 3, "batch_size": 10, "lr": 1e-3,
              "lr_min": 1e-5, "workers": 0, "image_size": 32, "overrides": {"scnn_widths": [8, 8]}}
    return TrainConfig(**{**values, **changes})
