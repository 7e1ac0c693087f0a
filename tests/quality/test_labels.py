"""The one reader of label files, and the commands that read them refusing bad ones before any output."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest

from dqi.cli import main
from dqi.errors import ConfigError, DataError
from dqi.quality.labels import read_labels


def _labels(n: int = 4, **columns) -> pd.DataFrame:
    table = pd.DataFrame({"frame_id": [f"{i:06d}" for i in range(n)], "image_path": [f"/x/{i}.png" for i in range(n)],
                          "dqi": np.linspace(10.0, 40.0, n), "n_gt": [1] * n})
    for metric in ("f1", "recall", "precision", "ap50"):
        table[metric] = np.linspace(0.2, 0.9, n)
    for name, values in columns.items():
        table[name] = values
    return table


def test_one_file_and_several(tmp_path):
    _labels().to_parquet(tmp_path / "a.parquet")
    _labels(3).assign(dqi=[1, 2, 3]).to_parquet(tmp_path / "b.parquet")  # integer dqi, same frame ids
    one = read_labels(tmp_path / "a.parquet")
    assert one["frame_id"].tolist() == ["000000", "000001", "000002", "000003"]
    assert one["dqi"].dtype == np.float64 and set(one["source"]) == {"a"}
    both = read_labels([tmp_path / "a.parquet", tmp_path / "b.parquet"])
    assert both["source"].tolist() == ["a"] * 4 + ["b"] * 3 and both.index.tolist() == list(range(7))
    assert both["dqi"].tolist()[4:] == [1.0, 2.0, 3.0]


def test_csv_keeps_frame_ids_as_written(tmp_path):
    _labels().to_csv(tmp_path / "labels.csv", index=False)
    assert read_labels(tmp_path / "labels.csv")["frame_id"].tolist()[:2] == ["000000", "000001"]


@pytest.mark.parametrize("table, fragment", [
    (_labels().drop(columns="dqi"), "lacks the column(s) dqi (has frame_id, image_path, n_gt, f1, recall"),
    (_labels().iloc[:0], "label file has no rows"),
    (_labels(frame_id=["a", "b", "a", "c"]), ":3: frame_id 'a' appears more than once"),
    (_labels(dqi=[1.0, np.inf, np.nan, 2.0]), ":2: 2 row(s) have a missing or non-finite dqi, the first row 2"),
    (_labels(dqi=["1", "2", "x", "4"]), ":3: 1 row(s) have a missing or non-finite dqi, the first row 3 "
                                        "(frame '000002'): 'x'"),
])
def test_bad_tables_raise_naming_the_file_and_row(tmp_path, table, fragment):
    path = tmp_path / "bad.parquet"
    table.to_parquet(path)
    with pytest.raises(DataError, match="^" + re.escape(str(path))) as caught:
        read_labels(path)
    assert fragment in str(caught.value)


def test_missing_unreadable_and_required_columns(tmp_path):
    with pytest.raises(DataError, match="missing.parquet: label file not found"):
        read_labels(tmp_path / "missing.parquet")
    (tmp_path / "corrupt.parquet").write_bytes(b"PAR1 not really")
    with pytest.raises(DataError, match="corrupt.parquet: cannot read label file"):
        read_labels(tmp_path / "corrupt.parquet")
    _labels().to_parquet(tmp_path / "a.parquet")
    with pytest.raises(DataError, match=r"lacks the column\(s\) weather"):
        read_labels(tmp_path / "a.parquet", required=("image_path", "weather"))
    with pytest.raises(ConfigError, match="no label files"):
        read_labels([])


@pytest.mark.parametrize("argv", [
    ["stats", "--labels", "{labels}", "--out", "{out}"],
    ["validate", "--labels", "{labels}", "--out", "{out}"],
    ["show", "--labels", "{labels}", "--out", "{out}"],
    ["operating-points", "--labels", "{labels}", "--predictions", "{labels}", "--bad", "f1<0.5", "--out", "{out}"],
    ["train", "--labels", "{labels}", "--out", "{out}"],
])
def test_commands_refuse_a_label_file_of_no_rows_before_any_output(tmp_path, capsys, argv):
    labels = tmp_path / "empty.parquet"
    _labels().iloc[:0].to_parquet(labels)
    out = tmp_path / "out"
    assert main([part.format(labels=labels, out=out) for part in argv]) == 2
    err = capsys.readouterr().err
    assert f"{labels}: label file has no rows" in err and "Traceback" not in err
    assert not out.exists()
