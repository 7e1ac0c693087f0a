"""`dqi stats --labels FILE [...] --out DIR`: DQI distribution per dataset and attribute (paper Fig. 12-14).

Writes `summary.csv` (one row per group: n, mean, std, min, median, max of DQI and the mean of
its two terms), `hist_datasets.png`, and per attribute column (`attr_timeofday`, `attr_weather`,
...) `hist_<attr>.png` and `means_<attr>.png`. A numeric attribute with more than 12 distinct values
is grouped into quintiles.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from dqi._util.arguments import add_labels, add_out
from dqi._util.files import write_csv
from dqi.errors import ConfigError
from dqi.studies import read_labels, split_names, write_study_json

_MAX_LEVELS = 12


def _dataset_names(labels) -> list[str]:
    if "dataset" not in labels.columns:
        return list(labels["source"])
    names = labels["dataset"].astype(str)
    sources_per_name = labels.groupby(names)["source"].nunique()
    clash = set(sources_per_name[sources_per_name > 1].index)
    return [f"{n}/{s}" if n in clash else n for n, s in zip(names, labels["source"])]


def attribute_groups(values):
    """Group keys of an attribute column: its values, or quintile ranges of a many-valued number."""
    import pandas as pd

    numeric = pd.to_numeric(values, errors="coerce")
    if numeric.notna().all() and numeric.nunique() > _MAX_LEVELS:
        codes, edges = pd.qcut(numeric, 5, labels=False, retbins=True, duplicates="drop")
        names = [f"q{i + 1}: {edges[i]:.3g}..{edges[i + 1]:.3g}" for i in range(len(edges) - 1)]
        return codes.map(lambda code: names[int(code)]).astype(str)  # "q1: ..." sorts in value order
    return values.astype(str)


def summarise(labels, groups, grouping: str) -> list[dict]:
    """One summary row per group value, in sorted order."""
    rows = []
    for name, table in labels.groupby(np.asarray(groups), sort=True):
        dqi = table["dqi"].to_numpy(float)
        row = {"grouping": grouping, "group": str(name), "n": int(dqi.size), "mean": float(dqi.mean()),
               "std": float(dqi.std(ddof=1)) if dqi.size > 1 else 0.0, "min": float(dqi.min()),
               "median": float(np.median(dqi)), "max": float(dqi.max())}
        for term in ("saliency_term", "object_term"):
            if term in table.columns:
                row[f"mean_{term}"] = float(table[term].astype(float).mean())
        rows.append(row)
    return rows


def run_stats(paths: list[str | Path], out: str | Path, *, by: list[str] | None = None, bins: int = 30) -> Path:
    """Compute the study and write its files into `out`; returns the path of `summary.csv`."""
    import pandas as pd

    from dqi.report import plots
    out = Path(out)
    labels = read_labels(paths)
    attributes = by if by else [c for c in labels.columns if c.startswith("attr_")]
    for name in attributes:
        if name not in labels.columns:
            alternative = f"attr_{name}"
            if alternative not in labels.columns:
                raise ConfigError(f"--by {name}: no such column; attribute columns: "
                                  f"{', '.join(c for c in labels.columns if c.startswith('attr_')) or 'none'}")
    attributes = [a if a in labels.columns else f"attr_{a}" for a in attributes]
    datasets = _dataset_names(labels)
    rows = summarise(labels, datasets, "dataset")
    groups = {name: labels["dqi"].to_numpy(float)[np.asarray(datasets) == name] for name in sorted(set(datasets))}
    plots.histograms(groups, out / "hist_datasets.png", title="DQI distribution per dataset", bins=bins)
    for attribute in attributes:
        present = labels[labels[attribute].notna() & (labels[attribute].astype(str) != "")]
        if present.empty:
            continue
        keys = attribute_groups(present[attribute])
        attribute_rows = summarise(present, keys, attribute)
        rows.extend(attribute_rows)
        label = attribute.removeprefix("attr_")
        plots.histograms({r["group"]: present["dqi"].to_numpy(float)[np.asarray(keys) == r["group"]]
                          for r in attribute_rows}, out / f"hist_{label}.png", title=f"DQI by {label}", bins=bins)
        plots.group_means([r["group"] for r in attribute_rows], [r["mean"] for r in attribute_rows],
                          [r["std"] for r in attribute_rows], out / f"means_{label}.png", title=f"mean DQI by {label}")
    summary = pd.DataFrame(rows)
    write_csv(out / "summary.csv", summary, float_format="%.6g")
    overall = labels["dqi"].to_numpy(float)
    spread = overall.std(ddof=1) if overall.size > 1 else 0.0
    write_study_json(out, "stats", {"labels": [str(p) for p in paths], "by": attributes, "bins": bins},
                     f"{overall.size} frames: DQI mean {overall.mean():.2f}, std {spread:.2f}; "
                     + "; ".join(f"{r['group']}: {r['mean']:.2f} +- {r['std']:.2f} (n={r['n']})"
                                 for r in rows if r["grouping"] == "dataset"))
    return out / "summary.csv"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_labels(parser, many=True)
    add_out(parser, "DIR", "folder for summary.csv and the plots")
    parser.add_argument("--by", metavar="COLUMNS", default=None,
                        help="attribute columns to group by, comma separated (default: every attr_* column)")
    parser.add_argument("--bins", type=int, metavar="N", default=30, help="histogram bins")


def run(args: argparse.Namespace) -> int:
    from dqi._util.files import check_output

    check_output(args.out, "dir")
    if args.bins < 1:
        raise ConfigError(f"--bins must be at least 1, got {args.bins}")
    path = run_stats(args.labels, args.out, by=split_names(args.by or ""), bins=args.bins)
    import pandas as pd

    with pd.option_context("display.width", 160, "display.max_columns", 12):
        print(pd.read_csv(path).to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print(f"stats: {path.parent}")
    return 0
