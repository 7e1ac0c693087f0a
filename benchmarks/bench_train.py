"""Training throughput of SPA-NET per preset, and of the Table 2 baselines, on this machine: images per second.

For each model (by default the presets small, paper, official; `--models` adds `vit`, `hyperiqa`, `dbcnn`,
`tres`, the paper's Table 2 baselines) it times, on synthetic 320x96 frames:
- preprocess: `dqi.inference.preprocess.preprocess` per image (resize, SLIC, segment features), one process;
  this is what each DataLoader worker does;
- step: one optimizer step (forward, Huber loss, backward, gradient clipping, Adam) on a batch
  already prepared;
- sequential: both one after the other in one process (workers=0); with W workers the data side
  runs in parallel and the rate approaches min(step, W x preprocess) when cores allow;
- GFLOP/frame: the forward pass's floating-point operations for one frame (`torch.utils.flop_counter`, a
  multiply-add counted as 2; matrix products and convolutions, not element-wise work). Unlike seconds it
  does not depend on what else the machine runs, so it checks an estimate of hours made from a loaded run:
  on a CPU the convolutional baselines are compute-bound and their steps scale with it.
Ratios are against the first model. A few steps per preset keep the script under ~2 minutes on 2 cores.
`--image-size N` sets every model's network input (the self-assessment benchmark trains all at 192 px).

    python benchmarks/bench_train.py [--batch-size 4] [--steps 2]
    python benchmarks/bench_train.py --models small,vit,hyperiqa,dbcnn,tres --image-size 192 --batch-size 16
    python benchmarks/bench_train.py --models vit,dbcnn --image-size 192 --batch-size 16 --device cuda
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from dqi.inference.preprocess import preprocess, stack
from dqi.inference.superpixels import backend
from dqi.models import create_model
from dqi.models.export import sample_image

PRESETS = ("small", "paper", "official")  # SPA-NET's; any other name is a model of `dqi.models` (its one preset)


def build(name: str, image_size: int | None):
    """SPA-NET at preset `name`, or the model `name` (`vit` at its small preset), at `image_size` if given."""
    sized = {} if image_size is None else {"image_size": image_size}
    if name in PRESETS:
        return create_model("spanet", preset=name, **sized)
    return create_model(name, **({"preset": "small"} if name == "vit" else {}), **sized)


def forward_gflops(model: torch.nn.Module, inputs: dict[str, torch.Tensor]) -> float:
    """GFLOP of `model`'s forward pass on the first frame of `inputs`, in eval mode, without gradients."""
    one = {key: value[:1] for key, value in inputs.items()}
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad(), FlopCounterMode(display=False) as counter:
            model(one)
    finally:
        model.train(was_training)
    return counter.get_total_flops() / 1e9


def bench(name: str, batch: int, steps: int, image_size: int | None = None, device: str = "cpu") -> dict:
    torch.manual_seed(0)
    model = build(name, image_size).to(device)
    model.train()
    config = model.config.preprocess
    images = [sample_image(96, 320, seed=i) for i in range(batch)]
    start = time.perf_counter()
    samples = [preprocess(image, config) for image in images]
    preprocess_rate = batch / (time.perf_counter() - start)
    inputs = {key: torch.from_numpy(value).to(device) for key, value in stack(samples).items()}
    gflops = forward_gflops(model, inputs)
    target = torch.full((batch,), 60.0, device=device)
    optimizer = torch.optim.Adam(model.parameters(), lr=2e-5)

    def step() -> None:
        loss = torch.nn.functional.huber_loss(model(inputs), target, delta=20.0)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()

    def synchronize() -> None:  # a GPU runs the steps asynchronously: time them done
        if torch.device(device).type == "cuda":
            torch.cuda.synchronize(device)

    step()  # warm-up: allocations, Adam state
    synchronize()
    start = time.perf_counter()
    for _ in range(steps):
        step()
    synchronize()
    seconds = (time.perf_counter() - start) / steps
    step_rate = batch / seconds
    return {"preset": name, "params": sum(p.numel() for p in model.parameters()), "image": config.image_size,
            "segments": config.n_superpixels, "step_s": seconds, "step": step_rate, "preprocess": preprocess_rate,
            "sequential": 1.0 / (1.0 / step_rate + 1.0 / preprocess_rate), "gflops": gflops}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--models", default=",".join(PRESETS),
                        help="comma list: SPA-NET presets (small, paper, official) and models (vit, hyperiqa, dbcnn, "
                             "tres)")
    parser.add_argument("--image-size", type=int, help="every model's network input in pixels; each its own if unset")
    parser.add_argument("--device", default="cpu",
                        help="where the steps run: cpu, cuda, cuda:N or auto (preprocessing stays on the CPU)")
    args = parser.parse_args()
    names = [name.strip() for name in args.models.split(",") if name.strip()]
    known = (*PRESETS, "vit", "hyperiqa", "dbcnn", "tres")
    if not names or set(names) - set(known):
        parser.error(f"--models takes a comma list of {', '.join(known)}; got {args.models!r}")
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__} "
          f"({torch.get_num_threads()} threads), SLIC: {backend()}; batch {args.batch_size}, {args.steps} timed steps")
    from dqi._util.arguments import check_device
    from dqi.errors import ConfigError

    try:
        check_device(args.device)
    except ConfigError as error:
        parser.error(str(error))
    device = ("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device
    if device.startswith("cuda"):
        print(f"device: {torch.cuda.get_device_name(device)}")
    rows = [bench(name, args.batch_size, args.steps, args.image_size, device) for name in names]
    base = rows[0]
    print(f"| model | params | input | segments | s/step | step img/s | preprocess img/s | sequential img/s "
          f"| step vs {base['preset']} | GFLOP/frame | GFLOP vs {base['preset']} |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['preset']} | {row['params'] / 1e6:.1f} M | {row['image']} | {row['segments']} "
              f"| {row['step_s']:.2f} | {row['step']:.1f} | {row['preprocess']:.1f} | {row['sequential']:.1f} "
              f"| {row['step'] / base['step']:.3f}x | {row['gflops']:.2f} | {row['gflops'] / base['gflops']:.1f}x |")
    assert np.isfinite([row["step"] for row in rows]).all()


if __name__ == "__main__":
    main()
