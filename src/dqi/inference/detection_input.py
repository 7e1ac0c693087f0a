"""Where `dqi predict` and `dqi monitor` get the boxes of a model's detection features: one rule for both.

A model whose features come from the detector's output (`online-dqi`, `confidence`, `detection-summary`, a
hybrid with detections: `needs_detections`) is fed either by `--detector SPEC`, run on every frame, or by
`--detections PATH`, the detector's output that `dqi detect` wrote (a COCO results JSON or a folder of KITTI
result files; BDD100K results too). The file is read by `dqi.datasets.read_detections`, the reader of
`dqi train`, `dqi eval` and `dqi label`, against the frames of a dataset, so the same frame gets the same
boxes in every command (checked against and clipped to its image's size):

- `--dataset SPEC`, the dataset `dqi detect` read: each input image is the frame whose file it is, and
  the file is read against the whole dataset, as `dqi train --dataset SPEC` reads it;
- without it, the dataset `images:INPUT` (`dqi.datasets.images`): a frame's id is its path under the folder
  without the extension, the file stem in a flat folder. Those are the ids `dqi detect --dataset images:INPUT`
  writes, and those of a KITTI dataset whose `image_2/` is INPUT, so a COCO results file's integer
  `image_id` 12 is `000012.png`. Entries of images that are not in INPUT (the rest of a dataset INPUT is a
  part of) are left out.

An input none of whose images the file names is an error naming the count (the file was written for other
frames, or is empty); a file that names only some of them (a COCO file has no entry for a frame without
detections) is one line on stderr naming how many matched.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from dqi.errors import ConfigError, DataError
from dqi.types import Boxes

__all__ = ["DetectionInput", "add_detection_arguments", "resolve_detection_input", "boxes_of_images"]


@dataclass(frozen=True)
class DetectionInput:
    """What feeds a model's detection features: neither (a model without them), a detector to run on every frame
    (`detector`, built with `options`: preset, score_threshold, names), or `boxes` read from a detections file,
    keyed by the absolute path of each input image (`boxes_of`)."""

    detector: str | None = None
    options: Mapping[str, object] = field(default_factory=dict)
    boxes: Mapping[str, Boxes] | None = None

    def boxes_of(self, image: str | os.PathLike) -> Boxes:
        """The boxes of one input image (every image of the input has an entry)."""
        return self.boxes[os.path.abspath(image)]


def add_detection_arguments(parser: argparse.ArgumentParser, *, detector_help: str) -> None:
    """`--detector`, `--detections`, `--dataset`, `--names`, `--detector-preset`, `--detector-score`: the flags
    of `resolve_detection_input`, the same in `dqi predict` and `dqi monitor`."""
    parser.add_argument("--detector", metavar="SPEC", help=detector_help)
    parser.add_argument("--detections", metavar="PATH",
                        help="instead of --detector: its output on the input's images (`dqi detect`: COCO results "
                             "JSON or a KITTI result folder), read against the frames of --dataset, else of "
                             "images:INPUT (a frame's id is its file name's stem)")
    parser.add_argument("--dataset", metavar="SPEC",
                        help="with --detections: the dataset `dqi detect` read (needed where its frame ids are not "
                             "the images' file names: nuScenes, COCO)")
    parser.add_argument("--names", metavar="FILE", help="a darknet --detector's class names, one per line "
                                                        "(none: COCO's 80 classes)")
    parser.add_argument("--detector-preset", metavar="NAME",
                        help="thresholds of the --detector: yolov4 (score >= 0.4, NMS 0.5) or dino; none: its own")
    parser.add_argument("--detector-score", type=float, metavar="X",
                        help="the --detector's score threshold, over the preset's (0.05 keeps the uncertain boxes "
                             "a model of the raw output, e.g. detection-summary on `dqi detect --score-threshold "
                             "0.05`, was trained on)")


def resolve_detection_input(predictor, *, detector: str | None = None, detections: str | os.PathLike | None = None,
                            dataset: str | None = None, preset: str | None = None, score: float | None = None,
                            names: str | None = None, input_spec: str = "INPUT",
                            images: Sequence[str | os.PathLike] | None = None, command: str = "dqi") -> DetectionInput:
    """The one rule of `dqi predict` and `dqi monitor` for the boxes of `predictor`'s detection features.

    Args:
        predictor: the model; only one with `needs_detections` reads boxes (others ignore --detector and
            --detections).
        detector, preset, score, names: `--detector SPEC` and the thresholds and class names it is built with.
        detections, dataset: `--detections PATH` and `--dataset SPEC` (module docstring).
        input_spec, images: INPUT as typed and its image files in order; `images` None for a video or camera,
            which has no files to find boxes of.
        command: names the command in the line on stderr (`dqi predict`).

    Raises:
        ConfigError: both --detector and --detections; neither for a model that needs boxes; detector options
            or --dataset that nothing reads; --detections for a video or camera.
        DataError: the file is bad or names none of the input's images (`boxes_of_images`).
    """
    if detections is not None and detector is not None:
        raise ConfigError("give --detector SPEC or --detections PATH, not both")
    needs = bool(getattr(predictor, "needs_detections", False))
    options = {"preset": preset, "score_threshold": score, "names": names}
    if not (needs and detector is not None) and any(value is not None for value in options.values()):
        raise ConfigError("--detector-preset, --detector-score and --names set up the --detector, and no detector "
                          "runs here")
    if score is not None and not 0.0 <= score <= 1.0:
        raise ConfigError(f"--detector-score must be in [0, 1], got {score}")
    if dataset is not None and (detections is None or not needs):
        raise ConfigError("--dataset SPEC names the dataset a --detections file was written for, and no detections "
                          "file is read here")
    if not needs:
        return DetectionInput()
    if detections is None:
        if detector is None:
            raise ConfigError(f"{getattr(predictor, 'model_name', 'the model')} needs the detector's boxes of every "
                              "frame: pass --detector SPEC or --detections PATH")
        return DetectionInput(detector=detector, options=options)
    if images is None:
        raise ConfigError("--detections finds each image's boxes by its file: the input must be images (a folder, "
                          "a glob, images:DIR|GLOB); for a video or camera give --detector SPEC")
    return DetectionInput(boxes=boxes_of_images(detections, images, dataset=dataset, input_spec=input_spec,
                                                command=command))


def boxes_of_images(detections: str | os.PathLike, images: Sequence[str | os.PathLike], *, dataset: str | None = None,
                    input_spec: str = "INPUT", command: str = "dqi") -> dict[str, Boxes]:
    """The boxes of each image in `images` from a detections file (module docstring), keyed by its absolute path.

    Raises:
        DataError: the file is bad (as `read_detections`), an image is not a frame of `dataset`, or the file
            names none of the images.
    """
    from dqi.datasets import open_dataset, read_detections

    paths = [Path(image) for image in images]
    opened = open_dataset(dataset) if dataset is not None else _images_dataset(input_spec)
    by_file = {os.path.realpath(frame.image_path): frame.frame_id for frame in opened.frames}
    frame_of = {path: by_file.get(os.path.realpath(path)) for path in paths}
    missing = [path for path, frame_id in frame_of.items() if frame_id is None]
    if missing:
        raise DataError(f"{len(missing)} of the {len(paths)} images of {input_spec} are not frames of the "
                        f"{opened.name} dataset at {opened.root} (e.g. {missing[0]}): give the dataset the detections "
                        "were written for", dataset)
    matched: set[str] = set()
    others: set[str] | None = None if dataset is not None else set()
    found = read_detections(detections, opened, matched=matched, others=others)
    wanted = set(frame_of.values())
    hits = len(wanted & matched)
    if hits == 0:
        if others:
            problem = (f"it names {len(others)} other images, e.g. {', '.join(sorted(others)[:3])}: pass --dataset "
                       "SPEC, the dataset `dqi detect` read, where its ids are not the images' file names")
        else:
            problem = ("it names no image at all: an empty detections file" if not matched else
                       "the file was written for other frames")
        raise DataError(f"no image of {input_spec} has an entry in these detections (0 of {len(wanted)} frames "
                        f"matched; {problem})", detections)
    notes = []
    if hits < len(wanted):
        notes.append(f"the other {len(wanted) - hits} have none there and are scored with no detections")
    if others:
        notes.append(f"entries of {len(others)} images not in {input_spec} are left out")
    if notes:
        print(f"{command}: {hits} of the {len(wanted)} frames of {input_spec} have entries in {detections}; "
              + "; ".join(notes), file=sys.stderr)
    return {os.path.abspath(path): found[frame_id] for path, frame_id in frame_of.items()}


def _images_dataset(input_spec: str):
    """The `images:` dataset of INPUT; a single image file is a dataset of one frame, its stem the id."""
    from dqi.datasets.base import Dataset, image_size
    from dqi.datasets.images import open_images
    from dqi.types import Frame

    spec = input_spec.removeprefix("images:")
    if not Path(spec).is_file():
        return open_images(spec)
    path = Path(spec).resolve()
    width, height = image_size(path)
    frame = Frame(frame_id=path.stem, image_path=str(path), width=width, height=height, relative_path=path.name)
    return Dataset("images", path.parent, [frame], _no_ground_truth, has_ground_truth=False)


def _no_ground_truth(frame):
    raise AssertionError("Dataset.ground_truth refuses datasets without ground truth before calling this")
