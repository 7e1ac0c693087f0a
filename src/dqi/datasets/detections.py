"""Detection files: read KITTI result folders, COCO and BDD100K results JSON; write COCO and KITTI results.

Every problem raises DataError naming the file and the line (KITTI) or entry (JSON list index, from 0).
With a dataset, detections are matched to its frames, boxes are checked against and clipped to the
frame size, and every frame gets an entry (`Boxes.empty()` when it has no detections). A caller that
can fail one frame (`dqi label`) passes `frame_errors`: a bad entry of a known frame then fails that
frame alone; what cannot be tied to a frame (bad JSON, an unknown image id) still fails the file.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

from dqi._util.files import write_atomic
from dqi.datasets.base import Dataset, boxes_from_rows, check_box, field, number, read_json
from dqi.datasets.classmap import COCO_CATEGORIES, ClassMap, vocabulary_name
from dqi.datasets.kitti import parse_line
from dqi.errors import DataError
from dqi.types import Boxes, Frame

# vocabulary name -> the COCO category id a COCO detector gives it; 0 where COCO has none
_COCO_ID = {name: identifier for identifier, name in COCO_CATEGORIES.items()}
COCO_ID_OF = {label: _COCO_ID[coco] for label, coco in (
    ("pedestrian", "person"), ("bicycle", "bicycle"), ("car", "car"), ("motorcycle", "motorcycle"),
    ("bus", "bus"), ("train", "train"), ("truck", "truck"), ("traffic light", "traffic light"),
    ("traffic sign", "stop sign"))}
# vocabulary name -> KITTI type in result files (the devkit evaluates Car, Pedestrian, Cyclist by name)
KITTI_TYPE_OF = {"car": "Car", "van": "Van", "truck": "Truck", "pedestrian": "Pedestrian",
                 "cyclist": "Cyclist", "train": "Tram"}


class _Frames:
    """Resolves the ids a detection file uses to the frames of a dataset (or keeps them without one).

    `matched` (when given) collects the frame ids the file names; `others` (when given) the ids of the file that
    match no frame, whose entries are then left out instead of failing the file.
    """

    def __init__(self, dataset: Dataset | None, path: Path, errors: dict[str, DataError] | None = None,
                 matched: set[str] | None = None, others: set[str] | None = None) -> None:
        self.dataset = dataset
        self.path = path
        self.errors = errors
        self.matched = matched
        self.others = others
        self.by_key: dict[str, Frame] = {}
        if dataset is None:
            return
        for frame in dataset.frames:
            self.by_key[frame.frame_id] = frame
        for frame in dataset.frames:
            # numeric ids ("000123") also answer to the integer a COCO results file writes (123)
            if _is_number(frame.frame_id):
                key = str(int(frame.frame_id))
                other = self.by_key.setdefault(key, frame)
                if other is not frame and other.frame_id != key:
                    raise DataError(f"frame ids {other.frame_id!r} and {frame.frame_id!r} are the same number; "
                                    "a results file cannot tell them apart", path)
            stem = Path(frame.relative_path).stem if frame.relative_path else ""
            if stem and stem not in self.by_key:
                self.by_key[stem] = frame  # BDD100K names ("abc.jpg") and file stems

    def resolve(self, key, line: int | None, where: str) -> tuple[str, int, int] | None:
        """(frame_id, width, height) for an id of the file; None for one of no frame when `others` collects them."""
        text = str(key)
        if self.dataset is None:
            if self.matched is not None:
                self.matched.add(text)
            return text, 0, 0
        frame = self.by_key.get(text)
        if frame is None and Path(text).suffix.lower() in (".jpg", ".jpeg", ".png"):
            frame = self.by_key.get(Path(text).stem)
        if frame is None and _is_number(text):
            frame = self.by_key.get(str(int(text)))
        if frame is None and self.others is not None:
            self.others.add(text)
            return None
        if frame is None:
            raise DataError(f"{where}image id {key!r} matches no frame of the {self.dataset.name} dataset "
                            f"at {self.dataset.root}", self.path, line)
        if self.matched is not None:
            self.matched.add(frame.frame_id)
        return frame.frame_id, frame.width, frame.height

    def fail(self, frame_id: str, error: DataError) -> None:
        """A bad entry of frame `frame_id`: that frame's error (the first one kept) when collecting, else raised."""
        if self.errors is None:
            raise error
        self.errors.setdefault(frame_id, error)

    def result(self, rows: dict[str, list]) -> dict[str, Boxes]:
        ids = [frame.frame_id for frame in self.dataset.frames] if self.dataset is not None else sorted(rows)
        failed = self.errors or {}
        return {frame_id: boxes_from_rows(rows.get(frame_id, [])) for frame_id in ids if frame_id not in failed}


def read_detections(path: str | Path, dataset: Dataset | None = None, *, class_map: ClassMap | None = None,
                    frame_errors: dict[str, DataError] | None = None, matched: set[str] | None = None,
                    others: set[str] | None = None) -> dict[str, Boxes]:
    """Detections keyed by frame id, the file format found from its content.

    Args:
        path: a folder of KITTI result files (`<frame_id>.txt`, 16 fields), a COCO results JSON
            (list of {image_id, category_id, bbox [x, y, w, h], score}) or a BDD100K results JSON
            (det_20 frames with `score` in each label, or a flat list of {name, category, bbox xyxy, score}).
        dataset: frames to match; without it, ids are taken as written and boxes are not clipped.
        class_map: maps the file's class names to the vocabulary (default `ClassMap.default()`);
            detections of no vocabulary class are dropped.
        frame_errors: when given, a bad entry of a known frame (a box outside the image, a bad score,
            a malformed line) is stored here as frame_id -> DataError and that frame left out of the
            result, instead of failing the whole file.
        matched: when given, the ids of the frames the file has an entry for (a KITTI result file, a COCO
            detection, a BDD100K frame) are added to it: a caller can tell a file of other frames, or of none
            (`[]`), from one whose frames had no detections.
        others: when given (with a dataset), the ids of the file that match no frame are added to it and their
            entries left out, instead of failing the file (the file covers more frames than `dataset` holds).

    Returns:
        frame_id -> Boxes (xyxy pixels, clipped to the frame); with a dataset, one entry per frame
        (less the frames of `frame_errors`).
    """
    path = Path(path)
    class_map = _Counted(class_map or ClassMap.default())
    frames = _Frames(dataset, path, frame_errors, matched, others)
    if path.is_dir():
        if not any(path.glob("*.txt")):
            raise DataError("no KITTI result files (*.txt) in this folder; `dqi detect --kitti-out` writes one "
                            "per frame", path)
        return class_map.check(frames.result(_read_kitti_folder(path, frames, class_map)), path)
    if not path.exists():
        raise DataError("detections not found (expected a folder of KITTI result files or a JSON file)", path)
    data = read_json(path)
    if isinstance(data, dict) and isinstance(data.get("frames"), list):
        data = data["frames"]  # Scalabel's {"frames": [...]} wrapper of det_20 files
    if not isinstance(data, list):
        raise DataError("a results JSON is a list (COCO: of detections; BDD100K: of frames or detections)", path)
    first = next((entry for entry in data if isinstance(entry, dict)), {})
    if "image_id" in first:
        rows = _read_coco(data, path, frames, class_map, dataset)
    elif "labels" in first or ("name" in first and "bbox" not in first):
        rows = _read_bdd_frames(data, path, frames, class_map)
    elif "name" in first:
        rows = _read_bdd_flat(data, path, frames, class_map)
    elif data:
        raise DataError("unknown results format: entries have neither image_id (COCO) nor name (BDD100K): "
                        f"{json.dumps(first)[:120] if first else data[0]!r}", path)
    else:
        rows = {}
    return class_map.check(frames.result(rows), path)


class _Counted:
    """A class map that counts what it keeps and drops, so a file of none but unknown classes is refused."""

    def __init__(self, class_map: ClassMap) -> None:
        self.class_map = class_map
        self.kept = 0
        self.dropped: dict[str, int] = {}

    def map(self, source: str, name: str) -> str | None:
        label = self.class_map.map(source, name)
        if label is None:
            self.dropped[name] = self.dropped.get(name, 0) + 1
        else:
            self.kept += 1
        return label

    def check(self, result: dict[str, Boxes], path: Path) -> dict[str, Boxes]:
        if self.dropped and not self.kept:  # a detector of other classes, or names the map spells otherwise
            names = sorted(self.dropped, key=lambda name: -self.dropped[name])
            raise DataError(f"none of the {sum(self.dropped.values())} detections is of a class dqi knows "
                            f"(found: {', '.join(map(repr, names[:5]))}{', ...' if len(names) > 5 else ''}); "
                            "map them with --class-map (docs/datasets.md)", path)
        return result


def _score(value, path: Path, line: int | None, where: str) -> float:
    score = number(value, path, line, "score", where)
    if not 0.0 <= score <= 1.0:
        raise DataError(f"{where}score {score:g} is outside [0, 1]", path, line)
    return score


def _read_kitti_folder(folder: Path, frames: _Frames, class_map: ClassMap) -> dict[str, list]:
    rows: dict[str, list] = {}
    for file in sorted(folder.glob("*.txt")):
        resolved = frames.resolve(file.stem, None, f"result file {file.name}: ")
        if resolved is None:
            continue
        frame_id, width, height = resolved
        try:
            rows.setdefault(frame_id, []).extend(_read_kitti_file(file, width, height, class_map))
        except DataError as error:
            frames.fail(frame_id, error)
    return rows


def _read_kitti_file(file: Path, width: int, height: int, class_map: ClassMap) -> list:
    try:
        text = file.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise DataError(f"cannot read result file: {error}", file) from None
    entries = []
    for line, content in enumerate(text.splitlines(), start=1):
        if not content.strip():
            continue
        obj = parse_line(content, file, line, fields=(16,))
        box = check_box(obj.box, width, height, file, line)
        if not 0.0 <= obj.score <= 1.0:
            raise DataError(f"score {obj.score:g} is outside [0, 1]", file, line)
        label = class_map.map("kitti", obj.type)
        if label is not None:
            entries.append((box, obj.score, label))
    return entries


def _xywh_box(value, path: Path, where: str) -> tuple[float, float, float, float]:
    if not isinstance(value, list) or len(value) != 4:
        raise DataError(f"{where}bbox must be a list of 4 numbers, got {value!r}", path)
    x, y, w, h = (number(v, path, None, "bbox value", where) for v in value)
    if w < 0 or h < 0:
        raise DataError(f"{where}bbox [x, y, w, h] has a negative size: {value!r}", path)
    return x, y, x + w, y + h


def _read_coco(data: list, path: Path, frames: _Frames, class_map: ClassMap,
               dataset: Dataset | None) -> dict[str, list]:
    categories = dataset.categories if dataset is not None and dataset.categories is not None else None
    rows: dict[str, list] = {}
    for index, entry in enumerate(data):
        where = f"entry {index}: "
        image_id = field(entry, "image_id", path, index, (int, str))
        resolved = frames.resolve(image_id, None, where)
        if resolved is None:
            continue
        frame_id, width, height = resolved
        entries = rows.setdefault(frame_id, [])
        try:
            if categories is not None:
                category_id = field(entry, "category_id", path, index, int)
                if category_id not in categories:
                    raise DataError(f"{where}category_id {category_id} is not in the dataset's categories", path)
                label = class_map.map("coco", categories[category_id])
            elif "category_name" in entry:
                label = class_map.map("coco", field(entry, "category_name", path, index, str))
            else:
                category_id = field(entry, "category_id", path, index, int)
                if category_id not in COCO_CATEGORIES:
                    raise DataError(f"{where}category_id {category_id} is not a COCO category id (1-90) and the "
                                    "entry has no category_name", path)
                label = class_map.map("coco", COCO_CATEGORIES[category_id])
            box = check_box(_xywh_box(entry.get("bbox"), path, where), width, height, path, None, where)
            score = _score(field(entry, "score", path, index, (int, float)), path, None, where)
        except DataError as error:
            frames.fail(frame_id, error)
            continue
        if label is not None:
            entries.append((box, score, label))
    return rows


def _xyxy_mapping(value, path: Path, where: str) -> tuple[float, float, float, float]:
    if not isinstance(value, dict):
        raise DataError(f"{where}box2d must be an object {{x1, y1, x2, y2}}, got {value!r}", path)
    missing = [key for key in ("x1", "y1", "x2", "y2") if key not in value]
    if missing:
        raise DataError(f"{where}box2d has no {', '.join(missing)}", path)
    return tuple(number(value[key], path, None, key, where) for key in ("x1", "y1", "x2", "y2"))


def _read_bdd_frames(data: list, path: Path, frames: _Frames, class_map: ClassMap) -> dict[str, list]:
    rows: dict[str, list] = {}
    for index, entry in enumerate(data):
        name = field(entry, "name", path, index, str, "frame")
        resolved = frames.resolve(name, None, f"frame {index}: ")
        if resolved is None:
            continue
        frame_id, width, height = resolved
        try:
            rows.setdefault(frame_id, []).extend(_bdd_frame_labels(entry, index, name, width, height, path,
                                                                   class_map))
        except DataError as error:
            frames.fail(frame_id, error)
    return rows


def _bdd_frame_labels(entry: dict, index: int, name: str, width: int, height: int, path: Path,
                      class_map: ClassMap) -> list:
    labels = entry.get("labels") or []
    if not isinstance(labels, list):
        raise DataError(f"frame {index} ({name}): labels is not a list", path)
    entries = []
    for number_, label_entry in enumerate(labels):
        where = f"frame {index} ({name}) label {number_}: "
        category = field(label_entry, "category", path, number_, str, f"frame {index} ({name}) label")
        if "box2d" not in label_entry:
            continue  # lane and drivable-area labels carry poly2d, not boxes
        box = check_box(_xyxy_mapping(label_entry["box2d"], path, where), width, height, path, None, where)
        score = _score(field(label_entry, "score", path, number_, (int, float), f"frame {index} ({name}) label"),
                       path, None, where)
        label = class_map.map("bdd100k", category)
        if label is not None:
            entries.append((box, score, label))
    return entries


def _read_bdd_flat(data: list, path: Path, frames: _Frames, class_map: ClassMap) -> dict[str, list]:
    rows: dict[str, list] = {}
    for index, entry in enumerate(data):
        where = f"entry {index}: "
        name = field(entry, "name", path, index, str)
        resolved = frames.resolve(name, None, where)
        if resolved is None:
            continue
        frame_id, width, height = resolved
        entries = rows.setdefault(frame_id, [])
        try:
            category = field(entry, "category", path, index, str)
            bbox = field(entry, "bbox", path, index, list)
            if len(bbox) != 4:
                raise DataError(f"{where}bbox must be [x1, y1, x2, y2], got {bbox!r}", path)
            box = check_box(tuple(number(v, path, None, "bbox value", where) for v in bbox), width, height, path,
                            None, where)
            score = _score(field(entry, "score", path, index, (int, float)), path, None, where)
        except DataError as error:
            frames.fail(frame_id, error)
            continue
        label = class_map.map("bdd100k", category)
        if label is not None:
            entries.append((box, score, label))
    return rows


def _is_number(text: str) -> bool:
    return text.isascii() and text.isdigit()


def _coco_image_id(frame_id: str):
    return int(frame_id) if _is_number(frame_id) else frame_id


def write_coco_results(path: str | Path, detections: Mapping[str, Boxes], dataset: Dataset | None) -> None:
    """Write a COCO results JSON, atomically.

    Each detection is {image_id, category_id, category_name, bbox [x, y, w, h], score}: image_id is
    int(frame_id) for numeric frame ids (KITTI, COCO) and the frame id string otherwise (BDD100K,
    nuScenes); category_id is the dataset's own id of the class for a COCO dataset, else the COCO id of
    the vocabulary class (0 where COCO has none: van, cyclist); category_name is the vocabulary name,
    which `read_detections` prefers. Frames are written in frame-id order.
    """
    known = None if dataset is None else {frame.frame_id for frame in dataset.frames}
    own_ids: dict[str, int] = {}
    if dataset is not None and dataset.categories is not None:
        class_map = ClassMap.default()
        for identifier, name in sorted(dataset.categories.items()):
            label = class_map.map("coco", name)
            if label is not None:
                own_ids.setdefault(label, identifier)
    entries = []
    for frame_id in sorted(detections):
        if known is not None and frame_id not in known:
            raise DataError(f"detections for frame {frame_id!r}, which the {dataset.name} dataset does not have",
                            path)
        boxes = detections[frame_id]
        image_id = _coco_image_id(frame_id)
        for (x1, y1, x2, y2), score, label in zip(boxes.xyxy.tolist(), boxes.scores.tolist(), boxes.labels):
            entries.append({"image_id": image_id, "category_id": own_ids.get(label, COCO_ID_OF.get(label, 0)),
                            "category_name": label,
                            "bbox": [round(x1, 3), round(y1, 3), round(x2 - x1, 3), round(y2 - y1, 3)],
                            "score": round(score, 6)})
    write_atomic(Path(path), json.dumps(entries) + "\n")


def write_kitti_results(folder: str | Path, detections: Mapping[str, Boxes]) -> None:
    """Write one KITTI result file per frame (16 fields; 3D fields unknown), each atomically.

    Frames without detections get an empty file, as the KITTI devkit expects. Types are KITTI's names
    where KITTI has the class (Car, Van, Truck, Pedestrian, Cyclist, Tram), else the vocabulary name with
    underscores for spaces ("traffic_light"); `read_detections` maps both back.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for frame_id, boxes in detections.items():
        if not frame_id or "/" in frame_id or "\\" in frame_id or frame_id.startswith("."):
            raise DataError(f"frame id {frame_id!r} cannot be a KITTI result file name", folder)
        lines = []
        for (x1, y1, x2, y2), score, label in zip(boxes.xyxy.tolist(), boxes.scores.tolist(), boxes.labels):
            kitti_type = KITTI_TYPE_OF.get(label) or (vocabulary_name(label) or label).replace(" ", "_")
            lines.append(f"{kitti_type} -1 -1 -10 {x1:.2f} {y1:.2f} {x2:.2f} {y2:.2f} "
                         f"-1 -1 -1 -1000 -1000 -1000 -10 {score:.6f}\n")
        write_atomic(folder / f"{frame_id}.txt", "".join(lines))
