"""Property-based fuzzing of the readers: any input either parses into valid ground truth or raises DataError.

Inputs are drawn near the formats (right field counts with hostile values: NaN, inf, huge, negative,
reversed boxes, unknown classes, wrong types) and far from them (random text), so both the parsers'
happy paths and their error paths are exercised. No other exception type may escape.
"""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from dqi.datasets import open_dataset
from dqi.datasets.classmap import DONTCARE, VOCABULARY, ClassMap
from dqi.datasets.kitti import read_label_file
from dqi.errors import DataError
from dqi.types import Frame
from tests.helpers import write_image

FUZZ = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
WIDTH, HEIGHT = 64, 48

numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32),
                    st.integers(-10**6, 10**6), st.sampled_from([0, -1, 1, 63.99, 64, 48, 1e30, -1e30]))
number_text = st.one_of(numbers.map(str), st.sampled_from(["nan", "inf", "-inf", "1e400", "", "x", "0x10", "1,5"]))
kitti_types = st.sampled_from(["Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc",
                               "DontCare", "Bus", "car", "Zebra", "", "Car\t"])


def check_valid(truth, width: int, height: int) -> None:
    n = len(truth.labels)
    assert truth.xyxy.shape == (n, 4) and truth.xyxy.dtype == np.float32
    assert np.isfinite(truth.xyxy).all()
    x1, y1, x2, y2 = truth.xyxy.T
    assert (x1 <= x2).all() and (y1 <= y2).all()
    assert (x1 >= 0).all() and (y1 >= 0).all() and (x2 <= width).all() and (y2 <= height).all()
    assert set(truth.labels) <= set(VOCABULARY) | {DONTCARE}
    if truth.ignore is not None:
        assert truth.ignore.shape == (n,) and truth.ignore.dtype == bool


def mostly(valid, hostile):
    """Valid values seven times as often as hostile ones, so the happy path is reached too."""
    return st.one_of(*[valid] * 7, hostile)


# x1 y1 x2 y2 with x1 <= x2, y1 <= y2 (reaching past the image or wholly outside it at times)
xyxy = st.tuples(st.floats(-5, 60, width=32), st.floats(-5, 40, width=32), st.floats(1, 40, width=32),
                 st.floats(1, 30, width=32)).map(lambda b: [b[0], b[1], b[0] + b[2], b[1] + b[3]])


coordinate = st.floats(-5, 70, width=32)
kitti_fields = st.tuples(
    mostly(st.floats(0, 1).map(lambda v: f"{v:.2f}"), number_text),         # truncated
    mostly(st.integers(0, 3).map(str), number_text),                        # occluded
    mostly(st.floats(-3.2, 3.2).map(lambda v: f"{v:.2f}"), number_text),    # alpha
    mostly(xyxy.map(lambda b: [f"{v:.2f}" for v in b]), st.lists(number_text, min_size=4, max_size=4)),  # box
    *(mostly(st.floats(-50, 50).map(lambda v: f"{v:.2f}"), number_text) for _ in range(7)),  # 3D
).map(lambda t: [*t[:3], *t[3], *t[4:]])
kitti_lines = st.one_of(
    st.tuples(kitti_types, kitti_fields, st.one_of(st.none(), number_text)).map(
        lambda t: " ".join([t[0], *t[1]] + ([] if t[2] is None else [t[2]]))),
    st.text(max_size=80),
    *[st.tuples(kitti_types, kitti_fields).map(lambda t: " ".join([t[0], *t[1]]))] * 4,
)


@FUZZ
@given(st.lists(kitti_lines, max_size=4))
def test_kitti_label_lines(lines):
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "000000.txt"
        path.write_text("\n".join(lines), encoding="utf-8", errors="surrogatepass") if _encodable(lines) else None
        if not path.exists():
            return
        frame = Frame("000000", str(Path(folder) / "000000.png"), WIDTH, HEIGHT, "000000.png")
        try:
            truth = read_label_file(path, frame, ClassMap.default())
        except DataError:
            event("DataError")
            return
        event(f"parsed {min(len(truth.labels), 2)}+ objects")
        check_valid(truth, WIDTH, HEIGHT)


def _encodable(lines) -> bool:
    try:
        "\n".join(lines).encode("utf-8")
        return True
    except UnicodeEncodeError:
        return False


json_numbers = st.one_of(st.integers(-10**4, 10**4), st.floats(allow_nan=False, allow_infinity=False, width=32),
                         st.sampled_from([0, 64, 48, -1, 1e300]))
json_values = st.one_of(json_numbers, st.text(max_size=8), st.none(), st.booleans(), st.lists(json_numbers, max_size=5))
xywh = st.tuples(st.floats(-5, 60, width=32), st.floats(-5, 40, width=32), st.floats(1, 40, width=32),
                 st.floats(1, 30, width=32)).map(list)
boxes = mostly(xywh,
              st.one_of(st.lists(json_numbers, min_size=4, max_size=4), json_values))


def _json_load_all(spec_for, write) -> None:
    """Write one dataset with `write(root)`, open it and read every frame's ground truth."""
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        write(root)
        try:
            dataset = open_dataset(spec_for(root))
        except DataError:
            event("DataError at open")
            return
        for frame in dataset.frames:
            try:
                truth = dataset.ground_truth(frame)
            except DataError:
                event("DataError in a frame")
                continue
            event(f"parsed {min(len(truth.labels), 2)}+ objects")
            check_valid(truth, frame.width, frame.height)


coco_annotation = st.fixed_dictionaries(
    {"id": st.integers(0, 50), "image_id": mostly(st.sampled_from([1, 2]), json_values),
     "category_id": mostly(st.sampled_from([1, 3, 6, 99]), json_values), "bbox": boxes},
    optional={"iscrowd": mostly(st.sampled_from([0, 1]), json_values), "area": json_numbers})


@FUZZ
@given(st.lists(coco_annotation, max_size=4), mostly(st.just(WIDTH), st.one_of(st.sampled_from([0, -5]), json_values)))
def test_coco_annotations(annotations, width):
    def write(root):
        write_image(root / "images" / "a.png", WIDTH, HEIGHT)
        images = [{"id": 1, "file_name": "a.png", "width": WIDTH, "height": HEIGHT},
                  {"id": 2, "file_name": "a.png", "width": width, "height": HEIGHT}]
        categories = [{"id": 1, "name": "person"}, {"id": 3, "name": "car"}, {"id": 6, "name": "bus"}]
        (root / "ann.json").write_text(json.dumps({"images": images, "annotations": annotations,
                                                   "categories": categories}))
    _json_load_all(lambda root: f"coco:{root / 'ann.json'}@{root / 'images'}", write)


bdd_label = st.fixed_dictionaries(
    {"category": mostly(st.sampled_from(["car", "pedestrian", "rider", "other vehicle", "trailer", "train",
                                         "traffic light", "van", "zebra"]), json_values),
     "box2d": mostly(xyxy.map(lambda b: dict(zip(("x1", "y1", "x2", "y2"), b))),
                     st.one_of(st.fixed_dictionaries({"x1": json_numbers, "y1": json_numbers, "x2": json_numbers,
                                                      "y2": json_numbers}), json_values))},
    optional={"attributes": mostly(st.fixed_dictionaries({}, optional={"occluded": st.booleans(),
                                                                       "truncated": st.booleans(),
                                                                       "crowd": st.booleans()}), json_values),
              "id": json_values})


@FUZZ
@given(st.lists(bdd_label, max_size=4))
def test_bdd100k_labels(labels):
    def write(root):
        write_image(root / "images" / "100k" / "val" / "a.jpg", WIDTH, HEIGHT)
        path = root / "labels" / "det_20" / "det_val.json"
        path.parent.mkdir(parents=True)
        path.write_text(json.dumps([{"name": "a.jpg", "attributes": {"weather": "clear"}, "labels": labels}]))
    _json_load_all(lambda root: f"bdd100k:{root}", write)


nuscenes_record = st.fixed_dictionaries(
    {"sample_data_token": st.sampled_from(["sd1", "sd2"]), "filename": st.sampled_from(["samples/CAM_FRONT/a.jpg"]),
     "bbox_corners": mostly(xyxy, st.one_of(st.lists(json_numbers, min_size=4, max_size=4), json_values)),
     "category_name": mostly(st.sampled_from(["vehicle.car", "human.pedestrian.adult", "animal", "x.y"]),
                             json_values),
     "visibility_token": mostly(st.sampled_from(["", "1", "2", "3", "4"]), json_values)})


@FUZZ
@given(st.lists(nuscenes_record, max_size=4))
def test_nuscenes_records(records):
    def write(root):
        write_image(root / "samples" / "CAM_FRONT" / "a.jpg", WIDTH, HEIGHT)
        path = root / "v1.0-mini" / "image_annotations.json"
        path.parent.mkdir(parents=True)
        path.write_text(json.dumps(records))
    _json_load_all(lambda root: f"nuscenes:{root}", write)


def test_the_fuzzed_formats_do_parse_when_well_formed(tmp_path):
    """The generators reach the parsers' happy path too (a fuzz that only ever errors proves little)."""
    path = tmp_path / "000000.txt"
    path.write_text("Car 0.00 0 -1.58 1.00 2.00 30.00 40.00 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59\n")
    frame = Frame("000000", str(tmp_path / "000000.png"), WIDTH, HEIGHT, "000000.png")
    truth = read_label_file(path, frame, ClassMap.default())
    check_valid(truth, WIDTH, HEIGHT)
    assert truth.labels == ("car",) and not math.isnan(float(truth.truncation[0]))
