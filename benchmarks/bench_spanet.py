"""SPA-NET end-to-end latency per frame: a decoded 1242x375 BGR frame -> its DQI, batch 1.

Per preset: torch and onnxruntime (fp32 and dynamic int8), time per stage (resize + normalise,
superpixels, segment features, network), frames/s against the targets of the SPA-NET issue
(`paper` >= 15 frames/s with onnxruntime, `small` >= 50; `paper@256`: the paper preset with SLIC and
the segment features on a 256 x 256 copy, `superpixel_size=256`), parameter counts, the int8-vs-fp32 output
difference, and training images/s (forward + backward + Adam step, preprocessing excluded).
`--superpixels-only` prints just the cost of SLIC + segment features per frame where they are
computed: on the resized input (S x S) or on the native frame (`superpixels_at="native"`, the
`official` default), with and without the `superpixel_max_side` cap.
Untrained weights: latency does not depend on them. "CPU ms" is this process's CPU time per frame:
with one thread (the default here) it is about what a frame takes on an idle core, while the
wall-clock columns include waiting for the other processes on a shared machine.

    .venv/bin/python benchmarks/bench_spanet.py [--presets small,paper,official] [--frames 20] [--superpixels-only]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from dqi.inference import superpixels
from dqi.inference.preprocess import PreprocessConfig, preprocess, stack
from dqi.inference.runtime import STAGES, Predictor
from dqi.models import create_model
from dqi.models.export import export_onnx, sample_image

TARGETS = {"paper": 15.0, "small": 50.0}  # frames/s, onnxruntime, this 2-core machine


def _machine() -> str:
    cpu = platform.processor() or "cpu"
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as info:
            cpu = next(line.split(":", 1)[1].strip() for line in info if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"{cpu}, {os.cpu_count()} cores, load average {load:.1f} at start"


def _time_predictor(run_stages, frame: np.ndarray, frames: int) -> dict[str, float]:
    """Mean seconds per frame of each stage and in total over `frames` calls (after 3 warm-up calls)."""
    for _ in range(3):
        run_stages(frame)
    totals = dict.fromkeys(STAGES, 0.0)
    start, cpu_start = time.perf_counter(), time.process_time()
    for _ in range(frames):
        for key, value in run_stages(frame).items():
            totals[key] += value
    totals = {key: value / frames for key, value in totals.items()}
    totals["total"] = (time.perf_counter() - start) / frames
    # CPU seconds of this process: with one thread, about what the frame takes on an idle core
    totals["cpu"] = (time.process_time() - cpu_start) / frames
    return totals


def _torch_stages(model):
    def run(frame: np.ndarray) -> dict[str, float]:
        seconds = dict.fromkeys(STAGES, 0.0)
        arrays = stack([preprocess(frame, model.config.preprocess, seconds, bgr=True)])
        start = time.perf_counter()
        with torch.inference_mode():
            model({key: torch.from_numpy(value) for key, value in arrays.items()})
        seconds["network"] = time.perf_counter() - start
        return seconds
    return run


def _onnx_stages(predictor: Predictor):
    def run(frame: np.ndarray) -> dict[str, float]:
        return predictor.predict_timed([frame])[1]
    return run


def _train_images_per_second(model, batch_size: int, steps: int) -> float:
    arrays = stack([preprocess(sample_image(seed=i), model.config.preprocess) for i in range(batch_size)])
    batch = {key: torch.from_numpy(value) for key, value in arrays.items()}
    target = torch.rand(batch_size)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-5)
    model.train()

    def step() -> None:
        optimizer.zero_grad()
        torch.nn.functional.huber_loss(model(batch), target).backward()
        optimizer.step()

    step()  # warm-up
    start = time.perf_counter()
    for _ in range(steps):
        step()
    model.eval()
    return batch_size * steps / (time.perf_counter() - start)


# (label, frame height, width, PreprocessConfig keywords): where SLIC and the segment features run
SUPERPIXEL_CASES = (
    ("input 192 (small)", 375, 1242, dict(image_size=192, n_superpixels=128)),
    ("input 512 (paper)", 375, 1242, dict(image_size=512, n_superpixels=500)),
    ("input 512, superpixel_size 256", 375, 1242, dict(image_size=512, n_superpixels=500, superpixel_size=256)),
    ("native (official)", 375, 1242, dict(n_superpixels=500, superpixels_at="native")),
    ("native, cap 640", 375, 1242, dict(n_superpixels=500, superpixels_at="native", superpixel_max_side=640)),
    ("input 512 (paper)", 900, 1600, dict(image_size=512, n_superpixels=500)),
    ("native, cap 1280 (official)", 900, 1600, dict(n_superpixels=500, superpixels_at="native")),
    ("native, no cap", 900, 1600, dict(n_superpixels=500, superpixels_at="native", superpixel_max_side=0)),
)


def _cpu_ms(frame: np.ndarray, config: PreprocessConfig, frames: int,
            seconds: dict[str, float] | None = None) -> float:
    """CPU milliseconds of this process per `preprocess` call (after 2 warm-up calls)."""
    for _ in range(2):
        preprocess(frame, config, bgr=True)
    start = time.process_time()
    for _ in range(frames):
        preprocess(frame, config, seconds, bgr=True)
    return 1000 * (time.process_time() - start) / frames


def superpixel_cost(frames: int) -> None:
    """Print the per-frame cost of SLIC + segment features where they are computed (SUPERPIXEL_CASES).

    Wall-clock ms come from `preprocess`'s own "superpixels" and "features" stages; CPU ms are the
    process's CPU time of the whole `preprocess` minus that of the same call without superpixels
    (one thread: about what an idle core takes, whatever the other processes on the machine do).
    """
    print("\n| frame | superpixels computed on | segmented pixels | SLIC ms | features ms | SLIC + features CPU ms |")
    print("|---|---|---|---|---|---|")
    for label, height, width, options in SUPERPIXEL_CASES:
        config = PreprocessConfig(**options)
        frame = np.ascontiguousarray(sample_image(height, width, seed=7)[..., ::-1])
        if config.superpixels_at == "native":
            cap = config.superpixel_max_side
            scale = min(1.0, cap / max(height, width)) if cap else 1.0
            pixels = round(width * scale) * round(height * scale)
        else:
            pixels = (config.superpixel_size or config.image_size) ** 2
        seconds = {"superpixels": 0.0, "features": 0.0}
        cpu = _cpu_ms(frame, config, frames, seconds)
        cpu -= _cpu_ms(frame, PreprocessConfig(image_size=config.image_size, n_superpixels=0), frames)
        slic_ms, features_ms = (1000 * seconds[key] / frames for key in ("superpixels", "features"))
        print(f"| {width}x{height} | {label} | {pixels:,} | {slic_ms:.1f} | {features_ms:.1f} | {cpu:.1f} |")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", default="small,paper,paper@256,official",
                        help="comma-separated; PRESET@P runs SLIC and the segment features on a P x P image")
    parser.add_argument("--frames", type=int, default=20, help="timed frames per preset and backend")
    parser.add_argument("--train-steps", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1,
                        help="torch and onnxruntime threads (default 1: on a shared 2-core machine more threads "
                             "thrash; pass 2 on an idle one)")
    parser.add_argument("--superpixels-only", action="store_true",
                        help="only the superpixel cost table (input vs native resolution); no models")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    print(f"machine: {_machine()}; torch {torch.__version__} ({torch.get_num_threads()} threads), "
          f"SLIC: {superpixels.backend()}")
    superpixel_cost(args.frames)
    if args.superpixels_only:
        return 0
    frame = np.ascontiguousarray(sample_image(375, 1242, seed=7)[..., ::-1])  # decoded BGR frame
    rows, extra = [], []
    with tempfile.TemporaryDirectory() as scratch:
        for preset in args.presets.split(","):
            torch.manual_seed(0)
            name, _, side = preset.partition("@")
            model = create_model("spanet", preset=name, **({"superpixel_size": int(side)} if side else {})).eval()
            params = sum(p.numel() for p in model.parameters())
            fp32, int8 = Path(scratch) / f"{preset}.onnx", Path(scratch) / f"{preset}.int8.onnx"
            export_onnx(model, fp32, check=False)
            export_onnx(model, int8, quantize=True, check=False)
            frames = args.frames if name == "small" else max(3, args.frames // 5)
            backends = {"torch": _torch_stages(model),
                        "onnxruntime": _onnx_stages(Predictor(fp32, threads=args.threads)),
                        "onnxruntime int8": _onnx_stages(Predictor(int8, threads=args.threads))}
            for backend, run_stages in backends.items():
                seconds = _time_predictor(run_stages, frame, frames)
                fps, cpu_fps = 1.0 / seconds["total"], 1.0 / seconds["cpu"]
                target = TARGETS.get(name)
                verdict = "-"
                if target is not None and backend != "torch":
                    verdict = ("yes" if fps >= target else "no") + " / " + ("yes" if cpu_fps >= target else "no")
                rows.append((preset, backend, *(1000 * seconds[s] for s in STAGES), 1000 * seconds["total"], fps,
                             1000 * seconds["cpu"], cpu_fps, f">= {target:.0f}" if target else "-", verdict))
            test_frames = [np.ascontiguousarray(sample_image(375, 1242, seed=100 + i)[..., ::-1]) for i in range(8)]
            out32, out8 = Predictor(fp32).predict(test_frames), Predictor(int8).predict(test_frames)
            train = _train_images_per_second(model, 4, args.train_steps if name == "small" else 1)
            extra.append((preset, params, fp32.stat().st_size / 2**20, int8.stat().st_size / 2**20,
                          float(np.abs(out8 - out32).max()), float(np.ptp(out32)), train))
            del model
    header = ("preset", "backend", *(f"{s} ms" for s in STAGES), "total ms", "frames/s", "CPU ms", "frames/s by CPU",
              "target", "met (wall / CPU)")
    print("\n| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for row in rows:
        print(f"| {row[0]} | {row[1]} | " + " | ".join(f"{v:.1f}" for v in row[2:10]) + f" | {row[10]} | {row[11]} |")
    print("\n| preset | parameters | ONNX MB | int8 ONNX MB | int8 vs fp32 max abs diff (8 frames) | "
          "fp32 output range | train images/s (batch 4) |")
    print("|---|---|---|---|---|---|---|")
    for preset, params, mb32, mb8, diff, spread, train in extra:
        print(f"| {preset} | {params / 1e6:.2f} M | {mb32:.1f} | {mb8:.1f} | {diff:.2e} | {spread:.2e} | {train:.1f} |")
    wall = {(r[0], r[1]): r[7] for r in rows}
    cpu = {(r[0], r[1]): r[9] for r in rows}
    for preset in dict.fromkeys(r[0] for r in rows):
        target = TARGETS.get(preset.partition("@")[0])
        if target is None:
            continue
        best = max(wall[(preset, b)] for b in ("onnxruntime", "onnxruntime int8"))
        best_cpu = max(cpu[(preset, b)] for b in ("onnxruntime", "onnxruntime int8"))
        print(f"{preset}: best onnxruntime {best:.1f} frames/s wall-clock ({'met' if best >= target else 'MISSED'}), "
              f"{best_cpu:.1f} by CPU time ({'met' if best_cpu >= target else 'MISSED'}); target {target:.0f}")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"load average at end: {load:.1f} (other processes share these cores; rerun on an idle machine)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
