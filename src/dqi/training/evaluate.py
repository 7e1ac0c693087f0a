"""`dqi eval --run DIR --labels FILE`: score a trained run on DQI labels (R2, SRCC, PLCC, KRCC, RMSE).

By default the run's best checkpoint is scored on the test frames of its own split (RUN/split.csv),
which neither training nor the choice of the best epoch saw; `--split val` scores the validation
frames the best epoch was chosen on (how the paper's Tables 2-5 report, an optimistic figure), `--split
all` every frame of the label file (another dataset, say). A run folder from before the three-way
split has no test frames: by default its validation frames are scored, with a note saying so, and
`--split test` is refused. The result goes to RUN/eval.json (or `--out`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from dqi._util.arguments import (
    add_batch_size,
    add_device,
    add_labels,
    add_loader_workers,
    add_out,
)
from dqi._util.files import write_atomic, write_csv
from dqi.errors import DataError
from dqi.metrics import METRIC_NAMES, evaluate, format_table
from dqi.quality.labels import read_labels
from dqi.training import data as dqi_data

__all__ = ["predict_dataset", "evaluate_run", "write_eval", "add_arguments", "run"]


@torch.no_grad()
def predict_dataset(model: torch.nn.Module, dataset: dqi_data.DQIDataset, *, batch_size: int = 16, workers: int = 0,
                    device: str | torch.device = "cpu", progress: bool = True) -> np.ndarray:
    """Predicted DQI of every item of `dataset`, in its order: float64 (N,)."""
    from tqdm import tqdm

    device = torch.device(device)
    model.to(device).eval()
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, num_workers=workers, shuffle=False)
    preds = []
    for batch in tqdm(loader, desc="predict", unit="batch", disable=not progress, dynamic_ncols=True):
        batch = {key: value.to(device) for key, value in batch.items()}
        preds.append(model(batch).float().cpu())
    return torch.cat(preds).numpy().astype(np.float64)


def evaluate_run(run_dir: str | os.PathLike, labels: str | os.PathLike, *, split: str | None = None,
                 checkpoint: str = "best", batch_size: int = 16, workers: int = 0, device: str = "auto",
                 predictions: str | os.PathLike | None = None, detections: str | None = None,
                 dataset: str | None = None) -> dict:
    """Score the `checkpoint` ("best" or "last") of a run on the `split` frames of `labels`.

    Args:
        split: "test", "val" or "all"; None: "test", or "val" for a run whose split.csv has no test frames.
        detections, dataset: a hybrid with detection inputs: the detector's output on these labels' frames
            (None: the run's `--detections` and `--dataset`).

    Returns:
        dict with "run", "checkpoint", "epoch", "model", "preset", "parameters", "split" (the one scored),
        "n", "labels", "metrics" (the keys of `dqi.metrics.evaluate`) and, when None fell back to "val", "note".
    """
    from dqi.models.checkpoint import load_model
    from dqi.training.distributed import resolve_device

    run_dir = Path(run_dir)
    if split not in (None, "test", "val", "all"):
        raise DataError(f"split must be 'test', 'val' or 'all', got {split!r}")
    if checkpoint not in ("best", "last"):
        raise DataError(f"checkpoint must be 'best' or 'last', got {checkpoint!r}")
    frame_ids, note = None, None
    if split != "all":
        parts = dqi_data.read_split(run_dir / "split.csv")
        if split is None and not parts["test"]:
            split, note = "val", (f"{run_dir / 'split.csv'} has no test frames (a two-way train/val split): "
                                  "scored its validation frames, on which the best epoch was chosen")
        elif split == "test" and not parts["test"]:
            raise DataError("no test frames: a two-way train/val split (a run from before the three-way split, "
                            "or test_fraction 0); score it with --split val", run_dir / "split.csv")
        split = split or "test"
        frame_ids = parts[split]
    model, ckpt = load_model(run_dir / f"{checkpoint}.pt")
    table = read_labels(labels, required=dqi_data.REQUIRED_COLUMNS)
    train_config = ckpt.get("train_config") or {}
    target = train_config.get("target", "dqi")
    extras = None
    if model.config.name == "hybrid":  # S from the labels, the detection summary from the detections
        from dqi.training.hybrid import hybrid_inputs

        extras = hybrid_inputs(model.config, table,
                               detections=detections or train_config.get("detections"),
                               dataset=dataset if detections else train_config.get("dataset"), where=str(labels))
    dataset = dqi_data.DQIDataset(table, model.config.preprocess, frame_ids, target=target, extras=extras)
    pred = predict_dataset(model, dataset, batch_size=batch_size, workers=workers, device=resolve_device(device))
    if predictions is not None:
        write_csv(predictions, pd.DataFrame({"frame_id": dataset.frame_ids, target: dataset.targets, "pred": pred}))
    result = {"run": str(run_dir), "checkpoint": checkpoint, "epoch": int(ckpt.get("epoch", 0)),
              "model": ckpt["model_name"], "preset": getattr(model.config, "preset", None),
              "parameters": sum(p.numel() for p in model.parameters()), "split": split, "n": len(dataset),
              "labels": str(labels), "target": target, "metrics": evaluate(pred, dataset.targets)}
    if note:
        result["note"] = note
    return result


def write_eval(run_dir: str | os.PathLike, labels: str | os.PathLike, out: str | os.PathLike | None = None,
               **options) -> tuple[dict, Path]:
    """`evaluate_run(run_dir, labels, **options)` written as JSON to `out` (default RUN/eval.json): (result, path).

    Written atomically and last: `dqi demo` takes eval.json for "done".
    """
    from dqi.inference.linear import LINEAR_FILE

    if (Path(run_dir) / LINEAR_FILE).is_file():
        from dqi.training.closed_form import evaluate_closed_form

        keep = ("split", "predictions", "detections", "dataset")
        result = evaluate_closed_form(run_dir, labels, **{k: v for k, v in options.items() if k in keep})
    else:
        result = evaluate_run(run_dir, labels, **options)
    out = Path(out) if out else Path(run_dir) / "eval.json"
    write_atomic(out, json.dumps(result, indent=2))
    return result, out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", metavar="DIR", required=True, help="run folder of `dqi train`")
    add_labels(parser)
    parser.add_argument("--split", choices=["test", "val", "all"], default=None,
                        help="the run's test frames (none: test, or val for a run with a two-way split.csv), its "
                             "validation frames (RUN/split.csv), or every frame of the labels")
    parser.add_argument("--checkpoint", choices=["best", "last"], default="best", help="which checkpoint to score")
    add_out(parser, "FILE", "JSON output (default: RUN/eval.json)", required=False)
    parser.add_argument("--predictions", metavar="FILE", help="also write per-frame predictions (CSV)")
    parser.add_argument("--detections", metavar="PATH",
                        help="closed-form and hybrid runs: the detector's output on these labels' frames (none: "
                             "the run's)")
    parser.add_argument("--dataset", metavar="SPEC", help="closed-form and hybrid runs: the dataset --detections is "
                                                          "keyed by")
    add_batch_size(parser, 16)
    add_loader_workers(parser, 0)
    add_device(parser)


def run(args: argparse.Namespace) -> int:
    from dqi._util.arguments import check_device
    from dqi._util.files import check_output

    check_device(args.device)
    out = check_output(args.out or Path(args.run) / "eval.json", "file")  # before any work: nothing is lost
    if args.predictions:
        check_output(args.predictions, "file", flag="--predictions")
    result, out = write_eval(args.run, args.labels, out, split=args.split, checkpoint=args.checkpoint,
                             batch_size=args.batch_size, workers=args.loader_workers, device=args.device,
                             predictions=args.predictions, detections=args.detections, dataset=args.dataset)
    if "note" in result:
        print(f"note: {result['note']}", file=sys.stderr)
    label = result["model"] + (f" ({result['preset']})" if result["preset"] else "")
    print(f"{result['run']}: {result['checkpoint']} checkpoint (epoch {result['epoch']}), "
          f"{result['n']} {result['split']} frames")
    print(format_table({label: result["metrics"]}, METRIC_NAMES))
    print(f"wrote {out}")
    return 0
