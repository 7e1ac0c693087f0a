"""One vocabulary of road-user classes, and the maps from each dataset's and detector's names to it.

Readers and detectors return vocabulary names only, so `dqi.quality.index` can match a COCO detector's
"person" against a KITTI "Pedestrian". A name that maps to None is not a vocabulary class: readers
drop such ground-truth objects and detections (see docs/datasets.md). `DONTCARE` labels class-less
ignore regions (KITTI `DontCare`); ignore regions that have a class (COCO and BDD100K crowd, BDD100K
"other person") keep it.

The map of a source is looked up by the name in lower case; a name absent from the map that is
itself a vocabulary name (spaces or underscores) maps to itself, so result files written with
vocabulary names (`write_kitti_results`, `write_coco_results`) read back unchanged.
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

from dqi.errors import ConfigError, yaml_problem

VOCABULARY: tuple[str, ...] = (
    "car", "van", "truck", "bus", "train",
    "pedestrian", "cyclist", "motorcycle", "bicycle",
    "traffic light", "traffic sign",
)
DONTCARE = "dontcare"
SOURCES: tuple[str, ...] = ("kitti", "bdd100k", "nuscenes", "nuimages", "coco")

# COCO 2017 detection categories: id -> name (the 80 classes, with COCO's gaps in the ids 1-90).
COCO_CATEGORIES: Mapping[int, str] = MappingProxyType({
    1: "person", 2: "bicycle", 3: "car", 4: "motorcycle", 5: "airplane", 6: "bus", 7: "train", 8: "truck",
    9: "boat", 10: "traffic light", 11: "fire hydrant", 13: "stop sign", 14: "parking meter", 15: "bench",
    16: "bird", 17: "cat", 18: "dog", 19: "horse", 20: "sheep", 21: "cow", 22: "elephant", 23: "bear",
    24: "zebra", 25: "giraffe", 27: "backpack", 28: "umbrella", 31: "handbag", 32: "tie", 33: "suitcase",
    34: "frisbee", 35: "skis", 36: "snowboard", 37: "sports ball", 38: "kite", 39: "baseball bat",
    40: "baseball glove", 41: "skateboard", 42: "surfboard", 43: "tennis racket", 44: "bottle",
    46: "wine glass", 47: "cup", 48: "fork", 49: "knife", 50: "spoon", 51: "bowl", 52: "banana", 53: "apple",
    54: "sandwich", 55: "orange", 56: "broccoli", 57: "carrot", 58: "hot dog", 59: "pizza", 60: "donut",
    61: "cake", 62: "chair", 63: "couch", 64: "potted plant", 65: "bed", 67: "dining table", 70: "toilet",
    72: "tv", 73: "laptop", 74: "mouse", 75: "remote", 76: "keyboard", 77: "cell phone", 78: "microwave",
    79: "oven", 80: "toaster", 81: "sink", 82: "refrigerator", 84: "book", 85: "clock", 86: "vase",
    87: "scissors", 88: "teddy bear", 89: "hair drier", 90: "toothbrush",
})

_NUSCENES = {
    "vehicle.car": "car", "vehicle.truck": "truck", "vehicle.construction": "truck",
    "vehicle.bus.bendy": "bus", "vehicle.bus.rigid": "bus", "vehicle.motorcycle": "motorcycle",
    "vehicle.bicycle": "bicycle", "vehicle.trailer": None,
    "vehicle.emergency.ambulance": None, "vehicle.emergency.police": None, "vehicle.ego": None,
    "human.pedestrian.adult": "pedestrian", "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian", "human.pedestrian.police_officer": "pedestrian",
    "human.pedestrian.personal_mobility": None, "human.pedestrian.stroller": None,
    "human.pedestrian.wheelchair": None,
    "animal": None, "movable_object.barrier": None, "movable_object.trafficcone": None,
    "movable_object.pushable_pullable": None, "movable_object.debris": None,
    "static_object.bicycle_rack": None, "flat.driveable_surface": None,
}

# source -> {source name (lower case) -> vocabulary name or None}
_DEFAULT: dict[str, dict[str, str | None]] = {
    "kitti": {
        "car": "car", "van": "van", "truck": "truck", "pedestrian": "pedestrian",
        "person_sitting": "pedestrian", "cyclist": "cyclist", "tram": "train", "misc": None,
        "bus": "bus",  # not a KITTI class: `dqi synth` writes it
    },
    "bdd100k": {
        "car": "car", "truck": "truck", "bus": "bus", "train": "train", "pedestrian": "pedestrian",
        "rider": "cyclist", "motorcycle": "motorcycle", "bicycle": "bicycle",
        "traffic light": "traffic light", "traffic sign": "traffic sign",
        # the toolkit's det.toml [name_mapping] (bdd100k 1.0.1): older names, and van/caravan counted as cars
        "person": "pedestrian", "bike": "bicycle", "motor": "motorcycle", "van": "car", "caravan": "car",
        # det.toml [ignored_mapping]: ignore regions of a class (dqi.datasets.bdd100k.IGNORED_MAPPING)
        "other vehicle": None, "other person": None, "trailer": None,
    },
    "nuscenes": dict(_NUSCENES),
    "nuimages": dict(_NUSCENES),
    "coco": {
        **{name: None for name in COCO_CATEGORIES.values()},
        "person": "pedestrian", "bicycle": "bicycle", "car": "car", "motorcycle": "motorcycle", "bus": "bus",
        "train": "train", "truck": "truck", "traffic light": "traffic light", "stop sign": "traffic sign",
        # Darknet's coco.names spells six of COCO's names its own way
        "motorbike": "motorcycle", "aeroplane": None, "sofa": None, "pottedplant": None, "diningtable": None,
        "tvmonitor": None,
    },
}


def vocabulary_name(name: str) -> str | None:
    """`name` as a vocabulary name ("Traffic_Light" -> "traffic light"), or None when it is not one."""
    key = name.strip().lower().replace("_", " ")
    return key if key in VOCABULARY else None


@dataclass(frozen=True)
class ClassMap:
    """Maps (source, name) to a vocabulary name or None.

    Attributes:
        tables: source -> {lower-case source name -> vocabulary name or None}.
    """

    tables: Mapping[str, Mapping[str, str | None]]

    def __post_init__(self) -> None:
        frozen = {source: MappingProxyType(dict(table)) for source, table in self.tables.items()}
        object.__setattr__(self, "tables", MappingProxyType(frozen))

    def __reduce__(self):
        # mappingproxies cannot be pickled; worker processes may need the map
        return (ClassMap, ({source: dict(table) for source, table in self.tables.items()},))

    @classmethod
    def default(cls) -> ClassMap:
        """The project's map (docs/datasets.md lists it)."""
        return cls(_DEFAULT)

    @classmethod
    def from_yaml(cls, path: str | Path) -> ClassMap:
        """The default map with the entries of a YAML file laid over it.

        The file holds one mapping per source, `{kitti: {Tram: null, Misc: car}, coco: {...}}`, whose
        values are vocabulary names or null (drop); an optional top-level `base: empty` starts from no
        entries instead of the defaults. Unknown keys, sources and vocabulary names raise ConfigError.
        """
        import yaml

        from dqi._util.config import load_yaml

        path = Path(path)
        try:
            data = load_yaml(path.read_text(encoding="utf-8"))
        except OSError as error:
            raise ConfigError(f"cannot read class map {path}: {error.strerror or error}") from error
        except yaml.YAMLError as error:
            raise ConfigError(f"{path}: not valid YAML: {yaml_problem(error)}") from None
        data = {} if data is None else data
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: a class map is a mapping of source -> {{name: vocabulary name}}")
        base = data.pop("base", "default")
        if base not in ("default", "empty"):
            raise ConfigError(f"{path}: base must be 'default' or 'empty', got {base!r}")
        tables = {source: dict(_DEFAULT[source]) if base == "default" else {} for source in SOURCES}
        for source, entries in data.items():
            if source not in SOURCES:
                raise ConfigError(f"{path}: unknown key {source!r}{_did_you_mean(str(source), (*SOURCES, 'base'))}")
            if not isinstance(entries, dict):
                raise ConfigError(f"{path}: {source} must map names to vocabulary names, got {entries!r}")
            for name, target in entries.items():
                if target is not None and (not isinstance(target, str) or vocabulary_name(target) is None):
                    raise ConfigError(f"{path}: {source}.{name}: {target!r} is not a vocabulary class"
                                      f"{_did_you_mean(str(target), VOCABULARY)}; the vocabulary is "
                                      f"{', '.join(VOCABULARY)} (or null to drop)")
                tables[source][str(name).strip().lower()] = None if target is None else vocabulary_name(target)
        return cls(tables)

    def map(self, source: str, name: str) -> str | None:
        """The vocabulary name of `name` in `source` ('kitti', 'bdd100k', 'nuscenes', 'nuimages', 'coco').

        Returns None for a name that is not a vocabulary class (callers drop it).
        """
        table = self.tables.get(source)
        if table is None:
            raise ConfigError(f"unknown class-map source {source!r}{_did_you_mean(source, tuple(self.tables))}")
        key = name.strip().lower()
        if key in table:
            return table[key]
        return vocabulary_name(key)


def _did_you_mean(word: str, choices: tuple[str, ...]) -> str:
    close = difflib.get_close_matches(word, choices, n=3)
    return f" (did you mean {', '.join(close)}?)" if close else ""
