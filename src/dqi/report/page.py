"""The building blocks of the report's page: sections, tables, embedded figures, paths relative to the report."""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["FIGURE_GUIDE", "Section", "figure_guide", "image_html", "relative_paths", "shown_path", "table_html"]

_MAX_TABLE_ROWS = 60

# What good looks like in each figure, by file name (fnmatch patterns, first match wins), then by the kind of the
# study whose folder holds it (study.json's "study").
_ARTIFACTS = ("Good: the DQI falls steadily as each artifact strengthens, in step with the detector's mAP (green) "
              "where it is drawn; a flat line is an artifact DQI does not see.")
_HISTOGRAM = "Groups a detector finds harder should sit lower; heavy overlap means DQI does not tell them apart."
_ROC = ("Good: the curve hugs the top-left corner (failing frames caught at few false alarms); the diagonal is a "
        "coin toss.")
_SCATTER = ("Good: a rising cloud (high SRCC): frames with a higher DQI are detected better; a flat cloud means DQI "
            "says nothing about the detector's accuracy.")
FIGURE_GUIDE = (
    ("curves_*.png", "Good: the validation loss falls and levels off while the validation SRCC rises to a plateau; "
                     "a validation loss that climbs while the training loss still falls is overfitting."),
    ("monitor_*.png", "Good: the smoothed score stays above the threshold (orange) on clear stretches and falls "
                      "under it, alarmed (red), where the detector fails; alarms on clear stretches are false alarms."),
    ("roc.png", _ROC + " The dot is the suggested threshold."),
    ("roc_compare.png", "Each predictor's ROC on the same frames: the higher curve flags failing frames better; "
                        "the diagonal is chance."),
    ("*trend*.png", _ARTIFACTS),
    ("hist*.png", _HISTOGRAM),
    ("means_*.png", "Good: the harder conditions (night, rain, ...) have the lower mean DQI; bars are one std."),
    ("scatter_*.png", _SCATTER),
)
_STUDY_GUIDE = {"artifacts": _ARTIFACTS, "stats": _HISTOGRAM, "operating-points": _ROC, "self-assessment": _ROC,
                "validate": _SCATTER,
                "show": "Frames with their boxes and saliency map: a frame the detector struggles on should carry "
                        "a lower DQI."}


def figure_guide(name: str, study: str | None = None) -> str:
    """What good looks like in the figure named `name` of a `study` folder ("" when the report does not know it)."""
    import fnmatch

    for pattern, text in FIGURE_GUIDE:
        if fnmatch.fnmatch(name, pattern):
            return text
    return _STUDY_GUIDE.get(study or "", "")


@dataclass
class Section:
    title: str
    html: list[str] = field(default_factory=list)


def _escape(value) -> str:
    return html.escape(str(value), quote=True)


def _format(value) -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return "NaN"
        return f"{value:.4g}" if abs(value) >= 1e-3 or value == 0 else f"{value:.2e}"
    return str(value)


def table_html(header: list[str], rows: Iterable[list]) -> str:
    """An HTML table; numbers right-aligned and rounded to 4 significant digits."""
    rows = list(rows)
    cells = ["<table><thead><tr>"]
    cells += [f"<th class='text'>{_escape(h)}</th>" if i == 0 else f"<th>{_escape(h)}</th>"
              for i, h in enumerate(header)]
    cells.append("</tr></thead><tbody>")
    for row in rows[:_MAX_TABLE_ROWS]:
        cells.append("<tr>")
        for value in row:
            numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
            cells.append(f"<td>{_escape(_format(value))}</td>" if numeric
                         else f"<td class='text'>{_escape(value)}</td>")
        cells.append("</tr>")
    cells.append("</tbody></table>")
    if len(rows) > _MAX_TABLE_ROWS:
        cells.append(f"<p class='note'>first {_MAX_TABLE_ROWS} of {len(rows)} rows</p>")
    return "".join(cells)


def image_html(path: Path, caption: str = "", guide: str | None = None) -> str:
    """A PNG embedded as base64 data, with a caption and what good looks like in it (None: `figure_guide`)."""
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    alt = _escape(caption or path.name)
    guide = figure_guide(path.name) if guide is None else guide
    text = _escape(caption) + (f"<br>{_escape(guide)}" if guide else "")
    text = f"<figcaption>{text}</figcaption>" if text else ""
    return f"<figure><img alt='{alt}' src='data:image/png;base64,{data}'>{text}</figure>"


def shown_path(path: Path, base: Path | None) -> str:
    """`path` as the report writes it: relative to the report's folder `base` (POSIX slashes), as given without."""
    import os

    if base is None:
        return str(path)
    return Path(os.path.relpath(Path(path).resolve(), Path(base).resolve())).as_posix()


def relative_paths(value, base: Path | None):
    """`value` (a config or record: dicts, lists, strings) with every absolute path in it relative to `base`: a
    string that is an absolute path, or a dataset spec `kind:/abs/path`, becomes `../runs/x`, `kitti:../world`."""
    import re

    if base is None:
        return value
    if isinstance(value, dict):
        return {key: relative_paths(item, base) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(relative_paths(item, base) for item in value)
    if isinstance(value, str):
        match = re.fullmatch(r"([a-z0-9_]+:)?(/.*)", value)
        if match and "\n" not in value:
            return (match.group(1) or "") + shown_path(Path(match.group(2)), base)
    return value
