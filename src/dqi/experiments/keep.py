"""What a repository keeps of a `dqi assess` run (`--keep DEST`), and its tables made again from it (`--rescore DIR`).

A kept folder holds the run's results, its test sets' labels and every predictor's test predictions
(`RunLayout.kept_files`, `RunLayout.run_files`; no model, no training world, no detections), so that the
scores and the paired differences can be computed again after the run's models (hundreds of megabytes,
never committed) are gone. Every bootstrap is seeded by the world's seed (the folder's self_assessment.json).
"""

from __future__ import annotations

import json
from pathlib import Path

from dqi.errors import ConfigError, DataError
from dqi.experiments.layout import TEST_SETS, RunLayout
from dqi.experiments.predictors import Predictor
from dqi.experiments.settings import Settings

__all__ = ["keep", "rescore"]


DQI_TOLERANCE = 1e-3  # DQI points (0-100 scale): float rounding of the boxes, not another world


def keep(run: Path, dest: Path, settings: Settings | None = None) -> list[Path]:
    """Copy a run's results, its test sets' labels and every predictor's test predictions into `dest`.

    `dest` is then a run folder for `dqi assess --out DEST --paired` and for `rescore`. Returns the files
    written.

    A `dest` that already holds a kept run gains the run's predictors instead (a later session's run of the
    same world, e.g. one predictor trained after the first run's folder was lost): its world settings and
    test labels must equal the run's, the run's predictors are copied in (one of the same name is replaced),
    the stages new to `dest` are appended to its timings.csv, and its results.csv, results.md and
    target_fit.csv are scored again over every predictor it then holds that either results.csv names (its
    target comes from there; `settings`' resamples). paired_fit.* and seed_sweep.* are left to `rescore`.
    """
    import shutil

    mine, theirs = RunLayout(run), RunLayout(dest)
    run, dest = mine.root, theirs.root
    if not mine.manifest.is_file():
        raise DataError(f"--keep: {run} is not a self-assessment folder (no {mine.manifest.name})")
    if dest.resolve() == run.resolve() or run.resolve() in dest.resolve().parents:
        raise ConfigError(f"--keep: {dest} is inside the run {run}; choose a folder outside it")
    merging = theirs.manifest.is_file()
    if merging:
        _check_same_world(mine, theirs)
    sources = [] if merging else [path for path in mine.kept_files() if path.is_file()]
    sources += [] if merging else [mine.labels(s) for s in TEST_SETS if mine.labels(s).is_file()]
    for folder in mine.runs():
        if not any(mine.predictions(folder.name, s).is_file() for s in TEST_SETS):
            continue  # it never reached its test sets: nothing to pair
        sources += [path for path in mine.run_files(folder.name) if path.is_file()]
    written = []
    for source in sources:
        target = dest / source.relative_to(run)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, target)
        written.append(target)
    if merging:
        written += _merge(mine, theirs, (settings or Settings()).resamples)
    added = [folder.name for folder in mine.runs() if any(mine.predictions(folder.name, s).is_file()
                                                          for s in TEST_SETS)]
    written.append(record_provenance(theirs, mine, added))
    print(f"[assess] kept {len(written)} files of {run} in {dest}"
          + (" (merged into the kept run there)" if merging else ""), flush=True)
    return written


def code_commit() -> str:
    """The git commit of the code that runs (with "+changes" when the checkout has uncommitted edits), or the
    package version outside a git checkout."""
    import subprocess

    from dqi.version import __version__

    source = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=source, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "."], cwd=source,
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return f"dqi {__version__}"
    if head.returncode != 0:
        return f"dqi {__version__}"
    return head.stdout.strip() + ("+changes" if dirty.stdout.strip() else "")


def record_provenance(dest: RunLayout, run: RunLayout, predictors: list[str]) -> Path:
    """Append this keep to DEST/manifest.json: when, the code commit, the detector's sha256, the predictors
    copied and the `dqi` lines of the run's commands.txt that made them (what replays them)."""
    import datetime

    from dqi._util.files import write_atomic

    world = json.loads(run.manifest.read_text(encoding="utf-8"))
    found = (json.loads(dest.provenance.read_text(encoding="utf-8")) if dest.provenance.is_file()
             else {"benchmark": "dqi assess", "world": world, "detector_sha256": world.get("detector_sha256", ""),
                   "keeps": []})
    lines = run.commands.read_text(encoding="utf-8").splitlines() if run.commands.is_file() else []
    runs = [f"{run.run(name)}" for name in predictors]
    found["keeps"].append({
        "date": datetime.date.today().isoformat(), "code_commit": code_commit(), "run": str(run.root),
        "predictors": predictors,
        "commands": [line for line in lines if not line.startswith("dqi train") or any(r in line for r in runs)]})
    write_atomic(dest.provenance, json.dumps(found, indent=2) + "\n")
    return dest.provenance


def _check_same_world(run: RunLayout, dest: RunLayout) -> None:
    """A DataError unless `dest` (a kept run) is of the same world as `run`: settings equal, and the test labels'
    frames, F1 and recall equal, their DQI within `DQI_TOLERANCE` (another CPU's convolution kernels move the
    detector's boxes by float rounding: on 2026-12-25's machine DQI moved by at most 3e-5, F1 not at all)."""
    import pandas as pd

    mine, theirs = (json.loads(layout.manifest.read_text()) for layout in (run, dest))
    if mine != theirs:
        differ = sorted(k for k in mine.keys() | theirs.keys() if mine.get(k) != theirs.get(k))
        raise DataError(f"--keep: {dest.root} holds another world ({', '.join(differ)} differ from {run.manifest}); "
                        "keep into a new folder")
    for test_set in TEST_SETS:
        a, b = run.labels(test_set), dest.labels(test_set)
        if not a.is_file() or not b.is_file():
            raise DataError(f"--keep: {a if not a.is_file() else b} is missing")
        columns = ("frame_id", "f1", "recall", "dqi")
        left, right = (pd.read_parquet(path).reindex(columns=columns) for path in (a, b))
        exact = list(columns[:3])
        drift = (left["dqi"] - right["dqi"]).abs().max() if len(left) == len(right) else float("inf")
        if not left[exact].equals(right[exact]) or not drift <= DQI_TOLERANCE:
            raise DataError(f"--keep: the labels of {b} differ from {a}: the same settings made another world; keep "
                            "into a new folder")


def _targets(*layouts: RunLayout) -> dict[str, str]:
    """Predictor -> target, as the folders' results.csv name them (the first folder's order first)."""
    import pandas as pd

    targets: dict[str, str] = {}
    for layout in layouts:
        if layout.results.is_file():
            for name, target in pd.read_csv(layout.results)[["predictor", "target"]].itertuples(index=False):
                targets.setdefault(name, target)
    return targets


def _score(layout: RunLayout, targets: dict[str, str], resamples: int) -> list[Path]:
    """results.csv, results.md and target_fit.csv of a kept folder, over the predictors of `targets` it holds."""
    from dqi._util.files import write_atomic
    from dqi.experiments.scoring import markdown, score

    held = [p for p in targets if all(layout.predictions(p, s).is_file() for s in TEST_SETS)]
    for name in sorted(targets.keys() - set(held)):
        print(f"[assess] {name}: not scored, {layout.root} lacks some of its test predictions", flush=True)
    seed = json.loads(layout.manifest.read_text())["seed"]
    settings = Settings(out=str(layout.root), resamples=resamples, seed=seed)
    table, _ = score(settings, [Predictor(p, targets[p]) for p in held], figures=False)
    write_atomic(layout.results_md, markdown(table) + "\n")
    return [layout.results, layout.results_md, layout.target_fit]


def _merge(run: RunLayout, dest: RunLayout, resamples: int) -> list[Path]:
    """After a merge: timings appended, results scored again over every predictor `dest` holds."""
    import pandas as pd

    from dqi._util.files import write_csv

    written = _score(dest, _targets(dest, run), resamples)  # dest's order first, then the predictors new to it
    old, new = (pd.read_csv(layout.timings) if layout.timings.is_file()
                else pd.DataFrame(columns=["stage", "seconds"]) for layout in (dest, run))
    new = new[~new["stage"].isin(set(old["stage"]) | {"total this session"})]
    if len(new):
        total = old["stage"] == "total this session"
        timings = pd.concat([old[~total], new, old[total]], ignore_index=True)
        write_csv(dest.timings, timings, float_format="%.1f")
    return [*written, dest.timings]


def rescore(folder: Path, *, resamples: int = 1000) -> list[Path]:
    """Write a kept folder's results.csv, results.md, target_fit.csv, paired_fit.* and seed_sweep.* again from its
    test labels and predictions (the predictors its results.csv names, in that order); returns the files written.

    On an unchanged folder the files come out byte for byte as they were: a check that the committed tables
    are what the committed predictions give.
    """
    from dqi.experiments.paired import PAIRS, compare, seed_sweep

    layout = RunLayout(folder)
    if not layout.manifest.is_file() or not layout.results.is_file():
        raise DataError(f"--rescore: {layout.root} is not a kept self-assessment folder (no "
                        f"{layout.manifest.name} or {layout.results.name})")
    written = _score(layout, _targets(layout), resamples)
    seed = json.loads(layout.manifest.read_text())["seed"]
    if len(compare(layout.root, PAIRS, resamples=resamples, seed=seed)):
        written += list(layout.table("paired_fit"))
    if len(seed_sweep(layout.root)):
        written += list(layout.table("seed_sweep"))
    return written

