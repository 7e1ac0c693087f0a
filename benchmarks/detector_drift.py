"""The drift test's number for any default-detector file: AP@0.5 on objects >= 25 px on scenes of seed 4242.

`tests/detectors/test_default_detector.py::test_the_shipped_detector_still_fits_the_world` scores the
committed asset on the first 8 scenes of seed 4242 at 621x188 and 1242x375 and needs >= 0.8 at both. This
prints that number, and the same on N scenes of the seed (a steadier estimate), for checkpoints that are
not the asset yet: a training run's `snapshot()`, a candidate. pycocotools, class-agnostic, detections
from score 0.05, DontCare ignored (`dqi.detectors.coco_eval.coco_ap50`).
Usage: python benchmarks/detector_drift.py FILE.pt [FILE.pt ...] [--scenes 40] [--scenes-dir DIR]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from dqi.detectors.coco_eval import DRIFT_BAR, DRIFT_SCENES, DRIFT_SEED, DRIFT_SIZES, drift_ap


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("weights", nargs="+", type=Path, metavar="FILE", help="default-detector checkpoints")
    parser.add_argument("--scenes", type=int, default=40, metavar="N",
                        help=f"scenes per size (>= {DRIFT_SCENES}; the first {DRIFT_SCENES} are the test's)")
    parser.add_argument("--scenes-dir", type=Path, default=None, metavar="DIR", help="keep the scenes here")
    parser.add_argument("--threads", type=int, default=1, metavar="N", help="torch threads")
    args = parser.parse_args()
    if args.scenes < DRIFT_SCENES:
        parser.error(f"--scenes must be >= {DRIFT_SCENES}")
    for path in args.weights:
        if not path.is_file():
            parser.error(f"{path}: no such file")

    import torch

    from dqi.detectors.torchvision_backend import DefaultDetector

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as temp:
        root = args.scenes_dir or Path(temp)
        print(f"| file | size | AP >= 25 px, {DRIFT_SCENES} scenes of seed {DRIFT_SEED} (the test's) | "
              f"{args.scenes} scenes | test passes (>= {DRIFT_BAR}) |\n|---|---|---|---|---|")
        for path in args.weights:
            detector = DefaultDetector(path, score_threshold=0.05)
            for width, height in DRIFT_SIZES:
                first, every = drift_ap(detector, root / f"{width}x{height}_{args.scenes}", (width, height),
                                        args.scenes)
                print(f"| {path} | {width}x{height} | {first:.3f} | {every:.3f} | "
                      f"{'yes' if first >= DRIFT_BAR else 'no'} |", flush=True)


if __name__ == "__main__":
    main()
