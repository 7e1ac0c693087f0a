"""The extra cost of default-fast's pre-NMS candidate statistics, side by side with its plain pass.

`DefaultOnnxDetector.detect` against `detect_candidates` (the same network pass, boxes byte-identical, plus
`dqi.detectors.candidates.candidate_statistics` per image) on the same frames: `--frames` frames of
`dqi synth` seed 1000 at 621x188, one image per call (the monitor's way) and in batches of 8 (`dqi detect`'s
`--batch-size 8`), at score thresholds 0.05 (the benchmark world's raw detections: many candidates) and 0.5
(the detector's own). The two are interleaved repeat by repeat so load hits them alike; printed per
setting: median ms per frame of each, the difference and its share. The first line names the CPU, the
threads and the load average: above the CPU count the figures are loaded.

Usage: python benchmarks/bench_candidates.py [--frames 24] [--repeats 3] [--threads 2] [--work DIR]
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

from _extra_cost import cpu_name, extra_row, interleaved_ms, load_state


def main() -> None:
    from dqi.detectors.default.runtime import DEFAULT_ONNX, DefaultOnnxDetector
    from dqi.detectors.default.scenes import generate_scenes, load_scenes

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--work", type=Path, default=None)
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_candidates_"))
    images = load_scenes(generate_scenes(work / "scenes", args.frames, 1000, (621, 188)))[0]
    start_load = os.getloadavg()[0]
    print(f"CPU: {cpu_name()}, {os.cpu_count()} cores; onnxruntime threads {args.threads}; {len(images)} frames "
          f"621x188, {args.repeats} repeats; load {start_load:.1f}")
    lines = ["| score threshold | batch | detect ms/frame | detect_candidates ms/frame | extra ms | extra % |",
             "|---|---|---|---|---|---|"]
    for threshold in (0.05, 0.5):
        detector = DefaultOnnxDetector(DEFAULT_ONNX, score_threshold=threshold, threads=args.threads)
        detector.detect(images[:1])  # the session's first run allocates
        for batch in (1, 8):
            ms = interleaved_ms({"plain": detector.detect, "candidates": detector.detect_candidates}, images,
                                batch, args.repeats)
            lines.append(extra_row((f"{threshold:g}", batch), ms["plain"], ms["candidates"]))
            print(lines[-1], flush=True)
    end_load = os.getloadavg()[0]
    print("\n".join(lines))
    print(f"load average {start_load:.1f} -> {end_load:.1f} ({load_state(max(start_load, end_load))})")


if __name__ == "__main__":
    main()
