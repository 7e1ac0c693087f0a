"""KITTI object detection: `image_2/<id>.png` + `label_2/<id>.txt`, optional `attributes.csv`.

A label line has 15 space-separated fields (devkit `readme.txt`): type, truncated [0, 1], occluded
(0 visible, 1 partly, 2 largely occluded, 3 unknown), alpha, bbox left top right bottom (pixels),
dimensions h w l, location x y z, rotation_y; result files add a 16th, score. `DontCare` boxes are
ignore regions, with -1 truncation and occlusion (stored as NaN); other values outside those ranges are a
DataError. The type as written is kept (`GroundTruth.source_labels`) for KITTI's evaluation rules
(`dqi.detectors.metrics.kitti_rules`: Person_sitting, difficulty levels).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from functools import partial
from pathlib import Path

from dqi.datasets.base import Dataset, check_box, file_inside, image_size, make_ground_truth, number
from dqi.datasets.classmap import DONTCARE, ClassMap
from dqi.errors import ConfigError, DataError
from dqi.types import Frame, GroundTruth

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
_NUMERIC_FIELDS = ("truncated", "occluded", "alpha", "left", "top", "right", "bottom",
                   "height", "width", "length", "x", "y", "z", "rotation_y", "score")


@dataclass(frozen=True)
class KittiObject:
    """One parsed line: the type as written, its box and, where the line has them, truncation, occlusion, score."""

    type: str
    box: tuple[float, float, float, float]
    truncated: float
    occluded: float
    score: float | None


def parse_line(text: str, path: Path, line: int, fields: tuple[int, ...] = (15, 16)) -> KittiObject:
    """Parse one KITTI label or result line; DataError names the file, line and field at fault."""
    parts = text.split()
    if len(parts) not in fields:
        expected = " or ".join(str(n) for n in fields)
        raise DataError(f"expected {expected} space-separated fields, got {len(parts)}", path, line)
    values = [number(part, path, line, f"field {i + 2} ({_NUMERIC_FIELDS[i]})")
              for i, part in enumerate(parts[1:])]
    truncated, occluded = values[0], values[1]
    # devkit readme.txt: truncated is a float in [0, 1], occluded one of 0-3; -1 marks DontCare (and result files)
    if not (0.0 <= truncated <= 1.0 or truncated == -1.0):
        raise DataError(f"field 2 (truncated) must lie in [0, 1] (or be -1 for DontCare), got {parts[1]}", path, line)
    if occluded not in (-1.0, 0.0, 1.0, 2.0, 3.0):
        raise DataError(f"field 3 (occluded) must be 0, 1, 2 or 3 (or -1 for DontCare), got {parts[2]}", path, line)
    return KittiObject(type=parts[0], box=(values[3], values[4], values[5], values[6]),
                       truncated=math.nan if truncated < 0 else truncated,
                       occluded=math.nan if occluded < 0 else occluded,
                       score=values[14] if len(values) == 15 else None)


def find_root(path: Path) -> Path:
    """The folder holding `image_2`: PATH itself or PATH/training."""
    for candidate in (path, path / "training"):
        if (candidate / "image_2").is_dir():
            return candidate
    raise ConfigError(f"kitti:{path}: no image_2 folder in {path} or {path / 'training'} "
                      "(expected the KITTI layout ROOT/image_2/*.png + ROOT/label_2/*.txt)")


def open_kitti(spec: str | Path, class_map: ClassMap) -> Dataset:
    """Open a KITTI-layout folder (`kitti:ROOT`, ROOT may also be the parent of `training`).

    Frame sizes come from the image headers (read without decoding). Label files are parsed on each
    `ground_truth` call; a missing one raises DataError then, so a `testing` folder opens too.
    """
    root = find_root(Path(spec).expanduser())
    images = root / "image_2"
    paths = sorted(p for p in images.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    stems = {}
    for image_path in paths:
        file_inside(root, image_path, "image")
        if image_path.stem in stems:
            raise DataError(f"two images share the frame id {image_path.stem!r}: {stems[image_path.stem].name} "
                            f"and {image_path.name}", images)
        stems[image_path.stem] = image_path
    attributes, attribute_names = _read_attributes(root / "attributes.csv", set(stems))
    frames = []
    for stem, image_path in stems.items():
        width, height = image_size(image_path)
        frames.append(Frame(frame_id=stem, image_path=str(image_path.resolve()), width=width, height=height,
                            relative_path=str(image_path.relative_to(images)),
                            attributes=attributes.get(stem, {})))
    load = partial(_load, root, class_map)
    return Dataset("kitti", images.resolve(), frames, load, attribute_names=attribute_names)


def _load(root: Path, class_map: ClassMap, frame: Frame) -> GroundTruth:
    path = root / "label_2" / f"{frame.frame_id}.txt"
    if path.exists():
        file_inside(root, path, "label file")
    return read_label_file(path, frame, class_map)


def read_label_file(path: Path, frame: Frame, class_map: ClassMap) -> GroundTruth:
    """Ground truth of one frame; objects whose type maps to no vocabulary class are dropped."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataError(f"label file of frame {frame.frame_id!r} not found", path) from None
    except (OSError, UnicodeDecodeError) as error:
        raise DataError(f"cannot read label file: {error}", path) from None
    rows = []
    for number_, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        obj = parse_line(line, path, number_)
        box = check_box(obj.box, frame.width, frame.height, path, number_)
        if obj.type == "DontCare":
            rows.append((box, DONTCARE, True, math.nan, math.nan, obj.type))
            continue
        if math.isnan(obj.truncated):
            raise DataError(f"a {obj.type} object needs a truncation in [0, 1]; -1 is for DontCare only", path,
                            number_)
        label = class_map.map("kitti", obj.type)
        if label is not None:
            rows.append((box, label, False, obj.truncated, obj.occluded, obj.type))
    return make_ground_truth(rows)


def _read_attributes(path: Path, frame_ids: set[str]) -> tuple[dict[str, dict[str, str]], tuple[str, ...]]:
    """attributes.csv: a `frame_id` column and one column per attribute, values kept as text."""
    if not path.exists():
        return {}, ()
    try:
        with open(path, newline="", encoding="utf-8-sig") as handle:
            reader = csv.reader(handle)
            header = next(reader, None)
            if header is None:
                return {}, ()
            if "frame_id" not in header:
                raise DataError(f"no frame_id column (columns: {', '.join(header)})", path, 1)
            if len(set(header)) != len(header):
                raise DataError("repeated column names", path, 1)
            key = header.index("frame_id")
            names = tuple(name for name in header if name != "frame_id")
            rows: dict[str, dict[str, str]] = {}
            for row in reader:
                line = reader.line_num
                if not row:
                    continue
                if len(row) != len(header):
                    raise DataError(f"expected {len(header)} columns, got {len(row)}", path, line)
                frame_id = row[key]
                if frame_id not in frame_ids:
                    raise DataError(f"frame {frame_id!r} has no image in image_2", path, line)
                if frame_id in rows:
                    raise DataError(f"frame {frame_id!r} appears twice", path, line)
                rows[frame_id] = {name: value for name, value in zip(header, row) if name != "frame_id"}
    except (OSError, UnicodeDecodeError, csv.Error) as error:
        raise DataError(f"cannot read attributes: {error}", path) from None
    return rows, names
