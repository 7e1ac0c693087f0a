"""Fine-grained saliency: dqi.quality.saliency.fine_grained against OpenCV's own, side by side in one run.

Prints size, OpenCV ms, ours ms (default threads, and one thread), speed-up and whether the maps are
equal bit for bit. Times are the best of a few interleaved repeats on a generated road scene.
Run: .venv/bin/python benchmarks/bench_saliency.py [--repeats N]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import cv2
import numpy as np

from dqi.quality.saliency import fine_grained, reference

SIZES = ((1242, 375), (1280, 720), (1600, 900))  # width x height: KITTI, 720p, 900p (nuScenes)


def _scene(width: int, height: int, seed: int = 0) -> np.ndarray:
    """A road-like BGR frame: sky gradient, road, lane lines, boxes for cars, sensor noise."""
    rng = np.random.default_rng(seed)
    image = np.empty((height, width, 3), np.uint8)
    image[: height // 2] = np.linspace(235, 130, height // 2)[:, None, None].astype(np.uint8)
    image[height // 2:] = (70, 72, 75)
    for k in range(10):
        cv2.line(image, (width // 2, height // 2), (int(width * (k + 0.5) / 10), height - 1), (230, 230, 230), 3)
    for _ in range(12):
        x, y = int(rng.integers(0, width - 80)), int(rng.integers(height // 3, height - 40))
        color = tuple(int(c) for c in rng.integers(0, 256, 3))
        cv2.rectangle(image, (x, y), (x + int(rng.integers(30, 160)), y + int(rng.integers(20, 80))), color, -1)
    return np.clip(image + rng.normal(0, 5, image.shape), 0, 255).astype(np.uint8)


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _best_ms(function, image: np.ndarray) -> float:
    start = time.perf_counter()
    function(image)
    return 1000 * (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"machine: {os.cpu_count()} CPUs ({_cpu_model()}), load average {load:.2f}, "
          f"OpenCV {cv2.__version__} with {cv2.getNumThreads()} threads, numpy {np.__version__}")
    print(f"best of {args.repeats} interleaved repeats, generated road scene, BGR uint8\n")
    header = f"{'size':>10} | {'OpenCV ms':>9} | {'ours ms':>7} | {'ours 1-thread ms':>16} | {'speed-up':>8} | exact"
    print(header)
    print("-" * len(header))
    for width, height in SIZES:
        image = _scene(width, height)
        exact = np.array_equal(fine_grained(image), reference(image))
        times = {"opencv": [], "ours": [], "ours1": []}
        for _ in range(args.repeats):  # interleaved, so a burst of load on the shared machine hits both
            times["opencv"].append(_best_ms(reference, image))
            times["ours"].append(_best_ms(fine_grained, image))
            times["ours1"].append(_best_ms(lambda im: fine_grained(im, threads=1), image))
        opencv, ours, ours1 = (min(times[k]) for k in ("opencv", "ours", "ours1"))
        print(f"{width:>5}x{height:<4} | {opencv:9.1f} | {ours:7.1f} | {ours1:16.1f} | {opencv / ours:7.1f}x | "
              f"{'yes' if exact else 'NO'}")


if __name__ == "__main__":
    main()
