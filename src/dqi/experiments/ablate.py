"""`dqi ablate`: the paper's two SPA-NET ablations, each row one `dqi train` run under DIR.

- Table 4, superpixel size: SPA-NET with 0, 100, ..., 500 SLIC segments (0 = no superpixel branch).
- Table 5, position encoding: the superpixel size and centroid encoding on and off, at the number
  of segments of `--n-superpixels` (default: the preset's; the paper's 500). The "on" row is the
  same run as Table 4's row of that size, so it is trained once.

Each row is the run's best checkpoint (its best validation epoch, as `dqi train` picks it) scored by
`dqi eval` on the run's test frames, or on its validation frames when the split has none (`--test-fraction
0`: then the frames that chose the epoch score it, and the row says `val`), with 95 % percentile bootstrap
intervals over those frames (`dqi.metrics.intervals`, `--resamples`, seeded by `--seed`). Every row also
gets its difference from the table's reference row (Table 4: no superpixels, the 0 row, else the first;
Table 5: encoding off) on the same frames, `d_R2` and `d_SRCC` with a paired interval
(`dqi.metrics.paired_difference`): the rows' own intervals overlap long before two rows differ by chance,
because they share the test frames' difficulty, and the paired one cancels it.
Runs are resumable: a finished run is skipped, a killed one continues from its last checkpoint. Each run's
training and scoring are stages of `dqi.experiments.stages.Stages`: DIR/commands.txt gets the `dqi train` and
`dqi eval` line of each one that runs (the TrainConfig values no flag gives in RUN/replay.yaml), and
DIR/timings.csv their wall times.
Outputs: DIR/ablation_superpixels.{md,csv} and DIR/ablation_position_encoding.{md,csv}, in the
paper's layout ("Superpixel Size | R2 | PLCC | SRCC"), the interval after each value; each run's
RUN/eval.json and RUN/predictions.csv.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import pandas as pd

from dqi._util.arguments import add_restart
from dqi._util.files import write_atomic, write_csv
from dqi.errors import ConfigError
from dqi.experiments.stages import Stages, merged_timings, train_options
from dqi.training.train import TrainConfig, add_training_arguments, clear_run, config_from_args, train

__all__ = ["ablate", "add_arguments", "run"]

_COLUMNS = ("R2", "PLCC", "SRCC")


def _parse_list(text: str, what: str, parse) -> list:
    try:
        values = [parse(part.strip()) for part in text.split(",") if part.strip()]
    except ValueError as error:
        raise ConfigError(f"--{what}: {error}") from error
    if not values:
        raise ConfigError(f"--{what} is empty")
    return values


def _on_off(text: str) -> bool:
    if text.lower() not in ("on", "off"):
        raise ValueError(f"expected on or off, got {text!r}")
    return text.lower() == "on"


def _run_name(n_superpixels: int, position_encoding: bool) -> str:
    return f"sp{n_superpixels}_pos{'on' if position_encoding else 'off'}"


def _train_row(base: TrainConfig, stages: Stages, n_superpixels: int, position_encoding: bool,
               cleared: set[str] | None, resamples: int, tables: dict[str, pd.DataFrame]) -> dict:
    """One table row; `cleared`: with --restart, the runs already started over (a run shared by both tables
    is trained once); `tables` gets the run's test predictions by run name (for the paired differences)."""
    from dqi.experiments import steps
    from dqi.metrics import intervals

    run_dir = stages.out / _run_name(n_superpixels, position_encoding)
    summary_path, eval_path, predictions = run_dir / "summary.json", run_dir / "eval.json", run_dir / "predictions.csv"
    if cleared is not None and run_dir.name not in cleared:
        clear_run(run_dir)
        eval_path.unlink(missing_ok=True)
        predictions.unlink(missing_ok=True)
        cleared.add(run_dir.name)
    if not summary_path.is_file():
        eval_path.unlink(missing_ok=True)  # a retrained run is scored again
    # n_superpixels = 0 has no superpixel branch, so no encoding to switch off.
    config = dataclasses.replace(base, out=str(run_dir), resume=True, n_superpixels=n_superpixels,
                                 position_encoding=position_encoding if n_superpixels else None)
    stages.run(f"train {run_dir.name}", summary_path.is_file, lambda _: train(config), command="train",
               options=train_options(config, run_dir / "replay.yaml"))
    stages.run(f"eval {run_dir.name}", lambda: eval_path.is_file() and predictions.is_file(), steps.evaluate,
               command="eval", options={"run": run_dir, "labels": base.labels, "out": eval_path,
                                        "predictions": predictions, "batch_size": base.batch_size,
                                        "loader_workers": base.workers, "device": base.device})
    scored = json.loads(eval_path.read_text(encoding="utf-8"))
    table = tables[run_dir.name] = pd.read_csv(predictions, dtype={"frame_id": str}).set_index("frame_id")
    bounds = intervals(table["pred"], table[base.target], names=("r2", "plcc", "srcc"), resamples=resamples,
                       seed=base.seed)
    metrics = scored["metrics"]
    row = {"R2": metrics["r2"], "PLCC": metrics["plcc"], "SRCC": metrics["srcc"]}
    for column in _COLUMNS:
        row[f"{column}_lo"], row[f"{column}_hi"] = bounds[column.lower()]
    summary = json.loads(summary_path.read_text(encoding="utf-8"))
    return {**row, "split": scored["split"], "n": scored["n"], "run": run_dir.name, "best_epoch": summary["best_epoch"]}


def _with_differences(rows: list[dict], first: str, reference: int, out: Path, target: str, resamples: int,
                      seed: int, tables: dict[str, pd.DataFrame]) -> list[dict]:
    """`rows` with d_R2 / d_SRCC (and _lo, _hi): each row minus the reference row on the frames both scored
    (`tables`: each run's test predictions by frame id, as `_train_row` read them)."""
    from dqi.metrics import paired_difference

    base = tables[rows[reference]["run"]]
    done = []
    for index, row in enumerate(rows):
        row = {**row, "reference": rows[reference][first]}
        if index == reference:
            done.append(row | {f"d_{c}{end}": float("nan") for c in ("R2", "SRCC") for end in ("", "_lo", "_hi")})
            continue
        mine = tables[row["run"]]
        frames = mine.index.intersection(base.index).sort_values()
        if len(frames) < 2:
            raise ConfigError(f"{out / row['run']} and {out / rows[reference]['run']} share {len(frames)} scored "
                              "frames; the rows were scored on different splits (delete their eval.json to rescore)")
        gaps = paired_difference(mine.loc[frames, "pred"], base.loc[frames, "pred"], mine.loc[frames, target],
                                 names=("r2", "srcc"), resamples=resamples, seed=seed)
        for column in ("R2", "SRCC"):
            row[f"d_{column}"], row[f"d_{column}_lo"], row[f"d_{column}_hi"] = gaps[column.lower()]
        done.append(row)
    return done


def _write_table(rows: list[dict], first: str, path_stem: Path) -> None:
    table = pd.DataFrame(rows)
    write_csv(path_stem.with_suffix(".csv"), table)

    def cell(row: dict, column: str) -> str:
        low, high = row[f"{column}_lo"], row[f"{column}_hi"]
        return f"{row[column]:.3f}" + ("" if pd.isna(low) else f" [{low:.3f}, {high:.3f}]")

    def gap(row: dict) -> str:
        if pd.isna(row["d_SRCC"]):
            return "(reference)"
        low, high = row["d_SRCC_lo"], row["d_SRCC_hi"]
        return f"{row['d_SRCC']:+.3f}" + ("" if pd.isna(low) else f" [{low:+.3f}, {high:+.3f}]")

    reference = rows[0]["reference"]
    lines = [f"| {first} | " + " | ".join(_COLUMNS) + f" | SRCC vs {reference} (paired) | frames |",
             "|---" * (len(_COLUMNS) + 3) + "|"]
    lines += [f"| {row[first]} | " + " | ".join(cell(row, c) for c in _COLUMNS) + f" | {gap(row)} "
              f"| {row['n']} {row['split']} |" for row in rows]
    write_atomic(path_stem.with_suffix(".md"), "\n".join(lines) + "\n")
    print("\n".join(lines))


def ablate(base: TrainConfig, out: str | Path, superpixels: list[int] | None = (0, 100, 200, 300, 400, 500),
           position_encoding: list[bool] | None = (True, False), *, restart: bool = False,
           resamples: int = 1000) -> dict[str, Path]:
    """Run both ablations with the training settings of `base` (its `out` is ignored).

    Args:
        superpixels: Table 4's segment counts; None or empty skips the table.
        position_encoding: Table 5's settings; None or empty skips it. Its segment count is
            `base.n_superpixels`, else the model preset's.
        restart: train every run again from scratch instead of resuming or skipping it.
        resamples: bootstrap resamples of each row's intervals (0: none).

    Returns:
        {"superpixels": csv path, "position_encoding": csv path} of the tables written.
    """
    import time

    from dqi.models import create_model

    out = Path(out)
    stages, start = Stages(out, "ablate", "dqi ablate"), time.perf_counter()
    written = {}
    cleared = set() if restart else None
    tables: dict[str, pd.DataFrame] = {}
    if superpixels:
        rows = [{"Superpixel Size": k, **_train_row(base, stages, k, True, cleared, resamples, tables)}
                for k in superpixels]
        reference = superpixels.index(0) if 0 in superpixels else 0
        rows = _with_differences(rows, "Superpixel Size", reference, out, base.target, resamples, base.seed, tables)
        _write_table(rows, "Superpixel Size", out / "ablation_superpixels")
        written["superpixels"] = out / "ablation_superpixels.csv"
    if position_encoding:
        k = base.n_superpixels
        if k is None:
            k = create_model(base.model, preset=base.preset, **base.model_overrides()).config.preprocess.n_superpixels
        if k == 0:
            raise ConfigError("the position-encoding ablation needs superpixels; pass --n-superpixels N > 0")
        rows = [{"Position Encoding": "With Pos-Encoding" if on else "No Pos-Encoding",
                 **_train_row(base, stages, k, on, cleared, resamples, tables)}
                for on in sorted(position_encoding)]  # off first, as in the paper
        rows = _with_differences(rows, "Position Encoding", 0, out, base.target, resamples, base.seed, tables)
        _write_table(rows, "Position Encoding", out / "ablation_position_encoding")
        written["position_encoding"] = out / "ablation_position_encoding.csv"
    write_csv(out / "timings.csv", merged_timings(out / "timings.csv", stages.ran, time.perf_counter() - start),
              float_format="%.1f")
    return written


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_training_arguments(parser, position_encoding_flag=False)
    parser.add_argument("--out", metavar="DIR", required=True,
                        help="folder of the sub-runs and the tables; a rerun skips finished runs, resumes the others")
    parser.add_argument("--superpixels", metavar="N,N,...", default="0,100,200,300,400,500",
                        help="Table 4 segment counts, comma-separated; empty skips it")
    parser.add_argument("--position-encoding", metavar="on,off", dest="encodings", default="on,off",
                        help="Table 5 settings, comma-separated on/off; empty skips it")
    parser.add_argument("--resamples", type=int, default=1000, metavar="N",
                        help="bootstrap resamples of each row's 95 %% intervals (0: none)")
    add_restart(parser, "train every run in --out again")


def run(args: argparse.Namespace) -> int:
    from dqi._util.files import check_output

    check_output(args.out, "dir")
    superpixels = _parse_list(args.superpixels, "superpixels", int) if args.superpixels.strip() else []
    if any(k < 0 for k in superpixels):
        raise ConfigError(f"--superpixels must be >= 0, got {superpixels}")
    encodings = _parse_list(args.encodings, "position-encoding", _on_off) if args.encodings.strip() else []
    if args.resamples < 0:
        raise ConfigError(f"--resamples must be >= 0, got {args.resamples}")
    ablate(config_from_args(args), args.out, superpixels, encodings, restart=args.restart, resamples=args.resamples)
    return 0
