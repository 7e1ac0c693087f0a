"""Throughput of `dqi detect` with the default detector: one process vs 2 local workers vs Ray at 2 CPUs.

Every row runs the real command (`dqi detect`, COCO output, `--restart`) on the same synthetic frames
(621x188, the detector's input size) and compares its output with the first row's. The one process
uses torch's threads (2 here), each worker of the other rows one thread, which changes the float
rounding of the convolutions: the output column shows by how much. The times include each worker's
start (importing torch, loading the weights), which short runs do not amortise. Ray is started
before timing (`ray.init` printed apart). On a machine with GPUs, `--device cuda` makes each Ray task
ask for one.

    python benchmarks/bench_detect_scaling.py [--frames 32] [--batch-size 4] [--no-ray] [--device cpu]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

from dqi.cli import main as dqi


def run(root: Path, out: Path, args: argparse.Namespace, *extra: str) -> float:
    start = time.perf_counter()
    status = dqi(["detect", "--dataset", f"kitti:{root}", "--detector", "default", "--out", str(out),
                  "--batch-size", str(args.batch_size), "--device", args.device, "--restart", *extra])
    assert status == 0, status
    return time.perf_counter() - start


def difference(path: Path, reference: Path) -> str:
    """'identical', or the largest difference in score and in box coordinates (px) of matching entries."""
    if path.read_bytes() == reference.read_bytes():
        return "identical"
    got, want = json.loads(path.read_text()), json.loads(reference.read_text())
    if len(got) != len(want) or [e["image_id"] for e in got] != [e["image_id"] for e in want]:
        return f"{len(got)} vs {len(want)} boxes"
    score = max(abs(a["score"] - b["score"]) for a, b in zip(got, want))
    box = max(abs(x - y) for a, b in zip(got, want) for x, y in zip(a["bbox"], b["bbox"]))
    return f"score {score:.0e}, box {box:.0e} px"


def main() -> None:
    import torch

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=32)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--no-ray", action="store_true")
    args = parser.parse_args()
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    with tempfile.TemporaryDirectory(prefix="bench_detect_") as folder:
        work = Path(folder)
        root = work / "synth"
        assert dqi(["synth", "--out", str(root), "--n", str(args.frames), "--seed", "0", "--size", "621x188",
                    "--no-progress"]) == 0
        print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch "
              f"{torch.__version__} ({torch.get_num_threads()} threads), load average before "
              f"{os.getloadavg()[0]:.1f}; {args.frames} frames 621x188, batch {args.batch_size}, device {args.device}")
        run(root, work / "warm.json", args)  # imports, weights, caches: not timed
        rows = [("local, 1 process", run(root, work / "one.json", args))]
        rows.append(("local, 2 workers", run(root, work / "two.json", args, "--workers", "2")))
        outputs = {"local, 1 process": work / "one.json", "local, 2 workers": work / "two.json"}
        ray_start = None
        if not args.no_ray:
            try:
                import ray
            except ImportError:
                print("Ray is not installed (pip install 'dqi[ray]'): Ray row skipped")
            else:
                start = time.perf_counter()
                ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
                ray_start = time.perf_counter() - start
                try:
                    rows.append(("ray, 2 CPUs", run(root, work / "ray.json", args, "--backend", "ray")))
                    outputs["ray, 2 CPUs"] = work / "ray.json"
                finally:
                    ray.shutdown()
        reference = outputs["local, 1 process"]
        print(f"\n{'backend':<18} {'frames/s':>9} {'s total':>8} {'vs 1 process':>13}  output vs 1 process")
        for name, seconds in rows:
            print(f"{name:<18} {args.frames / seconds:9.1f} {seconds:8.1f} {rows[0][1] / seconds:12.2f}x  "
                  f"{difference(outputs[name], reference)}")
        if ray_start is not None:
            print(f"ray.init of a local Ray: {ray_start:.1f} s (not in the times above)")
        print(f"load average after {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
