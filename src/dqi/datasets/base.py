"""The one `Dataset` every reader returns, and the checks shared by readers of labels and detections."""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from types import MappingProxyType

import numpy as np

from dqi._util.files import read_json  # noqa: F401 - the readers' JSON reader, one for every command
from dqi._util.images import read_header
from dqi.errors import ConfigError, DataError
from dqi.types import Boxes, Frame, GroundTruth


class Dataset:
    """Frames of one dataset and lazy access to their ground truth.

    Attributes:
        name: format name ('kitti', 'bdd100k', 'nuscenes', 'nuimages', 'coco', 'images').
        root: image root; `Frame.relative_path` is relative to it.
        frames: all frames, sorted by frame_id.
        attribute_names: names of the attributes the frames carry (`Frame.attributes` keys).
        categories: COCO datasets only: category id -> category name, as the annotation file gives them.
        has_ground_truth: False for plain images (`images:DIR`): `ground_truth()` then raises ConfigError.
    """

    def __init__(self, name: str, root: Path, frames: Sequence[Frame],
                 load_ground_truth: Callable[[Frame], GroundTruth], *,
                 attribute_names: Sequence[str] = (), categories: Mapping[int, str] | None = None,
                 has_ground_truth: bool = True) -> None:
        self.name = name
        self.root = Path(root)
        self.frames: tuple[Frame, ...] = tuple(sorted(frames, key=lambda frame: frame.frame_id))
        self._by_id = {frame.frame_id: frame for frame in self.frames}
        assert len(self._by_id) == len(self.frames), "readers give unique frame ids"
        self._load_ground_truth = load_ground_truth
        self.attribute_names: tuple[str, ...] = tuple(attribute_names)
        self._categories = None if categories is None else dict(categories)
        self.has_ground_truth = bool(has_ground_truth)

    @property
    def categories(self) -> Mapping[int, str] | None:
        return None if self._categories is None else MappingProxyType(self._categories)

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self) -> Iterator[Frame]:
        return iter(self.frames)

    def __repr__(self) -> str:
        return f"Dataset({self.name!r}, root={str(self.root)!r}, frames={len(self.frames)})"

    def frame(self, frame_id: str) -> Frame:
        """The frame of that id; KeyError (naming the dataset) when there is none."""
        try:
            return self._by_id[frame_id]
        except KeyError:
            raise KeyError(f"{self.name} dataset at {self.root} has no frame {frame_id!r}") from None

    def ground_truth(self, frame: Frame | str) -> GroundTruth:
        """Annotated objects of a frame, parsed on each call; DataError names the file and line at fault."""
        if not self.has_ground_truth:
            raise ConfigError(f"the {self.name} dataset at {self.root} has no ground truth (label with --mode all; "
                              "dqi artifacts takes the clean frames' detections instead: --pseudo-ground-truth)")
        if isinstance(frame, str):
            frame = self.frame(frame)
        return self._load_ground_truth(frame)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the image file's header without decoding it; (0, 0) when unreadable.

    Any failure of the header read (`dqi._util.images.read_header`: missing, not an image, a forged
    header, a decompression bomb) leaves the frame in the dataset with size (0, 0); it fails, frame by
    frame, when a command reads its pixels with `read_bgr`, which refuses the same files.
    """
    try:
        return read_header(path)
    except DataError:
        return 0, 0


def image_inside(root: Path, name: str, path: Path | str, where: str) -> Path:
    """`root / name`, resolved; DataError (naming the annotation file and the entry) when it leaves `root`.

    Annotation files are untrusted: a `file_name` of "../../secret.png" or an absolute path must not make
    a command read, store or draw a file outside the dataset's image folder.
    """
    base = Path(root).resolve()
    target = (base / name).resolve()
    if not target.is_relative_to(base):
        raise DataError(f"{where}: image {name!r} lies outside the image folder {base}", path)
    return target


def file_inside(root: Path, path: Path, what: str = "file", *, root_name: str = "the dataset root") -> Path:
    """`path` resolved; DataError naming `path` when it, or a link on its way, leads out of `root` or loops.

    The one rule for files found by listing a folder the user named (an image folder, label files, the
    folders of `dqi report`): a symlink out of it is refused, never read, so no command copies or embeds
    what lies elsewhere. `root_name` says what `root` is in the message.
    """
    base = Path(root).resolve()
    try:
        target = Path(path).resolve()
    except (RuntimeError, OSError) as error:  # a link that points back at itself (RuntimeError before 3.13)
        raise DataError(f"{what} is a symlink that loops ({error})", path) from None
    if not target.is_relative_to(base):
        raise DataError(f"{what} is a link to {target}, outside {root_name} {base}: copy the file in, or "
                        "name a root that holds it", path)
    return target


def image_dimension(entry, key: str, path: Path, index: int, what: str = "entry") -> int:
    """A positive `width`/`height` of an annotation file's image entry (0 would turn off box checks)."""
    value = field(entry, key, path, index, int, what)
    if value < 1:
        raise DataError(f"{what} {index} has {key} {value}; an image is at least 1 pixel", path)
    return value


def number(text, path: Path | str, line: int | None, what: str, where: str = "") -> float:
    """A finite float from a text or JSON field, else DataError."""
    if isinstance(text, bool):
        raise DataError(f"{where}{what} is not a number: {text!r}", path, line)
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise DataError(f"{where}{what} is not a number: {text!r}", path, line) from None
    if not math.isfinite(value):
        raise DataError(f"{where}{what} is not finite: {text!r}", path, line)
    return value


def check_box(box: Sequence[float], width: int, height: int, path: Path | str, line: int | None,
              where: str = "") -> tuple[float, float, float, float]:
    """Validate an xyxy box and clip it to a width x height image (no clipping when the size is 0).

    Raises DataError for x2 < x1, y2 < y1, or a box wholly outside the image. A box that only reaches
    past the border is valid (detectors often return such boxes) and comes back clipped.
    """
    x1, y1, x2, y2 = box
    if x2 < x1 or y2 < y1:
        raise DataError(f"{where}box has x2 < x1 or y2 < y1: [{x1:g}, {y1:g}, {x2:g}, {y2:g}]", path, line)
    if width > 0 and height > 0:
        if x2 <= 0 or y2 <= 0 or x1 >= width or y1 >= height:
            raise DataError(f"{where}box [{x1:g}, {y1:g}, {x2:g}, {y2:g}] lies wholly outside the "
                            f"{width}x{height} image", path, line)
        x1, x2 = min(max(x1, 0.0), width), min(max(x2, 0.0), width)
        y1, y2 = min(max(y1, 0.0), height), min(max(y2, 0.0), height)
    return x1, y1, x2, y2


def boxes_from_rows(rows: list[tuple[tuple[float, float, float, float], float, str]]) -> Boxes:
    """Boxes from (xyxy, score, label) rows."""
    if not rows:
        return Boxes.empty()
    return Boxes(np.array([row[0] for row in rows], np.float32), np.array([row[1] for row in rows], np.float32),
                 tuple(row[2] for row in rows))


def make_ground_truth(rows: list[tuple]) -> GroundTruth:
    """GroundTruth from (xyxy, label, ignore, truncation, occlusion[, source label[, track id]]) rows."""
    if not rows:
        return GroundTruth.empty()
    return GroundTruth(np.array([row[0] for row in rows], np.float32), tuple(row[1] for row in rows),
                       ignore=np.array([row[2] for row in rows], bool),
                       truncation=np.array([row[3] for row in rows], np.float32),
                       occlusion=np.array([row[4] for row in rows], np.float32),
                       source_labels=tuple(row[5] if len(row) > 5 else "" for row in rows),
                       track_ids=np.array([row[6] if len(row) > 6 else -1 for row in rows], np.int64))


def field(entry, key: str, path: Path, index: int, kinds: type | tuple[type, ...], what: str = "entry"):
    """entry[key] checked to be of `kinds`, else DataError naming the entry index."""
    if not isinstance(entry, dict):
        raise DataError(f"{what} {index} is not a JSON object: {_short(entry)}", path)
    if key not in entry:
        raise DataError(f"{what} {index} has no {key!r}: {_short(entry)}", path)
    value = entry[key]
    if not isinstance(value, kinds) or isinstance(value, bool) and bool not in _as_tuple(kinds):
        raise DataError(f"{what} {index}: {key!r} has the wrong type: {_short(value)}", path)
    return value


def _as_tuple(kinds) -> tuple:
    return kinds if isinstance(kinds, tuple) else (kinds,)


def _short(value, limit: int = 120) -> str:
    text = json.dumps(value, default=str) if not isinstance(value, str) else repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def split_spec(spec: str | Path) -> tuple[Path, Path | None]:
    """`ANNOTATIONS@IMAGES` -> (annotations, images); a path that exists as written -> (path, None)."""
    text = str(spec)
    if Path(text).expanduser().exists() or "@" not in text:
        return Path(text).expanduser(), None
    annotations, images = text.rsplit("@", 1)
    return Path(annotations).expanduser(), Path(images).expanduser()


def camera_of(filename: str) -> str:
    """nuScenes/nuImages camera channel from a path like `samples/CAM_FRONT/x.jpg` ('' when absent)."""
    parts = Path(filename).parts
    return parts[1] if len(parts) >= 3 and parts[0] in ("samples", "sweeps") else ""
