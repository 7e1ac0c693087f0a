"""Dataset readers: one per public format, all returning the same `Dataset` of `Frame`s.

Spec strings (docs/datasets.md): `kitti:ROOT`, `kitti-tracking:ROOT[:SEQ,SEQ]`, `bdd100k:LABELS.json@IMAGES`
or `bdd100k:ROOT`, `nuscenes:image_annotations.json@DATAROOT` or `nuscenes:DATAROOT`, `nuimages:TABLES@DATAROOT`
or `nuimages:DATAROOT`, `coco:ANNOTATIONS.json@IMAGES` or `coco:ROOT`; `images:DIR` or `images:GLOB` for plain
images without ground truth.
"""

from __future__ import annotations

import difflib
import importlib
from pathlib import Path

from dqi.datasets.base import Dataset
from dqi.datasets.classmap import ClassMap
from dqi.datasets.detections import read_detections, write_coco_results, write_kitti_results
from dqi.datasets.split import split_frames
from dqi.errors import ConfigError

__all__ = ["FORMATS", "Dataset", "open_dataset", "read_detections", "split_frames", "write_coco_results",
           "write_kitti_results"]

# format -> (module, opener, spec syntax shown in errors)
FORMATS: dict[str, tuple[str, str, str]] = {
    "kitti": ("dqi.datasets.kitti", "open_kitti", "kitti:ROOT (ROOT/image_2/*.png, ROOT/label_2/*.txt)"),
    "kitti-tracking": ("dqi.datasets.kitti_tracking", "open_kitti_tracking",
                       "kitti-tracking:ROOT[:SEQ,SEQ] (ROOT/image_02/SSSS/*.png, ROOT/label_02/SSSS.txt)"),
    "bdd100k": ("dqi.datasets.bdd100k", "open_bdd100k", "bdd100k:LABELS.json@IMAGE_DIR or bdd100k:ROOT"),
    "nuscenes": ("dqi.datasets.nuscenes", "open_nuscenes",
                 "nuscenes:image_annotations.json@DATAROOT or nuscenes:DATAROOT"),
    "nuimages": ("dqi.datasets.nuscenes", "open_nuimages", "nuimages:TABLES_DIR@DATAROOT or nuimages:DATAROOT"),
    "coco": ("dqi.datasets.coco", "open_coco", "coco:ANNOTATIONS.json@IMAGE_DIR or coco:ROOT"),
    "images": ("dqi.datasets.images", "open_images", "images:DIR or images:GLOB (no ground truth)"),
}


def open_dataset(spec: str, *, class_map: ClassMap | None = None) -> Dataset:
    """Open a dataset from a spec string `FORMAT:PATH` (see docs/datasets.md for each format's PATH).

    Raises ConfigError for an unknown format or a path of the wrong layout, DataError for malformed files.
    A spec that is a plain folder (no `FORMAT:`) is refused with a hint to write `images:DIR`.
    """
    name, sep, rest = spec.partition(":")
    name = name.strip().lower()
    if not sep or not rest:
        hint = f" (a folder of images without labels: images:{spec})" if Path(spec).expanduser().is_dir() else ""
        raise ConfigError(f"dataset spec {spec!r} must be FORMAT:PATH{hint}, one of: "
                          + "; ".join(syntax for _, _, syntax in FORMATS.values()))
    if name not in FORMATS:
        close = difflib.get_close_matches(name, list(FORMATS), n=3)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise ConfigError(f"unknown dataset format {name!r} in {spec!r}{hint}; formats: {', '.join(FORMATS)}")
    module_name, opener, syntax = FORMATS[name]
    # a glob pattern, and a tracking root with its sequences (ROOT:SEQ,SEQ), are checked by their openers
    if name not in ("images", "kitti-tracking") and not Path(rest).expanduser().exists():
        for part in rest.rsplit("@", 1):
            if not Path(part).expanduser().exists():
                raise ConfigError(f"{spec}: {part} does not exist (expected {syntax})")
    module = importlib.import_module(module_name)
    return getattr(module, opener)(rest, class_map or ClassMap.default())
