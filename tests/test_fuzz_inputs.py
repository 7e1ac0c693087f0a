"""A bounded fuzzing pass over the inputs users write by hand (issue 40, item 5): `dqi operating-points`' predictions
CSV, label file and `--bad` condition, YAML configs (a train config, a class map) and Darknet cfgs.

Every input is either accepted or refused with one dqi error (`ConfigError` or `DataError`: `dqi.errors.DQIError`),
never another exception. Inputs are drawn near the formats (the right columns, keys and sections with hostile
values: NaN, inf, huge, negative, wrong types, duplicates, deep nesting) and far from them (random text), so the
happy paths are reached too. Examples are few (`FUZZ`) and the inputs tiny: the file runs in well under a minute.
The readers' own fuzzing (KITTI, COCO, BDD100K, nuScenes entries) is tests/datasets/test_fuzz.py.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st

from dqi.cli import main
from dqi.datasets.classmap import SOURCES, VOCABULARY, ClassMap
from dqi.errors import DQIError
from dqi.training.config import TrainConfig

FUZZ = settings(max_examples=40, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
N = 8  # frames of the label file

numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**12, 10**12),
                    st.sampled_from([0, -1, 1, 0.5, 1e308, -1e308]))
cells = st.one_of(numbers.map(str), st.sampled_from(["", "nan", "inf", "-inf", "x", "1e400", "0x10", "1,5", '"', "\\",
                                                     "000003", "3", "\u00e9", "\x00"]), st.text(max_size=6))


def mostly(valid, hostile):
    """Valid values seven times as often as hostile ones, so the happy path is reached too."""
    return st.one_of(*[valid] * 7, hostile)


def _lines(rows: list[list[str]]) -> str:
    return "".join(",".join(row) + "\n" for row in rows)


@pytest.fixture(scope="module")
def labels(tmp_path_factory) -> Path:
    """A label file in `dqi label`'s columns: 8 frames, f1 from 0.05 to 0.95."""
    root = tmp_path_factory.mktemp("labels")
    frames = [f"{i:06d}" for i in range(N)]
    table = pd.DataFrame({"frame_id": frames, "image_path": [str(root / f"{f}.png") for f in frames],
                          "dqi": np.linspace(20, 80, N), "f1": np.linspace(0.05, 0.95, N), "dqi_version": "1"})
    table.to_parquet(root / "labels.parquet")
    return root / "labels.parquet"


def _run(argv: list[str]) -> tuple[int, str]:
    """`dqi ARGV` in this process: (status, stderr); any exception but a dqi error escapes and fails the test."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        status = main(argv)
    return status, err.getvalue()


def _accepted_or_one_error(command: str, status: int, err: str) -> None:
    assert "Traceback" not in err
    assert status in (0, 2), err
    if status == 2:
        assert err.strip().splitlines()[-1].startswith(f"dqi {command}: error: "), err
    event("accepted" if status == 0 else "refused")


# -- operating-points --------------------------------------------------------------------------------------------
VALID_HEADERS = [["source", "frame", "timestamp", "dqi"], ["frame_id", "pred"], ["frame_id", "f1", "pred"]]


def _corrupted(draw, rows: list[list[str]]) -> str:
    """`rows` as CSV text after up to three edits: a cell made hostile, a row cut short or doubled."""
    for _ in range(draw(st.integers(0, 3)) if len(rows) > 1 else 0):
        index = draw(st.integers(1, len(rows) - 1))
        edit = draw(st.sampled_from(["cell", "cell", "short", "twice"]))
        if edit == "cell" and rows[index]:
            rows[index][draw(st.integers(0, len(rows[index]) - 1))] = draw(cells)
        elif edit == "short":
            rows[index] = rows[index][:-1]
        else:
            rows.append(list(rows[index]))
    return _lines(rows)


def _prediction_rows(draw, labels_dir: str) -> str:
    header = draw(mostly(st.sampled_from(VALID_HEADERS), st.sampled_from([["frame_id", "dqi"], ["a", "b"], [],
                                                                           ["source", "frame", "timestamp", "f1"],
                                                                           ["frame_id", "pred", "source"]])))
    values = {"frame_id": lambda i: f"{i:06d}", "source": lambda i: f"{labels_dir}/{i:06d}.png",
              "frame": lambda i: "0", "timestamp": lambda i: ""}
    rows = [header] + [[values.get(column, lambda i: f"{draw(st.floats(0, 100)):.3f}")(i) for column in header]
                       for i in draw(st.permutations(range(N)))[:draw(st.integers(0, N))]]
    return _corrupted(draw, rows)


@st.composite
def predictions_files(draw, labels_dir: str = "LABELS") -> str:
    """A predictions CSV: `dqi predict`'s or `dqi eval --predictions`' columns with fuzzed cells, or any text."""
    return draw(st.text(max_size=80)) if draw(st.integers(0, 7)) == 0 else _prediction_rows(draw, labels_dir)


@FUZZ
@given(text=predictions_files(), bad=st.one_of(st.sampled_from(["f1<0.5", "f1 <= 0.3", "dqi>50", "f1<0", "f1<<",
                                                                "nope<1", "image_path<1", "f1<1e999", "f1<nan"]),
                                               st.text(max_size=10)),
       far=st.sampled_from(["0.05", "0", "1", "-0.1", "2", "nan", "x"]))
@example(text="source,frame,timestamp,dqi\n", bad="f1<0.5", far="0.05")  # issue 40, row 9: a header only
def test_operating_points_takes_any_predictions_csv_or_says_why_not(labels, text, bad, far):
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        text = text.replace("LABELS", str(labels.parent))
        (folder / "p.csv").write_text(text, encoding="utf-8", errors="surrogatepass")
        status, err = _run(["operating-points", "--labels", str(labels), "--predictions", str(folder / "p.csv"),
                            "--bad", bad, "--target-far", far, "--out", str(folder / "op"), "--resamples", "0"])
        _accepted_or_one_error("operating-points", status, err)
        assert (folder / "op" / "operating_point.json").is_file() == (status == 0)


@st.composite
def label_files(draw) -> str:
    """A label CSV (the reader takes `.csv` as CSV): the columns `dqi label` writes, cells fuzzed, or any text."""
    if draw(st.integers(0, 7)) == 0:
        return draw(st.text(max_size=60))
    columns = ["frame_id", "image_path", "dqi", "f1"]
    columns = draw(mostly(st.just(columns), st.permutations(columns).map(lambda c: c[:-1])))
    rows = [columns] + [[f"{i:06d}" if c == "frame_id" else f"/x/{i:06d}.png" if c == "image_path" else
                         f"{draw(st.floats(0, 1)):.3f}" for c in columns] for i in range(draw(st.integers(0, N)))]
    return _corrupted(draw, rows)


@FUZZ
@given(text=label_files())
def test_operating_points_takes_any_label_file_or_says_why_not(text):
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        (folder / "l.csv").write_text(text, encoding="utf-8", errors="surrogatepass")
        (folder / "p.csv").write_text("frame_id,pred\n" + "".join(f"{i:06d},{i / N}\n" for i in range(N)))
        status, err = _run(["operating-points", "--labels", str(folder / "l.csv"), "--predictions",
                            str(folder / "p.csv"), "--bad", "f1<0.5", "--out", str(folder / "op")])
        _accepted_or_one_error("operating-points", status, err)


# -- YAML: the train config and the class map --------------------------------------------------------------------
FIELDS = [name for name in TrainConfig.__dataclass_fields__]
yaml_scalars = st.one_of(numbers.map(str), st.sampled_from(["true", "false", "null", "~", "''", "'3'", "[]", "{}",
                                                            "[1, 2]", "{a: 1}", "!!binary aGk=", "2001-12-14",
                                                            "!!python/name:os.system", "*anchor", ".inf", "0o17"]),
                         st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=8).map(json.dumps))
HOSTILE_YAML = ["[" * 3000, "a: " + "{b: " * 3000, "a: &x [1]\nb: *x\n",
                "a: &a [x, x]\nb: &b [*a, *a]\nc: &c [*b, *b]\nd: [*c, *c, *c]\n", "\t- x", "key: [unclosed", "- - -",
                "? [a, b]\n: 1\n", "%YAML 9.9\n---\na: 1\n"]


def _default(name: str):
    field = TrainConfig.__dataclass_fields__[name]
    value = field.default if field.default is not dataclasses.MISSING else field.default_factory()
    return list(value) if isinstance(value, tuple) else value


@st.composite
def train_configs(draw) -> str:
    """A train config: its fields at their defaults (the labels and out set) with a few hostile values, unknown
    keys and duplicates at times, or hostile YAML, or any text."""
    choice = draw(st.integers(0, 9))
    if choice == 0:
        return draw(st.sampled_from(HOSTILE_YAML))
    if choice == 1:
        return draw(st.text(max_size=40))
    values = {"labels": "l.parquet", "out": "r"}
    values.update({name: _default(name) for name in draw(st.lists(st.sampled_from(FIELDS), max_size=6))
                   if name not in ("labels", "out")})
    lines = [f"{key}: {json.dumps(value)}" for key, value in values.items()]
    for _ in range(draw(st.integers(0, 2))):
        key = draw(st.one_of(*[st.sampled_from(FIELDS + ["overrides"])] * 4, st.text(max_size=5).map(json.dumps)))
        lines.append(f"{key}: {draw(yaml_scalars)}")
    return "\n".join(lines) + "\n"


@FUZZ
@given(text=train_configs())
@example(text="epochs: 1\nepochs: 2\n")  # issue 40, row 12: a key given twice
@example(text="[" * 3000)  # nested deeper than PyYAML's recursion: a RecursionError before dqi._util.config caught it
def test_a_train_config_is_read_or_refused_with_one_error(text):
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "train.yaml"
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
        try:
            config = TrainConfig.from_yaml(path)
            config.model_overrides()
            event("accepted")
        except DQIError:
            event("refused")


@st.composite
def class_maps(draw) -> str:
    """A class map: sources mapping names to vocabulary names (or null, or anything), `base:`, or hostile YAML."""
    names = st.one_of(st.sampled_from(["Car", "Tram", "person", "rider", "", "123", "null"]), st.text(max_size=5))
    targets = st.one_of(st.sampled_from([*VOCABULARY, "null", "zebra", "CAR", "1", "[car]", "{a: b}"]), yaml_scalars)
    lines = []
    for source in draw(st.lists(st.one_of(st.sampled_from(SOURCES), st.sampled_from(["base", "kiti", "1"])),
                                max_size=3)):
        if source == "base":
            lines.append(f"base: {draw(st.sampled_from(['default', 'empty', 'none', '[]']))}")
            continue
        lines.append(f"{source}:")
        lines += [f"  {json.dumps(draw(names))}: {draw(targets)}" for _ in range(draw(st.integers(0, 3)))]
    return draw(st.one_of(st.just("\n".join(lines) + "\n"), st.sampled_from(HOSTILE_YAML), st.text(max_size=40)))


@FUZZ
@given(text=class_maps())
def test_a_class_map_is_read_or_refused_with_one_error(text):
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "map.yaml"
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
        try:
            class_map = ClassMap.from_yaml(path)
            assert all(class_map.map(source, "car") in (*VOCABULARY, None) for source in SOURCES)
            event("accepted")
        except DQIError:
            event("refused")


# -- Darknet cfgs ------------------------------------------------------------------------------------------------
# A cfg of small, valid layers (built in milliseconds when accepted), then a few options set to hostile values:
# past the limits (dqi.detectors.darknet_cfg.LIMITS), zero, negative, not a number, a layer that is not there.
VALID = {
    "net": {"width": st.sampled_from(["16", "32"]), "height": st.sampled_from(["16", "32"]), "channels": st.just("3")},
    "convolutional": {"filters": st.sampled_from(["4", "8", "18"]), "size": st.sampled_from(["1", "3"]),
                      "stride": st.sampled_from(["1", "2"]), "pad": st.just("1"),
                      "batch_normalize": st.sampled_from(["0", "1"]),
                      "activation": st.sampled_from(["leaky", "linear"])},
    "maxpool": {"size": st.just("2"), "stride": st.sampled_from(["1", "2"])},
    "upsample": {"stride": st.just("2")},
    "route": {"layers": st.sampled_from(["-1", "-2", "-1,-2"])},
    "shortcut": {"from": st.sampled_from(["-1", "-2"]), "activation": st.just("linear")},
    "yolo": {"classes": st.just("1"), "anchors": st.just("10,14,23,27,37,58"), "mask": st.just("0,1,2"),
             "num": st.just("3")},
}
HOSTILE = {"width": "6400000", "height": "8193", "channels": "65", "filters": "2000000000", "size": "100000",
           "stride": "65", "padding": "64", "groups": "16385", "classes": "100001", "num": "1001", "layers": "-100",
           "from": "9", "mask": "7", "anchors": "nan,1", "activation": "bogus", "group_id": "5", "scale_x_y": "nan"}
hostile_values = st.one_of(st.sampled_from(["0", "-1", "", "x", "1.5", "1e400", "16384", "8192", "63", "64"]),
                           st.integers(-10**12, 10**12).map(str))


@st.composite
def darknet_cfgs(draw) -> str:
    """[net], up to five small layers and a 1x1 convolution into [yolo], with up to two options made hostile."""
    if draw(st.integers(0, 9)) == 0:
        return draw(st.text(max_size=60))
    kinds = ["net", *draw(st.lists(st.sampled_from(["convolutional", "maxpool", "upsample", "route", "shortcut"]),
                                   max_size=5)), "convolutional", "yolo"]
    sections = [(kind, {key: draw(value) for key, value in VALID[kind].items()}) for kind in kinds]
    sections[-2][1].update(filters="18", size="1")  # (classes + 5) * 3 channels into the head
    for _ in range(draw(st.integers(0, 2))):
        kind, options = sections[draw(st.integers(0, len(sections) - 1))]
        key = draw(st.sampled_from(sorted(set(VALID[kind]) | {"padding", "groups", "group_id", "scale_x_y"})))
        options[key] = draw(st.one_of(st.just(HOSTILE.get(key, "-1")), hostile_values))
    return "".join(f"[{kind}]\n" + "".join(f"{key}={value}\n" for key, value in options.items())
                   for kind, options in sections)


@FUZZ
@given(text=darknet_cfgs())
@example(text="[net]\nwidth=6400000\nheight=16\n[convolutional]\nfilters=18\n[yolo]\n")  # issue 40, row 5
@example(text="[net]\nwidth=16\nheight=16\n[convolutional]\nfilters=18\nsize=3\npad=1\n[yolo]\nclasses=1\n"
              "anchors=10,14,23,27,37,58\nmask=0,1,2\n")  # a cfg that is accepted
def test_a_darknet_cfg_is_built_or_refused_with_one_error(text):
    from dqi.detectors.darknet_cfg import parse_cfg
    from dqi.detectors.darknet_model import DarknetModel

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "net.cfg"
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
        try:
            model = DarknetModel(parse_cfg(path))
            assert sum(p.numel() for p in model.parameters()) < 50_000_000
            event("accepted")
        except DQIError:
            event("refused")
