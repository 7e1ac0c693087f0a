"""nuScenes 2D export and nuImages readers on small files written from the devkit's formats."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dqi.datasets import open_dataset
from dqi.datasets.nuscenes import scene_conditions
from dqi.errors import ConfigError, DataError
from tests.helpers import write_image

FRONT = "samples/CAM_FRONT/n015-2018-07-24-11-22-45+0800__CAM_FRONT__1532402927612460.jpg"
BACK = "samples/CAM_BACK/n015-2018-07-24-11-22-45+0800__CAM_BACK__1532402927637525.jpg"


def export_record(token, filename, corners, category, visibility):
    """One record as export_2d_annotations_as_json.py writes it."""
    return {"attribute_tokens": [], "bbox_corners": corners, "category_name": category, "filename": filename,
            "instance_token": "i" + token, "next": "", "num_lidar_pts": 3, "num_radar_pts": 0, "prev": "",
            "sample_annotation_token": "a" + token, "sample_data_token": token, "visibility_token": visibility}


RECORDS = [
    export_record("sd1", FRONT, [100.25, 200.5, 300.0, 400.75], "vehicle.car", "4"),
    export_record("sd1", FRONT, [0.0, 10.0, 1600.0, 900.0], "human.pedestrian.adult", "1"),
    export_record("sd1", FRONT, [5.0, 6.0, 7.0, 8.0], "movable_object.barrier", "2"),
    export_record("sd0", BACK, [1.0, 2.0, 3.0, 4.0], "vehicle.bus.rigid", ""),
]


# the nuScenes tables the export was made from: sd1 (CAM_FRONT) is in a rainy night scene, sd0 (CAM_BACK)
# in a day scene; the sweeps sw1, sw2 and the samples and scene of another log are not exported
SCENES = [
    {"token": "sc-day", "name": "scene-0553", "log_token": "l1", "nbr_samples": 1, "first_sample_token": "s0",
     "last_sample_token": "s0", "description": "Wait at intersection, bicycle, large truck, peds crossing crosswalk"},
    {"token": "sc-night", "name": "scene-1077", "log_token": "l2", "nbr_samples": 2, "first_sample_token": "s1",
     "last_sample_token": "s2", "description": "Night, rain, pedestrians, parked cars"},
    {"token": "sc-other", "name": "scene-0061", "log_token": "l3", "nbr_samples": 1, "first_sample_token": "s9",
     "last_sample_token": "s9", "description": "Rain, peds, parked truck"},
]
SAMPLES = [
    {"token": "s0", "timestamp": 1532402927647951, "prev": "", "next": "", "scene_token": "sc-day"},
    {"token": "s1", "timestamp": 1532402927647952, "prev": "", "next": "s2", "scene_token": "sc-night"},
    {"token": "s2", "timestamp": 1532402928147847, "prev": "s1", "next": "", "scene_token": "sc-night"},
    {"token": "s9", "timestamp": 1532402929147847, "prev": "", "next": "", "scene_token": "sc-other"},
]


def sample_data_record(token, sample, filename, key_frame=True):
    return {"token": token, "sample_token": sample, "ego_pose_token": "e" + token, "calibrated_sensor_token": "c",
            "timestamp": 1532402927612460, "fileformat": "jpg", "is_key_frame": key_frame, "height": 900,
            "width": 1600, "filename": filename, "prev": "", "next": ""}


SAMPLE_DATA = [
    sample_data_record("sw1", "s1", "sweeps/CAM_FRONT/a.jpg", key_frame=False),
    sample_data_record("sd1", "s1", FRONT),
    sample_data_record("sd0", "s0", BACK),
    sample_data_record("sw2", "s9", "sweeps/CAM_BACK/b.jpg", key_frame=False),
]


def make_nuscenes(dataroot, records=RECORDS, tables=None):
    """DATAROOT/v1.0-mini/image_annotations.json and, unless tables is False, the tables it came from.

    tables: None for SCENES, SAMPLES and SAMPLE_DATA, or {table name: records} replacing some of them
    (records None leaves that table out).
    """
    write_image(dataroot / FRONT, 1600, 900)
    write_image(dataroot / BACK, 1600, 900)
    path = dataroot / "v1.0-mini" / "image_annotations.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(records, indent=4, sort_keys=True))
    if tables is not False:
        contents = {"scene": SCENES, "sample": SAMPLES, "sample_data": SAMPLE_DATA, **(tables or {})}
        for name, content in contents.items():
            if content is not None:
                (path.parent / f"{name}.json").write_text(json.dumps(content, indent=0))
    return path


def test_nuscenes_export(tmp_path):
    path = make_nuscenes(tmp_path / "nus", tables=False)
    for spec in (tmp_path / "nus", path, f"{path}@{tmp_path / 'nus'}"):
        dataset = open_dataset(f"nuscenes:{spec}")
        assert [frame.frame_id for frame in dataset.frames] == ["sd0", "sd1"]
    assert dataset.name == "nuscenes" and dataset.attribute_names == ("camera",)
    assert dict(dataset.frame("sd1").attributes) == {"camera": "CAM_FRONT"}  # no tables: no conditions
    assert dataset.root == (tmp_path / "nus").resolve()
    frame = dataset.frame("sd1")
    assert (frame.width, frame.height, frame.relative_path) == (1600, 900, FRONT)
    assert frame.attributes["camera"] == "CAM_FRONT"
    gt = dataset.ground_truth(frame)
    assert gt.labels == ("car", "pedestrian")
    np.testing.assert_array_equal(gt.xyxy, np.array([[100.25, 200.5, 300, 400.75], [0, 10, 1600, 900]], np.float32))
    np.testing.assert_array_equal(gt.occlusion, np.array([0, 3], np.float32))
    assert np.isnan(gt.truncation).all() and not gt.ignore.any()
    back = dataset.ground_truth("sd0")
    assert back.labels == ("bus",) and np.isnan(back.occlusion[0])


@pytest.mark.parametrize("change, message", [
    ({"bbox_corners": [10.0, 2.0, 3.0, 4.0]}, "entry 1: box has x2 < x1"),
    ({"bbox_corners": [1700.0, 2.0, 1800.0, 4.0]}, "entry 1: box .* wholly outside"),
    ({"bbox_corners": [1.0, 2.0, 3.0]}, "entry 1: bbox_corners must be"),
    ({"bbox_corners": [1.0, None, 3.0, 4.0]}, "entry 1: bbox_corners value is not a number"),
    ({"visibility_token": "7"}, "entry 1: visibility_token must be 1-4"),
])
def test_nuscenes_malformed_boxes(tmp_path, change, message):
    path = make_nuscenes(tmp_path / "nus", [RECORDS[0], {**RECORDS[1], **change}])
    dataset = open_dataset(f"nuscenes:{tmp_path / 'nus'}")
    with pytest.raises(DataError, match=message) as info:
        dataset.ground_truth("sd1")
    assert info.value.path == str(path)


def test_nuscenes_malformed_files(tmp_path):
    make_nuscenes(tmp_path / "nus", [RECORDS[0], {**RECORDS[1], "filename": BACK}])
    with pytest.raises(DataError, match="sd1 has two filenames"):
        open_dataset(f"nuscenes:{tmp_path / 'nus'}")
    make_nuscenes(tmp_path / "nus", [{k: v for k, v in RECORDS[0].items() if k != "filename"}])
    with pytest.raises(DataError, match="entry 0 has no 'filename'"):
        open_dataset(f"nuscenes:{tmp_path / 'nus'}")
    with pytest.raises(ConfigError, match="no v1.0-\\*/image_annotations.json"):
        open_dataset(f"nuscenes:{tmp_path}")


def test_nuscenes_conditions(tmp_path):
    path = make_nuscenes(tmp_path / "nus")
    for spec in (tmp_path / "nus", path, f"{path}@{tmp_path / 'nus'}"):
        dataset = open_dataset(f"nuscenes:{spec}")
        assert dataset.attribute_names == ("camera", "timeofday", "weather")
        assert dict(dataset.frame("sd1").attributes) == {"camera": "CAM_FRONT", "timeofday": "night",
                                                         "weather": "rainy"}
        assert dict(dataset.frame("sd0").attributes) == {"camera": "CAM_BACK", "timeofday": "daytime",
                                                         "weather": "undefined"}
    # the export moved next to its version folder: the one DATAROOT/v1.0-*/scene.json is found
    path.rename(tmp_path / "nus" / "image_annotations.json")
    dataset = open_dataset(f"nuscenes:{tmp_path / 'nus'}")
    assert dataset.frame("sd1").attributes["timeofday"] == "night"
    (tmp_path / "nus" / "v1.0-trainval").mkdir()
    (tmp_path / "nus" / "v1.0-trainval" / "scene.json").write_text("[]")
    with pytest.raises(ConfigError, match="several versions"):
        open_dataset(f"nuscenes:{tmp_path / 'nus'}")


# BDD100K's frame attribute values (its label format documentation)
BDD100K_VALUES = {"timeofday": {"daytime", "night", "dawn/dusk", "undefined"},
                  "weather": {"rainy", "snowy", "clear", "overcast", "partly cloudy", "foggy", "undefined"}}


def test_nuscenes_conditions_pool_with_bdd100k(tmp_path):
    """Attribute names and values are BDD100K's: `dqi label` writes them as attr_ columns, `dqi stats` pools them."""
    import pandas as pd

    from dqi.quality.labeling import label_dataset
    from dqi.studies.stats import run_stats
    from dqi.types import Boxes
    from tests.datasets.test_bdd100k import make_bdd

    nuscenes = open_dataset(f"nuscenes:{make_nuscenes(tmp_path / 'nus')}")
    bdd = open_dataset(f"bdd100k:{make_bdd(tmp_path / 'bdd')}")
    assert set(nuscenes.attribute_names) & set(bdd.attribute_names) == {"timeofday", "weather"}
    for frame in (*nuscenes.frames, *bdd.frames):
        for name, values in BDD100K_VALUES.items():
            assert frame.attributes[name] in values, (frame.frame_id, name)
    for _, timeofday, weather in DESCRIPTIONS:
        assert timeofday in BDD100K_VALUES["timeofday"] and weather in BDD100K_VALUES["weather"]
    paths = []
    for dataset in (nuscenes, bdd):
        paths.append(tmp_path / f"{dataset.name}.parquet")
        label_dataset(dataset, {frame.frame_id: Boxes.empty() for frame in dataset.frames}, paths[-1], mode="all",
                      workers=1, progress=False)
    table = pd.read_parquet(paths[0]).set_index("frame_id")
    assert table.loc["sd1", "attr_timeofday"] == "night" and table.loc["sd1", "attr_weather"] == "rainy"
    assert table.loc["sd0", "attr_timeofday"] == "daytime" and table.loc["sd0", "attr_weather"] == "undefined"
    summary = pd.read_csv(run_stats(paths, tmp_path / "stats", by=["timeofday", "weather"]))
    groups = {(row.grouping, row.group): row.n for row in summary.itertuples()}
    # one nuScenes and one BDD100K frame in each of night, daytime and rainy
    assert groups[("attr_timeofday", "night")] == groups[("attr_timeofday", "daytime")] == 2
    assert groups[("attr_weather", "rainy")] == 2
    assert groups[("attr_weather", "undefined")] == groups[("attr_weather", "clear")] == 1


DESCRIPTIONS = [  # (scene description, timeofday, weather); nuScenes-style descriptions
    ("Night, rain, pedestrians, parked cars", "night", "rainy"),
    ("Rain, peds, parked truck, wait at intersection", "daytime", "rainy"),
    ("Wait at intersection, bicycle", "daytime", "undefined"),
    ("Night, big street, bus stop, high speed", "night", "undefined"),
    ("Heavy rain, night driving, wipers on", "night", "rainy"),
    ("Raining, NIGHT, cones", "night", "rainy"),
    ("Night, after rain, many peds, PMD, ped with bag, jaywalker", "night", "undefined"),
    ("After rain, wet road, no rain now", "daytime", "undefined"),
    ("After rain, then rain again, peds", "daytime", "rainy"),
    ("Peds near train station, drain cover, terrain", "daytime", "undefined"),
    ("Nighttime, parking lot", "night", "undefined"),
    ("", "daytime", "undefined"),
]


@pytest.mark.parametrize("description, timeofday, weather", DESCRIPTIONS)
def test_scene_conditions(description, timeofday, weather):
    assert scene_conditions(description) == {"timeofday": timeofday, "weather": weather}


def test_scene_conditions_follow_the_devkit_substring_rule():
    """Where the plain `"night"/"rain" in description.lower()` rule is not fooled by train, drain, terrain or
    "after rain" / "no rain", ours agrees with it."""
    for description, _, _ in DESCRIPTIONS:
        text = description.lower()
        got = scene_conditions(description)
        assert (got["timeofday"] == "night") == ("night" in text)
        fooled = any(word in text for word in ("train", "drain", "terrain", "after rain", "no rain"))
        if not fooled:
            assert (got["weather"] == "rainy") == ("rain" in text), description


def _without(records, token):
    return [record for record in records if record["token"] != token]


@pytest.mark.parametrize("tables, table, message", [
    ({"sample_data": _without(SAMPLE_DATA, "sd1")}, "sample_data", "sample_data_token sd1 of .* is not in "
     "sample_data.json"),
    ({"sample_data": [*_without(SAMPLE_DATA, "sd1"), sample_data_record("sd1", "zz", FRONT)]}, "sample",
     "sample_token zz \\(sample_data.json entry 3, token sd1\\) is not in sample.json"),
    ({"sample": [*_without(SAMPLES, "s1"), {**SAMPLES[1], "scene_token": "sc-x"}]}, "scene",
     "scene_token sc-x \\(sample.json entry 3, token s1\\) is not in scene.json"),
    ({"scene": _without(SCENES, "sc-night")}, "scene", "scene_token sc-night .* is not in scene.json"),
    ({"scene": [SCENES[0], {k: v for k, v in SCENES[1].items() if k != "description"}]}, "scene",
     "entry 1 has no 'description'"),
    ({"scene": [SCENES[0], {**SCENES[1], "description": None}]}, "scene", "entry 1: 'description' has the wrong"),
    ({"scene": [SCENES[0], "sc-night"]}, "scene", "entry 1 is not a JSON object"),
    ({"scene": {"sc-night": SCENES[1]}}, "scene", "is a JSON list of records"),
    ({"scene": [*SCENES, SCENES[0]]}, "scene", "entry 3: two scene records share the token sc-day"),
    ({"sample": [*_without(SAMPLES, "s1"), {k: v for k, v in SAMPLES[1].items() if k != "scene_token"}]},
     "sample", "entry 3 has no 'scene_token'"),
    ({"sample_data": [*SAMPLE_DATA, SAMPLE_DATA[1]]}, "sample_data", "two sample_data records share the token sd1"),
    ({"sample": None}, "sample", "nuScenes table sample.json not found"),
    ({"sample_data": None}, "sample_data", "nuScenes table sample_data.json not found"),
])
def test_nuscenes_malformed_conditions(tmp_path, tables, table, message):
    path = make_nuscenes(tmp_path / "nus", tables=tables)
    with pytest.raises(DataError, match=message) as info:
        open_dataset(f"nuscenes:{tmp_path / 'nus'}")
    assert info.value.path == str(path.parent / f"{table}.json")


def test_nuscenes_scene_table_not_json(tmp_path):
    path = make_nuscenes(tmp_path / "nus")
    (path.parent / "scene.json").write_text('[\n{"token": "sc-day",\n "description": }\n]')
    with pytest.raises(DataError, match="not valid JSON") as info:
        open_dataset(f"nuscenes:{path}")
    assert (info.value.path, info.value.line) == (str(path.parent / "scene.json"), 3)


def _random_records(rng, n):
    """Records shaped to trip a streaming parser: '},' inside strings, nested values, long numbers, unicode."""
    texts = ["plain", "a},{b", "}, ", "quote \\\" }, [", "Night, rain\n", "ünïcødé ✓", ""]
    records = []
    for index in range(n):
        record = {"token": f"t{index}", "text": str(rng.choice(texts)), "number": float(rng.normal()) * 10 ** 6,
                  "int": int(rng.integers(-10 ** 12, 10 ** 12)), "flag": bool(rng.integers(2)), "none": None}
        if rng.random() < 0.3:
            record["nested"] = {"inner": {"x": [1, {"y": "},"}]}, "list": [[], {}]}
        draw = rng.random()
        records.append(record if draw < 0.9 else [record, index] if draw < 0.95 else int(rng.integers(10 ** 9)))
    return records


@pytest.mark.parametrize("indent", [None, 0, 2])
def test_json_records_equal_json_load(tmp_path, indent):
    from dqi.datasets.base import read_json
    from dqi.datasets.nuscenes import _json_records

    rng = np.random.default_rng(indent or 0)
    for n in (0, 1, 40):
        path = tmp_path / f"table{n}.json"
        path.write_text("  \n" + json.dumps(_random_records(rng, n), indent=indent, ensure_ascii=False) + "\n ",
                        encoding="utf-8")
        records = list(_json_records(path))
        assert [index for index, _ in records] == list(range(n))
        assert [record for _, record in records] == read_json(path)


def test_json_records_errors_name_the_file(tmp_path):
    """Whatever Python's json rejects, the stream rejects too, at the line `read_json` names."""
    from dqi.datasets.base import read_json
    from dqi.datasets.nuscenes import _json_records

    good = json.dumps(_random_records(np.random.default_rng(1), 12), indent=0)
    rng = np.random.default_rng(2)
    bad = [good[:-1], good[:len(good) // 2], good + " x", good.replace("},", "} ", 1), good.replace("},", "},,", 3),
           good.replace(": ", ":: ", 5), good[:-2] + ",]", "[\n1 2]", "[", "  ", "[1]\n\n]"]
    bad += [good[:at] + "#" + good[at:] for at in rng.integers(1, len(good) - 1, 10)]
    n_invalid = 0
    for index, text in enumerate(bad):
        path = tmp_path / f"bad{index}.json"
        path.write_text(text)
        try:
            valid = read_json(path)
        except DataError as error:
            expected, n_invalid = error, n_invalid + 1
        else:  # a '#' or a replacement that fell inside a string
            assert [record for _, record in _json_records(path)] == valid
            continue
        with pytest.raises(DataError) as got:
            list(_json_records(path))
        assert (got.value.path, got.value.line, got.value.message) == (str(path), expected.line, expected.message)
    assert n_invalid >= 12
    path = tmp_path / "object.json"
    path.write_text('{"token": "s1"}')
    with pytest.raises(DataError, match="is a JSON list of records"):
        list(_json_records(path))
    path.write_bytes(b'[{"token": "\xff"}]')
    with pytest.raises(DataError, match="not UTF-8 text"):
        list(_json_records(path))


def test_nuimages_has_no_conditions(tmp_path):
    """nuImages has no scene descriptions: its frames carry the camera only, even beside a log.json."""
    tables = make_nuimages(tmp_path / "nuim")
    (tables / "log.json").write_text(json.dumps([{"token": "l1", "logfile": "n013-2018-08-27-14-41-26+0800",
                                                  "vehicle": "n013", "date_captured": "2018-08-27",
                                                  "location": "singapore-onenorth"}]))
    dataset = open_dataset(f"nuimages:{tables}")
    assert dataset.attribute_names == ("camera",)
    assert all(set(frame.attributes) == {"camera"} for frame in dataset.frames)


def make_nuimages(dataroot, objects=None):
    tables = dataroot / "v1.0-val"
    tables.mkdir(parents=True)
    write_image(dataroot / FRONT, 1600, 900)
    sample_data = [
        {"token": "k1", "sample_token": "s1", "filename": FRONT, "fileformat": "jpg", "width": 1600, "height": 900,
         "is_key_frame": True, "timestamp": 1, "prev": "", "next": "w1"},
        {"token": "w1", "sample_token": "s1", "filename": "sweeps/CAM_FRONT/x.jpg", "fileformat": "jpg",
         "width": 1600, "height": 900, "is_key_frame": False, "timestamp": 2, "prev": "k1", "next": ""},
        {"token": "k2", "sample_token": "s2", "filename": BACK, "fileformat": "jpg", "width": 1600, "height": 900,
         "is_key_frame": True, "timestamp": 3, "prev": "", "next": ""},
    ]
    category = [{"token": "c-car", "name": "vehicle.car", "description": ""},
                {"token": "c-cone", "name": "movable_object.trafficcone", "description": ""},
                {"token": "c-bike", "name": "vehicle.bicycle", "description": ""}]
    objects = objects if objects is not None else [
        {"token": "o1", "sample_data_token": "k1", "category_token": "c-car", "attribute_tokens": [],
         "bbox": [10, 20, 110, 220], "mask": None},
        {"token": "o2", "sample_data_token": "k1", "category_token": "c-cone", "attribute_tokens": [],
         "bbox": [1, 2, 3, 4], "mask": None},
        {"token": "o3", "sample_data_token": "k1", "category_token": "c-bike", "attribute_tokens": [],
         "bbox": [1500, 800, 1700, 950], "mask": None},
    ]
    for name, records in (("sample_data", sample_data), ("category", category), ("object_ann", objects)):
        (tables / f"{name}.json").write_text(json.dumps(records))
    return tables


def test_nuimages(tmp_path):
    tables = make_nuimages(tmp_path / "nuim")
    for spec in (tmp_path / "nuim", tables, f"{tables}@{tmp_path / 'nuim'}"):
        dataset = open_dataset(f"nuimages:{spec}")
        assert [frame.frame_id for frame in dataset.frames] == ["k1", "k2"]  # the sweep w1 is left out
    frame = dataset.frame("k1")
    assert (frame.width, frame.height, frame.attributes["camera"]) == (1600, 900, "CAM_FRONT")
    assert frame.image_path == str((tmp_path / "nuim" / FRONT).resolve())
    gt = dataset.ground_truth(frame)
    assert gt.labels == ("car", "bicycle")
    np.testing.assert_array_equal(gt.xyxy, np.array([[10, 20, 110, 220], [1500, 800, 1600, 900]], np.float32))
    assert len(dataset.ground_truth("k2")) == 0


@pytest.mark.parametrize("change, message, at_open", [
    ({"sample_data_token": "w1"}, "sample_data_token w1 is no key frame", True),
    ({"sample_data_token": "zz"}, "sample_data_token zz is no key frame", True),
    ({"category_token": "c-x"}, "category_token c-x is not in category.json", True),
    ({"bbox": [5, 1, 4, 2]}, "entry 0: box has x2 < x1", False),
    ({"bbox": [5, 1, 4]}, "entry 0: bbox must be", False),
])
def test_nuimages_malformed(tmp_path, change, message, at_open):
    base = {"token": "o1", "sample_data_token": "k1", "category_token": "c-car", "bbox": [1, 2, 3, 4]}
    tables = make_nuimages(tmp_path / "nuim", [{**base, **change}])
    if at_open:
        with pytest.raises(DataError, match=message) as info:
            open_dataset(f"nuimages:{tables}")
    else:
        dataset = open_dataset(f"nuimages:{tables}")
        with pytest.raises(DataError, match=message) as info:
            dataset.ground_truth("k1")
    assert info.value.path == str(tables / "object_ann.json")


def test_nuimages_missing_table(tmp_path):
    tables = make_nuimages(tmp_path / "nuim")
    (tables / "category.json").unlink()
    with pytest.raises(DataError, match="category.json not found"):
        open_dataset(f"nuimages:{tables}")
