"""The default detector's runtimes side by side: today's torch path against each faster candidate, in one run.

Candidates (same committed weights, `src/dqi/assets/default_detector.pt`):
- `torch`: `DefaultDetector` (torchvision FCOS), today's path; the reference.
- `onnx fp32`: the network exported to ONNX (`dqi.detectors.default.export`), run by onnxruntime, torchvision's
  postprocessing in numpy (`dqi.detectors.default.runtime`); boxes equal torch's to float rounding.
- `onnx int8`: the same graph statically quantised: the committed `default_detector.int8.onnx`
  (`default-fast`; built here from calibration frames of seed 0 when it is absent).
- `onnx int8, small frames native`: int8 with 621x188 frames run at their own height instead of 1.5x
  (`input_heights=(188, 469)`; 1242x375 unchanged).
Printed: frames/s at batch 1 (median over the frames, repeats interleaved across candidates so load hits
them alike) at 621x188 and 1242x375 with 1 and 2 threads (torch's or onnxruntime's), each candidate's
speed over torch's, frames per CPU-second of the process at 1 thread (the work itself: on a shared
machine the closest figure to a quiet machine's 1-thread frames/s), and pycocotools AP@0.5,
class-agnostic, objects >= 25 px (`dqi.detectors.coco_eval`, the rule of benchmarks/detector_targets.py;
detections from score 0.05) on `--scenes` scenes of an unseen seed at each size, with the difference
from torch's AP ("AP yes": no more than 0.01 below torch's at either size; "speed yes": >= 10 frames/s
at 621x188 and >= 4 at 1242x375 with 1 or 2 threads, the better of the two at each size). Speed runs at each
detector's own score threshold (0.5). The first line names the CPU and the load average during the run:
above the CPU count the machine was shared and every figure is loaded. About 5 CPU-minutes: measured 4.8
minutes at load 2.4-5.6 and 8-11 at load 5-8 on 2 cores; 6-20 s of it the fp32 export.

Usage: python benchmarks/bench_detector_runtime.py [--scenes 40] [--seed 1000] [--speed-frames 6]
       [--repeats 2] [--threads 1,2] [--work DIR] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from _extra_cost import cpu_name

SIZES = ((621, 188), (1242, 375))
GOALS = {"621x188": 10.0, "1242x375": 4.0}  # frames/s on 2 cores (issue 38 item 3)
AP_TOLERANCE = 0.01  # AP@0.5 >= 25 px within this of torch's at both sizes


def _candidates(work: Path, threads: int, score_threshold: float | None) -> dict:
    """name -> detector, built for `threads` threads (onnxruntime fixes them when the session is made)."""
    from dqi.detectors.default.runtime import DefaultOnnxDetector
    from dqi.detectors.torchvision_backend import DefaultDetector

    int8 = _int8_file(work)
    options = {"score_threshold": score_threshold, "threads": threads}
    return {"torch": DefaultDetector(score_threshold=score_threshold),
            "onnx fp32": DefaultOnnxDetector(work / "default_detector.fp32.onnx", **options),
            "onnx int8": DefaultOnnxDetector(int8, **options),
            "onnx int8, small frames native": DefaultOnnxDetector(int8, input_heights=(188, 469), **options)}


def _int8_file(work: Path) -> Path:
    from dqi.detectors.default.runtime import DEFAULT_ONNX

    return DEFAULT_ONNX if DEFAULT_ONNX.is_file() else work / "default_detector.int8.onnx"


def _build(work: Path) -> dict:
    """Export what is not committed into `work`; returns how long each export took (s)."""
    from dqi.detectors.default.export import calibration_frames, export_default_detector
    from dqi.detectors.default.model import DEFAULT_WEIGHTS

    seconds = {}
    for quantize, path in (("none", work / "default_detector.fp32.onnx"), ("int8", _int8_file(work))):
        if path.is_file():
            continue
        started = time.perf_counter()
        calibration = calibration_frames(work / "calibration") if quantize == "int8" else ()
        export_default_detector(DEFAULT_WEIGHTS, path, quantize=quantize, calibration=calibration)
        seconds[quantize] = time.perf_counter() - started
    return seconds


def _speed(work: Path, frames: dict, threads: int, repeats: int) -> tuple[dict, dict]:
    """(name -> size -> frames/s at batch 1 with `threads` threads, the same per CPU-second of this process);
    repeats interleaved across candidates."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        detectors = _candidates(work, threads, None)
        times = {name: {size: [] for size in frames} for name in detectors}
        cpu = {name: {size: [] for size in frames} for name in detectors}
        for detector in detectors.values():  # warm-up: first-call allocations
            for images in frames.values():
                detector.detect(images[:1])
        for _ in range(repeats):
            for size, images in frames.items():
                for name, detector in detectors.items():
                    for image in images:
                        started, started_cpu = time.perf_counter(), time.process_time()
                        detector.detect([image])
                        times[name][size].append(time.perf_counter() - started)
                        cpu[name][size].append(time.process_time() - started_cpu)
    finally:
        torch.set_num_threads(before)
    def rate(table: dict) -> dict:
        return {name: {size: 1.0 / float(np.median(values)) for size, values in sizes.items()}
                for name, sizes in table.items()}

    return rate(times), rate(cpu)


def _accuracy(work: Path, scenes: dict) -> dict:
    """name -> size -> AP@0.5 (class-agnostic, objects >= 25 px, pycocotools) from score 0.05."""
    from dqi.detectors.coco_eval import coco_ap50

    detectors = _candidates(work, 2, 0.05)
    return {name: {size: coco_ap50([detector.detect([image])[0] for image in images], truths, min_height=25.0)["AP"]
                   for size, (images, truths) in scenes.items()}
            for name, detector in detectors.items()}


def format_table(result: dict) -> str:
    sizes, threads = list(result["sizes"]), result["threads"]
    head = ["candidate"]
    head += [f"frames/s {size}, {t} thr" for size in sizes for t in threads]
    head += [f"x torch {size}, {threads[-1]} thr" for size in sizes]
    per_cpu = result.get("per_cpu_second")
    if per_cpu:
        head += [f"frames/CPU-s {size}, 1 thr" for size in sizes]
    head += [f"AP>=25px {size}" for size in sizes]
    head += [f"AP - torch {size}" for size in sizes]
    head += ["meets the goals"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    reference = result["accuracy"]["torch"]
    last = str(threads[-1])
    for name in result["accuracy"]:
        speed = {t: result["speed"][str(t)][name] for t in threads}
        cells = [name]
        cells += [f"{speed[t][size]:.1f}" for size in sizes for t in threads]
        cells += [f"{result['speed'][last][name][size] / result['speed'][last]['torch'][size]:.2f}x"
                  for size in sizes]
        if per_cpu:
            cells += [f"{per_cpu[name][size]:.1f}" for size in sizes]
        cells += [f"{result['accuracy'][name][size]:.3f}" for size in sizes]
        deltas = {size: result["accuracy"][name][size] - reference[size] for size in sizes}
        cells += [f"{deltas[size]:+.3f}" for size in sizes]
        # on 2 cores: the thread count is the user's choice (on a shared machine 1 thread often beats 2)
        fast = all(max(speed[t][size] for t in threads if t <= 2) >= GOALS.get(size, 0) for size in sizes)
        close = all(d >= -AP_TOLERANCE for d in deltas.values())  # no more than 0.01 below torch at either size
        cells.append(("speed yes" if fast else "speed no") + (", AP yes" if close else ", AP no"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=40, metavar="N", help="scenes per size for AP")
    parser.add_argument("--seed", type=int, default=1000, metavar="N", help="scene seed (never trained on)")
    parser.add_argument("--speed-frames", type=int, default=6, metavar="N", help="frames per size timed")
    parser.add_argument("--repeats", type=int, default=2, metavar="N", help="timed passes over the frames")
    parser.add_argument("--threads", default="1,2", metavar="N,N", help="thread counts of the speed columns")
    parser.add_argument("--work", type=Path, default=None, metavar="DIR",
                        help="keep the exports and scenes here (default: a temporary folder)")
    parser.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the numbers here")
    args = parser.parse_args()

    from dqi.detectors.default.scenes import generate_scenes, load_scenes

    work = args.work or Path(tempfile.mkdtemp())
    work.mkdir(parents=True, exist_ok=True)
    built = _build(work)
    scenes, frames = {}, {}
    for width, height in SIZES:
        size = f"{width}x{height}"
        n = max(args.scenes, args.speed_frames)
        images, truths = load_scenes(generate_scenes(work / f"{args.seed}_{size}_{n}", n, args.seed, (width, height)))
        scenes[size] = (images[:args.scenes], truths[:args.scenes])
        frames[size] = images[:args.speed_frames]
    threads = [int(t) for t in args.threads.split(",")]
    load = [os.getloadavg()[0]]
    result = {"sizes": [f"{w}x{h}" for w, h in SIZES], "threads": threads, "scenes": args.scenes, "seed": args.seed,
              "speed": {}, "built_s": built}
    for count in threads:
        result["speed"][str(count)], per_cpu = _speed(work, frames, count, args.repeats)
        if count == 1:  # with one thread the CPU time is the work itself, whatever else the machine runs
            result["per_cpu_second"] = per_cpu
        load.append(os.getloadavg()[0])
    result["accuracy"] = _accuracy(work, scenes)
    load.append(os.getloadavg()[0])
    result["load"] = load
    int8 = _int8_file(work)
    loaded = max(load) > (os.cpu_count() or 1)
    print(f"machine: {cpu_name()}, {os.cpu_count()} CPUs, load average {min(load):.1f}-{max(load):.1f}"
          + (" (LOADED: shared with other jobs, every figure below is slower than on a quiet machine)" if loaded
             else "") + f"; frames/s at batch 1, median of {args.speed_frames} frames x "
          f"{args.repeats} interleaved passes; AP on {args.scenes} scenes of seed {args.seed} per size; int8 file "
          f"{int8.name} ({int8.stat().st_size / 1e6:.1f} MB)" + (f"; built here in {built}" if built else ""))
    print(format_table(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
