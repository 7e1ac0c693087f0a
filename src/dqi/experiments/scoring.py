"""The scores of a `dqi assess` folder: results.csv (flagging the failing frames), target_fit.csv (following the
target: the paper's Table 2 view), results.md, and the Table 2 rows as the paper lays them out (`table2`)."""

from __future__ import annotations

from dqi.experiments.layout import RunLayout
from dqi.experiments.predictors import Predictor
from dqi.experiments.settings import ALSO_FAILING, FAILING, TEST_SETS, Settings

__all__ = ["BASELINE", "FIT_COLUMNS", "RESULT_COLUMNS", "TABLE2", "markdown", "score", "table2"]

RESULT_COLUMNS = ("predictor", "target", "test_set", "n", "n_failing", "srcc_target", "srcc_f1", "auroc", "auroc_lo",
                  "auroc_hi", "auprc", "fpr_at_95tpr")
FIT_COLUMNS = ("predictor", "target", "test_set", "n", "r2", "r2_lo", "r2_hi", "srcc", "srcc_lo", "srcc_hi", "plcc",
               "plcc_lo", "plcc_hi")
BASELINE = "confidence"  # the flag to beat: `auroc_gain` of every other predictor is measured against it


def score(settings: Settings, predictors: list[Predictor], cache: dict | None = None, *, figures: bool = True):
    """Scores every prediction file; returns (results, fit) and writes them with the ROC figures.

    OUT/results.csv: RESULT_COLUMNS first, then the rest of `dqi.monitor.flagging.assess`: how well each
    predictor flags the failing frames. OUT/target_fit.csv (FIT_COLUMNS): how each predictor follows its own
    target label (the paper's Table 2 view), R2, SRCC and PLCC (`dqi.metrics`) each with a 95 % percentile
    bootstrap interval over the test frames (`--resamples`, seeded).
    `cache`: rows scored before, by (predictor, test set, the prediction file's mtime); filled here.
    `figures=False` writes no ROC figure (a kept folder holds none).
    """
    import numpy as np
    import pandas as pd

    from dqi._util.files import write_csv
    from dqi.metrics import evaluate, intervals
    from dqi.monitor.flagging import assess
    from dqi.monitor.operating_points import compare_predictors, parse_condition
    from dqi.quality.labels import read_labels
    from dqi.studies import write_study_json

    layout = RunLayout(settings.out)
    cache = {} if cache is None else cache
    failing, also = parse_condition(FAILING), parse_condition(ALSO_FAILING)
    rows, fits = [], []
    for test_set in TEST_SETS:
        labels = read_labels(layout.labels(test_set), required=("frame_id", "image_path", "f1", "recall"))
        by_id = labels.set_index("frame_id")
        files, scores = {}, {}
        for predictor in predictors:
            path = layout.predictions(predictor.name, test_set)
            files[predictor.name] = str(path)
            key = (predictor.name, predictor.target, test_set, path.stat().st_mtime_ns)
            if key not in cache:
                preds = pd.read_csv(path, dtype={"frame_id": str})
                truth = by_id.loc[preds["frame_id"]]
                pred, f1 = preds["pred"].to_numpy(np.float64), truth["f1"].to_numpy(np.float64)
                target = truth[predictor.target].to_numpy(np.float64)
                row = assess(pred, target, f1,
                             {"f1": failing.apply(f1), "recall": also.apply(truth["recall"].to_numpy(np.float64))},
                             resamples=settings.resamples, seed=settings.seed)
                fit = {"predictor": predictor.name, "target": predictor.target, "test_set": test_set, "n": len(pred)}
                metrics = evaluate(pred, target)
                bounds = intervals(pred, target, names=("r2", "srcc", "plcc"), resamples=settings.resamples,
                                   seed=settings.seed)
                for name in ("r2", "srcc", "plcc"):
                    fit[name], (fit[f"{name}_lo"], fit[f"{name}_hi"]) = metrics[name], bounds[name]
                cache[key] = ({"predictor": predictor.name, "target": predictor.target, "test_set": test_set, **row},
                              fit)
            row, fit = cache[key]
            rows.append(row)
            fits.append(fit)
            scores[predictor.name] = (key, path)
        rows[len(rows) - len(scores):] = _with_gains(rows[len(rows) - len(scores):], scores, by_id, failing,
                                                     settings, cache)
        bad = failing.apply(labels["f1"].to_numpy(np.float64))
        if figures and files and bad.any() and not bad.all():
            folder = layout.roc(test_set)
            compare_predictors(labels, failing, files, folder, resamples=0)
            write_study_json(folder, "self-assessment", {"test_set": test_set, "failing": FAILING},
                             f"test set {test_set}: {int(bad.sum())} failing of {len(bad)} frames ({FAILING})")
    table, fit = pd.DataFrame(rows), pd.DataFrame(fits, columns=list(FIT_COLUMNS))
    if table.empty:
        return table, fit
    for column in ("n", "n_failing", "n_failing_recall"):
        table[column] = table[column].astype(int)
    table = table[[*RESULT_COLUMNS, *(c for c in table.columns if c not in RESULT_COLUMNS)]]
    write_csv(layout.results, table, float_format="%.4f")
    write_csv(layout.target_fit, fit, float_format="%.4f")
    return table, fit


def _with_gains(rows: list[dict], scores: dict, by_id, failing, settings: Settings, cache: dict) -> list[dict]:
    """The rows of one test set with `auroc_gain` (`_lo`, `_hi`): AUROC minus the baseline's on the same frames,
    a paired bootstrap (`dqi.monitor.flagging.auroc_gain`); NaN without the baseline or a ROC."""
    import numpy as np
    import pandas as pd

    from dqi.monitor.flagging import auroc_gain

    def read(path):
        preds = pd.read_csv(path, dtype={"frame_id": str})
        return pd.Series(preds["pred"].to_numpy(np.float64), index=preds["frame_id"])

    out = []
    for row in rows:
        gain = {"auroc_gain": float("nan"), "auroc_gain_lo": float("nan"), "auroc_gain_hi": float("nan")}
        if BASELINE in scores and row["predictor"] != BASELINE:
            key = ("gain", scores[row["predictor"]][0], scores[BASELINE][0])
            if key not in cache:
                mine, base = read(scores[row["predictor"]][1]), read(scores[BASELINE][1])
                common = mine.index.intersection(base.index)
                bad = failing.apply(by_id.loc[common, "f1"].to_numpy(np.float64))
                cache[key] = auroc_gain(mine[common].to_numpy(), base[common].to_numpy(), bad,
                                        resamples=settings.resamples, seed=settings.seed) \
                    if bad.any() and not bad.all() else gain
            gain = cache[key]
        out.append({**row, **gain})
    return out


def markdown(table) -> str:
    """The results as a markdown table: AUROC with its interval, AUPRC, false alarms at 95 % caught, SRCC."""
    lines = ["| predictor | target | test set | n | failing | SRCC target | SRCC F1 | AUROC [95% CI] | "
             f"AUROC - {BASELINE} [paired 95% CI] | AUPRC | FPR@95%TPR | TPR@5%FPR | AUROC recall<0.5 |",
             "|---" * 13 + "|"]
    for r in table.itertuples():
        gain = "" if r.auroc_gain != r.auroc_gain else \
            f"{r.auroc_gain:+.3f} [{r.auroc_gain_lo:+.3f}, {r.auroc_gain_hi:+.3f}]"  # NaN: the baseline itself
        lines.append(f"| {r.predictor} | {r.target} | {r.test_set} | {r.n} | {r.n_failing} | {r.srcc_target:.3f} | "
                     f"{r.srcc_f1:.3f} | {r.auroc:.3f} [{r.auroc_lo:.3f}, {r.auroc_hi:.3f}] | {gain} | "
                     f"{r.auprc:.3f} | {r.fpr_at_95tpr:.3f} | {r.tpr_at_5fpr:.3f} | {r.auroc_recall:.3f} |")
    return "\n".join(lines)


# The paper's Table 2 (R2, SRCC, PLCC against DQI; the IQA networks trained from scratch): its rows among the
# predictors, with the paper's names. It was once a script of its own on a smaller world; it is now these rows
# of target_fit.csv, on the benchmark's frames, split and recipe.
TABLE2 = (("spanet_small", "SPA-NET (small)"), ("spanet_paper", "SPA-NET (paper)"),
          ("spanet_paper_plus", "SPA-NET (paper+)"), ("vit_small", "ViT (small, = SPA-NET small without superpixels)"),
          ("hyperiqa", "HyperIQA"), ("dbcnn", "DBCNN"), ("tres", "TReS"))


def table2(layout: RunLayout, test_set: str = "clean") -> str:
    """Table 2 from a folder's target_fit.csv: the `TABLE2` rows it has on `test_set`, with their intervals and,
    where the run folder keeps them, the parameters (eval_SET.json) and the best epoch (summary.json)."""
    import json

    import pandas as pd

    fit = pd.read_csv(layout.target_fit).set_index(["predictor", "test_set"])
    lines = ["| model | parameters (M) | best epoch | R2 [95% CI] | SRCC [95% CI] | PLCC [95% CI] |",
             "|---|---|---|---|---|---|"]
    for name, label in TABLE2:
        if (name, test_set) not in fit.index:
            continue
        row = fit.loc[(name, test_set)]
        scored = layout.eval(name, test_set)
        parameters = json.loads(scored.read_text()).get("parameters") if scored.is_file() else None
        summary = layout.run(name) / "summary.json"
        best = json.loads(summary.read_text()).get("best_epoch") if summary.is_file() else None
        cells = [f"{row[m]:.3f} [{row[f'{m}_lo']:.3f}, {row[f'{m}_hi']:.3f}]" for m in ("r2", "srcc", "plcc")]
        lines.append(f"| {label} | {'' if parameters is None else f'{parameters / 1e6:.2f}'} | "
                     f"{'' if best is None else best} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
