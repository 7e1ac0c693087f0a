"""End-to-end speed of `dqi monitor`: out of the box (the default detector + the shipped flagger, 621x188), and per
SPA-NET preset and the hybrid at 1242x375 (`--presets`).

Out of the box: `dqi monitor VIDEO` with no `--run` (or `--run DIR` of `--flagger DIR`, a folder that `dqi assess
--export-flagger` wrote) on a generated 621x188 video (synthetic scenes panned across, mp4v, 10 frames/s): every
frame, then `--realtime` at the video's rate; a table of frames/s and the mean time of each stage, the detector's
first. Its target (issue 38 item 4) is 10 frames/s on 2 cores.

    .venv/bin/python benchmarks/bench_monitor.py [--frames 60] [--flagger DIR] [--detector default,default-fast]

SPA-NET presets (`--presets small,hybrid-small,paper,official`): for each preset an untrained model is exported
to ONNX (speed does not depend on the weights), then `dqi monitor` runs in this process on the same generated
1242x375 video (mp4v, 30 frames/s) twice:

- every frame (the default): the throughput, frames/s, and the mean latency of each stage;
- `--realtime` at the video's 30 frames/s: frames processed and dropped (target: `small` without drops).

`hybrid-small` is the hybrid (`dqi.models.hybrid`, the "residual" way) over the small SPA-NET: the
runtime computes the exact saliency term S of every 1242x375 frame in a thread beside the network
(its "saliency" stage overlaps "resize" to "network"); its target is 50 frames/s end to end. A second
table times, on the same decoded frames, S computed before the network (`Predictor.predict`) against
S computed beside it (`Predictor.predict_timed`, what the monitor calls).

Run: `.venv/bin/python benchmarks/bench_monitor.py --presets small,hybrid-small,paper,official [--frames 150]`.

The machine (CPU, cores, load average at the start and the end) is printed with the tables: figures taken while
other jobs share the cores are marked LOADED, and compare only with figures of the same run.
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


SHIPPED_SIZE = (621, 188)
SHIPPED_FPS = 10.0
# stages of the out-of-the-box monitor, in a frame's order
SHIPPED_STAGES = ("decode", "detector", "features", "network", "smoothing", "temporal", "frame_total")


def make_video(path: Path, frames: int, size: tuple[int, int] = SIZE, fps: float = FPS) -> Path:
    from dqi.synth import synthesize

    scenes = [synthesize(i, 5, (size[0] + 120, size[1]))[0] for i in range(max(1, frames // 30 + 1))]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    for i in range(frames):
        shift = 4 * (i % 30)  # a slow pan: consecutive frames differ like a drive's
        writer.write(np.ascontiguousarray(scenes[i // 30][:, shift:shift + size[0]]))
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


def monitor(model: Path | None, video: Path, out: Path, *extra: str) -> dict:
    """`dqi monitor [--run MODEL] VIDEO --out OUT ...` in this process; its summary record (with "line": the last
    line it printed, the one a person reads)."""
    from dqi.cli import main

    err = io.StringIO()
    run = [] if model is None else ["--run", str(model)]
    with contextlib.redirect_stderr(err):
        status = main(["monitor", *run, str(video), "--out", str(out), *extra])
    if status != 0:
        raise SystemExit(f"dqi monitor exited with {status}: {err.getvalue()[-2000:]}")
    return {**json.loads(out.read_text().splitlines()[-1]), "line": err.getvalue().strip().splitlines()[-1]}


def shipped(args, folder: Path, load: str) -> None:
    """The out-of-the-box monitor: the flagger on each detector of --detector, every frame and --realtime, one
    table (the detectors measured one after the other on the same video)."""
    from dqi.inference.shipped import load_flagger

    flagger = load_flagger(args.flagger)  # a missing flagger fails here, before the video is made
    video = make_video(folder / "drive_621.mp4", args.frames, SHIPPED_SIZE, SHIPPED_FPS)
    run = None if args.flagger is None else Path(args.flagger)
    detectors = [None] if args.detector is None else [d.strip() or None for d in args.detector.split(",")]
    rows, lines = [], []
    for detector in detectors:
        extra = ([] if args.threads is None else ["--threads", str(args.threads)]) + \
                ([] if detector is None else ["--detector", detector])
        name = detector or flagger.detector_spec
        monitor(run, video, folder / "warm.jsonl", "--limit", "2", *extra)  # model loads, first-call costs
        start = time.perf_counter()
        every = monitor(run, video, folder / "every.jsonl", *extra)
        live = monitor(run, video, folder / "live.jsonl", "--realtime", *extra)
        rows += [(name, "every frame", every), (name, f"--realtime {SHIPPED_FPS:g} fps", live)]
        if args.temporal:  # the temporal features of issue 39 beside the score, every frame
            rows.append((name, "every frame, --temporal", monitor(run, video, folder / "temporal.jsonl",
                                                                  "--temporal", *extra)))
        lines.append(f"{name}: {every['line']}")
        print(f"  {name}: done in {time.perf_counter() - start:.0f} s", file=sys.stderr)
    print(f"\nout of the box: dqi monitor VIDEO ({'the package' if run is None else run}'s flagger {flagger.name}, "
          f"fitted on the {flagger.detector_spec} detector at preset {flagger.detector_preset}), "
          f"{SHIPPED_SIZE[0]}x{SHIPPED_SIZE[1]}, {args.frames} frames at {SHIPPED_FPS:g} frames/s; {load}\n")
    header = ("| detector | mode | frames processed / dropped | frames/s | "
              + " | ".join(f"{stage} ms" for stage in SHIPPED_STAGES) + " |")
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    for detector, mode, summary in rows:
        stages = summary["latency_ms"]
        print(f"| {detector} | {mode} | {summary['frames_processed']} / {summary['frames_dropped']} | "
              f"{summary['fps']:.1f} | "
              + " | ".join(f"{stages[s]['mean_ms']:.1f}" if s in stages else "-" for s in SHIPPED_STAGES) + " |")
    print("\nthe monitor's last lines:\n  " + "\n  ".join(lines))
    for detector, mode, summary in rows:
        if mode == f"--realtime {SHIPPED_FPS:g} fps":
            continue
        latency = summary["latency_ms"]
        print(f"target (>= 10 frames/s end to end at 621x188 on 2 cores), {detector}, {mode}: "
              f"{'met' if summary['fps'] >= 10.0 else 'NOT met'} ({summary['fps']:.1f} frames/s; the detector "
              f"{latency['detector']['mean_ms']:.0f} ms of {latency['frame_total']['mean_ms']:.0f} ms a frame)")


def loaded() -> str:
    """LOADED (with the load average) when other work shares the cores, else "idle"."""
    load = os.getloadavg()[0]
    return f"LOADED: load average {load:.1f} on {os.cpu_count()} cores" if load > 0.5 * (os.cpu_count() or 1) \
        else f"idle: load average {load:.1f}"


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
    parser.add_argument("--frames", type=int, default=None,
                        help="frames of the video (default 60 out of the box, 150 with --presets)")
    parser.add_argument("--flagger", metavar="DIR", default=None,
                        help="out of the box: the flagger folder to run (default: the package's, no --run)")
    parser.add_argument("--threads", type=int, default=None, help="dqi monitor --threads (default: its own)")
    parser.add_argument("--detector", metavar="SPEC", default=None,
                        help="out of the box: dqi monitor --detector, comma separated to compare (e.g. "
                             "default,default-fast; none: the flagger's own)")
    parser.add_argument("--temporal", action="store_true",
                        help="out of the box: also every frame with dqi monitor --temporal (the tracker's features)")
    parser.add_argument("--presets", default=None,
                        help="instead: SPA-NET presets at 1242x375, e.g. small,hybrid-small,paper,official")
    parser.add_argument("--slow-frames", type=int, default=12,
                        help="frames for presets slower than real time (default 12)")
    args = parser.parse_args()
    print(f"machine: {machine()}")
    if args.presets is None:
        args.frames = args.frames or 60
        with tempfile.TemporaryDirectory() as scratch:
            shipped(args, Path(scratch), loaded())
        print(f"machine at the end: {loaded()}")
        return 0
    args.frames = args.frames or 150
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
    print(f"machine at the end: {loaded()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
