"""The extra cost of default-fast's pooled insides, side by side with its plain pass.

`DefaultOnnxDetector.detect` against `detect_insides` (the graph with C3-C5 and P3-P7 as extra outputs,
boxes byte-identical, plus the pooling of `dqi.detectors.insides` per image; boxes >= 0.4 pooled under, as
benchmarks/insides_features.py) on the same frames: `--frames` frames of `dqi synth` seed 1000 at 621x188,
score threshold 0.05 (the benchmark world's raw detections), one image per call (the monitor's way) and in
batches of 8 (`dqi detect`'s `--batch-size 8`). The two are interleaved repeat by repeat so load hits them
alike; printed per setting: median ms per frame of each, the difference and its share. Then the pooling
alone (`runtime.pooled_insides`, timed per image inside the batch-8 calls): a figure less noisy than a
difference of two loaded passes. The first line names the CPU, the threads and the load average: above
the CPU count the figures are loaded.

Usage: python benchmarks/bench_insides.py [--frames 24] [--repeats 3] [--threads 1] [--work DIR]
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np

from _extra_cost import cpu_name, extra_row, interleaved_ms, load_state, timed_attribute


def main() -> None:
    from dqi.detectors.default import runtime
    from dqi.detectors.default.runtime import DEFAULT_ONNX, DefaultOnnxDetector
    from dqi.detectors.default.scenes import generate_scenes, load_scenes

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--work", type=Path, default=None)
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_insides_"))
    images = load_scenes(generate_scenes(work / "scenes", args.frames, 1000, (621, 188)))[0]
    start_load = os.getloadavg()[0]
    print(f"CPU: {cpu_name()}, {os.cpu_count()} cores; onnxruntime threads {args.threads}; {len(images)} frames "
          f"621x188, {args.repeats} repeats; load {start_load:.1f}")
    detector = DefaultOnnxDetector(DEFAULT_ONNX, score_threshold=0.05, threads=args.threads)
    detector.detect(images[:1])  # each session's first run allocates; the insides' session is built here
    detector.detect_insides(images[:1], box_score=0.4)
    lines = ["| batch | detect ms/frame | detect_insides ms/frame | extra ms | extra % |", "|---|---|---|---|---|"]
    for batch in (1, 8):
        ms = interleaved_ms({"plain": detector.detect,
                             "insides": lambda chunk: detector.detect_insides(chunk, box_score=0.4)},
                            images, batch, args.repeats)
        lines.append(extra_row((batch,), ms["plain"], ms["insides"]))
        print(lines[-1], flush=True)
    pooling: list[float] = []
    with timed_attribute(runtime, "pooled_insides", pooling):  # the module attribute `_run` calls
        for _ in range(args.repeats):
            for first in range(0, len(images), 8):
                detector.detect_insides(images[first:first + 8], box_score=0.4)
    print(f"pooling alone: median {np.median(pooling):.1f} ms a frame (min {min(pooling):.1f}, {len(pooling)} frames)")
    end_load = os.getloadavg()[0]
    print("\n".join(lines))
    print(f"load average {start_load:.1f} -> {end_load:.1f} ({load_state(max(start_load, end_load))})")


if __name__ == "__main__":
    main()
