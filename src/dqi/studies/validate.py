"""`dqi validate --labels FILE --out DIR`: does DQI track the frame's real detection accuracy?

The paper never checked this. For DQI and each of its two terms, the SRCC, PLCC and KRCC (with
p-values) against the per-frame F1, recall, precision and AP@0.5 of the label file, over the
frames that have ground truth (a frame without objects has F1 = 1 or 0 by convention only).
Writes `correlations.csv`, `binned.csv` (mean accuracy per DQI quintile) and a scatter plot per metric.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from dqi._util.arguments import add_labels, add_out
from dqi._util.files import write_csv
from dqi.errors import ConfigError, DataError
from dqi.studies import read_labels, split_names, write_study_json

ACCURACY = ("f1", "recall", "precision", "ap50")
SCORES = ("dqi", "object_term", "saliency_term")


def correlations(score: np.ndarray, accuracy: np.ndarray) -> dict[str, float]:
    """SRCC, PLCC, KRCC of two vectors (0 for a constant one, as `dqi.metrics`) and their p-values."""
    from scipy import stats

    from dqi.metrics import evaluate

    found = evaluate(score, accuracy)
    result = {"srcc": found["srcc"], "plcc": found["plcc"], "krcc": found["krcc"]}
    constant = score.min() == score.max() or accuracy.min() == accuracy.max()
    for name, test in (("srcc", stats.spearmanr), ("plcc", stats.pearsonr), ("krcc", stats.kendalltau)):
        result[f"{name}_p"] = 1.0 if constant or score.size < 3 else float(test(score, accuracy)[1])
    return result


def run_validate(paths: list[str | Path], out: str | Path, *, against: list[str] | None = None,
                 min_gt: int = 1) -> Path:
    """Compute the study and write its files into `out`; returns the path of `correlations.csv`."""
    import pandas as pd

    from dqi.report import plots
    out = Path(out)
    against = against or list(ACCURACY)
    unknown = [a for a in against if a not in ACCURACY]
    if unknown:
        raise ConfigError(f"--against {','.join(unknown)}: choose from {', '.join(ACCURACY)}")
    labels = read_labels(paths, required=("frame_id", "dqi", "n_gt", *against))
    labels = labels[labels["n_gt"].astype(int) >= min_gt]
    if len(labels) < 2:
        raise DataError(f"fewer than 2 frames with at least {min_gt} ground-truth object(s) in "
                        f"{', '.join(map(str, paths))}")
    rows, binned = [], []
    quintile = pd.qcut(labels["dqi"].rank(method="first"), min(5, len(labels)), labels=False)
    for metric in against:
        accuracy = labels[metric].to_numpy(float)
        if not np.isfinite(accuracy).all():
            raise DataError(f"column {metric} has non-finite values", paths[0])
        for score_name in SCORES:
            if score_name not in labels.columns:
                continue
            score = labels[score_name].to_numpy(float)
            rows.append({"score": score_name, "accuracy": metric, "n": int(score.size),
                         **correlations(score, accuracy)})
        found = next(r for r in rows if r["score"] == "dqi" and r["accuracy"] == metric)
        plots.scatter(labels["dqi"].to_numpy(float), accuracy, out / f"scatter_{metric}.png", xlabel="DQI",
                      ylabel=metric, title=f"DQI vs per-frame {metric}",
                      note=f"SRCC {found['srcc']:.3f}  PLCC {found['plcc']:.3f}  n={found['n']}")
        for q, table in labels.groupby(quintile):
            binned.append({"accuracy": metric, "dqi_quintile": int(q) + 1, "dqi_min": float(table["dqi"].min()),
                           "dqi_max": float(table["dqi"].max()), "n": len(table),
                           "mean_accuracy": float(table[metric].astype(float).mean())})
    write_csv(out / "correlations.csv", pd.DataFrame(rows), float_format="%.6g")
    write_csv(out / "binned.csv", pd.DataFrame(binned), float_format="%.6g")
    main = [r for r in rows if r["score"] == "dqi"]
    write_study_json(out, "validate", {"labels": [str(p) for p in paths], "against": against, "min_gt": min_gt},
                     f"DQI vs per-frame accuracy over {len(labels)} frames with ground truth: "
                     + ", ".join(f"{r['accuracy']} SRCC {r['srcc']:.3f} / PLCC {r['plcc']:.3f}" for r in main))
    return out / "correlations.csv"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_labels(parser, many=True)
    add_out(parser, "DIR", "folder for correlations.csv and the scatter plots")
    parser.add_argument("--against", metavar="COLUMNS", default=",".join(ACCURACY),
                        help="per-frame accuracy columns, comma separated")
    parser.add_argument("--min-gt", type=int, metavar="N", default=1,
                        help="leave out frames with fewer ground-truth objects")


def run(args: argparse.Namespace) -> int:
    from dqi._util.files import check_output

    check_output(args.out, "dir")
    path = run_validate(args.labels, args.out, against=split_names(args.against), min_gt=args.min_gt)
    import pandas as pd

    print(pd.read_csv(path).to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print(f"validate: {path.parent}")
    return 0
