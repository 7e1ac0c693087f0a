"""`dqi operating-points --labels FILE --predictions preds.csv --bad "f1<0.5" --out DIR`: thresholds for a monitor.

`--predictions NAME=FILE`, repeated, compares several predictors on the frames every file has: their
ROC curves in one figure (`roc_compare.png`) and AUROC, AUPRC, false alarms at 95 % caught, caught at
5 % false alarms with bootstrap intervals (`comparison.csv`); the first file sets the threshold.

Frames whose real detection quality is bad (the `--bad` condition on a per-frame column of the label
file) are the positives; a predicted score under the threshold t is an alarm (a score of the target the
predictor learned, `score_target`: predicted DQI, predicted F1, ...; the figures and `operating_point.json`'s
"target" say which, and `dqi monitor` refuses a model of another). For every threshold
between the distinct predicted values:

    false_alarm_rate  = good frames with an alarm / good frames      (the ROC's x)
    detection_rate    = bad frames with an alarm / bad frames        (the ROC's y)
    missed_frame_rate = 1 - detection_rate

AUROC is the area under (false_alarm_rate, detection_rate), ties counted half, as
`sklearn.metrics.roc_auc_score(bad, -dqi)`. The suggested threshold is the largest one whose false
alarm rate is at most `--target-far`: the most bad frames caught within that budget. These are
per-frame rates of the raw prediction; the monitor's smoothing delays alarms and removes blips. A
threshold that catches no bad frame, or one that alarms on more good frames than a lower one catching the
same bad frames, is warned of (and listed under "warnings").

Frames the model was fitted to (the train part of `--run DIR`'s split.csv, or of the run whose model the
predictions' journal names) are left out, with a line saying how many: their rates flatter the model.
`--include-training-frames` keeps them (counted as "n_training_frames").

DIR gets `operating_points.csv` (one row per threshold), `roc.png` and `operating_point.json`
(which `dqi monitor --operating-point` reads), with several predictors also `comparison.csv` and
`roc_compare.png`; `study.json` makes `dqi report` show them all.
"""

from __future__ import annotations

import argparse
import difflib
import json
import math
import operator
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from dqi._util.arguments import add_labels, add_out, non_negative_int
from dqi._util.files import write_atomic, write_csv
from dqi.errors import ConfigError, DataError
from dqi.monitor.flagging import auroc, roc_table
from dqi.quality.labels import read_labels
from dqi.registry import score_label

__all__ = ["Condition", "parse_condition", "join_predictions", "roc_table", "auroc", "suggest_threshold",
           "plot_operating_points", "score_column", "score_target", "threshold_label", "named_predictions",
           "compare_predictors", "NothingToCompare", "training_frames", "threshold_warnings", "add_arguments",
           "run"]

_OPERATORS = {"<=": operator.le, ">=": operator.ge, "==": operator.eq, "!=": operator.ne,
              "<": operator.lt, ">": operator.gt}
_CONDITION = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(<=|>=|==|!=|<|>)\s*"
                        r"([-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?)\s*$")


@dataclass(frozen=True)
class Condition:
    """`<column> <op> <number>`, e.g. f1 < 0.5: which frames count as bad."""

    column: str
    op: str
    value: float

    def __str__(self) -> str:
        return f"{self.column}{self.op}{self.value:g}"

    def apply(self, values: np.ndarray) -> np.ndarray:
        """Bool mask of `values` (float array) meeting the condition; NaN never does."""
        return _OPERATORS[self.op](np.asarray(values, np.float64), self.value)


def parse_condition(text: str) -> Condition:
    """Parse `<column><op><number>` (ops <, <=, >, >=, ==, !=); no expression is ever evaluated.

    Example:
        >>> parse_condition("f1 < 0.5")
        Condition(column='f1', op='<', value=0.5)
    """
    match = _CONDITION.match(str(text))
    if match is None:
        raise ConfigError(f"--bad must look like <column><op><number>, e.g. \"f1<0.5\" (ops: "
                          f"{', '.join(_OPERATORS)}); got {text!r}")
    value = float(match.group(3))
    if not math.isfinite(value):
        raise ConfigError(f"--bad needs a finite number, got {text!r}")
    return Condition(match.group(1), match.group(2), value)


def _normal_path(path: str) -> str:
    return os.path.normcase(os.path.normpath(os.path.abspath(path)))


def score_column(preds: pd.DataFrame, pred_path: str = "preds.csv") -> str:
    """The column of predicted scores: `pred` (`dqi eval --predictions`), else the fourth of `dqi predict`'s
    CSV (source, frame, timestamp, then the target the model learned: `dqi`, `f1`, ...), else `dqi`."""
    columns = list(map(str, preds.columns))
    if "pred" in columns:
        return "pred"
    if columns[:3] == ["source", "frame", "timestamp"] and len(columns) == 4:
        return columns[3]
    if "dqi" in columns:
        return "dqi"
    raise DataError(f"predictions have no score column (pred, dqi, or dqi predict's fourth; columns: "
                    f"{', '.join(columns)})", pred_path)


def score_target(preds: pd.DataFrame, pred_path: str = "preds.csv") -> str:
    """The label column the scores predict: `dqi predict` names its score column by it, `dqi eval --predictions`
    writes it beside `pred` (frame_id, TARGET, pred); "dqi" where the file does not say."""
    column = score_column(preds, pred_path)
    if column != "pred":
        return column
    others = [str(c) for c in preds.columns if str(c) not in ("frame_id", "pred")]
    return others[0] if len(others) == 1 else "dqi"


def join_predictions(labels: pd.DataFrame, preds: pd.DataFrame, *, pred_path: str = "preds.csv"
                     ) -> tuple[pd.DataFrame, str]:
    """Predicted DQI beside the label rows.

    The join key is `frame_id` when the predictions have that column; otherwise the image path
    (`dqi predict`'s `source` against the labels' `image_path`, both made absolute), and when no path
    matches, the file name stem of `source` against `frame_id` (a dataset that moved).

    Returns:
        (label rows that have a prediction, with the prediction in column `pred_dqi`; the key used).
    """
    column = score_column(preds, pred_path)
    values = pd.to_numeric(preds[column], errors="coerce").to_numpy(np.float64)
    bad = np.flatnonzero(~np.isfinite(values))
    if len(bad):
        cell = preds[column].iloc[bad[0]]
        cell = repr(cell) if isinstance(cell, str) else "empty" if pd.isna(cell) else f"{float(cell):g}"
        raise DataError(f"predicted {column} is not a finite number: {cell}", pred_path,
                        int(bad[0]) + 2)  # +1 header, +1 one-based
    if "frame_id" in preds.columns:
        keys = preds["frame_id"].astype(str)
        label_keys = labels["frame_id"].astype(str)
        how = "frame_id"
    else:
        if "source" not in preds.columns:
            raise DataError("predictions need a 'frame_id' or a 'source' column (`dqi predict` writes source)",
                            pred_path)
        keys = preds["source"].astype(str).map(_normal_path)
        label_keys = labels["image_path"].astype(str).map(_normal_path)
        how = "image_path"
        if not keys.isin(set(label_keys)).any():
            keys = preds["source"].astype(str).map(lambda p: Path(p).stem)
            label_keys = labels["frame_id"].astype(str)
            how = "file name stem = frame_id"
    duplicated = keys[keys.duplicated()]
    if len(duplicated):
        raise DataError(f"several predictions for one frame ({how} {duplicated.iloc[0]!r}); a label frame is one "
                        "image (predictions of videos cannot be joined to labels)", pred_path)
    table = pd.DataFrame({"key": keys.to_numpy(), "pred_dqi": values})
    joined = labels.assign(key=label_keys.to_numpy()).merge(table, on="key", how="inner").drop(columns="key")
    if joined.empty:
        raise DataError(f"no prediction matches a label frame by {how} (e.g. prediction {keys.iloc[0]!r}, "
                        f"label {label_keys.iloc[0]!r})", pred_path)
    return joined, how


def suggest_threshold(table: pd.DataFrame, target_far: float) -> pd.Series:
    """The row of the largest threshold whose false alarm rate is at most `target_far`."""
    if not 0.0 <= target_far <= 1.0:
        raise ConfigError(f"--target-far must be in [0, 1], got {target_far}")
    allowed = table[table["false_alarm_rate"] <= target_far + 1e-12]
    return allowed.iloc[-1]  # the first row (no alarm) always qualifies


def plot_operating_points(table: pd.DataFrame, suggested: pd.Series, path: str | Path, *, area: float,
                          title: str, target: str = "dqi") -> Path:
    """ROC (left) and the false-alarm and missed-frame rates against the threshold (right), as a PNG.

    `target`: the label column the scores predict; the threshold's axis names it ("predicted F1 < t").
    """
    from dqi.report.plots import _figure, _save  # the project's Figure/Agg helpers, no pyplot

    figure = _figure(8.0, 3.4)
    roc, rates = figure.subplots(1, 2)
    roc.plot(table["false_alarm_rate"], table["detection_rate"], "-", color="#4a78a8", label=f"AUROC {area:.3f}")
    roc.plot([0, 1], [0, 1], ":", color="#999999", linewidth=1)
    roc.plot([suggested["false_alarm_rate"]], [suggested["detection_rate"]], "o", color="#c0392b",
             label=f"t = {suggested['threshold']:.2f}")
    roc.set_xlabel("false alarm rate (good frames alarmed)")
    roc.set_ylabel("detection rate (bad frames alarmed)")
    roc.set_xlim(0, 1)
    roc.set_ylim(0, 1.02)
    roc.legend(fontsize=8, loc="lower right")
    roc.grid(alpha=0.3)
    inner = table.iloc[1:-1] if len(table) > 2 else table
    rates.plot(inner["threshold"], inner["false_alarm_rate"], "-", color="#e6a100", label="false alarm rate")
    rates.plot(inner["threshold"], inner["missed_frame_rate"], "-", color="#3b3b98", label="missed frame rate")
    rates.axvline(float(suggested["threshold"]), color="#c0392b", linestyle="--", linewidth=1)
    rates.set_xlabel(threshold_label(target))
    rates.set_ylabel("rate")
    rates.set_ylim(0, 1.02)
    rates.legend(fontsize=8)
    rates.grid(alpha=0.3)
    figure.suptitle(title)
    return _save(figure, path)


def threshold_label(target: str) -> str:
    """The threshold axis of a ROC figure: "threshold (alarm when predicted F1 < t)"."""
    return f"threshold (alarm when {score_label(target)} < t)"


_NAME = re.compile(r"^[A-Za-z0-9_.+-]+$")


def named_predictions(specs: list[str]) -> dict[str, str]:
    """Predictor name -> file of `--predictions FILE` / `NAME=FILE` values, in order.

    A value that is an existing file, or has no `=`, is a file named by its stem; otherwise the text
    before the first `=` is the name (letters, digits, `_.+-`).
    """
    named: dict[str, str] = {}
    for spec in specs:
        name, sep, path = str(spec).partition("=")
        if Path(spec).is_file() or not sep:
            name, path = Path(spec).stem, str(spec)
        elif not _NAME.match(name) or not path:
            raise ConfigError(f"--predictions takes FILE or NAME=FILE (NAME of letters, digits, _.+-), got {spec!r}")
        if name in named:
            raise ConfigError(f"--predictions names {name!r} twice; give each file its own NAME=FILE")
        named[name] = path
    return named


class NothingToCompare(DataError):
    """The frames every predictions file scored are all bad or all good: there is no ROC to draw."""


def compare_predictors(labels: pd.DataFrame, condition: Condition, files: dict[str, str], out: Path, *,
                       resamples: int = 1000, seed: int = 0) -> pd.DataFrame:
    """ROC of several predictors on the frames they all scored: `comparison.csv` and `roc_compare.png`.

    Args:
        files: predictor name -> predictions CSV (any format `join_predictions` reads).
        resamples, seed: bootstrap of the 95 % intervals (`dqi.monitor.flagging.flag_summary`); 0: none.

    Returns:
        one row per predictor: name, n, n_bad, the `FLAG_METRICS` and `<metric>_lo`, `<metric>_hi`.
    """
    return _write_comparison(_shared_frames(labels, condition, files), condition, out, resamples=resamples,
                             seed=seed)


def training_frames(run: str | os.PathLike | None, predictions: str | os.PathLike
                    ) -> tuple[frozenset[str], Path] | None:
    """The images a model was fitted to (normalised absolute paths) and the split file that says so.

    The run is `run` (a `dqi train` run folder), else the run whose model `dqi predict` names in the predictions'
    journal (`FILE.journal.jsonl`: its model file lies in a run folder). The train part of its split.csv names
    frame ids, which are unique only within one dataset, so they are turned into image paths through the label
    file the run was trained on (its config.yaml's `labels`): a frame of another dataset with the same id is not
    one it was trained on. None where no run is named, or a discovered run's label file is gone.
    """
    import yaml

    from dqi.training.data import read_split

    if run is not None:
        split = Path(run) / "split.csv"
        if not split.is_file():
            raise DataError("--run must be a `dqi train` run folder: it has no split.csv", run)
    else:
        journal = Path(predictions).with_name(Path(predictions).name + ".journal.jsonl")
        try:
            with open(journal, encoding="utf-8") as handle:
                header = json.loads(handle.readline())
            split = Path(str(header["model"])).parent / "split.csv"
        except (OSError, ValueError, KeyError, TypeError):  # no journal, or not predict's: nothing says
            return None
        if not split.is_file():
            return None
    try:
        config = yaml.safe_load((split.parent / "config.yaml").read_text(encoding="utf-8")) or {}
        trained_on = Path(str(config["labels"]))
    except (OSError, yaml.YAMLError, KeyError, TypeError):
        config, trained_on = None, None
    if trained_on is None or not trained_on.is_file():
        if run is None:
            return None
        raise DataError(f"cannot tell the run's training frames: the label file it was trained on ({trained_on}) "
                        "is not there; give --include-training-frames to score every frame", split.parent)
    labels = read_labels(trained_on, required=("frame_id", "image_path"))
    train = labels[labels["frame_id"].astype(str).isin(set(read_split(split)["train"]))]
    return frozenset(train["image_path"].astype(str).map(_normal_path)), split


def threshold_warnings(table: pd.DataFrame, suggested: pd.Series) -> list[str]:
    """What is wrong with the suggested threshold (a row of `roc_table`): it catches no bad frame, or a lower
    threshold catches the same bad frames with fewer false alarms (the suggestion alarms more than it must)."""
    warnings = []
    caught, alarms = int(suggested["tp"]), int(suggested["fp"])
    if caught == 0:
        warnings.append(f"threshold {suggested['threshold']:.4g} catches none of the {int(suggested['fn'])} bad "
                        "frames within the false alarm target: raise --target-far, or see roc.png")
    else:
        leanest = table[(table["tp"] == caught) & (table["threshold"] <= suggested["threshold"])].iloc[0]
        if int(leanest["fp"]) < alarms:
            warnings.append(f"threshold {suggested['threshold']:.4g} alarms on {alarms} good frames, more than it "
                            f"must: {leanest['threshold']:.4g} catches the same {caught} bad frames with "
                            f"{int(leanest['fp'])} (false alarm rate {leanest['false_alarm_rate']:.3f})")
    return warnings


def _shared_frames(labels: pd.DataFrame, condition: Condition, files: dict[str, str],
                   leave_out: frozenset[str] = frozenset()) -> tuple[dict[str, pd.DataFrame], list[str], np.ndarray]:
    """Every predictions file joined to the labels (name -> table by frame_id), the frames they all have with a
    known `condition.column` (less `leave_out`), and which of those are bad; reads and checks every file, writes
    nothing."""
    joined = {}
    for name, path in files.items():
        table, _ = join_predictions(labels, _read_predictions(Path(path)), pred_path=path)
        joined[name] = table.set_index("frame_id")
    common = sorted(set.intersection(*(set(t.index) for t in joined.values())) - leave_out)
    truth = labels.set_index("frame_id").loc[common, condition.column].to_numpy(np.float64)
    known = np.isfinite(truth)
    common = [frame for frame, ok in zip(common, known) if ok]
    bad = condition.apply(truth[known])
    if bad.all() or not bad.any():
        raise NothingToCompare(f"the {len(common)} frames every predictions file has are all "
                               f"{'bad' if bad.all() else 'good'}"
                               f" under {condition}: nothing to compare")
    return joined, common, bad


def _write_comparison(shared, condition: Condition, out: Path, *, resamples: int, seed: int) -> pd.DataFrame:
    """`comparison.csv` and `roc_compare.png` of `_shared_frames`' result; the table of `compare_predictors`."""
    from dqi.monitor.flagging import flag_summary
    from dqi.report.plots import _figure, _save

    joined, common, bad = shared
    figure = _figure(4.6, 4.2)
    axes = figure.subplots(1, 1)
    rows = []
    for name, table in joined.items():
        score = table.loc[common, "pred_dqi"].to_numpy(np.float64)
        metrics = flag_summary(score, bad, resamples=resamples, seed=seed)
        rows.append({"name": name, "n": len(common), "n_bad": int(bad.sum()), **metrics})
        curve = roc_table(score, bad)
        axes.plot(curve["false_alarm_rate"], curve["detection_rate"], "-", label=f"{name} ({metrics['auroc']:.3f})")
    axes.plot([0, 1], [0, 1], ":", color="#999999", linewidth=1)
    axes.set_xlabel("false alarm rate")
    axes.set_ylabel("detection rate of bad frames")
    axes.set_title(f"bad: {condition} ({int(bad.sum())} / {len(common)} frames)", fontsize=9)
    axes.legend(fontsize=7, loc="lower right", title="AUROC", title_fontsize=7)
    axes.grid(alpha=0.3)
    _save(figure, out / "roc_compare.png")
    table = pd.DataFrame(rows)
    write_csv(out / "comparison.csv", table, float_format="%.6g")
    return table


def _read_labels(path: Path, condition: Condition) -> pd.DataFrame:
    labels = read_labels(path, required=("frame_id", "image_path"))
    if condition.column not in labels.columns:
        numeric = [c for c in labels.columns if pd.api.types.is_numeric_dtype(labels[c])]
        close = difflib.get_close_matches(condition.column, numeric, n=3)
        hint = f"did you mean {', '.join(close)}?" if close else f"numeric columns: {', '.join(numeric)}"
        raise ConfigError(f"--bad names column {condition.column!r}, which {path} lacks ({hint})")
    if not pd.api.types.is_numeric_dtype(labels[condition.column]):
        raise ConfigError(f"--bad column {condition.column!r} of {path} is not numeric")
    return labels


def _read_predictions(path: Path) -> pd.DataFrame:
    if not path.is_file():
        raise DataError("predictions file not found", path)
    try:
        table = pd.read_csv(path, dtype={"frame_id": str})
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, ValueError) as error:
        raise DataError(f"not a readable predictions CSV: {error}", path) from None
    if table.empty:
        raise DataError("the predictions CSV has no rows (a header only)", path)
    return table


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_labels(parser)
    parser.add_argument("--predictions", metavar="FILE", required=True, action="append",
                        help="predictions CSV (`dqi predict`: source, frame, timestamp, dqi; `dqi eval --predictions`:"
                             " frame_id, pred), or NAME=FILE; repeat it to compare predictors on the frames every file"
                             " has (comparison.csv, roc_compare.png); the first sets the threshold")
    parser.add_argument("--bad", metavar="CONDITION", required=True,
                        help='bad frames, <column><op><number> on the labels, e.g. "f1<0.5"')
    add_out(parser, "DIR", "output folder: operating_points.csv, roc.png, operating_point.json")
    parser.add_argument("--target-far", type=float, metavar="X", default=0.05,
                        help="false alarm rate the suggested threshold may reach")
    parser.add_argument("--resamples", type=non_negative_int, metavar="N", default=1000,
                        help="bootstrap resamples of the intervals in comparison.csv (0: none)")
    parser.add_argument("--run", metavar="DIR",
                        help="the `dqi train` run folder of the model that made the predictions: the frames of its "
                             "split.csv's train part are left out (none: the run the predictions' journal names)")
    parser.add_argument("--include-training-frames", action="store_true",
                        help="keep the frames the model was trained on (their rates are optimistic)")


def run(args: argparse.Namespace) -> int:
    from dqi._util.files import check_output

    check_output(args.out, "dir")
    condition = parse_condition(args.bad)
    if not 0.0 <= args.target_far <= 1.0:
        raise ConfigError(f"--target-far must be in [0, 1], got {args.target_far}")
    files = named_predictions(args.predictions)
    primary = next(iter(files.values()))
    labels = _read_labels(Path(args.labels), condition)
    preds = _read_predictions(Path(primary))
    target = score_target(preds, primary)
    joined, how = join_predictions(labels, preds, pred_path=primary)
    include = getattr(args, "include_training_frames", False)
    try:
        trained = training_frames(getattr(args, "run", None), primary)
    except DataError:
        if not include:
            raise
        trained = None  # kept whichever they are
    in_training = (joined["image_path"].astype(str).map(_normal_path).isin(trained[0]).to_numpy() if trained
                   else np.zeros(len(joined), bool))
    leave_out = frozenset() if include else frozenset(joined["frame_id"].astype(str)[in_training])
    if in_training.all() and not include:
        raise DataError(f"all {len(joined)} frames of the predictions trained the model ({trained[1]}): their rates "
                        "say nothing of new frames; score other frames, or give --include-training-frames", primary)
    if in_training.any():
        print(f"dqi operating-points: {int(in_training.sum())} of {len(joined)} frames are of the model's training "
              f"split ({trained[1]}); " + ("kept (--include-training-frames): their rates are optimistic" if include
                                           else "left out (--include-training-frames keeps them)"), file=sys.stderr)
        if not include:
            joined = joined[~in_training]
    # every file read and checked before anything is written: a bad second file leaves no first file's ROC
    shared = _shared_frames(labels, condition, files, leave_out) if len(files) > 1 else None
    known = joined[condition.column].notna().to_numpy()
    if not known.all():
        print(f"dqi operating-points: {int((~known).sum())} frames have no {condition.column}; left out",
              file=sys.stderr)
    joined = joined[known]
    bad = condition.apply(joined[condition.column].to_numpy(np.float64))
    if bad.all() or not bad.any():
        raise DataError(f"{'every' if bad.all() else 'no'} frame of {len(bad)} is bad under {condition}: the ROC "
                        "needs both bad and good frames; choose another condition", args.labels)
    table = roc_table(joined["pred_dqi"].to_numpy(), bad)
    area = auroc(table)
    suggested = suggest_threshold(table, args.target_far)
    warnings = threshold_warnings(table, suggested)
    out = Path(args.out)
    write_csv(out / "operating_points.csv", table, float_format="%.6g")
    plot_operating_points(table, suggested, out / "roc.png", area=area,
                          title=f"bad: {condition}  ({int(bad.sum())} bad / {len(bad)} frames)", target=target)
    versions = sorted(set(joined["dqi_version"].astype(str))) if "dqi_version" in joined.columns else []
    summary = {"threshold": float(suggested["threshold"]), "target": target, "target_far": args.target_far,
               "false_alarm_rate": float(suggested["false_alarm_rate"]),
               "detection_rate": float(suggested["detection_rate"]),
               "missed_frame_rate": float(suggested["missed_frame_rate"]), "auroc": area, "bad": str(condition),
               "n_bad": int(bad.sum()), "n_good": int((~bad).sum()), "n_labels": len(labels),
               "n_joined": len(joined), "join": how, "labels": str(args.labels), "pred": primary,
               "dqi_definition_version": versions[0] if len(versions) == 1 else None,
               "training_split": None if trained is None else str(trained[1]),
               "n_training_frames": int(in_training.sum()) if include else 0, "warnings": warnings}
    text = f"AUROC {area:.3f} of {int(bad.sum())} bad / {len(bad)} frames ({condition})"
    if shared is not None:
        compared = _write_comparison(shared, condition, out, resamples=args.resamples, seed=0)
        text = f"{condition}, {int(compared['n_bad'].iloc[0])} bad of {int(compared['n'].iloc[0])} shared frames: " + \
            ", ".join(f"{row.name} AUROC {row.auroc:.3f}" for row in compared.itertuples())
        print(text)
    from dqi.studies import write_study_json

    write_study_json(out, "operating-points", {"bad": str(condition), "predictions": files,
                                                "target_far": args.target_far, "resamples": args.resamples}, text)
    write_atomic(out / "operating_point.json", json.dumps(summary, indent=2) + "\n")  # last: the run is done
    print(f"AUROC {area:.3f} ({summary['n_bad']} bad, {summary['n_good']} good frames; joined on {how}, "
          f"{len(labels) - len(joined)} label frames without a prediction)")
    print(f"suggested threshold {summary['threshold']:.3f} of {score_label(target)}: false alarm rate "
          f"{summary['false_alarm_rate']:.3f} "
          f"(target {args.target_far}), missed frame rate {summary['missed_frame_rate']:.3f}")
    for warning in warnings:
        print(f"dqi operating-points: warning: {warning}", file=sys.stderr)
    print(f"wrote {out / 'operating_points.csv'}, {out / 'roc.png'}, {out / 'operating_point.json'}"
          + (f", {out / 'comparison.csv'}, {out / 'roc_compare.png'}" if len(files) > 1 else ""))
    return 0
