"""BDD100K detection labels (`det_20`, Scalabel format): one JSON list of frames.

A frame is `{name, attributes: {weather, scene, timeofday}, labels: [{id, category,
attributes: {occluded, truncated}, box2d: {x1, y1, x2, y2}}]}`; frames may lack `labels`, and labels
without `box2d` (lanes, drivable area) are skipped.

Ground truth follows the toolkit's detection config (`bdd100k/configs/det.toml` of bdd100k 1.0.1, which its
evaluation hands to pycocotools through scalabel's COCO conversion):
- `[name_mapping]` renames categories (van, caravan -> car; bike, motor, person): in the class map;
- `[ignored_mapping]` turns "other person", "other vehicle" and "trailer" into ignore regions that keep the
  class they map to (`IGNORED_MAPPING`), so they absorb detections of that class only (unless the class
  map gives the category a class of its own);
- a label whose `crowd` or `ignored` attribute is true is an ignore region of its class (COCO's iscrowd).
tests/datasets/test_bdd100k.py checks these tables against the installed toolkit's file.
"""

from __future__ import annotations

import math
from functools import partial
from pathlib import Path

from dqi.datasets.base import (
    Dataset,
    check_box,
    field,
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

FRAME_ATTRIBUTES = ("weather", "scene", "timeofday")
# det.toml [ignored_mapping]: category -> the toolkit class whose ignore region it becomes
IGNORED_MAPPING = {"other person": "pedestrian", "other vehicle": "car", "trailer": "truck"}
# scalabel's check_crowd / check_ignored: label attributes that make a box iscrowd
CROWD_ATTRIBUTES = ("crowd", "ignored")
SYNTAX = "bdd100k:LABELS.json@IMAGE_DIR or bdd100k:ROOT (ROOT/labels/det_20/det_val.json, ROOT/images/100k/val)"


def open_bdd100k(spec: str, class_map: ClassMap) -> Dataset:
    """Open `bdd100k:LABELS.json@IMAGE_DIR`, or `bdd100k:ROOT` with the official layout (validation split).

    Frame ids are the image names without extension; sizes come from the image headers (0 when an
    image is missing: the command that reads its pixels reports it).
    """
    labels_path, images = split_spec(spec)
    if images is None:
        if labels_path.is_file():
            raise ConfigError(f"bdd100k:{spec}: name the image folder too: {SYNTAX}")
        root = labels_path
        labels_path, images = root / "labels" / "det_20" / "det_val.json", root / "images" / "100k" / "val"
        if not labels_path.is_file():
            raise ConfigError(f"bdd100k:{spec}: {labels_path} not found; expected {SYNTAX}")
    data = read_json(labels_path)
    if isinstance(data, dict) and isinstance(data.get("frames"), list):
        data = data["frames"]
    if not isinstance(data, list):
        raise DataError("a BDD100K label file is a JSON list of frames", labels_path)
    frames, raw_labels, names_seen = [], {}, set()
    for index, entry in enumerate(data):
        name = field(entry, "name", labels_path, index, str, "frame")
        frame_id = Path(name).stem
        if frame_id in raw_labels:
            raise DataError(f"frame {index}: image {name!r} appears twice", labels_path)
        attributes = entry.get("attributes") or {}
        if not isinstance(attributes, dict):
            raise DataError(f"frame {index} ({name}): attributes is not an object", labels_path)
        values = {key: str(attributes[key]) for key in FRAME_ATTRIBUTES if key in attributes}
        names_seen.update(values)
        labels = entry.get("labels") or []
        if not isinstance(labels, list):
            raise DataError(f"frame {index} ({name}): labels is not a list", labels_path)
        raw_labels[frame_id] = (index, name, labels)
        image_path = image_inside(images, name, labels_path, f"frame {index}")
        width, height = image_size(image_path)
        frames.append(Frame(frame_id=frame_id, image_path=str(image_path), width=width, height=height,
                            relative_path=name, attributes=values))
    return Dataset("bdd100k", images.resolve(), frames, partial(_load, raw_labels, labels_path, class_map),
                   attribute_names=tuple(key for key in FRAME_ATTRIBUTES if key in names_seen))


def _load(raw_labels: dict, path: Path, class_map: ClassMap, frame: Frame) -> GroundTruth:
    index, name, labels = raw_labels[frame.frame_id]
    return _ground_truth(labels, frame, path, f"frame {index} ({name})", class_map)


def _flag(attributes: dict, key: str, path: Path, where: str) -> float:
    """A label's boolean attribute as 1.0 / 0.0, NaN when absent."""
    value = attributes.get(key)
    if value is None:
        return math.nan
    if isinstance(value, bool):
        return float(value)
    raise DataError(f"{where}: attribute {key!r} must be true or false, got {value!r}", path)


def _ground_truth(labels: list, frame: Frame, path: Path, where: str, class_map: ClassMap) -> GroundTruth:
    rows = []
    for index, label in enumerate(labels):
        here = f"{where} label {index}"
        category = field(label, "category", path, index, str, f"{where} label")
        box2d = label.get("box2d")
        if box2d is None:
            continue
        if not isinstance(box2d, dict) or any(key not in box2d for key in ("x1", "y1", "x2", "y2")):
            raise DataError(f"{here}: box2d must be {{x1, y1, x2, y2}}, got {box2d!r}", path)
        box = tuple(number(box2d[key], path, None, key, f"{here}: ") for key in ("x1", "y1", "x2", "y2"))
        box = check_box(box, frame.width, frame.height, path, None, f"{here}: ")
        attributes = label.get("attributes") or {}
        if not isinstance(attributes, dict):
            raise DataError(f"{here}: attributes is not an object", path)
        occluded = _flag(attributes, "occluded", path, here)
        truncated = _flag(attributes, "truncated", path, here)
        crowd = any(_flag(attributes, key, path, here) == 1.0 for key in CROWD_ATTRIBUTES)
        name = class_map.map("bdd100k", category)
        if name is not None:
            rows.append((box, name, crowd, truncated, occluded, category))
            continue
        region = IGNORED_MAPPING.get(category.strip().lower())
        region = None if region is None else class_map.map("bdd100k", region)
        if region is not None:
            rows.append((box, region, True, truncated, occluded, category))
    return make_ground_truth(rows)
