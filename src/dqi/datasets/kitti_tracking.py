"""KITTI tracking: `image_02/SSSS/FFFFFF.png` + `label_02/SSSS.txt`, frames of sequences in time order.

`kitti-tracking:ROOT` reads ROOT/image_02 (or ROOT/training/image_02, the layout KITTI ships and
`dqi synth --drive` writes); `kitti-tracking:ROOT:0003,0007` only those sequences (numbers, zero-padded to
the folders' names). A frame's id is `SSSS_FFFFFF` (sequence, frame): unique across sequences, sorted in
time order within each, and a plain file name (KITTI result files, detection journals). Its attributes:
`sequence`, `frame` (the index in the sequence), `timestamp` (seconds: frame / fps, fps from drives.csv,
else 10, KITTI's rate); for a folder of `dqi synth --drive`, also `episode` (the kind of the failure
episode the frame is in, "" for none) and `episode_intensity` (in [0, 1], `Episode.intensity`).

A label line has 17 space-separated fields (the tracking devkit's readme): frame, track id, type,
truncated, occluded, alpha, bbox left top right bottom (pixels), dimensions h w l, location x y z,
rotation_y; result files add an 18th, score. Truncation is a float in [0, 1] (the readme's current
wording; KITTI's own files write the levels 0, 1, 2 there, read as they are); 2 marks an object the
annotators chose to ignore, read as an ignore region of its class; DontCare lines (track id -1, truncation
and occlusion -1) are ignore regions of any class. `GroundTruth.track_ids` holds the track ids (-1 for
ignore regions). A malformed line is a DataError naming the file and line.

`read_schedule(ROOT)` and `read_drives(ROOT)` read the failure episodes and drives of a `dqi synth
--drive` folder; `iter_drives(dataset)` yields each sequence's frames in order with its episodes, what
a study of a monitor in time walks through.
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from functools import lru_cache, partial
from pathlib import Path

from dqi.datasets.base import Dataset, check_box, file_inside, image_size, make_ground_truth, number
from dqi.datasets.classmap import DONTCARE, ClassMap
from dqi.errors import ConfigError, DataError
from dqi.types import Frame, GroundTruth

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
DEFAULT_FPS = 10.0  # KITTI's camera rate
SYNTAX = "kitti-tracking:ROOT or kitti-tracking:ROOT:SEQ,SEQ (ROOT/image_02/SSSS/*.png, ROOT/label_02/SSSS.txt)"
_FIELDS = ("frame", "track id", "type", "truncated", "occluded", "alpha", "left", "top", "right", "bottom",
           "height", "width", "length", "x", "y", "z", "rotation_y", "score")
_SUBSET = re.compile(r"^\d{1,9}(,\d{1,9})*$")


@dataclass(frozen=True)
class Episode:
    """One failure episode of a drive (a row of `schedule.csv`, `dqi.synth.drive`)."""

    sequence: str  # the drive's folder name, SSSS
    index: int  # its number within the drive
    kind: str
    start_frame: int  # the first frame it touches
    end_frame: int  # the last frame it touches (inclusive)
    severity: float  # peak, in [0, 1]
    ramp_in_frames: int
    ramp_out_frames: int
    fps: float = DEFAULT_FPS

    @property
    def start_s(self) -> float:
        return self.start_frame / self.fps

    @property
    def end_s(self) -> float:
        return self.end_frame / self.fps

    def intensity(self, frame: int) -> float:
        """0 outside [start_frame, end_frame]; inside, a linear ramp in and out, 1 between them."""
        if not self.start_frame <= frame <= self.end_frame:
            return 0.0
        return min(1.0, (frame - self.start_frame + 1) / (self.ramp_in_frames + 1),
                   (self.end_frame - frame + 1) / (self.ramp_out_frames + 1))

    def __contains__(self, frame: int) -> bool:
        return self.start_frame <= frame <= self.end_frame


@dataclass(frozen=True)
class DriveInfo:
    """A row of `drives.csv`."""

    sequence: str
    frames: int
    fps: float
    clean: bool
    seed: int
    attributes: dict  # the other columns, as text


@dataclass(frozen=True)
class DriveFrames:
    """A sequence's frames in time order, with its failure episodes (none for a clean drive or plain KITTI)."""

    sequence: str
    frames: tuple[Frame, ...]
    episodes: tuple[Episode, ...]
    fps: float

    def episode_at(self, frame: int) -> Episode | None:
        """The episode that touches frame index `frame`, None for none."""
        return next((episode for episode in self.episodes if frame in episode), None)


def find_root(path: Path) -> Path:
    """The folder holding `image_02`: PATH itself or PATH/training."""
    for candidate in (path, path / "training"):
        if (candidate / "image_02").is_dir():
            return candidate
    raise ConfigError(f"kitti-tracking:{path}: no image_02 folder in {path} or {path / 'training'} "
                      f"(expected {SYNTAX})")


def split_spec(spec: str | Path) -> tuple[Path, tuple[str, ...] | None]:
    """`ROOT` or `ROOT:SEQ,SEQ` -> (root, the sequence numbers asked for or None for all)."""
    text = str(spec)
    if not Path(text).expanduser().exists() and ":" in text:
        root, _, subset = text.rpartition(":")
        if _SUBSET.match(subset):
            return Path(root).expanduser(), tuple(dict.fromkeys(subset.split(",")))
    return Path(text).expanduser(), None


def _sequences(images: Path, root: Path, subset: tuple[str, ...] | None) -> list[Path]:
    folders = sorted(p for p in images.iterdir() if p.is_dir() and not p.name.startswith("."))
    for folder in folders:
        file_inside(root, folder, "sequence folder")
    if subset is None:
        return folders
    by_number = {int(p.name): p for p in folders if p.name.isdigit()}
    missing = [s for s in subset if int(s) not in by_number]
    if missing:
        raise ConfigError(f"kitti-tracking: no sequence {', '.join(missing)} in {images} (sequences: "
                          f"{', '.join(p.name for p in folders) or 'none'})")
    return [by_number[int(s)] for s in subset]


def open_kitti_tracking(spec: str | Path, class_map: ClassMap) -> Dataset:
    """Open a KITTI tracking folder (`kitti-tracking:ROOT[:SEQ,SEQ]`; module docstring).

    Frame sizes come from the image headers. A sequence's label file is parsed on the first
    `ground_truth` call of one of its frames (and again when it changes); a missing one raises DataError
    then, so a `testing` folder opens too.
    """
    path, subset = split_spec(spec)
    if not path.exists():
        raise ConfigError(f"kitti-tracking:{spec}: {path} does not exist (expected {SYNTAX})")
    root = find_root(path)
    images = root / "image_02"
    drives = {drive.sequence: drive for drive in read_drives(root)}
    schedule = read_schedule(root) if (root / "schedule.csv").is_file() else None
    frames = []
    for folder in _sequences(images, root, subset):
        fps = drives[folder.name].fps if folder.name in drives else DEFAULT_FPS
        episodes = schedule.get(folder.name, ()) if schedule is not None else ()
        for image_path in sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()):
            file_inside(root, image_path, "image")
            if not image_path.stem.isdigit():
                raise DataError(f"image {image_path.name!r} of sequence {folder.name} is not named by its frame "
                                "number (000000.png, ...)", image_path)
            index = int(image_path.stem)
            attributes = {"sequence": folder.name, "frame": str(index), "timestamp": f"{index / fps:.3f}"}
            if schedule is not None:
                episode = next((e for e in episodes if index in e), None)
                attributes["episode"] = episode.kind if episode is not None else ""
                attributes["episode_intensity"] = f"{episode.intensity(index):.4f}" if episode is not None else "0"
            width, height = image_size(image_path)
            frames.append(Frame(frame_id=f"{folder.name}_{image_path.stem}", image_path=str(image_path.resolve()),
                                width=width, height=height, relative_path=image_path.relative_to(images).as_posix(),
                                attributes=attributes))
    ids = [frame.frame_id for frame in frames]
    if len(set(ids)) != len(ids):
        twice = sorted({i for i in ids if ids.count(i) > 1})
        raise DataError(f"two images share the frame id {twice[0]!r} (one frame number, two image types)", images)
    names = ("sequence", "frame", "timestamp") + (("episode", "episode_intensity") if schedule is not None else ())
    return Dataset("kitti-tracking", images.resolve(), frames, partial(_load, root, class_map), attribute_names=names)


def _load(root: Path, class_map: ClassMap, frame: Frame) -> GroundTruth:
    sequence = frame.attributes["sequence"]
    path = root / "label_02" / f"{sequence}.txt"
    if path.exists():
        file_inside(root, path, "label file")
    try:
        stat = path.stat()
    except FileNotFoundError:
        raise DataError(f"label file of sequence {sequence} not found (frame {frame.frame_id!r})", path) from None
    except OSError as error:
        raise DataError(f"cannot read label file: {error}", path) from None
    by_frame = _parsed(str(path), stat.st_mtime_ns, stat.st_size)
    rows = [_row(obj, path, line, frame, class_map) for line, obj in by_frame.get(int(frame.attributes["frame"]), ())]
    return make_ground_truth([row for row in rows if row is not None])


@dataclass(frozen=True)
class TrackingObject:
    """One parsed label line."""

    frame: int
    track_id: int
    type: str
    box: tuple[float, float, float, float]
    truncated: float  # NaN for DontCare
    occluded: float  # NaN for DontCare
    score: float | None


def parse_line(text: str, path: Path | str, line: int, fields: tuple[int, ...] = (17, 18)) -> TrackingObject:
    """Parse one KITTI tracking label or result line; DataError names the file, line and field at fault."""
    parts = text.split()
    if len(parts) not in fields:
        expected = " or ".join(str(n) for n in fields)
        raise DataError(f"expected {expected} space-separated fields (frame, track id, type, truncated, ...), "
                        f"got {len(parts)}", path, line)
    frame, track = (number(parts[i], path, line, f"field {i + 1} ({_FIELDS[i]})") for i in (0, 1))
    if frame != int(frame) or frame < 0:
        raise DataError(f"field 1 (frame) must be a frame number >= 0, got {parts[0]}", path, line)
    if track != int(track) or track < -1:
        raise DataError(f"field 2 (track id) must be an integer >= -1, got {parts[1]}", path, line)
    values = [number(part, path, line, f"field {i + 4} ({_FIELDS[i + 3]})") for i, part in enumerate(parts[3:])]
    truncated, occluded = values[0], values[1]
    if not (0.0 <= truncated <= 1.0 or truncated in (-1.0, 2.0)):
        raise DataError(f"field 4 (truncated) must lie in [0, 1], be 2 (an ignored object) or -1 (DontCare), got "
                        f"{parts[3]}", path, line)
    if occluded not in (-1.0, 0.0, 1.0, 2.0, 3.0):
        raise DataError(f"field 5 (occluded) must be 0, 1, 2 or 3 (or -1 for DontCare), got {parts[4]}", path, line)
    return TrackingObject(frame=int(frame), track_id=int(track), type=parts[2],
                          box=(values[3], values[4], values[5], values[6]),
                          truncated=math.nan if truncated < 0 else truncated,
                          occluded=math.nan if occluded < 0 else occluded,
                          score=values[14] if len(values) == 15 else None)


@lru_cache(maxsize=4)
def _parsed(path: str, mtime_ns: int, size: int) -> dict[int, tuple[tuple[int, TrackingObject], ...]]:
    """frame -> ((line number, object), ...) of a label file, checked whole (cached while it is unchanged)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise DataError(f"cannot read label file: {error}", path) from None
    by_frame: dict[int, list[tuple[int, TrackingObject]]] = {}
    for line, content in enumerate(text.splitlines(), start=1):
        if content.strip():
            obj = parse_line(content, path, line)
            by_frame.setdefault(obj.frame, []).append((line, obj))
    return {frame: tuple(items) for frame, items in by_frame.items()}


def _row(obj: TrackingObject, path: Path, line: int, frame: Frame, class_map: ClassMap):
    box = check_box(obj.box, frame.width, frame.height, path, line)
    if obj.type == "DontCare":
        return box, DONTCARE, True, math.nan, math.nan, obj.type, -1
    if math.isnan(obj.truncated):
        raise DataError(f"a {obj.type} object needs a truncation in [0, 1] (or 2); -1 is for DontCare only", path, line)
    label = class_map.map("kitti", obj.type)
    if label is None:
        return None
    if obj.truncated == 2.0:  # ignored by the annotators: neither found nor missed
        return box, label, True, math.nan, obj.occluded, obj.type, obj.track_id
    return box, label, False, obj.truncated, obj.occluded, obj.type, obj.track_id


# ------------------------------------------------------------------------------- drives and schedule

def _root_of(root: str | Path) -> Path:
    path = Path(root).expanduser()
    for candidate in (path, path / "training"):
        if (candidate / "image_02").is_dir() or (candidate / "drives.csv").is_file():
            return candidate
    return path


def _csv_rows(path: Path, required: tuple[str, ...]) -> list[tuple[int, dict[str, str]]]:
    try:
        with open(path, newline="", encoding="utf-8-sig") as handle:
            reader = csv.DictReader(handle)
            missing = [name for name in required if name not in (reader.fieldnames or ())]
            if missing:
                raise DataError(f"no {', '.join(missing)} column (columns: {', '.join(reader.fieldnames or [])})",
                                path, 1)
            rows = []
            for row in reader:
                if None in row or any(value is None for value in row.values()):
                    raise DataError(f"expected {len(reader.fieldnames)} columns", path, reader.line_num)
                rows.append((reader.line_num, row))
            return rows
    except (OSError, UnicodeDecodeError, csv.Error) as error:
        raise DataError(f"cannot read: {error}", path) from None


def _int(text: str, path: Path, line: int, what: str, low: int = 0) -> int:
    value = number(text, path, line, what)
    if value != int(value) or value < low:
        raise DataError(f"{what} must be an integer >= {low}, got {text!r}", path, line)
    return int(value)


def read_drives(root: str | Path) -> tuple[DriveInfo, ...]:
    """The drives of a `dqi synth --drive` folder (ROOT or ROOT/training holds drives.csv); () when it has none."""
    path = _root_of(root) / "drives.csv"
    if not path.is_file():
        return ()
    out = []
    for line, row in _csv_rows(path, ("drive", "frames", "fps", "clean", "seed")):
        fps = number(row["fps"], path, line, "fps")
        if fps <= 0:
            raise DataError(f"fps must be positive, got {row['fps']!r}", path, line)
        if row["clean"] not in ("0", "1"):
            raise DataError(f"clean must be 0 or 1, got {row['clean']!r}", path, line)
        out.append(DriveInfo(sequence=row["drive"], frames=_int(row["frames"], path, line, "frames"), fps=fps,
                             clean=row["clean"] == "1", seed=_int(row["seed"], path, line, "seed"),
                             attributes={k: v for k, v in row.items()
                                         if k not in ("drive", "frames", "fps", "clean", "seed")}))
    return tuple(out)


def read_schedule(root: str | Path) -> dict[str, tuple[Episode, ...]]:
    """sequence -> its failure episodes in time order, for every drive of drives.csv (clean ones: ()).

    ROOT is the folder `dqi synth --drive` wrote (or its `training`); DataError names the file and line of
    a malformed row, ConfigError when there is no schedule.csv.
    """
    base = _root_of(root)
    path = base / "schedule.csv"
    if not path.is_file():
        raise ConfigError(f"no schedule.csv in {base}: not a folder of `dqi synth --drive`")
    drives = {drive.sequence: drive for drive in read_drives(base)}
    schedule: dict[str, list[Episode]] = {sequence: [] for sequence in drives}
    columns = ("drive", "episode", "kind", "start_frame", "end_frame", "severity", "ramp_in_frames",
               "ramp_out_frames")
    for line, row in _csv_rows(path, columns):
        drive = drives.get(row["drive"])
        if drives and drive is None:
            raise DataError(f"drive {row['drive']!r} is not in drives.csv", path, line)
        start = _int(row["start_frame"], path, line, "start_frame")
        end = _int(row["end_frame"], path, line, "end_frame")
        severity = number(row["severity"], path, line, "severity")
        if end < start or not 0.0 <= severity <= 1.0:
            raise DataError("end_frame before start_frame or severity outside [0, 1]", path, line)
        if drive is not None and end >= drive.frames:
            raise DataError(f"end_frame {end} is past the drive's {drive.frames} frames", path, line)
        schedule.setdefault(row["drive"], []).append(Episode(
            sequence=row["drive"], index=_int(row["episode"], path, line, "episode"), kind=row["kind"],
            start_frame=start, end_frame=end, severity=severity,
            ramp_in_frames=_int(row["ramp_in_frames"], path, line, "ramp_in_frames"),
            ramp_out_frames=_int(row["ramp_out_frames"], path, line, "ramp_out_frames"),
            fps=drive.fps if drive is not None else DEFAULT_FPS))
    return {sequence: tuple(sorted(episodes, key=lambda e: e.start_frame)) for sequence, episodes in schedule.items()}


def iter_drives(dataset: Dataset) -> Iterator[DriveFrames]:
    """Each sequence of a `kitti-tracking:` dataset: its frames in time order and its episodes."""
    if dataset.name != "kitti-tracking":
        raise ConfigError(f"iter_drives needs a kitti-tracking: dataset, got a {dataset.name} one")
    root = dataset.root.parent
    schedule = read_schedule(root) if (root / "schedule.csv").is_file() else {}
    fps = {drive.sequence: drive.fps for drive in read_drives(root)}
    by_sequence: dict[str, list[Frame]] = {}
    for frame in dataset.frames:
        by_sequence.setdefault(frame.attributes["sequence"], []).append(frame)
    for sequence in sorted(by_sequence):
        frames = sorted(by_sequence[sequence], key=lambda f: int(f.attributes["frame"]))
        yield DriveFrames(sequence, tuple(frames), schedule.get(sequence, ()), fps.get(sequence, DEFAULT_FPS))
