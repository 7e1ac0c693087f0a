"""Scenes per second of `dqi synth` at 1242x375 (KITTI's size), with 1 and 2 worker processes.

Also splits one worker's time into drawing (sample + render) and PNG encoding, and counts CPU time
(which other jobs on a shared machine do not inflate as much as wall time). Prints a Markdown table;
the goal is at least 10 scenes/s on the project's 2-core machine.

    .venv/bin/python benchmarks/bench_synth.py [--n 40]
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time

import cv2

from dqi.synth import generate, synthesize
from dqi.synth.writer import _PNG


def _cpu() -> float:
    """CPU seconds of this process and its finished children: robust to other jobs on the machine."""
    times = os.times()
    return times.user + times.system + times.children_user + times.children_system


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=60, help="scenes per run")
    parser.add_argument("--size", default="1242x375")
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))

    synthesize(0, 0, size)  # warm the cached noise fields
    draw = png = 0.0
    for index in range(args.n // 2):
        start = time.perf_counter()
        image, _, _ = synthesize(index, 12345, size)
        middle = time.perf_counter()
        cv2.imencode(".png", image, _PNG)
        draw += middle - start
        png += time.perf_counter() - middle
    count = args.n // 2

    rows = []
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as out:
            cpu_start, start = _cpu(), time.perf_counter()
            generate(out, args.n, seed=2026, size=size, workers=workers, progress=False)
            seconds, cpu = time.perf_counter() - start, _cpu() - cpu_start
        rows.append((workers, args.n / seconds, 1000 * seconds / args.n, 1000 * cpu / args.n))

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, load average {load:.1f} at start; "
          f"python {platform.python_version()}, OpenCV {cv2.__version__}; {args.n} scenes at {size[0]}x{size[1]}")
    print(f"one scene, one process: draw {1000 * draw / count:.1f} ms, PNG encode {1000 * png / count:.1f} ms\n")
    print("| workers | scenes/s | wall ms/scene | CPU ms/scene | vs 1 worker |")
    print("| ---: | ---: | ---: | ---: | ---: |")
    for workers, rate, ms, cpu in rows:
        print(f"| {workers} | {rate:.1f} | {ms:.1f} | {cpu:.1f} | {rate / rows[0][1]:.2f}x |")
    print("\n(wall time includes starting the worker processes; CPU time counts every process)")


if __name__ == "__main__":
    main()
