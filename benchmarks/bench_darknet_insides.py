"""The extra cost of the Darknet backend's pooled insides, side by side with its plain pass.

`DarknetDetector.detect` against `detect_insides` (the same forward pass with the layers the [yolo] heads read
tapped, boxes byte-identical, plus the pooling of `dqi.detectors.insides` per image) on the `yolov4-tiny`
preset at its 416x416 network size: `--frames` frames of `dqi synth` seed 1000 at 621x188, the preset's
score threshold (Darknet's 0.25), torch at `--threads` threads (default 1), one image per call and in
batches of 4. The two are interleaved repeat by repeat so load hits them alike; printed per setting: median
ms per frame of each, the difference and its share. Then the crop and pooling alone
(`insides.darknet_pool_families`, timed per image inside the batch-4 calls; the head maps' reshaping is not
in it): a figure less noisy than a difference of two loaded passes. The first line names the CPU, the
threads and the load average; LOADED when the load average passes the CPU count (the figures are then a
loaded machine's).

Usage: python benchmarks/bench_darknet_insides.py [--frames 12] [--repeats 5] [--threads 1] [--work DIR]
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np

from _extra_cost import cpu_name, extra_row, interleaved_ms, load_state, timed_attribute


def main() -> None:
    import torch

    from dqi.detectors import create_detector, insides
    from dqi.detectors.default.scenes import generate_scenes, load_scenes

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--work", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_darknet_insides_"))
    images = load_scenes(generate_scenes(work / "scenes", args.frames, 1000, (621, 188)))[0]
    start_load = os.getloadavg()[0]
    print(f"CPU: {cpu_name()}, {os.cpu_count()} cores; torch threads "
          f"{torch.get_num_threads()}; yolov4-tiny at 416x416; {len(images)} frames 621x188, {args.repeats} "
          f"repeats; load {start_load:.1f} ({load_state(start_load)})", flush=True)
    detector = create_detector("yolov4-tiny")
    detector.detect(images[:1])  # the first pass allocates
    detector.detect_insides(images[:1])
    lines = ["| batch | detect ms/frame | detect_insides ms/frame | extra ms | extra % |", "|---|---|---|---|---|"]
    for batch in (1, 4):
        ms = interleaved_ms({"plain": detector.detect, "insides": detector.detect_insides}, images, batch,
                            args.repeats)
        lines.append(extra_row((batch,), ms["plain"], ms["insides"]))
        print(lines[-1], flush=True)
    pooling: list[float] = []
    with timed_attribute(insides, "darknet_pool_families", pooling):  # the attribute `detect_insides` calls
        for _ in range(args.repeats):
            for first in range(0, len(images), 4):
                detector.detect_insides(images[first:first + 4])
    print(f"crop and pooling alone: median {np.median(pooling):.1f} ms a frame (min {min(pooling):.1f}, "
          f"{len(pooling)} frames)")
    end_load = os.getloadavg()[0]
    print("\n".join(lines))
    print(f"load average {start_load:.1f} -> {end_load:.1f} ({load_state(max(start_load, end_load))})")


if __name__ == "__main__":
    main()
