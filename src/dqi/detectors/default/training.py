"""`dqi train-detector`: train the default detector (FCOS, ResNet-18 FPN) from scratch on `dqi synth` scenes.

Reproducible: the scenes come from `--seed`, the batch order and augmentation of step k from
(seed, k) alone, so a run resumed from `last.pt` takes the same steps as one never stopped. The
number of steps is fixed once (by `--steps`, or from `--minutes` after timing the first steps) and
stored in the checkpoint; the learning rate warms up linearly, then follows a cosine.

Output folder: `scenes/` (the training set, KITTI layout), `last.pt` (weights, optimizer, step),
`model.pt` (float16 weights + config, what `--detector default` loads when copied to
`src/dqi/assets/default_detector.pt`), `metrics.csv`, and `eval.json` after the evaluation.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from dqi._util.arguments import add_config_arguments, add_restart, config_values, option, positive_int
from dqi._util.files import file_sha256, write_atomic
from dqi._util.images import parse_size
from dqi._util.journal import check_settings
from dqi.detectors.default.augmentation import MIN_BOX_PX, ScaleCrop, augment, draw_scale, scale_and_crop
from dqi.detectors.default.scenes import generate_scenes, load_scenes
from dqi.errors import ConfigError, DataError


@dataclass(frozen=True)
class TrainDetectorConfig:
    """One training run; stored in `last.pt` so a resume can check it continues the same run.

    The schedule is one of: `steps` > 0 (step-based, exactly reproducible); `steps` = 0 with a time
    budget of `minutes` (progress is elapsed / budget, so the run ends on time on a shared machine;
    the learning rate of every step is recorded so `--replay` can repeat it exactly).

    Multi-scale: each step scales its batch by one factor drawn in [scale_min, scale_max] of the scene
    size (width x height, the size the scenes are rendered at) and cuts a random crop_width x
    crop_height window (`dqi.detectors.default.augmentation`); `init` names a default-detector checkpoint to
    start from (its sha256 in `init_sha256`), empty to start from random weights.

    A field with a help line is a flag of `dqi train-detector` (`add_config_arguments`); the sizes are
    its `--size` and `--crop`, `init` its `--init`.
    """

    scenes: int = option(800, "number of training scenes", type=positive_int)
    width: int = 1242
    height: int = 375
    seed: int = option(0, "seed of the scenes, batch order and augmentation")
    batch: int = option(4, "images per optimizer step", flag="--batch-size", type=positive_int)
    lr: float = option(1e-3, "peak learning rate (AdamW)")
    weight_decay: float = 1e-4
    warmup: float = 0.05  # fraction of the run with a linear warm-up
    steps: int = option(0, "a step-based schedule of this many steps instead (0: use --minutes)")
    minutes: float = option(45.0, "training time budget (the schedule follows elapsed time)")
    scale_min: float = option(0.5, "smallest random scale of a training batch (of --size)", flag="--min-scale")
    scale_max: float = option(1.25, "largest random scale of a training batch (of --size)", flag="--max-scale")
    crop_width: int = 800
    crop_height: int = 288
    init: str = ""
    init_sha256: str = ""


def _targets(truth, classes: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    index = {name: i + 1 for i, name in enumerate(classes)}
    keep = [i for i, (label, ignore) in enumerate(zip(truth.labels, truth.ignore))
            if not ignore and label in index]
    boxes = truth.xyxy[keep].astype(np.float32).reshape(-1, 4)
    labels = np.array([index[truth.labels[i]] for i in keep], np.int64)
    size_ok = ((boxes[:, 2] - boxes[:, 0]) >= MIN_BOX_PX) & ((boxes[:, 3] - boxes[:, 1]) >= MIN_BOX_PX)
    return boxes[size_ok], labels[size_ok]


def learning_rate(progress: float, config: TrainDetectorConfig) -> float:
    """Linear warm-up over the first `config.warmup` of the run, then a cosine down to 1% of the peak."""
    progress = min(max(progress, 0.0), 1.0)
    if progress < config.warmup:
        return config.lr * max(progress / config.warmup, 0.01)
    rest = (progress - config.warmup) / max(1.0 - config.warmup, 1e-9)
    return config.lr * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * rest)))


def batch_indices(step: int, n: int, config: TrainDetectorConfig) -> np.ndarray:
    """The images of step `step`: a fresh permutation per epoch, from (seed, epoch) alone."""
    per_epoch = max(n // config.batch, 1)
    epoch, position = divmod(step, per_epoch)
    order = np.random.default_rng([config.seed, 7, epoch]).permutation(n)
    return order[position * config.batch:(position + 1) * config.batch]


def to_tensor(image_bgr: np.ndarray):
    import torch

    return torch.from_numpy(np.ascontiguousarray(image_bgr[:, :, ::-1])).permute(2, 0, 1).float().div_(255.0)


_METRICS = ["step", "lr", "loss", "classification", "bbox_regression", "bbox_ctrness", "seconds"]


def _metrics_rows(path: Path, step: int) -> list[list[str]]:
    """The rows of `metrics.csv` up to `step` (a resumed run's checkpoint; later rows are redone)."""
    if step == 0 or not path.is_file():
        return []
    with open(path, newline="", encoding="utf-8") as handle:
        return [row for row in list(csv.reader(handle))[1:] if row and row[0].isdigit() and int(row[0]) <= step]


def _write_metrics(path: Path, rows: list[list[str]]) -> None:
    text = io.StringIO()
    csv.writer(text).writerows([_METRICS, *rows])
    write_atomic(path, text.getvalue())


def _save_atomic(obj, path: Path) -> None:
    import torch

    from dqi._util.files import atomic_path

    with atomic_path(path, durable=True) as temp:
        torch.save(obj, str(temp))


def train(out: Path, config: TrainDetectorConfig, *, threads: int = 2, progress: bool = True,
          replay: list[float] | None = None, command: str = "") -> Path:
    """Train (or resume) the default detector in `out`; returns the path of `model.pt`.

    Args:
        threads: torch's threads while training (restored afterwards).
        replay: the per-step learning rates of an earlier run (its `lr_schedule`): repeats it step by step.
        command: the command line that made the run, recorded in `model.pt`.
    """
    from dqi._util.parallel import torch_threads

    with torch_threads(threads):
        return _train(out, config, progress=progress, replay=replay, command=command)


def _train(out: Path, config: TrainDetectorConfig, *, progress: bool, replay: list[float] | None,
           command: str) -> Path:
    import torch
    from tqdm import tqdm

    from dqi.detectors.default.model import DefaultDetectorConfig, build_detector_model, save_detector_checkpoint

    if replay is not None:
        config = replace(config, steps=len(replay), minutes=0.0)
    out.mkdir(parents=True, exist_ok=True)
    last = out / "last.pt"
    state = torch.load(str(last), map_location="cpu", weights_only=True) if last.is_file() else None
    if state is not None:
        check_settings(last, state["train_config"], asdict(config), fix="it belongs to another run; use another --out")
    scenes = generate_scenes(out / "scenes", config.scenes, config.seed, (config.width, config.height))
    images, truths = load_scenes(scenes)
    classes = tuple(sorted({label for t in truths for label, ig in zip(t.labels, t.ignore) if not ig}))
    if not classes:
        raise DataError("the training scenes hold no labelled objects", scenes)
    targets = [_targets(t, classes) for t in truths]
    # one label per object at inference (class-agnostic NMS): docs/detectors.md measures why
    model_config = DefaultDetectorConfig(classes=classes, width=config.width, height=config.height,
                                         min_height=round(config.height * config.scale_min),
                                         max_height=round(config.height * config.scale_max),
                                         class_agnostic_nms=True)

    torch.manual_seed(config.seed)
    model = build_detector_model(model_config)
    if config.init and state is None:
        _load_init(model, model_config, Path(config.init), config.init_sha256)
    decay = [p for n, p in model.named_parameters() if p.ndim > 1]
    no_decay = [p for n, p in model.named_parameters() if p.ndim <= 1]
    optimizer = torch.optim.AdamW([{"params": decay, "weight_decay": config.weight_decay},
                                   {"params": no_decay, "weight_decay": 0.0}], lr=config.lr)
    step, elapsed, lrs = 0, 0.0, []
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        step, elapsed, lrs = state["step"], state["elapsed"], list(state["lr_schedule"])
        print(f"resuming at step {step}", file=sys.stderr)

    metrics_path = out / "metrics.csv"
    metrics = _metrics_rows(metrics_path, step)

    def save(step_done: int) -> None:
        _write_metrics(metrics_path, metrics)  # rows past last.pt's step, should a kill come between, are redone
        _save_atomic({"model": model.state_dict(), "optimizer": optimizer.state_dict(), "step": step_done,
                      "elapsed": elapsed, "lr_schedule": lrs, "train_config": asdict(config),
                      "model_config": model_config.to_dict()}, last)

    budget = config.minutes * 60.0
    model.train()
    bar = tqdm(total=config.steps or None, initial=step, desc="train-detector", unit="step", disable=not progress,
               dynamic_ncols=True)
    last_save = time.monotonic()
    running = None
    while (step < config.steps) if config.steps else (elapsed < budget):
        started = time.monotonic()
        rng = np.random.default_rng([config.seed, 11, step])
        geometry = ScaleCrop(draw_scale(rng, config.scale_min, config.scale_max), config.crop_width,
                             config.crop_height)
        batch_images, batch_targets = [], []
        for i in batch_indices(step, len(images), config):
            image, boxes, labels = scale_and_crop(images[i], *targets[i], geometry, rng)
            image, boxes = augment(image, boxes, rng)
            batch_images.append(to_tensor(image))
            batch_targets.append({"boxes": torch.from_numpy(boxes), "labels": torch.from_numpy(labels)})
        if replay is not None:
            lr = float(replay[step])
        else:
            lr = learning_rate(step / config.steps if config.steps else elapsed / budget, config)
        for group in optimizer.param_groups:
            group["lr"] = lr
        losses = model(batch_images, batch_targets)
        loss = sum(losses.values())
        if not torch.isfinite(loss):
            raise DataError(f"training diverged at step {step} (loss {float(loss)})", last)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        optimizer.step()
        step += 1
        lrs.append(lr)
        elapsed += time.monotonic() - started
        value = float(loss.detach())
        running = value if running is None else 0.98 * running + 0.02 * value
        metrics.append([str(step), f"{lr:.6g}", f"{value:.5f}",
                        *(f"{float(losses[k].detach()):.5f}"
                          for k in ("classification", "bbox_regression", "bbox_ctrness")), f"{elapsed:.1f}"])
        bar.update(1)
        bar.set_postfix(loss=f"{running:.3f}", lr=f"{lr:.2e}", minutes=f"{elapsed / 60:.1f}")
        if (out / "STOP").exists():  # a safety valve on a shared machine: end early, keep what was learned
            print(f"\n{out / 'STOP'} found: stopping at step {step}", file=sys.stderr)
            break
        if time.monotonic() - last_save > 120:
            save(step)
            last_save = time.monotonic()
    bar.close()
    save(step)
    model.eval()
    final = out / "model.pt"
    training = {**asdict(config), "steps_done": step, "train_seconds": round(elapsed, 1),
                "generator_version": _generator_version(), "command": command}
    save_detector_checkpoint(final, model, model_config, extra={"training": training, "lr_schedule": lrs})
    return final


def snapshot(out: Path, path: Path | None = None) -> Path:
    """Write the weights of a run's `last.pt` as a float16 `model.pt`-style file (default OUT/snapshot.pt).

    For judging (or shipping) a run that is still training. Its training record holds the steps done so
    far and their learning rates, so `dqi train-detector ... --replay snapshot.pt` with the run's other
    settings takes exactly those steps again; `command` in the record is that replay command.
    """
    import torch

    from dqi.detectors.default.model import DefaultDetectorConfig, build_detector_model, save_detector_checkpoint

    last = Path(out) / "last.pt"
    if not last.is_file():
        raise DataError("no last.pt in the run folder (has it saved its first checkpoint?)", last)
    state = torch.load(str(last), map_location="cpu", weights_only=True)
    config = TrainDetectorConfig(**state["train_config"])
    model_config = DefaultDetectorConfig.from_dict(state["model_config"])
    model = build_detector_model(model_config)
    model.load_state_dict(state["model"])
    path = Path(out) / "snapshot.pt" if path is None else Path(path)
    replay = replay_command(config, Path(out), path)
    save_detector_checkpoint(path, model.eval(), model_config,
                             extra={"training": {**asdict(config), "steps_done": state["step"],
                                                 "train_seconds": round(state["elapsed"], 1),
                                                 "generator_version": _generator_version(), "command": replay},
                                    "lr_schedule": list(state["lr_schedule"])})
    return path


def replay_command(config: TrainDetectorConfig, out: Path, replay: Path) -> str:
    """The command that retakes the steps recorded in `replay` with the settings of `config`."""
    parts = ["dqi train-detector", f"--out {out}-replay", f"--scenes {config.scenes}",
             f"--size {config.width}x{config.height}", f"--min-scale {config.scale_min:g}",
             f"--max-scale {config.scale_max:g}", f"--crop {config.crop_width}x{config.crop_height}",
             f"--seed {config.seed}", f"--batch-size {config.batch}", f"--lr {config.lr:g}"]
    parts += [f"--init {config.init}"] if config.init else []
    return " ".join([*parts, "--threads 1", f"--replay {replay}"])


def _generator_version() -> str:
    from dqi.synth.writer import GENERATOR_VERSION

    return GENERATOR_VERSION


def _load_init(model, model_config, path: Path, sha256: str) -> None:
    """Start from the weights of a default-detector checkpoint of the same architecture and classes."""
    from dqi.detectors.default.model import DefaultDetectorConfig, read_detector_checkpoint

    if sha256 and file_sha256(path) != sha256:
        raise DataError(f"--init file changed since the run began (sha256 {sha256[:12]}... expected)", path)
    checkpoint = read_detector_checkpoint(path)
    found = DefaultDetectorConfig.from_dict(checkpoint["config"])
    same = ("classes", "fpn_channels", "head_convs", "anchor_sizes")
    if any(getattr(found, key) != getattr(model_config, key) for key in same):
        raise DataError(f"--init checkpoint has another architecture or classes ({found.classes}); "
                        f"this run trains {model_config.classes}", path)
    model.load_state_dict({key: value.float() if value.is_floating_point() else value
                           for key, value in checkpoint["state_dict"].items()})


# what `train` and the evaluation write to a run folder: removed by --restart (the scenes are kept: they
# depend on the seed and size alone, and are checked against their marker)
RUN_FILES = ("last.pt", "model.pt", "metrics.csv", "eval.json")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", metavar="DIR", required=True, type=Path,
                        help="run folder; a rerun resumes from its last.pt")
    add_config_arguments(parser, TrainDetectorConfig)
    parser.add_argument("--size", metavar="WxH", default="1242x375",
                        help="size the scenes are rendered at; --min-scale and --max-scale are of it")
    parser.add_argument("--crop", metavar="WxH", default="800x288",
                        help="largest window of a scaled training image (bounds the cost of a step)")
    parser.add_argument("--init", metavar="FILE", type=Path, default=None,
                        help="start from the weights of this default-detector checkpoint (same classes)")
    parser.add_argument("--replay", metavar="FILE", type=Path, default=None,
                        help="repeat the per-step learning rates stored in a model.pt (exact reproduction)")
    parser.add_argument("--threads", type=positive_int, metavar="N", default=2, help="torch CPU threads")
    parser.add_argument("--eval-scenes", type=int, metavar="N", default=200,
                        help="held-out scenes to evaluate on at the end (0: skip)")
    parser.add_argument("--eval-seed", type=int, metavar="N", default=1000,
                        help="seed of the held-out scenes (not --seed)")
    add_restart(parser, "remove the checkpoints and tables in --out (the scenes are kept)")


def command_line(args: argparse.Namespace) -> str:
    """The `dqi train-detector` command of `args`, every setting spelled out (recorded in `model.pt`)."""
    parts = ["dqi train-detector", f"--out {args.out}", f"--scenes {args.scenes}", f"--size {args.size}",
             f"--min-scale {args.scale_min:g}", f"--max-scale {args.scale_max:g}", f"--crop {args.crop}",
             f"--seed {args.seed}", f"--batch-size {args.batch}", f"--lr {args.lr:g}",
             f"--threads {args.threads}", f"--steps {args.steps}" if args.steps else f"--minutes {args.minutes:g}"]
    parts += [f"--init {args.init}"] if args.init is not None else []
    parts += [f"--replay {args.replay}"] if args.replay is not None else []
    parts += [f"--eval-scenes {args.eval_scenes}", f"--eval-seed {args.eval_seed}"]
    return " ".join(parts)


def run(args: argparse.Namespace) -> int:
    from dqi._util.files import check_output

    check_output(args.out, "dir")
    width, height = parse_size(args.size)
    crop_width, crop_height = parse_size(args.crop, "--crop")
    if args.steps < 0 or args.minutes <= 0:
        raise ConfigError("--steps must be >= 0 and --minutes > 0")
    if not 0 < args.scale_min <= args.scale_max <= 4:
        raise ConfigError(f"need 0 < --min-scale <= --max-scale <= 4, got {args.scale_min} and {args.scale_max}")
    if args.init is not None and not args.init.is_file():
        raise DataError("--init checkpoint not found", args.init)
    if args.restart:
        for name in RUN_FILES:
            (args.out / name).unlink(missing_ok=True)
    if args.eval_scenes and args.eval_seed == args.seed:
        raise ConfigError("--eval-seed must differ from --seed: evaluation scenes must be unseen")
    replay = None
    if args.replay is not None:
        import pickle

        import torch

        from dqi.errors import checkpoint_refusal

        try:
            stored = torch.load(str(args.replay), map_location="cpu", weights_only=True)
        except (OSError, RuntimeError, pickle.UnpicklingError, EOFError) as error:
            raise DataError(checkpoint_refusal(error), args.replay) from None  # never PyTorch's weights_only advice
        try:
            replay = [float(x) for x in stored["lr_schedule"]]
        except (KeyError, TypeError, ValueError) as error:
            raise DataError(f"no per-step learning rates to replay ({error})", args.replay) from None
    # the flags of the fields (scenes, seed, batch, lr, steps, the scales), then what --size, --crop, --init say
    config = TrainDetectorConfig(**{**config_values(args, TrainDetectorConfig),
                                    "minutes": 0.0 if args.steps else args.minutes, "width": width, "height": height,
                                    "crop_width": crop_width, "crop_height": crop_height,
                                    "init": "" if args.init is None else str(args.init),
                                    "init_sha256": "" if args.init is None else file_sha256(args.init)})
    model_path = train(args.out, config, threads=args.threads, replay=replay, command=command_line(args))
    print(f"weights: {model_path}")
    if args.eval_scenes:
        from dqi.detectors.default.evaluation import evaluate_conditions, format_table

        results = evaluate_conditions(model_path, args.out / "eval_scenes", n=args.eval_scenes, seed=args.eval_seed,
                                      size=(width, height), threads=args.threads)
        write_atomic(args.out / "eval.json", json.dumps(results, indent=2))
        print(format_table(results))
    return 0
