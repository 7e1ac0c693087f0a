"""What `dqi assess` runs: `Settings`, one field per option (its help beside it), and the benchmark's constants.

A *failing frame* is fixed before any result: per-frame F1 < 0.5 of the default detector at the `yolov4`
preset's thresholds (score >= 0.4, NMS IoU 0.5); recall < 0.5 is reported beside it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from dqi._util.arguments import non_negative_int, option, positive_int
from dqi.experiments.layout import TEST_SETS
from dqi.training.recipe import RECIPES

__all__ = ["ALSO_FAILING", "DETECTOR_PRESET", "FAILING", "QUICK", "RAW_SCORE", "Settings", "TEST_SEED_OFFSET",
           "TEST_SETS", "TRAIN_ARTIFACTS", "UNSEEN_ARTIFACTS", "detector_digest"]

TRAIN_ARTIFACTS = ("fog", "darken", "noise", "brighten")
UNSEEN_ARTIFACTS = ("speed", "rain", "jpeg", "low_light")
FAILING, ALSO_FAILING = "f1<0.5", "recall<0.5"
DETECTOR_PRESET = "yolov4"
RAW_SCORE = 0.05  # the detector's output is kept down to this score (RunLayout.detections(SET, raw=True))
TEST_SEED_OFFSET = 1000  # the test world's seed: S + 1000, a world no model trains on


@dataclass(frozen=True)
class Settings:
    """What the benchmark runs; `world()` goes to OUT/self_assessment.json (a rerun must match it).

    Each field with a help line is a flag of `dqi assess` (`dqi._util.arguments.option`).
    """

    out: str = option("runs/selfassess", "the run folder; a rerun resumes it, the studies read it", metavar="DIR")
    train_frames: int = option(2000, "synthetic training frames (seed --seed), half of them augmented",
                               type=positive_int)
    test_frames: int = option(500, "test frames (seed --seed + 1000), the same scenes in each test set",
                              type=positive_int)
    size: str = option("621x188", "frame size (the default detector's)", metavar="WxH")
    seed: int = option(0, "world seed, training seed and bootstrap seed")
    detector: str = option("default", "detector spec (docs/detectors.md)", metavar="SPEC")
    levels: str = option("0.2:1", "coefficient range of an augmented frame's artifact", metavar="LOW:HIGH")
    epochs: int = option(20, "training epochs of every network", type=positive_int)
    paper_epochs: int | None = option(None, "epochs of the paper-size presets, paper and paper+ (none: --epochs)",
                                      type=positive_int)
    batch_size: int = option(16, "training batch of every network", type=positive_int)
    lr: float = option(5e-4, "peak learning rate")
    lr_min: float = option(1e-5, "final learning rate of the cosine")
    image_size: int = option(192, "input side of every network", type=positive_int)
    iqa: str = option("tres", "the IQA network of the iqa_f1 row", metavar="NAME")
    recipe: str | None = option(None, "training recipe of every network (none: dqi train's)", choices=tuple(RECIPES))
    predictors: str | None = option(None, "predictors to run, comma separated, in that order (none: every one)",
                                    metavar="NAMES")
    resamples: int = option(1000, "bootstrap resamples of every interval", type=non_negative_int)
    # processes of synthesis and labelling (None: every core): the grammar's own `--workers N|auto` flag
    workers: int | None = None
    loader_workers: int = option(1, "DataLoader workers of training", type=non_negative_int)
    device: str = option("auto", "detection, training and prediction: auto (CUDA when there is a GPU, else cpu), "
                                 "cpu, cuda or cuda:N", metavar="DEVICE")
    backend: str = option("local", "detect and label in local processes or on a Ray cluster (pip install "
                                   "'dqi[ray]')", choices=("local", "ray"))
    ray_address: str | None = option(None, "with --backend ray: a running cluster (none: start a local Ray)",
                                     metavar="ADDRESS")

    def world(self) -> dict:
        """The settings every label depends on. The default detector is named by its weights' sha256
        (`default` and `default:FILE` of the same file are the same world; a new asset is another)."""
        digest = detector_digest(self.detector)
        name = self.detector if self.detector == "default-fast" or not digest else "default"
        return {key: getattr(self, key) for key in ("train_frames", "test_frames", "size", "seed", "levels")} | {
            "detector": name, "detector_sha256": digest, "failing": FAILING,
            "preset": DETECTOR_PRESET, "raw_score": RAW_SCORE}


# --quick: a tiny world for a smoke test; its figures mean nothing
QUICK = {"train_frames": 40, "test_frames": 32, "epochs": 1, "image_size": 64, "batch_size": 8, "resamples": 200}


def detector_digest(spec: str) -> str:
    """sha256 of the default detector's weights for `default` and `default:FILE`, of the int8 export's file for
    `default-fast` (another detector: its boxes are near the torch one's, not equal); "" for other specs."""
    if spec != "default" and spec != "default-fast" and not spec.startswith("default:"):
        return ""
    from dqi._util.files import file_sha256
    from dqi.detectors.default.model import DEFAULT_WEIGHTS
    from dqi.detectors.default.runtime import DEFAULT_ONNX

    path = {"default": DEFAULT_WEIGHTS, "default-fast": DEFAULT_ONNX}.get(spec) or Path(spec.split(":", 1)[1])
    return file_sha256(path) if path.is_file() else ""
