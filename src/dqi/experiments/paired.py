"""Which of two predictors follows DQI better on the same frames? Paired differences of a `dqi assess` folder.

    dqi assess --out runs/selfassess4 --paired                                     # the pairs of PAIRS
    dqi assess --out runs/selfassess4 --paired --pair hybrid:saliency --paired-out /tmp/pair

The benchmark's `target_fit.csv` bounds each predictor alone; two rows' intervals overlap long before the
two differ by chance, because most of each interval is the test frames' own difficulty, which both share.
Here both predictions of a pair are scored on the same resampled frames in every draw
(`dqi.metrics.paired_difference`, 1000 resamples, seeded), so that part cancels: an interval of the
difference that excludes 0 says one predictor is better on these frames. The paper's ablations (Tables 4-5)
and the Table 2 comparisons are such pairs.

Reads the benchmark's predictions and test labels (`RunLayout.predictions`, `RunLayout.labels`); writes
RUN/paired_fit.csv (one row per pair and test set: the differences a - b of R2, SRCC and PLCC with their
intervals) and RUN/paired_fit.md (into `out` instead when given: a kept run stays as it was kept). A pair
with a predictor the run lacks is listed as skipped.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np
import pandas as pd

from dqi.errors import DataError
from dqi.experiments.layout import TEST_SETS, RunLayout
from dqi.experiments.predictors import SEED_SWEEP, SWEEP_SEEDS, TABLE4_COUNTS

__all__ = ["IQA_NETWORKS", "METRICS", "PAIRS", "SWEEP_DIFFERENCES", "compare", "markdown", "parse_pair",
           "predictions", "seed_sweep", "truth"]

METRICS = ("r2", "srcc", "plcc")
# seed_sweep.csv: each swept predictor over its training seeds, and these differences (a, b, what a - b
# measures) seed by seed; paired_fit.csv pairs them at every seed of SWEEP_SEEDS
SWEEP_DIFFERENCES = (("spanet_small", "vit_small", "Table 4: 128 superpixels against none"),
                     ("spanet_small_sp300", "vit_small", "Table 4: 300 superpixels against none"),
                     ("spanet_small", "spanet_small_no_pe", "Table 5: the superpixels' position encoding"),
                     ("hybrid", "spanet_small", "the exact saliency line under SPA-NET"))
# (a, b, what a - b measures): a is the fuller model
# the IQA networks of the paper's Table 2, trained from scratch on the same frames
IQA_NETWORKS = (("tres", "TReS"), ("hyperiqa", "HyperIQA"), ("dbcnn", "DBCNN"))

PAIRS = (
    ("spanet_small", "vit_small", "Table 4: the superpixel branch (ViT small = SPA-NET small's pixel branch alone)"),
    ("spanet_small", "spanet_small_no_pe", "Table 5: the superpixels' position encoding"),
    ("hybrid", "spanet_small", "the exact saliency line under SPA-NET (hybrid learns only the residual)"),
    ("spanet_small", "saliency", "SPA-NET against the exact saliency line it could learn"),
    ("hybrid", "saliency", "what the network adds to the saliency line"),
    ("spanet_paper", "spanet_small", "the paper preset (20.3 M parameters) against small (1.25 M)"),
    ("spanet_paper_plus", "spanet_paper", "the convolution stem and contrast channel at the paper's size"),
    ("spanet_paper_plus", "spanet_small", "paper+ (19.2 M parameters) against small (1.25 M)"),
    # the paper's Table 2 claim: SPA-NET ahead of the IQA networks (trained from scratch on the same frames)
    *(("spanet_small", iqa, f"Table 2: SPA-NET against {label}") for iqa, label in IQA_NETWORKS),
    # the IQA networks among themselves (the paper's Table 2 puts DBCNN, its BiLinear row, last in R2)
    *((a, b, f"Table 2: {label_a} against {label_b}")
      for (a, label_a), (b, label_b) in itertools.combinations(IQA_NETWORKS, 2)),
    # Table 4's other counts (`small` has 128), each against no superpixel branch at all
    *((f"spanet_small_sp{n}", "vit_small", f"Table 4: {n} superpixels against none")
      for n in TABLE4_COUNTS),
    # the seed sweep's differences at the other training seeds (SEED_SWEEP)
    *((f"{a}_seed{s}", f"{b}_seed{s}", f"{what}, training seed {s}")
      for a, b, what in SWEEP_DIFFERENCES for s in SWEEP_SEEDS),
)


def predictions(run: Path, name: str, test_set: str) -> pd.Series | None:
    """A predictor's predictions on a test set by frame id; None when the run has none."""
    path = RunLayout(run).predictions(name, test_set)
    if not path.is_file():
        return None
    table = pd.read_csv(path, dtype={"frame_id": str})
    if not {"frame_id", "pred"} <= set(table.columns):
        raise DataError(f"needs the columns frame_id and pred, has {list(table.columns)}", path)
    return table.set_index("frame_id")["pred"]


def truth(run: Path, test_set: str, target: str) -> pd.Series:
    """A test set's `target` label by frame id (`RunLayout.labels`)."""
    from dqi.quality.labels import read_labels, target_values

    path = RunLayout(run).labels(test_set)
    labels = read_labels(path, required=("frame_id", target))
    return pd.Series(target_values(labels, target, path), index=labels["frame_id"].astype(str))


def compare(run: Path, pairs, *, target: str = "dqi", resamples: int = 1000, seed: int = 0,
            out: Path | None = None) -> pd.DataFrame:
    """One row per pair and test set the run has both predictions of; writes OUT/paired_fit.{csv,md} (OUT
    is the run unless given)."""
    from dqi.metrics import paired_difference

    truths = {test_set: truth(run, test_set, target) for test_set in TEST_SETS}  # read once, shared by every pair
    rows = []
    for a, b, what in pairs:
        for test_set in TEST_SETS:
            first, second = predictions(run, a, test_set), predictions(run, b, test_set)
            if first is None or second is None:
                missing = a if first is None else b
                print(f"[paired] {a} - {b} on {test_set}: skipped, no {RunLayout(run).predictions(missing, test_set)}",
                      flush=True)
                continue
            labels = truths[test_set]
            frames = first.index.intersection(second.index).intersection(labels.index).sort_values()
            if len(frames) < 3:
                raise DataError(f"paired: {a} and {b} share {len(frames)} frames of {test_set}; need >= 3")
            gaps = paired_difference(first.loc[frames].to_numpy(np.float64), second.loc[frames].to_numpy(np.float64),
                                     labels.loc[frames].to_numpy(np.float64), names=METRICS, resamples=resamples,
                                     seed=seed)
            row = {"a": a, "b": b, "test_set": test_set, "n": len(frames), "what": what}
            for name, (value, low, high) in gaps.items():
                row |= {f"d_{name}": value, f"d_{name}_lo": low, f"d_{name}_hi": high}
            rows.append(row)
    table = pd.DataFrame(rows)
    if table.empty:
        print("[paired] no pair has both predictions in this run", flush=True)
        return table
    _write_tables(run if out is None else out, "paired_fit", table, markdown(table))
    return table


def seed_sweep(run: Path, *, target: str = "dqi", out: Path | None = None) -> pd.DataFrame:
    """How much a row moves with the training seed alone: one row per swept predictor (and per difference of
    SWEEP_DIFFERENCES, seed by seed) and test set, with the mean, standard deviation (n - 1), minimum and
    maximum of R2 and SRCC over the seeds the run has (the run's own seed and SWEEP_SEEDS),
    and `ensemble_r2` / `ensemble_srcc`: the score of the seeds' mean prediction (for a difference, the
    difference of the two ensembles over the seeds both have). A paired interval of paired_fit.csv is over
    test frames for one training run; this spread is the part it leaves out. Writes OUT/seed_sweep.{csv,md}
    (OUT is the run unless given) when some predictor has two seeds or more."""
    from dqi.metrics import evaluate

    metrics = ("r2", "srcc")

    def names(base: str) -> list[str]:
        return [base, *(f"{base}_seed{s}" for s in SWEEP_SEEDS)]

    def summary(row: str, test_set: str, values: list[dict], ensemble: dict) -> dict:
        out = {"row": row, "test_set": test_set, "seeds": len(values)}
        for metric in metrics:
            series = np.array([value[metric] for value in values])
            out |= {f"{metric}_mean": series.mean(), f"{metric}_sd": series.std(ddof=1),
                    f"{metric}_min": series.min(), f"{metric}_max": series.max()}
        return out | {f"ensemble_{metric}": ensemble[metric] for metric in metrics}

    rows = []
    for test_set in TEST_SETS:
        if not RunLayout(run).labels(test_set).is_file():
            continue
        labels = truth(run, test_set, target)
        preds = {name: pred for base in SEED_SWEEP for name in names(base)
                 if (pred := predictions(run, name, test_set)) is not None}

        def score(members: list[str], preds=preds, labels=labels) -> dict:
            """The mean prediction of `members` (one name: its own) on the frames they and the labels share."""
            frames = labels.index
            for name in members:
                frames = frames.intersection(preds[name].index)
            mean = np.mean([preds[name].loc[frames].to_numpy(np.float64) for name in members], axis=0)
            return evaluate(mean, labels.loc[frames].to_numpy(np.float64))

        alone = {name: score([name]) for name in preds}  # each run scored once, for its row and its differences
        for base in SEED_SWEEP:
            present = [name for name in names(base) if name in preds]
            if len(present) >= 2:
                rows.append(summary(base, test_set, [alone[name] for name in present], score(present)))
        for a, b, _ in SWEEP_DIFFERENCES:
            both = [(x, y) for x, y in zip(names(a), names(b)) if x in preds and y in preds]
            if len(both) >= 2:
                gaps = [{m: alone[x][m] - alone[y][m] for m in metrics} for x, y in both]
                first, second = score([x for x, _ in both]), score([y for _, y in both])
                rows.append(summary(f"{a} - {b}", test_set, gaps, {m: first[m] - second[m] for m in metrics}))
    table = pd.DataFrame(rows)
    if table.empty:
        return table
    lines = ["| row | test set | seeds | R2 mean (sd) [min, max] | SRCC mean (sd) [min, max] | ensemble R2 / SRCC |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {r['row']} | {r['test_set']} | {r['seeds']} | "
              + " | ".join(f"{r[f'{m}_mean']:+.3f} ({r[f'{m}_sd']:.3f}) [{r[f'{m}_min']:+.3f}, {r[f'{m}_max']:+.3f}]"
                           for m in metrics) + f" | {r['ensemble_r2']:+.3f} / {r['ensemble_srcc']:+.3f} |"
              for r in table.to_dict("records")]
    _write_tables(run if out is None else out, "seed_sweep", table, "\n".join(lines))
    return table


def _write_tables(folder: Path, stem: str, table: pd.DataFrame, text: str) -> None:
    """FOLDER/STEM.csv (4 decimals) and FOLDER/STEM.md, each written whole or not at all."""
    from dqi._util.files import write_atomic, write_csv

    csv, md = RunLayout(folder).table(stem)
    csv.parent.mkdir(parents=True, exist_ok=True)
    write_csv(csv, table, float_format="%.4f")
    write_atomic(md, text + "\n")


def markdown(table: pd.DataFrame) -> str:
    def cell(row: dict, name: str) -> str:
        return f"{row[f'd_{name}']:+.3f} [{row[f'd_{name}_lo']:+.3f}, {row[f'd_{name}_hi']:+.3f}]"

    lines = ["| a - b | test set | n | R2 | SRCC | PLCC |", "|---|---|---|---|---|---|"]
    lines += [f"| {row['a']} - {row['b']} | {row['test_set']} | {row['n']} | "
              + " | ".join(cell(row, name) for name in METRICS) + " |" for row in table.to_dict("records")]
    return "\n".join(lines)


def parse_pair(text: str) -> tuple[str, str, str]:
    a, sep, b = text.partition(":")
    if not sep or not a.strip() or not b.strip():
        raise argparse.ArgumentTypeError(f"a pair is A:B (two predictor names), got {text!r}")
    return a.strip(), b.strip(), "--pair"

