"""The default detector against issue 12's targets, on fresh `dqi synth` scenes of an unseen seed.

Scored with pycocotools (`dqi.detectors.coco_eval`, COCO 101-point AP at IoU 0.5; DontCare regions are
crowd boxes; ">= 25 px" leaves out objects and detections under 25 px tall, KITTI's height cut):
class-agnostic AP on objects >= 25 px and on all objects, class-aware mAP on all objects; mean per-frame
precision and recall at the `yolov4` preset (score >= 0.4, NMS 0.5; `dqi.detectors.metrics.detection_stats`,
class-aware, every object counts: the matching DQI uses); AP >= 25 px under fog, darkness and motion blur
(`dqi.synth.artifacts`), which must fall; the weights' size; frames/s at 621x188, batch 1.
Scenes at each size are rendered at that size (`dqi synth --size`).

Usage: python benchmarks/detector_targets.py [--detector default] [--scenes 40] [--seed 1000]
       [--sizes 621x188,1242x375] [--threads 1] [--speed-threads 2] [--input-heights MIN,MAX] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

TARGETS = {"ap25": 0.85, "ap_all": 0.70, "map": 0.60, "precision": 0.6, "recall": 0.6, "mb": 30.0, "fps": 10.0}
CONDITIONS = (("fog", 0.6), ("dark", 0.8), ("speed", 1.0))  # dqi.detectors.default.evaluation.conditions() names


def _detect(detector, images: list[np.ndarray], batch: int) -> list:
    out = []
    for start in range(0, len(images), batch):
        out.extend(detector.detect(images[start:start + batch]))
    return out


def _above(boxes, threshold: float):
    from dqi.types import Boxes

    keep = boxes.scores >= threshold
    return Boxes(boxes.xyxy[keep], boxes.scores[keep], [x for x, k in zip(boxes.labels, keep) if k])


def score_size(detector, images, truths, *, seed: int, batch: int) -> dict:
    """Every number of one scene size: APs, per-frame precision/recall at the yolov4 preset, conditions."""
    import cv2

    from dqi.detectors.coco_eval import coco_ap50
    from dqi.detectors.default.evaluation import conditions
    from dqi.detectors.metrics import detection_stats
    from dqi.detectors.presets import get_preset

    started = time.perf_counter()
    detections = _detect(detector, images, batch)
    seconds = time.perf_counter() - started
    preset = get_preset("yolov4")
    stats = [detection_stats(_above(d, preset.score_threshold), t) for d, t in zip(detections, truths)]
    aware = coco_ap50(detections, truths, class_aware=True)
    row = {"ap25": coco_ap50(detections, truths, min_height=25.0)["AP"],
           "ap_all": coco_ap50(detections, truths)["AP"],
           "map": aware["mAP"], "per_class": {k: v for k, v in aware.items() if k != "mAP"},
           "map25": coco_ap50(detections, truths, class_aware=True, min_height=25.0)["mAP"],
           "precision": float(np.mean([s.precision for s in stats])),
           "recall": float(np.mean([s.recall for s in stats])),
           "detections_per_frame": float(np.mean([len(_above(d, preset.score_threshold)) for d in detections])),
           "ms_per_image": 1000 * seconds / len(images), "conditions": {}}
    table = {(name, level): function for name, level, function in conditions()[0]}
    for name, level in CONDITIONS:
        function = table[(name, level)]
        rng = np.random.default_rng([seed, 3])
        degraded = [cv2.cvtColor(function(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), level, rng), cv2.COLOR_RGB2BGR)
                    for img in images]
        row["conditions"][f"{name} {level:g}"] = coco_ap50(_detect(detector, degraded, batch), truths,
                                                           min_height=25.0)["AP"]
    return row


def frames_per_second(detector, images, threads: int, n: int = 12) -> float:
    """Frames per second, batch 1, `threads` torch threads: the median of `n` single-image calls."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        detector.detect(images[:1])
        times = []
        for image in images[:n]:
            started = time.perf_counter()
            detector.detect([image])
            times.append(time.perf_counter() - started)
    finally:
        torch.set_num_threads(before)
    return 1.0 / float(np.median(times))


def format_report(result: dict) -> str:
    sizes = list(result["sizes"])
    head = ["target", "goal", *sizes, "met"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def line(name, goal, values, ok):
        cells = [v if isinstance(v, str) else f"{v:.3f}" for v in values]
        met = "-" if ok is None else "yes" if ok else "no"
        lines.append(f"| {name} | {goal} | " + " | ".join(cells) + f" | {met} |")

    rows = result["sizes"]
    for key, name in (("ap25", "agnostic AP@0.5, objects >= 25 px"), ("ap_all", "agnostic AP@0.5, all objects"),
                      ("map", "class-aware mAP@0.5, all objects"),
                      ("precision", "mean per-frame precision, yolov4 preset"),
                      ("recall", "mean per-frame recall, yolov4 preset")):
        values = [rows[s][key] for s in sizes]
        line(name, f">= {TARGETS[key]:g}", values, all(v >= TARGETS[key] for v in values))
    line("class-aware mAP@0.5, objects >= 25 px (not a target)", "-", [rows[s]["map25"] for s in sizes], None)
    for condition in rows[sizes[0]]["conditions"]:
        values = [rows[s]["conditions"][condition] for s in sizes]
        line(f"AP >= 25 px under {condition}", "< clean", values,
             all(rows[s]["conditions"][condition] < rows[s]["ap25"] for s in sizes))
    fill = [""] * (len(sizes) - 1)
    lines.append(f"| weights file | <= {TARGETS['mb']:g} MB | {result['mb']:.1f} MB | {' | '.join(fill)} | "
                 f"{'yes' if result['mb'] <= TARGETS['mb'] else 'no'} |")
    for threads, fps in result["fps"].items():
        lines.append(f"| frames/s at 621x188, batch 1, {threads} torch thread(s) | >= {TARGETS['fps']:g} | {fps:.1f} |"
                     f" {' | '.join(fill)} | {'yes' if fps >= TARGETS['fps'] else 'no'} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--detector", default="default", metavar="SPEC", help="default or default:FILE")
    parser.add_argument("--scenes", type=int, default=40, metavar="N", help="scenes per size")
    parser.add_argument("--seed", type=int, default=1000, metavar="N", help="scene seed (unseen in training)")
    parser.add_argument("--sizes", default="621x188,1242x375", metavar="WxH,WxH", help="scene sizes")
    parser.add_argument("--threads", type=int, default=1, metavar="N", help="torch threads for the AP runs")
    parser.add_argument("--speed-threads", default="1,2", metavar="N,N", help="torch threads of the speed rows")
    parser.add_argument("--batch-size", type=int, default=4, metavar="N", help="images per call for the AP runs")
    parser.add_argument("--input-heights", default=None, metavar="MIN,MAX",
                        help="network input height range instead of the checkpoint's")
    parser.add_argument("--class-agnostic-nms", choices=("on", "off"), default=None,
                        help="suppress overlapping boxes across classes (default: the checkpoint's setting)")
    parser.add_argument("--scenes-dir", type=Path, default=None, metavar="DIR", help="keep the scenes here")
    parser.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the numbers here")
    args = parser.parse_args()

    import torch

    from dqi.detectors.default.model import DEFAULT_WEIGHTS
    from dqi.detectors.default.scenes import generate_scenes, load_scenes
    from dqi.detectors.torchvision_backend import DefaultDetector

    if args.detector != "default" and not args.detector.startswith("default:"):
        parser.error("--detector must be default or default:FILE")
    weights = DEFAULT_WEIGHTS if args.detector == "default" else Path(args.detector.split(":", 1)[1])
    heights = None if args.input_heights is None else tuple(int(v) for v in args.input_heights.split(","))
    agnostic = None if args.class_agnostic_nms is None else args.class_agnostic_nms == "on"
    detector = DefaultDetector(weights, score_threshold=0.05, input_heights=heights, class_agnostic_nms=agnostic)
    torch.set_num_threads(args.threads)
    root = args.scenes_dir or Path(tempfile.mkdtemp())
    result = {"detector": args.detector, "weights": str(weights), "config": detector.config.to_dict(),
              "scenes": args.scenes, "seed": args.seed, "sizes": {}, "fps": {},
              "mb": weights.stat().st_size / 1e6}
    loaded = {}
    for size in args.sizes.split(","):
        width, height = (int(v) for v in size.lower().split("x"))
        images, truths = load_scenes(generate_scenes(root / f"{args.seed}_{size}", args.scenes, args.seed,
                                                     (width, height)))
        loaded[size] = images
        result["sizes"][size] = score_size(detector, images, truths, seed=args.seed, batch=args.batch_size)
    speed_images = loaded.get("621x188") or load_scenes(generate_scenes(root / f"{args.seed}_621x188", 12,
                                                                        args.seed, (621, 188)))[0]
    nms_detector = DefaultDetector(weights, input_heights=heights,  # the checkpoint's own score threshold
                                   class_agnostic_nms=agnostic)
    for threads in args.speed_threads.split(","):
        result["fps"][threads] = frames_per_second(nms_detector, speed_images, int(threads))
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load "
          f"{os.getloadavg()[0]:.1f}; {args.detector} ({weights.name}, input heights "
          f"{detector.config.min_height}-{detector.config.max_height} px, class-agnostic NMS "
          f"{'on' if detector.config.class_agnostic_nms else 'off'}); {args.scenes} scenes of seed {args.seed} "
          f"per size; pycocotools AP@0.5 (101-point), DontCare as crowd")
    print(format_report(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
