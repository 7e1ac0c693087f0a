"""The synthetic scenes the default detector is trained (`dqi.detectors.default.training`) and evaluated
(`dqi.detectors.default.evaluation`) on: written once with `dqi.synth`, read back through the KITTI reader."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dqi._util.files import write_atomic
from dqi._util.images import read_bgr

__all__ = ["generate_scenes", "load_scenes"]


def generate_scenes(folder: Path, n: int, seed: int, size: tuple[int, int]) -> Path:
    """Write `n` synthetic scenes (`dqi.synth.generate`) to `folder`, skipped when a finished set is there.

    Args:
        size: (width, height) in pixels.
    Returns:
        `folder`, a KITTI-layout dataset.
    """
    from dqi.synth import generate

    folder = Path(folder)
    marker = folder / ".dqi-complete.json"
    wanted = {"n": n, "seed": seed, "size": list(size)}
    if marker.is_file() and json.loads(marker.read_text()) == wanted:
        return folder
    generate(folder, n, seed, size=tuple(size), workers=1)
    write_atomic(marker, json.dumps(wanted))  # the "done" marker of the scenes: after the last of them
    return folder


def load_scenes(folder: Path) -> tuple[list[np.ndarray], list]:
    """Images (H, W, 3) uint8 BGR and ground truth of a KITTI-layout folder, through the project's KITTI reader."""
    from dqi.datasets import open_dataset

    dataset = open_dataset(f"kitti:{folder}")
    images, truths = [], []
    for frame in dataset.frames:
        images.append(read_bgr(frame.image_path))
        truths.append(dataset.ground_truth(frame))
    return images, truths
