"""COCO object detection ground truth: `{images, annotations, categories}` in one JSON file.

`images`: {id, file_name, width, height}; `annotations`: {id, image_id, category_id, bbox [x, y, w, h]
(pixels), iscrowd}; `categories`: {id, name}. Crowd annotations are ignore regions that keep their
class. Frame ids are str(image id), so COCO results files match by their `image_id`.
"""

from __future__ import annotations

import math
from collections import defaultdict
from functools import partial
from pathlib import Path

from dqi.datasets.base import (
    Dataset,
    check_box,
    field,
    image_dimension,
    image_inside,
    make_ground_truth,
    number,
    read_json,
    split_spec,
)
from dqi.datasets.classmap import ClassMap
from dqi.errors import ConfigError, DataError
from dqi.types import Frame, GroundTruth

SYNTAX = ("coco:ANNOTATIONS.json@IMAGE_DIR or coco:ROOT (ROOT/annotations/instances_<split>.json with "
          "images in ROOT/<split>)")


def open_coco(spec: str, class_map: ClassMap) -> Dataset:
    """Open `coco:ANNOTATIONS.json@IMAGE_DIR`, or `coco:ROOT` holding one annotations/instances_*.json."""
    path, images = split_spec(spec)
    if images is None:
        if path.is_file():
            raise ConfigError(f"coco:{spec}: name the image folder too: {SYNTAX}")
        found = sorted((path / "annotations").glob("instances_*.json"))
        if len(found) != 1:
            what = "no" if not found else f"{len(found)} ({', '.join(p.name for p in found)})"
            raise ConfigError(f"coco:{spec}: {what} annotations/instances_*.json files under {path}; "
                              f"expected {SYNTAX}")
        path = found[0]
        images = path.parent.parent / path.stem.removeprefix("instances_")
    data = read_json(path)
    if not isinstance(data, dict):
        raise DataError("a COCO annotation file is a JSON object with images, annotations, categories", path)
    for key in ("images", "annotations", "categories"):
        if not isinstance(data.get(key), list):
            raise DataError(f"no {key!r} list", path)
    categories: dict[int, str] = {}
    for index, entry in enumerate(data["categories"]):
        categories[field(entry, "id", path, index, int, "category")] = field(entry, "name", path, index, str,
                                                                              "category")
    frames = []
    for index, entry in enumerate(data["images"]):
        image_id = field(entry, "id", path, index, int, "image")
        file_name = field(entry, "file_name", path, index, str, "image")
        width = image_dimension(entry, "width", path, index, "image")
        height = image_dimension(entry, "height", path, index, "image")
        image_path = image_inside(images, file_name, path, f"image {index}")
        frames.append(Frame(frame_id=str(image_id), image_path=str(image_path), width=width,
                            height=height, relative_path=file_name))
    known = {frame.frame_id for frame in frames}
    if len(known) != len(frames):
        raise DataError("two images share an id", path)
    annotations: dict[str, list] = defaultdict(list)
    for index, entry in enumerate(data["annotations"]):
        image_id = field(entry, "image_id", path, index, int, "annotation")
        if str(image_id) not in known:
            raise DataError(f"annotation {index}: image_id {image_id} has no image in 'images'", path)
        category_id = field(entry, "category_id", path, index, int, "annotation")
        if category_id not in categories:
            raise DataError(f"annotation {index}: category_id {category_id} is not in 'categories'", path)
        annotations[str(image_id)].append((index, entry))

    load = partial(_load, dict(annotations), path, categories, class_map)
    return Dataset("coco", images.resolve(), frames, load, categories=categories)


def _load(annotations: dict, path: Path, categories: dict, class_map: ClassMap, frame: Frame) -> GroundTruth:
    rows = []
    for index, entry in annotations.get(frame.frame_id, []):
        where = f"annotation {index}: "
        bbox = field(entry, "bbox", path, index, list, "annotation")
        if len(bbox) != 4:
            raise DataError(f"{where}bbox must be [x, y, w, h], got {bbox!r}", path)
        x, y, w, h = (number(v, path, None, "bbox value", where) for v in bbox)
        if w < 0 or h < 0:
            raise DataError(f"{where}bbox [x, y, w, h] has a negative size: {bbox!r}", path)
        box = check_box((x, y, x + w, y + h), frame.width, frame.height, path, None, where)
        crowd = entry.get("iscrowd", 0)
        if crowd not in (0, 1):
            raise DataError(f"{where}iscrowd must be 0 or 1, got {crowd!r}", path)
        category = categories[entry["category_id"]]
        label = class_map.map("coco", category)
        if label is not None:
            rows.append((box, label, bool(crowd), math.nan, math.nan, category))
    return make_ground_truth(rows)
