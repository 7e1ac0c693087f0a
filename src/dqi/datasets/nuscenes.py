"""nuScenes 2D boxes (the devkit's `export_2d_annotations_as_json.py`) and nuImages (its JSON tables).

nuScenes: `image_annotations.json` is a list of projected boxes `{filename, bbox_corners [xmin, ymin,
xmax, ymax], category_name, visibility_token, sample_data_token, ...}`; a camera image (frame) is one
`sample_data_token`. Images without any box are absent from the export, so they are absent here too.
Visibility (1: 0-40 %, 2: 40-60 %, 3: 60-80 %, 4: 80-100 % visible) becomes occlusion = 4 - visibility,
0 (visible) to 3 (mostly hidden), KITTI's direction.

Conditions: when the nuScenes tables sit beside `image_annotations.json` (where the devkit writes it) or
in the one `DATAROOT/v1.0-*` folder, each frame also gets `timeofday` and `weather` in BDD100K's vocabulary,
from its scene's `description` (sample_data.sample_token -> sample.scene_token -> scene.description), the
way nuScenes is usually split: "night" -> timeofday "night", else "daytime"; "rain" (as a word, not "after
rain" or "no rain") -> weather "rainy", else "undefined" (a description silent on rain does not say the sky
was clear). docs/datasets.md argues these choices.

nuImages: `object_ann.json` `{sample_data_token, category_token, bbox [xmin, ymin, xmax, ymax]}` joined
to `sample_data.json` (key frames: filename, width, height) and `category.json` (token -> name).
nuImages has no scene descriptions (its sample -> log carries vehicle, date and location only), so its
frames get no conditions. Both carry the frame attribute `camera` (CAM_FRONT, ...), read from the image path.
"""

from __future__ import annotations

import math
import re
from collections import defaultdict
from functools import partial
from pathlib import Path

from dqi.datasets.base import (
    Dataset,
    camera_of,
    check_box,
    field,
    image_dimension,
    image_inside,
    image_size,
    make_ground_truth,
    number,
    read_json,
    split_spec,
)
from dqi.datasets.classmap import ClassMap
from dqi.errors import ConfigError, DataError
from dqi.types import Frame, GroundTruth

NUSCENES_SYNTAX = ("nuscenes:image_annotations.json@DATAROOT, nuscenes:DATAROOT/VERSION/image_annotations.json "
                   "or nuscenes:DATAROOT (with DATAROOT/v1.0-*/image_annotations.json)")
NUIMAGES_SYNTAX = "nuimages:TABLES_DIR@DATAROOT, nuimages:DATAROOT/VERSION or nuimages:DATAROOT (one v1.0-* folder)"
NUIMAGES_TABLES = ("object_ann.json", "sample_data.json", "category.json")
CONDITION_TABLES = ("scene.json", "sample.json", "sample_data.json")

# word starts, so "train", "drain" and "terrain" are no rain; "after rain" and "no rain" say it is not raining
_NIGHT = re.compile(r"\bnight", re.IGNORECASE)
_RAIN = re.compile(r"\brain", re.IGNORECASE)
_NOT_RAINING = re.compile(r"\b(?:after|no)\s+rain\w*", re.IGNORECASE)


def _find_one(root: Path, pattern: str, spec: str, syntax: str) -> Path:
    found = sorted(root.glob(pattern))
    if len(found) == 1:
        return found[0]
    if not found:
        raise ConfigError(f"{spec}: no {pattern} under {root}; expected {syntax}")
    raise ConfigError(f"{spec}: several {pattern} under {root} ({', '.join(str(p) for p in found)}); "
                      f"name one: {syntax}")


def scene_conditions(description: str) -> dict[str, str]:
    """`timeofday` ("night" or "daytime") and `weather` ("rainy" or "undefined") of a nuScenes scene description.

    The values are BDD100K's, so studies can pool the two datasets. nuScenes tags no dusk or dawn (such
    drives count as "daytime") and no snow or fog; a description without "rain" leaves the weather unknown.
    """
    timeofday = "night" if _NIGHT.search(description) else "daytime"
    weather = "rainy" if _RAIN.search(_NOT_RAINING.sub(" ", description)) else "undefined"
    return {"timeofday": timeofday, "weather": weather}


def open_nuscenes(spec: str, class_map: ClassMap) -> Dataset:
    """Open the nuScenes 2D export; DATAROOT is the folder the `filename`s are relative to.

    Frames get `timeofday` and `weather` from their scene when the export's tables are found (see the
    module docstring); without a `scene.json` they carry `camera` only.
    """
    path, dataroot = split_spec(spec)
    if dataroot is None:
        if path.is_dir():
            direct = path / "image_annotations.json"
            path = direct if direct.is_file() else _find_one(path, "v1.0-*/image_annotations.json",
                                                              f"nuscenes:{spec}", NUSCENES_SYNTAX)
        # the export writes DATAROOT/VERSION/image_annotations.json
        dataroot = path.parent.parent if path.parent.name.startswith("v1.0") else path.parent
    data = read_json(path)
    if not isinstance(data, list):
        raise DataError("image_annotations.json is a JSON list of 2D boxes", path)
    filenames: dict[str, str] = {}
    boxes: dict[str, list] = defaultdict(list)
    for index, entry in enumerate(data):
        token = field(entry, "sample_data_token", path, index, str)
        filename = field(entry, "filename", path, index, str)
        if filenames.setdefault(token, filename) != filename:
            raise DataError(f"entry {index}: sample_data_token {token} has two filenames: "
                            f"{filenames[token]!r} and {filename!r}", path)
        boxes[token].append((index, entry))
    tables = _condition_tables(path, dataroot, f"nuscenes:{spec}")
    conditions = {} if tables is None else _frame_conditions(tables, path, set(filenames))
    frames = []
    for token, filename in filenames.items():
        image_path = image_inside(dataroot, filename, path, f"sample_data {token}")
        width, height = image_size(image_path)
        frames.append(Frame(frame_id=token, image_path=str(image_path), width=width, height=height,
                            relative_path=filename,
                            attributes={"camera": camera_of(filename), **conditions.get(token, {})}))
    names = ("camera",) if tables is None else ("camera", "timeofday", "weather")
    return Dataset("nuscenes", dataroot.resolve(), frames, partial(_load_nuscenes, dict(boxes), path, class_map),
                   attribute_names=names)


def _condition_tables(annotations: Path, dataroot: Path, spec: str) -> Path | None:
    """The folder of the nuScenes tables the export was made from, or None when there is none."""
    if (annotations.parent / "scene.json").is_file():
        return annotations.parent
    found = sorted(p.parent for p in dataroot.glob("v1.0-*/scene.json"))
    if len(found) > 1:
        raise ConfigError(f"{spec}: {annotations} is not beside a scene.json and {dataroot} holds several "
                          f"versions ({', '.join(str(p) for p in found)}); put image_annotations.json in the "
                          "version folder it was exported from")
    return found[0] if found else None


def _tables(folder: Path, names: tuple[str, ...], message: str) -> list[Path]:
    """The paths of `names` in `folder`; the first missing one is a DataError (`message` with {name}, {names})."""
    for name in names:
        if not (folder / name).is_file():
            raise DataError(message.format(name=name, names=", ".join(names)), folder / name)
    return [folder / name for name in names]


def _frame_conditions(tables: Path, annotations: Path, tokens: set[str]) -> dict[str, dict[str, str]]:
    """sample_data token -> scene conditions, through sample_data.sample_token -> sample.scene_token -> scene."""
    scene_path, sample_path, sample_data_path = _tables(
        tables, CONDITION_TABLES, "nuScenes table {name} not found (with scene.json, the frames' time of day and "
                                  "weather need {names})")
    scenes = {}
    for index, entry in _json_records(scene_path):
        token = field(entry, "token", scene_path, index, str)
        if token in scenes:
            raise DataError(f"entry {index}: two scene records share the token {token}", scene_path)
        scenes[token] = scene_conditions(field(entry, "description", scene_path, index, str))
    scene_of = {}
    for index, entry in _json_records(sample_path):
        token = field(entry, "token", sample_path, index, str)
        if token in scene_of:
            raise DataError(f"entry {index}: two sample records share the token {token}", sample_path)
        scene_of[token] = (index, field(entry, "scene_token", sample_path, index, str))
    sample_of = {}
    for index, entry in _json_records(sample_data_path):
        token = entry.get("token") if isinstance(entry, dict) else None
        if not isinstance(token, str):  # (2.6 M records in v1.0-trainval: `field` only to raise)
            field(entry, "token", sample_data_path, index, str)
        if token in tokens:  # sample_data.json holds every sweep too: check only the exported images
            if token in sample_of:
                raise DataError(f"entry {index}: two sample_data records share the token {token}", sample_data_path)
            sample_of[token] = (index, field(entry, "sample_token", sample_data_path, index, str))
    conditions = {}
    for token in sorted(tokens):
        if token not in sample_of:
            raise DataError(f"sample_data_token {token} of {annotations} is not in sample_data.json",
                            sample_data_path)
        index, sample = sample_of[token]
        if sample not in scene_of:
            raise DataError(f"sample_token {sample} (sample_data.json entry {index}, token {token}) is not in "
                            "sample.json", sample_path)
        index, scene = scene_of[sample]
        if scene not in scenes:
            raise DataError(f"scene_token {scene} (sample.json entry {index}, token {sample}) is not in "
                            "scene.json", scene_path)
        conditions[token] = scenes[scene]
    return conditions


def _corner_box(entry: dict, key: str, path: Path, index: int, frame: Frame):
    """The [xmin, ymin, xmax, ymax] box under `key` of a JSON entry, checked against the frame."""
    where = f"entry {index}: "
    corners = field(entry, key, path, index, list)
    if len(corners) != 4:
        raise DataError(f"{where}{key} must be [xmin, ymin, xmax, ymax], got {corners!r}", path)
    return check_box(tuple(number(v, path, None, f"{key} value", where) for v in corners),
                     frame.width, frame.height, path, None, where)


def _json_records(path: Path):
    """(index, record) of a file holding one JSON list, streamed with ijson (yajl2's C parser).

    Flat memory: parsed whole, v1.0-trainval's sample_data.json (2.6 M records, 0.9 GB) takes 3.3 GB.
    Invalid JSON or text that is not UTF-8 raises `read_json`'s DataError (file, line and column).
    """
    import ijson

    try:
        with open(path, "rb") as handle:
            events = ijson.parse(handle, use_float=True)
            first = next(events, None)
            if first is None or first[1] != "start_array":
                raise DataError("a nuScenes table is a JSON list of records", path)
            yield from enumerate(ijson.items(events, "item"))
    except ijson.JSONError as error:
        # yajl gives no line: Python's parser, run again on the broken file (only then), names it
        read_json(path)
        reason = error.args[0] if error.args else error
        reason = (reason.decode("utf-8", "replace") if isinstance(reason, bytes) else str(reason)).splitlines()[0]
        raise DataError(f"not valid JSON: {reason}", path) from None
    except OSError as error:
        raise DataError(f"cannot read: {error.strerror or error}", path) from None


def _load_nuscenes(boxes: dict, path: Path, class_map: ClassMap, frame: Frame) -> GroundTruth:
    rows = []
    for index, entry in boxes.get(frame.frame_id, []):
        where = f"entry {index}: "
        box = _corner_box(entry, "bbox_corners", path, index, frame)
        category = field(entry, "category_name", path, index, str)
        label = class_map.map("nuscenes", category)
        if label is not None:
            rows.append((box, label, False, math.nan, _occlusion(entry.get("visibility_token"), path, where),
                         category))
    return make_ground_truth(rows)


def _occlusion(token, path: Path, where: str) -> float:
    if token in (None, ""):
        return math.nan
    if str(token) not in ("1", "2", "3", "4"):
        raise DataError(f"{where}visibility_token must be 1-4, got {token!r}", path)
    return 4.0 - float(token)


def open_nuimages(spec: str, class_map: ClassMap) -> Dataset:
    """Open nuImages key frames; DATAROOT is the folder the sample_data `filename`s are relative to."""
    tables, dataroot = split_spec(spec)
    if dataroot is None:
        if not (tables / "object_ann.json").is_file():
            tables = _find_one(tables, "v1.0-*/object_ann.json", f"nuimages:{spec}", NUIMAGES_SYNTAX).parent
        dataroot = tables.parent
    objects_path, sample_data_path, category_path = _tables(
        tables, NUIMAGES_TABLES, "nuImages table {name} not found (a nuImages version folder holds {names})")
    categories = {}
    for index, entry in enumerate(_list(read_json(category_path), category_path)):
        categories[field(entry, "token", category_path, index, str)] = field(entry, "name", category_path, index,
                                                                              str)
    frames = []
    for index, entry in enumerate(_list(read_json(sample_data_path), sample_data_path)):
        if isinstance(entry, dict) and entry.get("is_key_frame", True) is not True:
            continue  # sweeps: unannotated frames around each key frame
        token = field(entry, "token", sample_data_path, index, str)
        filename = field(entry, "filename", sample_data_path, index, str)
        width = image_dimension(entry, "width", sample_data_path, index)
        height = image_dimension(entry, "height", sample_data_path, index)
        image_path = image_inside(dataroot, filename, sample_data_path, f"entry {index}")
        frames.append(Frame(frame_id=token, image_path=str(image_path), width=width,
                            height=height, relative_path=filename, attributes={"camera": camera_of(filename)}))
    known = {frame.frame_id for frame in frames}
    if len(known) != len(frames):
        raise DataError("two sample_data records share a token", sample_data_path)
    objects: dict[str, list] = defaultdict(list)
    for index, entry in enumerate(_list(read_json(objects_path), objects_path)):
        token = field(entry, "sample_data_token", objects_path, index, str)
        if token not in known:
            raise DataError(f"entry {index}: sample_data_token {token} is no key frame of sample_data.json "
                            "(an annotation without its image)", objects_path)
        category = field(entry, "category_token", objects_path, index, str)
        if category not in categories:
            raise DataError(f"entry {index}: category_token {category} is not in category.json", objects_path)
        objects[token].append((index, entry))
    load = partial(_load_nuimages, dict(objects), objects_path, categories, class_map)
    return Dataset("nuimages", dataroot.resolve(), frames, load, attribute_names=("camera",))


def _load_nuimages(objects: dict, objects_path: Path, categories: dict, class_map: ClassMap,
                   frame: Frame) -> GroundTruth:
    rows = []
    for index, entry in objects.get(frame.frame_id, []):
        box = _corner_box(entry, "bbox", objects_path, index, frame)
        category = categories[entry["category_token"]]
        label = class_map.map("nuimages", category)
        if label is not None:
            rows.append((box, label, False, math.nan, math.nan, category))
    return make_ground_truth(rows)


def _list(data, path: Path) -> list:
    if not isinstance(data, list):
        raise DataError("a nuScenes or nuImages table is a JSON list of records", path)
    return data
