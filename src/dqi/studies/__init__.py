"""The paper's studies as commands: `dqi artifacts`, `dqi stats`, `dqi show`, `dqi validate`.

Each writes its tables (CSV), its plots (PNG) and a `study.json` (the study's name, settings and a
one-line summary) into its output folder; `dqi report` finds them there.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

from dqi._util.files import write_atomic
from dqi.errors import ConfigError, DataError

__all__ = ["read_labels", "write_study_json", "split_names"]


def split_names(text: str | None) -> list[str]:
    """`"fog, darken"` -> `["fog", "darken"]`; empty or None gives []."""
    return [part.strip() for part in (text or "").split(",") if part.strip()]


def read_labels(paths: Sequence[str | Path], required: Sequence[str] = ("frame_id", "dqi")):
    """Label files of `dqi label` as one DataFrame, with a `source` column (the file's stem).

    Raises DataError naming the file when it is missing, unreadable, lacks a column of `required`
    or has non-finite DQI values.
    """
    import pandas as pd

    frames = []
    for path in map(Path, paths):
        if not path.is_file():
            raise DataError("label file not found", path)
        try:
            table = pd.read_parquet(path) if path.suffix != ".csv" else pd.read_csv(path)
        except Exception as error:  # pyarrow raises several unrelated types for a corrupt file
            raise DataError(f"cannot read label file: {type(error).__name__}: {error}", path) from None
        missing = [c for c in required if c not in table.columns]
        if missing:
            raise DataError(f"label file lacks the column(s) {', '.join(missing)} (has {', '.join(table.columns)})",
                            path)
        if "dqi" in table.columns:
            values = pd.to_numeric(table["dqi"], errors="coerce")
            bad = ~values.map(lambda v: math.isfinite(v))
            if bad.any():
                row = int(bad.to_numpy().nonzero()[0][0])
                raise DataError(f"dqi is not a finite number in row {row} (frame {table['frame_id'].iloc[row]!r}): "
                                f"{table['dqi'].iloc[row]!r}", path, row + 1)
            table["dqi"] = values.astype(float)
        table["source"] = path.stem
        frames.append(table)
    if not frames:
        raise ConfigError("no label files given")
    return pd.concat(frames, ignore_index=True)


def write_study_json(out: Path, study: str, settings: dict, summary: str = "") -> Path:
    """Write `out/study.json`: what `dqi report` shows as the study's settings and summary.

    A study's "done" marker (`dqi demo` skips a study that has it): written last, and whole.
    """
    import dqi

    data = {"study": study, "summary": summary, "dqi": dqi.__version__,
            "dqi_definition": dqi.DQI_DEFINITION_VERSION, "settings": settings}
    path = out / "study.json"
    write_atomic(path, json.dumps(data, indent=2, default=str))
    return path
