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

TEST_SCENES = 8  # what the drift test uses
SEED = 4242


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("weights", nargs="+", type=Path, metavar="FILE", help="default-detector checkpoints")
    parser.add_argument("--scenes", type=int, default=40, metavar="N",
                        help=f"scenes per size (>= {TEST_SCENES}; the first {TEST_SCENES} are the test's)")
    parser.add_argument("--scenes-dir", type=Path, default=None, metavar="DIR", help="keep the scenes here")
    parser.add_argument("--threads", type=int, default=1, metavar="N", help="torch threads")
    args = parser.parse_args()
    if args.scenes < TEST_SCENES:
        parser.error(f"--scenes must be >= {TEST_SCENES}")
    for path in args.weights:
        if not path.is_file():
            parser.error(f"{path}: no such file")

    import torch

    from dqi.detectors.coco_eval import coco_ap50
    from dqi.detectors.scenes import generate_scenes, load_scenes
    from dqi.detectors.torchvision_backend import DefaultDetector

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as temp:
        root = args.scenes_dir or Path(temp)
        data = {size: load_scenes(generate_scenes(root / f"{size[0]}x{size[1]}_{args.scenes}", args.scenes, SEED,
                                                  size))
                for size in ((621, 188), (1242, 375))}
        print(f"| file | size | AP >= 25 px, {TEST_SCENES} scenes (the test's) | {args.scenes} scenes | "
              "test passes (>= 0.8) |\n|---|---|---|---|---|")
        for path in args.weights:
            detector = DefaultDetector(path, score_threshold=0.05)
            for (width, height), (images, truths) in data.items():
                detections = [detector.detect([image])[0] for image in images]
                first = coco_ap50(detections[:TEST_SCENES], truths[:TEST_SCENES], min_height=25.0)["AP"]
                every = coco_ap50(detections, truths, min_height=25.0)["AP"]
                print(f"| {path} | {width}x{height} | {first:.3f} | {every:.3f} | {'yes' if first >= 0.8 else 'no'} |",
                      flush=True)


if __name__ == "__main__":
    main()
