"""End-to-end speed of `dqi monitor` on a 1242x375 video, per SPA-NET preset and the hybrid, with onnxruntime.

For each preset an untrained model is exported to ONNX (speed does not depend on the weights), then
`dqi monitor` runs in this process on the same generated video (synthetic scenes panned across, mp4v,
30 frames/s) twice:

- every frame (the default): the throughput, frames/s, and the mean latency of each stage;
- `--realtime` at the video's 30 frames/s: frames processed and dropped (target: `small` without drops).

`hybrid-small` is the hybrid (`dqi.models.hybrid`, the "residual" way) over the small SPA-NET: the
runtime computes the exact saliency term S of every 1242x375 frame in a thread beside the network
(its "saliency" stage overlaps "resize" to "network"); its target is 50 frames/s end to end. A second
table times, on the same decoded frames, S computed before the network (`Predictor.predict`) against
S computed beside it (`Predictor.predict_timed`, what the monitor calls).

Run: `.venv/bin/python benchmarks/bench_monitor.py [--frames 150] [--presets small,hybrid-small,paper,official]`.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

SIZE = (1242, 375)
FPS = 30.0


def make_video(path: Path, frames: int) -> Path:
    from dqi.synth import synthesize

    scenes = [synthesize(i, 5, (SIZE[0] + 120, SIZE[1]))[0] for i in range(max(1, frames // 30 + 1))]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, SIZE)
    for i in range(frames):
        shift = 4 * (i % 30)  # a slow pan: consecutive frames differ like a drive's
        writer.write(np.ascontiguousarray(scenes[i // 30][:, shift:shift + SIZE[0]]))
    writer.release()
    return path


def export(preset: str, folder: Path) -> Path:
    import torch

    from dqi.models import create_model
    from dqi.models.export import export_onnx

    torch.manual_seed(0)
    path = folder / f"{preset}.onnx"
    if preset.startswith("hybrid-"):  # an untrained line and network: the work per frame is the same
        model = create_model("hybrid", preset=preset.removeprefix("hybrid-"), coef=(1.0,), intercept=0.0)
    else:
        model = create_model("spanet", preset=preset)
    with contextlib.redirect_stdout(io.StringIO()):
        export_onnx(model.eval(), path, check=False)
    return path


def sequential_vs_concurrent(model: Path, video: Path, frames: int = 60) -> dict:
    """ms per frame of S then the network (`predict`) and of S beside it (`predict_timed`), same frames, alternating."""
    from dqi.inference.runtime import Predictor

    capture = cv2.VideoCapture(str(video))
    images = []
    while len(images) < frames:
        ok, image = capture.read()
        if not ok:
            break
        images.append(image)
    capture.release()
    predictor = Predictor(model, threads=max(1, (os.cpu_count() or 2) - 1))  # as the monitor opens it
    times = {"sequential": [], "concurrent": []}
    for image in images[:3]:
        predictor.predict_timed([image])
    for image in images:
        start = time.perf_counter()
        predictor.predict([image])
        times["sequential"].append(time.perf_counter() - start)
        start = time.perf_counter()
        predictor.predict_timed([image])
        times["concurrent"].append(time.perf_counter() - start)
    return {name: 1000.0 * float(np.median(values)) for name, values in times.items()}


def monitor(model: Path, video: Path, out: Path, *extra: str) -> dict:
    from dqi.cli import main

    with contextlib.redirect_stderr(io.StringIO()):
        status = main(["monitor", "--run", str(model), str(video), "--out", str(out), *extra])
    if status != 0:
        raise SystemExit(f"dqi monitor exited with {status}")
    return json.loads(out.read_text().splitlines()[-1])


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    import onnxruntime

    return (f"{cpu}, {os.cpu_count()} CPUs, load average {load:.1f}; Python {platform.python_version()}, "
            f"onnxruntime {onnxruntime.__version__}, OpenCV {cv2.__version__}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=150, help="frames of the video (default 150, 5 s)")
    parser.add_argument("--presets", default="small,hybrid-small,paper,official")
    parser.add_argument("--slow-frames", type=int, default=12,
                        help="frames for presets slower than real time (default 12)")
    args = parser.parse_args()
    print(f"machine: {machine()}")
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        folder = Path(scratch)
        video = make_video(folder / "drive.mp4", args.frames)
        for preset in args.presets.split(","):
            model = export(preset, folder)
            from dqi.inference.runtime import Predictor

            config = Predictor(model).preprocess_config
            monitor(model, video, folder / "warm.jsonl", "--limit", "3")  # onnxruntime warm-up
            start = time.perf_counter()
            every = monitor(model, video, folder / f"{preset}.jsonl", "--limit", str(args.slow_frames))
            if every["fps"] >= FPS:  # fast enough to be worth the whole video
                every = monitor(model, video, folder / f"{preset}.jsonl")
            frames = args.frames if every["fps"] >= FPS else 30
            live = monitor(model, video, folder / f"{preset}_rt.jsonl", "--realtime", "--limit", str(frames))
            seconds = time.perf_counter() - start
            latency = every["latency_ms"]
            rows.append({"preset": preset, "input": f"{config.image_size} px / {config.n_superpixels} sp",
                         "fps": every["fps"], "ratio": every["fps"] / FPS,
                         **{stage: latency.get(stage, {}).get("mean_ms", float("nan"))
                            for stage in ("decode", "resize", "superpixels", "features", "saliency", "network",
                                          "smoothing")},
                         "rt_processed": live["frames_processed"], "rt_dropped": live["frames_dropped"],
                         "rt_frames": live["frames_read"], "seconds": seconds})
            if preset.startswith("hybrid-"):
                rows[-1]["order"] = sequential_vs_concurrent(model, video)
            print(f"  {preset}: done in {seconds:.1f} s", file=sys.stderr)
    header = ("| preset | input | every frame: frames/s | x 30 fps | decode ms | resize ms | superpixels ms | "
              "features ms | saliency ms (beside) | network ms | smoothing ms | --realtime 30 fps: processed / "
              "dropped |")
    print()
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    for r in rows:
        print(f"| {r['preset']} | {r['input']} | {r['fps']:.1f} | {r['ratio']:.2f} | {r['decode']:.2f} | "
              f"{r['resize']:.2f} | {r['superpixels']:.2f} | {r['features']:.2f} | {r['saliency']:.2f} | "
              f"{r['network']:.2f} | "
              f"{r['smoothing']:.3f} | {r['rt_processed']} / {r['rt_dropped']} of {r['rt_frames']} |")
    small = next((r for r in rows if r["preset"] == "small"), None)
    if small is not None:
        met = small["ratio"] >= 1.0 and small["rt_dropped"] == 0
        print(f"\ntarget (small >= 30 frames/s in --realtime without drops): {'met' if met else 'NOT met'}")
    hybrid = next((r for r in rows if r["preset"] == "hybrid-small"), None)
    if hybrid is not None:
        order = hybrid["order"]
        print("\n| hybrid-small, one frame (median of 60, no decode) | ms | frames/s |\n|---|---|---|")
        for name, label in (("sequential", "S, then the network (`predict`)"),
                            ("concurrent", "S beside the network (`predict_timed`, the monitor's)")):
            print(f"| {label} | {order[name]:.2f} | {1000.0 / order[name]:.1f} |")
        print(f"\ntarget (hybrid-small >= 50 frames/s end to end in dqi monitor): "
              f"{'met' if hybrid['fps'] >= 50.0 else 'NOT met'} ({hybrid['fps']:.1f} frames/s)")
    print(f"machine at the end: load average {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
