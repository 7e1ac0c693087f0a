"""AP@0.5 and speed of detector specs on fresh `dqi synth` scenes (docs/detectors.md's table).

Rule: `dqi.detectors.default.evaluation` (Pascal VOC all-point AP at IoU 0.5, detections from score 0.05,
DontCare regions ignored); "h>=25px" also ignores ground truth and detections under 25 px tall (KITTI's
height cut). Class-agnostic AP is the fair number for COCO detectors: COCO has no van or cyclist.
Usage: python benchmarks/detector_ap.py --detector default --detector yolov4-tiny [--input-size 1248x384]
       [--scenes 40] [--seed 1000] [--size 1242x375] [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--detector", action="append", required=True, metavar="SPEC",
                        help="a detector spec (repeatable)")
    parser.add_argument("--input-size", default=None, metavar="WxH",
                        help="network input of the darknet / yolov4-tiny detectors (default: their cfg's)")
    parser.add_argument("--scenes", type=int, default=40, metavar="N", help="scenes (default 40)")
    parser.add_argument("--seed", type=int, default=1000, metavar="N", help="scene seed (default 1000, unseen)")
    parser.add_argument("--size", default="1242x375", metavar="WxH", help="scene size (default 1242x375)")
    parser.add_argument("--threads", type=int, default=1, metavar="N", help="torch threads (default 1)")
    parser.add_argument("--batch-size", type=int, default=4, metavar="N", help="images per call (default 4)")
    args = parser.parse_args()

    import torch

    from dqi.detectors import create_detector
    from dqi.detectors.default.evaluation import voc_map as mean_average_precision
    from dqi.detectors.default.scenes import generate_scenes, load_scenes

    torch.set_num_threads(args.threads)
    width, height = (int(v) for v in args.size.lower().split("x"))
    images, truths = load_scenes(generate_scenes(Path(tempfile.mkdtemp()), args.scenes, args.seed, (width, height)))
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch threads "
          f"{args.threads}, load {os.getloadavg()[0]:.1f}; {args.scenes} scenes of seed {args.seed} at {args.size}")
    print("| detector | input | agnostic AP | mAP | agnostic AP (h>=25px) | mAP (h>=25px) | ms/image |")
    print("|---|---|---|---|---|---|---|")
    for spec in args.detector:
        darknet = spec == "yolov4-tiny" or spec.startswith("darknet:")
        options = {"input_size": args.input_size} if darknet and args.input_size else {}
        detector = create_detector(spec, score_threshold=0.05, **options)
        detector.detect(images[:1])  # warm-up
        started = time.perf_counter()
        detections = []
        for start in range(0, len(images), args.batch_size):
            detections.extend(detector.detect(images[start:start + args.batch_size]))
        ms = 1000 * (time.perf_counter() - started) / len(images)
        every, tall = mean_average_precision(detections, truths), mean_average_precision(detections, truths,
                                                                                          min_height=25.0)
        shown = "x".join(map(str, getattr(detector, "input_size", ()))) or "own"
        print(f"| {spec} | {shown} | {every['agnostic']:.3f} | {every['mAP']:.3f} | {tall['agnostic']:.3f} | "
              f"{tall['mAP']:.3f} | {ms:.0f} |")


if __name__ == "__main__":
    main()
