"""`dqi report RUN_DIR... --out report.html`: one self-contained HTML page of runs and studies.

It walks the given folders and shows what it recognises:
- training runs (a folder with `config.yaml` and `metrics.csv`): a metrics table like the paper's
  Tables 2-3 (from `eval.json`, else the best epoch of `metrics.csv`) and the training curves; a closed-form
  fit (its `linear.json`) has no epochs: its table of splits and its coefficients instead;
- ablation tables (CSV files whose name has `ablat` in it), like Tables 4-5;
- studies (a folder with `study.json`, written by `dqi artifacts|stats|show|validate|operating-points`): their
  settings, their summary tables and their plots;
- monitored streams (a `dqi monitor` JSON Lines file, `*.jsonl` whose first record is a frame's): the score over
  time with the threshold and the alarms, the summary and the alarm events;
- every other PNG under the folders (up to 40; dataset image folders such as `image_2/` are skipped).
Each figure the report knows says under it what good looks like (`FIGURE_GUIDE`). Paths are written relative to
the report's folder. Images are embedded as base64 data, there are no external URLs, so the file opens offline.

Only what lies inside the folders given is read: a symlink under them that leads out (or loops) is one
DataError naming it, before anything is read (`dqi.datasets.base.file_inside`, docs/reliability.md rule 7),
never a table or an image of what lies elsewhere.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import math
import platform
import sys
from importlib import metadata
from pathlib import Path

from dqi._util.arguments import add_out
from dqi._util.files import read_json, write_atomic
from dqi.datasets.base import file_inside
from dqi.errors import DataError
from dqi.report.page import (
    Section,
    _escape,
    _format,
    figure_guide,
    image_html,
    relative_paths,
    shown_path,
    table_html,
)

METRIC_COLUMNS = ("r2", "srcc", "plcc", "krcc", "rmse")
# Summary tables that studies write, in the order they are shown; other CSVs of a study are listed by name.
STUDY_TABLES = ("levels.csv", "summary.csv", "correlations.csv", "groups.csv", "comparison.csv")
_MAX_OTHER_PLOTS = 40
# Image folders of datasets (KITTI, BDD100K, nuScenes): their PNGs are data, not plots.
_DATASET_FOLDERS = {"image_2", "image_3", "image_02", "image_03", "images", "samples", "sweeps"}

_CSS = """
body { font-family: -apple-system, 'Segoe UI', Helvetica, Arial, sans-serif; margin: 24px auto; max-width: 1200px;
       color: #222; line-height: 1.4; padding: 0 16px; }
h1 { border-bottom: 3px solid #4a78a8; padding-bottom: 6px; }
h2 { margin-top: 36px; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 10px 0 18px; font-size: 13px; }
th, td { border: 1px solid #ccc; padding: 4px 9px; text-align: right; }
th { background: #e8eef5; } td.text, th.text { text-align: left; }
tr:nth-child(even) td { background: #f6f8fa; }
img { max-width: 100%; border: 1px solid #ddd; margin: 6px 0; }
figure { margin: 12px 0; } figcaption { font-size: 12px; color: #555; }
pre { background: #f4f4f4; padding: 8px; font-size: 12px; overflow-x: auto; }
.note { color: #555; font-size: 13px; }
"""


def _as_number(text: str):
    try:
        number = float(text)
    except (TypeError, ValueError):
        return text
    return int(number) if number.is_integer() and "." not in str(text) and "e" not in str(text).lower() else number


def read_csv(path: Path) -> tuple[list[str], list[list]]:
    """Header and rows of a CSV file, numbers parsed; a malformed file raises DataError naming it."""
    try:
        with open(path, newline="") as handle:
            reader = csv.reader(handle)
            header = next(reader, None)
            if header is None:
                return [], []
            rows = []
            for number, row in enumerate(reader, start=2):
                if len(row) != len(header):
                    raise DataError(f"row has {len(row)} fields, the header {len(header)}", path, number)
                rows.append([_as_number(v) for v in row])
    except (OSError, UnicodeDecodeError, csv.Error) as error:
        raise DataError(f"cannot read CSV: {error}", path) from None
    return header, rows


def _read_json(path: Path) -> dict:
    data = read_json(path)  # a file nested too deeply too is one DataError
    if not isinstance(data, dict):
        raise DataError("expected a JSON object", path)
    return data


def _read_yaml(path: Path) -> dict:
    import yaml

    from dqi._util.config import load_yaml

    try:
        data = load_yaml(path.read_text())
    except (OSError, yaml.YAMLError) as error:
        raise DataError(f"cannot read YAML: {error}", path) from None
    return data if isinstance(data, dict) else {}


def _flat_metrics(data: dict) -> dict[str, float]:
    """The metric numbers of an eval.json, whether at the top level or under `metrics`."""
    found = {}
    for source in (data, data.get("metrics") if isinstance(data.get("metrics"), dict) else {}):
        for key, value in source.items():
            if key.lower() in METRIC_COLUMNS and isinstance(value, (int, float)):
                found[key.lower()] = float(value)
    return found


def _run_name(run: Path, config: dict) -> str:
    model = config.get("model")
    name = model.get("name") if isinstance(model, dict) else model
    preset = config.get("preset") or (model.get("preset") if isinstance(model, dict) else None)
    parts = [str(p) for p in (name, preset) if p]
    return f"{run.name} ({' '.join(parts)})" if parts else run.name


def _target_label(run: Path, config: dict) -> str:
    """What the run's model predicts, "predicted F1": its train config's target (a network's config.yaml holds
    it under "train", a closed form's at the top; else eval.json's; else "dqi")."""
    from dqi.registry import score_label

    train = config.get("train")
    target = (train.get("target") if isinstance(train, dict) else None) or config.get("target")
    if not target and (run / "eval.json").is_file():
        target = _read_json(run / "eval.json").get("target")
    return score_label(str(target or "dqi"))


def _best_epoch_metrics(header: list[str], rows: list[list]) -> dict[str, float]:
    """Metrics of the epoch with the highest validation SRCC in metrics.csv."""
    columns = {h.lower(): i for i, h in enumerate(header)}
    srcc = next((columns[c] for c in ("val_srcc", "srcc") if c in columns), None)
    if srcc is None or not rows:
        return {}
    best = max(rows, key=lambda r: r[srcc] if isinstance(r[srcc], (int, float)) else -math.inf)
    metrics = {}
    for name in METRIC_COLUMNS:
        for key in (f"val_{name}", name):
            if key in columns and isinstance(best[columns[key]], (int, float)):
                metrics[name] = float(best[columns[key]])
                break
    return metrics


def _fit_metrics(header: list[str], rows: list[list]) -> dict[str, float]:
    """A closed-form fit's metrics: its validation row of metrics.csv (split, n, r2, ...)."""
    columns = {h.lower(): i for i, h in enumerate(header)}
    val = next((r for r in rows if "split" in columns and r[columns["split"]] == "val"), None)
    if val is None:
        return {}
    return {m: float(val[columns[m]]) for m in METRIC_COLUMNS if m in columns
            and isinstance(val[columns[m]], (int, float))}


def _fit_details(run: Path, header: list[str], rows: list[list], base: Path | None) -> list[str]:
    """A closed-form fit has no epochs: its table of splits and its coefficients."""
    from dqi.inference.linear import LINEAR_FILE

    parts = [f"<h3>{_escape(run.name)}: a closed-form fit (least squares, no epochs)</h3>"
             "<p class='note'>Its metrics on each split of the frames; a validation SRCC far below the training "
             "one is a fit that learned its training frames (overfitting).</p>", table_html(header, rows)]
    model = _read_json(run / LINEAR_FILE)
    names, coef = model.get("features"), model.get("coef")
    if isinstance(names, list) and isinstance(coef, list) and len(names) == len(coef):
        parts.append(f"<details><summary>coefficients of {_escape(shown_path(run / LINEAR_FILE, base))} "
                     f"(intercept {_escape(_format(model.get('intercept')))})</summary>"
                     + table_html(["feature", "coefficient"], [[str(n), c] for n, c in zip(names, coef)])
                     + "</details>")
    return parts


def _training_section(runs: list[Path], workdir: Path, base: Path | None = None) -> Section | None:
    if not runs:
        return None
    from dqi.inference.linear import LINEAR_FILE
    from dqi.report import plots
    section = Section("Models (paper Tables 2-3)")
    rows = []
    details = []
    for run in runs:
        config = _read_yaml(run / "config.yaml") if (run / "config.yaml").is_file() else {}
        header, epochs = read_csv(run / "metrics.csv")
        closed_form = (run / LINEAR_FILE).is_file()
        source = "eval.json"
        metrics = _flat_metrics(_read_json(run / "eval.json")) if (run / "eval.json").is_file() else {}
        if not metrics and closed_form:
            metrics, source = _fit_metrics(header, epochs), "the fit (validation)"
        if not metrics:
            metrics, source = _best_epoch_metrics(header, epochs), "best epoch (validation)"
        rows.append([_run_name(run, config), _target_label(run, config),
                     *[metrics.get(m, float("nan")) for m in METRIC_COLUMNS], "-" if closed_form else len(epochs),
                     source])
        numeric = [i for i, h in enumerate(header) if h.lower() != "epoch"
                   and epochs and all(isinstance(r[i], (int, float)) for r in epochs)]
        if closed_form:
            details.extend(_fit_details(run, header, epochs, base))
        elif epochs and numeric:
            x = [r[header.index("epoch")] for r in epochs] if "epoch" in header else list(range(1, len(epochs) + 1))
            series = {header[i]: [r[i] for r in epochs] for i in numeric
                      if header[i].lower() != "lr" and not any(w in header[i].lower() for w in ("second", "time"))}
            png = plots.training_curves(x, series, workdir / f"curves_{len(details)}.png", title=run.name)
            details.append(image_html(png, f"training curves of {shown_path(run, base)}"))
        if config:
            import yaml

            details.append(f"<details><summary>config of {_escape(shown_path(run, base))}</summary><pre>"
                           f"{_escape(yaml.safe_dump(relative_paths(config, base), sort_keys=False))}</pre></details>")
    section.html.append("<p class='note'>Each run's metrics are against the target it predicts (its "
                        "<code>--target</code>).</p>")
    section.html.append(table_html(["run", "predicts", "R2", "SRCC", "PLCC", "KRCC", "RMSE", "epochs", "from"], rows))
    section.html.extend(details)
    return section


def _study_section(folder: Path, shown: set[Path], base: Path | None = None) -> Section:
    settings = _read_json(folder / "study.json")
    kind = settings.get("study", "study")
    section = Section(f"{kind} study: {folder.name}")
    if settings.get("summary"):
        section.html.append(f"<p>{_escape(settings['summary'])}</p>")
    for name in STUDY_TABLES:
        if (folder / name).is_file():
            header, rows = read_csv(folder / name)
            section.html.append(f"<h3>{_escape(name)}</h3>" + table_html(header, rows))
    for png in sorted(folder.glob("*.png")):
        section.html.append(image_html(png, png.name, figure_guide(png.name, str(kind))))
        shown.add(png.resolve())
    section.html.append(f"<details><summary>settings</summary><pre>"
                        f"{_escape(json.dumps(relative_paths(settings, base), indent=2))}"
                        f"</pre></details>")
    return section


def versions() -> dict[str, str]:
    """Versions of Python, the main libraries and the DQI definition (no heavy import needed)."""
    from dqi.version import DQI_DEFINITION_VERSION, __version__

    found = {"python": sys.version.split()[0], "platform": platform.platform(), "dqi": __version__,
             "DQI definition": DQI_DEFINITION_VERSION}
    for package in ("numpy", "torch", "torchvision", "opencv-contrib-python-headless", "onnxruntime", "scipy",
                    "pandas", "matplotlib"):
        try:
            found[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            found[package] = "not installed"
    return found


def _contents(folder: Path) -> list[tuple[Path, Path]]:
    """(path as found, resolved path) of every file and folder under `folder` the report may read; DataError
    naming a symlink that leads out of `folder` or loops. Dataset image folders (`image_2/`, ...) are not read."""
    found = []
    for path in folder.rglob("*"):
        if _DATASET_FOLDERS & set(path.relative_to(folder).parts[:-1]):
            continue
        found.append((path, file_inside(folder, path, "report input", root_name="the folder given")))
    return found


def collect(folders: list[Path], workdir: Path, base: Path | None = None) -> list[Section]:
    """The report's sections for the given run and study folders (plots it draws go to `workdir`; paths are
    written relative to `base`, the report's folder, where given)."""
    for folder in folders:
        if not folder.is_dir():
            raise DataError("not a folder", folder)
    # every file the report reads is one of these, inside the folders given (a link out is refused here)
    contents = [pair for folder in folders for pair in _contents(folder)]
    sections: list[Section] = []
    for folder in folders:  # a `dqi demo` folder: its steps, their times and the commands to rerun them
        if (folder / "timings.csv").is_file():
            header, rows = read_csv(folder / "timings.csv")
            section = Section(f"Pipeline: {folder.name}")
            section.html.append(table_html(header, rows))
            if (folder / "commands.txt").is_file():
                section.html.append(f"<pre>{_escape((folder / 'commands.txt').read_text())}</pre>")
            sections.append(section)
    every = sorted({folder.resolve() for folder in folders} | {resolved for _, resolved in contents
                                                                if resolved.is_dir()})
    runs = [d for d in every if (d / "metrics.csv").is_file() and (d / "config.yaml").is_file()]
    training = _training_section(runs, workdir, base)
    if training:
        sections.append(training)
    from dqi.report.monitor import VIDEO_SUFFIXES, is_monitor_records, monitor_section

    streams = sorted({resolved for path, resolved in contents if path.suffix == ".jsonl" and resolved.is_file()
                      and is_monitor_records(resolved)})
    videos = {resolved for path, resolved in contents if path.suffix.lower() in VIDEO_SUFFIXES and resolved.is_file()}
    if streams:
        sections.append(monitor_section(streams, workdir, base, videos))
    ablations = sorted({resolved for path, resolved in contents
                        if path.suffix == ".csv" and "ablat" in path.name.lower() and resolved.is_file()})
    if ablations:
        section = Section("Ablations (paper Tables 4-5)")
        for path in ablations:
            header, rows = read_csv(path)
            section.html.append(f"<h3>{_escape(path.parent.name)}/{_escape(path.name)}</h3>" + table_html(header, rows))
        sections.append(section)
    shown: set[Path] = set()
    for folder in every:
        if (folder / "study.json").is_file():
            sections.append(_study_section(folder, shown, base))
    others = sorted({resolved for path, resolved in contents if path.suffix == ".png" and resolved.is_file()}
                    - shown)
    if others:
        section = Section("Other plots")
        section.html.extend(image_html(p, shown_path(p, base)) for p in others[:_MAX_OTHER_PLOTS])
        if len(others) > _MAX_OTHER_PLOTS:
            section.html.append(f"<p class='note'>{len(others) - _MAX_OTHER_PLOTS} more PNG files not shown</p>")
        sections.append(section)
    return sections


def render(sections: list[Section], *, title: str, folders: list[Path], base: Path | None = None) -> str:
    """The whole HTML page (the folders named relative to `base`, the report's folder, where given)."""
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    body = [f"<h1>{_escape(title)}</h1>",
            f"<p class='note'>written {now} from {', '.join(_escape(shown_path(f, base)) for f in folders)}</p>"]
    if not sections:
        body.append("<p>No training runs, studies or plots were found in these folders.</p>")
    for section in sections:
        body.append(f"<h2>{_escape(section.title)}</h2>")
        body.extend(section.html)
    body.append("<h2>Versions</h2>" + table_html(["component", "version"], [[k, v] for k, v in versions().items()]))
    return ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
            f"<title>{_escape(title)}</title><style>{_CSS}</style></head><body>{''.join(body)}</body></html>")


def write_report(folders: list[str | Path], out: str | Path, *, title: str = "dqi report") -> Path:
    """Write the report of `folders` to the HTML file `out` and return its path."""
    import tempfile

    folders = [Path(f) for f in folders]
    out = Path(out)
    base = out.parent
    with tempfile.TemporaryDirectory() as workdir:
        page = render(collect(folders, Path(workdir), base), title=title, folders=folders, base=base)
    write_atomic(out, page)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("folders", nargs="+", metavar="DIR", help="training runs and study output folders")
    add_out(parser, "FILE", "HTML file to write", default="report.html")
    parser.add_argument("--title", metavar="TEXT", default="dqi report", help="title of the page")


def run(args: argparse.Namespace) -> int:
    from dqi._util.files import check_output

    check_output(args.out, "file")
    path = write_report(args.folders, args.out, title=args.title)
    print(f"report: {path} ({path.stat().st_size / 1e6:.2f} MB)")
    return 0
