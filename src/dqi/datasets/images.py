"""`images:DIR` or `images:GLOB`: a user's own photos or a dash-cam dump, with no ground truth.

DIR takes the images directly in the folder (not its subfolders); GLOB is a pattern (quote it in the
shell; `**` recurses). Images are the files with an image extension (`IMAGE_EXTENSIONS`); `image_files`
lists them in natural order of their paths (`frame_2.jpg` before `frame_10.jpg`, the order `dqi predict`
and `dqi monitor` play them in), and the dataset's frames, like every dataset's, are sorted by frame id
(`Dataset.frames`). A frame's id is its path relative to the
root (DIR, or the folder a GLOB starts in) without the extension, so `a/b/0001.jpg` under root `a` is
`b/0001`; two files that differ only in their extension are refused, as their ids would clash.

Such a dataset has `has_ground_truth = False`: `dqi detect`, `dqi label --mode all`, `dqi predict` and
`dqi monitor` need none; `dqi artifacts` takes the clean frames' confident detections as ground truth.
"""

from __future__ import annotations

import glob
import os
import re
from pathlib import Path

from dqi.datasets.base import Dataset, file_inside, image_size
from dqi.datasets.classmap import ClassMap
from dqi.errors import ConfigError, DataError
from dqi.types import Frame

IMAGE_EXTENSIONS = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm"})
SYNTAX = "images:DIR (the images in a folder) or images:'GLOB' (a pattern such as 'drive/**/*.jpg')"


def natural_key(path: str | Path) -> list:
    """Sort key in which numbers compare as numbers: frame_2 before frame_10."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", str(path))]


def image_files(spec: str | Path) -> tuple[Path, list[Path]]:
    """(root, image files in natural order) of a folder or a glob pattern.

    Raises:
        ConfigError when the folder does not exist or the pattern matches nothing; DataError when the
        folder holds no images.
    """
    text = str(spec)
    path = Path(text).expanduser()
    if path.is_dir():
        files = [p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS]
        if not files:
            raise DataError(f"no images ({', '.join(sorted(IMAGE_EXTENSIONS))}) in the folder", path)
        return path.resolve(), sorted((file_inside(path, p, "image") for p in files), key=natural_key)
    if not glob.has_magic(text):
        raise ConfigError(f"images:{text}: no such folder (expected {SYNTAX})")
    pattern = os.path.expanduser(text)
    matches = [Path(p) for p in glob.glob(pattern, recursive=True)
               if os.path.isfile(p) and Path(p).suffix.lower() in IMAGE_EXTENSIONS]
    if not matches:
        raise ConfigError(f"images:{text}: the pattern matches no image files ({', '.join(sorted(IMAGE_EXTENSIONS))})")
    root = _fixed_prefix(pattern)
    inside = (file_inside(root, p, "image") for p in matches)
    return root, sorted(inside, key=lambda p: natural_key(p.relative_to(root)))


def _fixed_prefix(pattern: str) -> Path:
    """The folder a glob pattern starts in: its leading parts without wildcards."""
    parts = Path(pattern).parts
    fixed = []
    for part in parts[:-1]:
        if glob.has_magic(part):
            break
        fixed.append(part)
    return Path(*fixed).resolve() if fixed else Path.cwd().resolve()


def open_images(spec: str, class_map: ClassMap | None = None) -> Dataset:
    """The `images:` dataset of a folder or glob (`class_map` is unused: there are no labels to map)."""
    root, files = image_files(spec)
    frames, seen = [], {}
    for path in files:
        relative = path.relative_to(root)
        frame_id = relative.with_suffix("").as_posix()
        if frame_id in seen:
            raise DataError(f"{seen[frame_id].name} and {path.name} would both be frame {frame_id!r}: rename one "
                            "or pick one kind with a pattern (images:'DIR/*.jpg')", path)
        seen[frame_id] = path
        width, height = image_size(path)
        frames.append(Frame(frame_id=frame_id, image_path=str(path), width=width, height=height,
                            relative_path=relative.as_posix()))
    return Dataset("images", root, frames, _no_ground_truth, has_ground_truth=False)


def _no_ground_truth(frame: Frame):
    raise AssertionError("Dataset.ground_truth refuses datasets without ground truth before calling this")
