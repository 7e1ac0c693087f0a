"""Throughput of `dqi label` on 1280x720 synthetic frames, detector time excluded (detections precomputed).

Prints one table: frames/s with the local backend at 1 and 2 workers and, when Ray is installed,
with Ray at 1 and 2 CPUs (Ray started before timing; its start-up is printed apart), and the time
each backend's dispatch alone costs per frame (the same items through `map_blocks` with no work),
which is the per-frame overhead of Ray. Every run labels the same frames from scratch into a fresh
output. The load average and the CPU time per frame are printed: on a shared machine the wall-clock
numbers move with what else runs, CPU time much less.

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

from dqi._util.parallel import map_blocks
from dqi.datasets import open_dataset, write_kitti_results
from dqi.quality.index import compute_dqi
from dqi.quality.labeling import label_dataset
from dqi.quality.saliency import fine_grained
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


def empty_rows(block: list) -> list[dict]:
    """A block's worth of row-sized results without the work: what dispatch alone costs."""
    return [{"frame_id": frame.frame_id, "dqi": 0.0, **{f"c{i}": i for i in range(20)}} for frame, _, _ in block]


def dispatch_overhead(items: list, backend: str, workers: int, repeat: int = 10) -> float:
    """Seconds per frame that map_blocks adds around the work (items shipped, rows shipped back)."""
    start = time.perf_counter()
    n = sum(len(rows) for rows in map_blocks(empty_rows, items * repeat, backend=backend, workers=workers,
                                                block_size=8))
    return (time.perf_counter() - start) / n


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

        # warm-up, not timed: imports (pandas, pyarrow), saliency tables, the forkserver the local pool forks from
        start = time.perf_counter()
        for workers in (1, 2):
            label_dataset(f"kitti:{root}", results, work / f"warm{workers}.parquet", workers=workers, limit=4,
                          progress=False)
        warm_up = time.perf_counter() - start
        cpu_start = time.process_time()
        rows = [("local, 1 worker", 1, run(root, results, work, "local1", workers=1))]
        cpu_per_frame = (time.process_time() - cpu_start) / args.frames  # all in this process
        rows.append(("local, 2 workers", 2, run(root, results, work, "local2", workers=2)))
        items = [(frame, dataset.ground_truth(frame), detections[frame.frame_id]) for frame in dataset.frames]
        overhead = {name: dispatch_overhead(items, "local", cpus) for name, cpus, _ in rows}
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
                        name = f"ray, {cpus} CPU{'s' * (cpus > 1)}"
                        rows.append((name, cpus, run(root, results, work, f"ray{cpus}", workers=cpus,
                                                     backend="ray")))
                        overhead[name] = dispatch_overhead(items, "ray", cpus)
                    finally:
                        ray.shutdown()
        print(f"\nlabelling (wall clock, from opening the dataset to the consolidated Parquet file; imports and the "
              f"first pool's forkserver warmed up before, {warm_up:.1f} s, and ray.init, not included):")
        print(f"{'backend':<18} {'frames/s':>9} {'s total':>8} {'vs local 1':>11} {'dispatch ms/frame':>18}")
        for name, _, seconds in rows:
            print(f"{name:<18} {args.frames / seconds:9.1f} {seconds:8.1f} {rows[0][2] / seconds:10.2f}x "
                  f"{1000 * overhead[name]:18.2f}")
        if ray_start is not None:
            print(f"ray.init of a local Ray: {ray_start:.1f} s, once per run (not in the times above)")
            print(f"per-frame overhead of Ray over the local pool at 2 CPUs (dispatch only, no work): "
                  f"{1000 * (overhead['ray, 2 CPUs'] - overhead['local, 2 workers']):+.2f} ms")
        print(f"CPU time per frame with 1 worker: {1000 * cpu_per_frame:.1f} ms, i.e. {1 / cpu_per_frame:.1f} "
              f"frames/s per idle core; load average after {os.getloadavg()[0]:.1f}; target >= 15 frames/s")


if __name__ == "__main__":
    main()
