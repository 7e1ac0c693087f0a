"""The one reader of label files (`dqi label` output), for training, evaluation, the studies and the monitor.

Every check runs before a command writes anything, so bad labels give one DataError naming the file
(and the 1-based row where one is at fault), never a pandas traceback halfway through an output.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from dqi.errors import ConfigError, DataError

__all__ = ["LABEL_COLUMNS", "ID_COLUMNS", "read_labels", "target_values", "check_varies"]

#: The columns every reader needs; a command asks for more with `required`.
LABEL_COLUMNS = ("frame_id", "dqi")
#: Columns that name a frame, its file or the labelling run, not a quality of the frame: never a target to learn
#: (a KITTI `frame_id` such as "000123" parses as a number, and its "fit" is meaningless).
ID_COLUMNS = ("frame_id", "image_path", "relative_path", "source", "dataset", "settings_hash", "dqi_version")


def read_labels(paths: str | os.PathLike | Sequence[str | os.PathLike],
                required: Sequence[str] = LABEL_COLUMNS):
    """Label files as one pandas DataFrame, in file order, with a `source` column (each file's stem).

    Args:
        paths: one label file or several: Parquet from `dqi label` (a `.csv` suffix is read as CSV).
        required: columns each file must have; `frame_id` and `dqi` are always required.

    Returns:
        the rows of every file with `frame_id` as str and `dqi` as float64, a fresh 0-based index.

    Raises:
        DataError naming the file: missing, unreadable, lacking a required column, no rows, a frame id
            twice in one file, or a missing or non-finite dqi (the row is named, 1-based).
        ConfigError: no paths at all.
    """
    import numpy as np
    import pandas as pd

    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    required = list(dict.fromkeys([*LABEL_COLUMNS, *required]))
    tables = []
    for path in map(Path, paths):
        if not path.is_file():
            raise DataError("label file not found", path)
        try:
            table = pd.read_csv(path, dtype={"frame_id": str}) if path.suffix.lower() == ".csv" \
                else pd.read_parquet(path)
        except Exception as error:  # pyarrow and pandas raise several unrelated types for a corrupt file
            raise DataError(f"cannot read label file: {type(error).__name__}: {error}", path) from None
        missing = [column for column in required if column not in table.columns]
        if missing:
            present = ", ".join(map(str, table.columns)) or "none"
            raise DataError(f"label file lacks the column(s) {', '.join(missing)} (has {present}); "
                            "a label file from `dqi label` has them", path)
        if table.empty:
            raise DataError("label file has no rows", path)
        table = table.reset_index(drop=True)
        table["frame_id"] = table["frame_id"].astype(str)
        duplicated = table["frame_id"].duplicated().to_numpy()
        if duplicated.any():
            row = int(np.flatnonzero(duplicated)[0])
            raise DataError(f"frame_id {table['frame_id'][row]!r} appears more than once", path, row + 1)
        dqi = pd.to_numeric(table["dqi"], errors="coerce").to_numpy(np.float64)
        bad = ~np.isfinite(dqi)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise DataError(f"{int(bad.sum())} row(s) have a missing or non-finite dqi, the first row {row + 1} "
                            f"(frame {table['frame_id'][row]!r}): {table['dqi'][row]!r}", path, row + 1)
        table["dqi"] = dqi
        table["source"] = path.stem
        tables.append(table)
    if not tables:
        raise ConfigError("no label files given")
    return tables[0] if len(tables) == 1 else pd.concat(tables, ignore_index=True)



def target_values(table, column: str, where: str | os.PathLike = ""):
    """(N,) float64 of a numeric label column used as a learning target (`dqi`, `f1`, `object_term`, ...).

    Raises:
        DataError: no such column, a column that names the frames (`ID_COLUMNS`), or a frame whose value is
            missing or not finite (named): a predictor cannot learn a target some frames lack (`dqi label
            --mode all` leaves `f1` empty, say).
    """
    import numpy as np
    import pandas as pd

    if column in ID_COLUMNS:
        raise DataError(f"{column} names the frames, it is no quantity of them to learn: choose a label column such "
                        "as dqi, f1, recall, object_term", where)
    if column not in table.columns:
        numeric = [c for c in table.columns if pd.api.types.is_numeric_dtype(table[c]) and c != "frame_id"]
        raise DataError(f"the label file has no column {column!r} to learn; numeric columns: "
                        f"{', '.join(map(str, numeric))}", where)
    values = pd.to_numeric(table[column], errors="coerce").to_numpy(np.float64)
    bad = ~np.isfinite(values)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise DataError(f"{int(bad.sum())} frames have no finite {column}, the first {table['frame_id'].iloc[first]!r}",
                        where)
    return values


def check_varies(values, column: str, where: str | os.PathLike = "", what: str = "train frames") -> None:
    """DataError when `values` (a learning target on the frames a model is fitted to) are all the same: the fit
    would be that constant, and every score of it (R2 = 1.0 on a constant validation set) meaningless."""
    import numpy as np

    values = np.asarray(values, np.float64)
    if len(values) and np.all(values == values[0]):
        raise DataError(f"{column} is {values[0]:g} on all {len(values)} {what}: a model of a constant learns "
                        "nothing; choose a target that varies", where)
