"""Throughput of `dqi label` on 1280x720 synthetic frames, detector time excluded (detections precomputed).

Prints one table: frames/s with the local backend at 1 and 2 workers and, when Ray is installed,
with Ray at 1 and 2 CPUs (Ray started before timing; its start-up is printed apart), plus the
per-frame overhead Ray adds over the local backend at the same number of CPUs. Every run labels
the same frames from scratch into a fresh output. The load average is printed: on a shared machine
the numbers move with what else runs.

    python benchmarks/bench_label.py [--frames 48] [--no-ray]
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from dqi.datasets import open_dataset, write_kitti_results
from dqi.dqi import compute_dqi
from dqi.labeling import label_dataset
from dqi.saliency import fine_grained
from dqi.synth import generate
from dqi.types import Boxes

SIZE = (1280, 720)


def make_detections(dataset, seed: int = 0) -> dict[str, Boxes]:
    """A plausible detector: most objects found with jittered boxes, a few false positives."""
    rng = np.random.default_rng(seed)
    detections = {}
    for frame in dataset.frames:
        truth = dataset.ground_truth(frame)
        keep = ~truth.ignore & (rng.uniform(size=len(truth)) < 0.8)
        xyxy = truth.xyxy[keep] + rng.normal(0, 2.0, (int(keep.sum()), 4)).astype(np.float32)
        labels = [label for label, k in zip(truth.labels, keep) if k]
        for _ in range(int(rng.integers(0, 3))):
            x, y = rng.uniform(0, SIZE[0] - 120), rng.uniform(SIZE[1] * 0.4, SIZE[1] - 80)
            box = [[x, y, x + rng.uniform(20, 120), y + rng.uniform(20, 80)]]
            xyxy = np.concatenate([xyxy, box]).astype(np.float32)
            labels.append("car")
        xyxy = np.concatenate([np.minimum(xyxy[:, :2], xyxy[:, 2:]), np.maximum(xyxy[:, :2], xyxy[:, 2:])], 1)
        xyxy = np.clip(xyxy, 0, [SIZE[0], SIZE[1], SIZE[0], SIZE[1]])
        detections[frame.frame_id] = Boxes(xyxy, rng.uniform(0.3, 1.0, len(labels)).astype(np.float32), tuple(labels))
    return detections


def time_stages(dataset, detections, n: int = 5) -> dict[str, float]:
    """Seconds per frame of each stage, in this process, one thread."""
    frames = dataset.frames[:n]
    start = time.perf_counter()
    images = [cv2.imread(frame.image_path) for frame in frames]
    read = (time.perf_counter() - start) / n
    start = time.perf_counter()
    for image in images:
        fine_grained(image, threads=1)
    saliency = (time.perf_counter() - start) / n
    start = time.perf_counter()
    for frame, image in zip(frames, images):
        compute_dqi(image, detections[frame.frame_id], dataset.ground_truth(frame), threads=1)
    dqi = (time.perf_counter() - start) / n
    return {"imread (PNG decode)": read, "fine_grained, full frame": saliency, "compute_dqi (frame + crops)": dqi}


def run(root: Path, results: Path, work: Path, name: str, **kwargs) -> float:
    out = work / f"{name}.parquet"
    start = time.perf_counter()
    result = label_dataset(f"kitti:{root}", results, out, progress=False, **kwargs)
    elapsed = time.perf_counter() - start
    assert result.complete and not result.errors and result.n_computed == result.n_frames, result
    return elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=48)
    parser.add_argument("--no-ray", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_label_") as folder:
        work = Path(folder)
        root = work / "synth"
        start = time.perf_counter()
        generate(root, args.frames, seed=0, size=SIZE, workers=2, progress=False)
        dataset = open_dataset(f"kitti:{root}")
        detections = make_detections(dataset)
        results = work / "results"
        write_kitti_results(results, detections)
        print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
              f"load average before {os.getloadavg()[0]:.1f}; {args.frames} frames {SIZE[0]}x{SIZE[1]} "
              f"(generated in {time.perf_counter() - start:.0f} s), "
              f"{np.mean([len(d) for d in detections.values()]):.1f} detections/frame")
        print("\nper frame, one process, one thread:")
        for stage, seconds in time_stages(dataset, detections).items():
            print(f"  {stage:<30} {1000 * seconds:7.1f} ms")

        rows = []
        for workers in (1, 2):
            rows.append((f"local, {workers} worker{'s' * (workers > 1)}", workers,
                         run(root, results, work, f"local{workers}", workers=workers)))
        ray_start = None
        if not args.no_ray:
            try:
                import ray
            except ImportError:
                print("\nRay is not installed (pip install 'dqi[ray]'): Ray rows skipped")
            else:
                os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
                for cpus in (1, 2):
                    start = time.perf_counter()
                    ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
                    ray_start = time.perf_counter() - start
                    try:
                        rows.append((f"ray, {cpus} CPU{'s' * (cpus > 1)}", cpus,
                                     run(root, results, work, f"ray{cpus}", workers=cpus, backend="ray")))
                    finally:
                        ray.shutdown()
        local = {cpus: seconds for name, cpus, seconds in rows if name.startswith("local")}
        print(f"\n{'backend':<18} {'frames/s':>9} {'s total':>8} {'vs local 1':>11} {'Ray overhead/frame':>19}")
        for name, cpus, seconds in rows:
            overhead = ""
            if name.startswith("ray"):
                overhead = f"{1000 * (seconds - local[cpus]) / args.frames:+.1f} ms"
            print(f"{name:<18} {args.frames / seconds:9.1f} {seconds:8.1f} {local[1] / seconds:10.2f}x {overhead:>19}")
        if ray_start is not None:
            print(f"(ray.init of a local Ray, not in the times above: {ray_start:.1f} s)")
        print(f"load average after {os.getloadavg()[0]:.1f}; target: >= 15 frames/s at 2 workers")


if __name__ == "__main__":
    main()
