"""`dqi augment`: a copy of any dataset in which a fraction of the frames carry one synthetic artifact.

A predictor trained only on clean frames never sees fog or darkness, and then rises where the
detector fails (issue "Online predictors that earn their place"). This writes training data that
has seen them: for every source frame (and every extra copy) a random draw decides whether it is
degraded; a degraded frame gets one artifact of `artifacts` at a level drawn uniformly from
`levels`, its random parameters drawn apart from applying them (`dqi.synth.artifacts`), and
recorded, so every output image can be replayed exactly.

Output, KITTI layout whatever the input format: `image_2/<id>.png`, `label_2/<id>.txt` (the source
label file copied byte for byte for KITTI sources; written from the reader's ground truth for the
others), `attributes.csv` (the source attributes plus `artifact`, `level`, `source_frame_id`),
`augment.jsonl` (the journal: settings header, then one line per frame with the artifact's
parameters) and `augment.json` last, when every frame is there. Frame ids are kept; copy k >= 1 of a
frame gets the id `<id>_k`. Frame i's draw depends on (seed, frame id, copy) alone, so the output is
the same whatever order or resume, and adding frames to the source leaves the others unchanged.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import math
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dqi._util.arguments import add_dataset, add_out, add_restart
from dqi.errors import ConfigError, DataError

__all__ = ["AugmentSettings", "augment_dataset", "draw", "parse_levels", "ground_truth_lines"]

KIND = "dqi_augment_journal"
DONE = "augment.json"


@dataclass(frozen=True)
class AugmentSettings:
    """What `dqi augment` does; the journal's header, so a resume continues the same run.

    Attributes:
        artifacts: names from `dqi.synth.artifacts.ARTIFACTS`.
        levels: (low, high) coefficient range in [0, 1]; each degraded frame draws uniformly from it.
        fraction: probability that a frame (copy) is degraded.
        seed: the draws depend on (seed, frame id, copy) only.
        copies: output frames per source frame (copy 0 keeps the id).
    """

    artifacts: tuple[str, ...]
    levels: tuple[float, float] = (0.0, 1.0)
    fraction: float = 0.5
    seed: int = 0
    copies: int = 1

    def __post_init__(self) -> None:
        from dqi.synth.artifacts import get_artifact

        if not self.artifacts:
            raise ConfigError("--artifacts names no artifact")
        for name in self.artifacts:
            get_artifact(name)  # ConfigError with close matches
        low, high = self.levels
        if not (0.0 <= low <= high <= 1.0):
            raise ConfigError(f"--levels must be LOW:HIGH with 0 <= LOW <= HIGH <= 1, got {low}:{high}")
        if not (0.0 <= self.fraction <= 1.0):
            raise ConfigError(f"--fraction must be in [0, 1], got {self.fraction}")
        if self.copies < 1:
            raise ConfigError(f"--copies must be at least 1, got {self.copies}")

    def header(self, source: str) -> dict:
        return {KIND: 1, "source": source, "artifacts": list(self.artifacts), "levels": list(self.levels),
                "fraction": self.fraction, "seed": self.seed, "copies": self.copies}


def parse_levels(text: str) -> tuple[float, float]:
    """'0:1' -> (0.0, 1.0); a single number 'c' -> (c, c)."""
    parts = text.split(":")
    try:
        values = [float(part) for part in parts]
    except ValueError:
        raise ConfigError(f"--levels must look like LOW:HIGH (e.g. 0:1), got {text!r}") from None
    if len(values) == 1:
        values = values * 2
    if len(values) != 2 or not all(math.isfinite(v) for v in values):
        raise ConfigError(f"--levels must look like LOW:HIGH (e.g. 0:1), got {text!r}")
    return values[0], values[1]


def output_id(frame_id: str, copy: int) -> str:
    return frame_id if copy == 0 else f"{frame_id}_{copy}"


def _rng(seed: int, frame_id: str, copy: int) -> np.random.Generator:
    key = int.from_bytes(hashlib.sha256(frame_id.encode("utf-8")).digest()[:8], "little")
    return np.random.default_rng([seed, key, copy])


def draw(settings: AugmentSettings, frame_id: str, copy: int, image_shape: tuple[int, ...]) -> dict:
    """The artifact parameters of one output frame: `{"name": "none", "c": 0.0}` for a clean one."""
    from dqi.synth.artifacts import sample_params

    rng = _rng(settings.seed, frame_id, copy)
    if rng.random() >= settings.fraction:
        return {"name": "none", "c": 0.0}
    name = settings.artifacts[int(rng.integers(len(settings.artifacts)))]
    low, high = settings.levels
    level = float(low + (high - low) * rng.random())
    return sample_params(name, image_shape, level, rng)


def ground_truth_lines(truth) -> str:
    """KITTI label lines (15 fields) of a GroundTruth: KITTI's type names where KITTI has the class.

    Class-less and classed ignore regions both become `DontCare` (KITTI has no classed ignore region);
    unknown truncation and occlusion are written as 0; the 3D fields are unknown (-1, -1000, -10).
    """
    from dqi.datasets.detections import KITTI_TYPE_OF

    lines = []
    ignore = truth.ignore if truth.ignore is not None else np.zeros(len(truth.labels), bool)
    for index, ((x1, y1, x2, y2), label) in enumerate(zip(truth.xyxy.tolist(), truth.labels)):
        if ignore[index]:
            lines.append(f"DontCare -1 -1 -10 {x1:.2f} {y1:.2f} {x2:.2f} {y2:.2f} -1 -1 -1 -1000 -1000 -1000 -10\n")
            continue
        truncation = _known(truth.truncation, index)
        occlusion = int(_known(truth.occlusion, index))
        kitti_type = KITTI_TYPE_OF.get(label) or label.replace(" ", "_")
        lines.append(f"{kitti_type} {truncation:.2f} {occlusion} -10 {x1:.2f} {y1:.2f} {x2:.2f} {y2:.2f} "
                     "-1 -1 -1 -1000 -1000 -1000 -10\n")
    return "".join(lines)


def _known(values, index: int) -> float:
    if values is None or not math.isfinite(float(values[index])):
        return 0.0
    return float(values[index])


def augment_dataset(spec: str, out: str | Path, settings: AugmentSettings, *, class_map=None,
                    restart: bool = False, progress: bool = True) -> dict:
    """Write the augmented copy of dataset `spec` to `out` (see the module docstring); resumable.

    Returns:
        the summary written to `out/augment.json`: frames written, degraded, per artifact, errors.

    Raises:
        ConfigError: `out` holds another run's journal (pass restart=True) or someone else's files, or lies
            inside the source dataset; the dataset has no ground truth to copy (`images:`). All before anything
            is written.
        DataError: the dataset cannot be opened. A frame whose image cannot be read is listed in the
        summary's `errors` and left out; the others are written.
    """
    import cv2
    from tqdm import tqdm

    from dqi._util import journal
    from dqi._util.files import write_atomic
    from dqi._util.images import read_bgr
    from dqi.datasets import open_dataset
    from dqi.synth.artifacts import apply

    dataset = open_dataset(spec, class_map=class_map)
    out = Path(out)
    if not dataset.has_ground_truth:
        raise ConfigError(f"{spec} has no labels to copy beside the degraded frames (an images: dataset); dqi augment "
                          "writes a labelled copy: give a dataset with ground truth")
    _check_outside(out, spec, dataset)
    journal_path = out / "augment.jsonl"
    if restart and out.exists():
        for name in ("image_2", "label_2"):
            shutil.rmtree(out / name, ignore_errors=True)
        for name in ("augment.jsonl", "attributes.csv", DONE):
            (out / name).unlink(missing_ok=True)
    if out.exists() and any(out.iterdir()) and not journal_path.is_file():
        raise ConfigError(f"{out} is not empty and holds no augment.jsonl: not a dqi augment folder; "
                          "choose an empty or new folder")
    header = settings.header(f"{dataset.name}:{dataset.root}")
    done = {record["frame_id"]: record for _, record in journal.read(journal_path, header, KIND)} \
        if journal_path.is_file() else {}
    (out / "image_2").mkdir(parents=True, exist_ok=True)
    (out / "label_2").mkdir(parents=True, exist_ok=True)
    errors: list[dict] = []
    jobs = [(frame, copy) for frame in dataset.frames for copy in range(settings.copies)
            if output_id(frame.frame_id, copy) not in done]
    with journal.open_append(journal_path, header) as handle:
        for frame, copy in tqdm(jobs, desc="augment", unit="frame", disable=not progress):
            new_id = output_id(frame.frame_id, copy)
            if not new_id or "/" in new_id or "\\" in new_id or new_id.startswith("."):
                errors.append({"frame_id": frame.frame_id, "error": "frame id cannot be a file name"})
                continue
            try:
                bgr = read_bgr(frame.image_path)
                truth_text = _label_text(dataset, frame)
            except DataError as error:
                errors.append({"frame_id": frame.frame_id, "error": str(error)})
                continue
            params = draw(settings, frame.frame_id, copy, bgr.shape)
            if params["name"] != "none":
                rgb = apply(params["name"], cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), params)
                bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
            encoded, png = cv2.imencode(".png", bgr)
            if not encoded:
                raise DataError("could not encode the image as PNG", out / "image_2" / f"{new_id}.png")
            write_atomic(out / "image_2" / f"{new_id}.png", png.tobytes())
            write_atomic(out / "label_2" / f"{new_id}.txt", truth_text)
            record = {"frame_id": new_id, "source_frame_id": frame.frame_id, "params": params,
                      "attributes": dict(frame.attributes)}
            journal.append(handle, [record])
            done[new_id] = record
    records = sorted(done.values(), key=lambda record: record["frame_id"])
    write_atomic(out / "attributes.csv", _attributes_csv(records, dataset.attribute_names))
    by_artifact: dict[str, int] = {}
    for record in records:
        by_artifact[record["params"]["name"]] = by_artifact.get(record["params"]["name"], 0) + 1
    summary = {"source": header["source"], "settings": header, "frames": len(records),
               "degraded": len(records) - by_artifact.get("none", 0), "by_artifact": by_artifact, "errors": errors}
    write_atomic(out / DONE, json.dumps(summary, indent=2) + "\n")  # last: the folder is complete
    return summary


def _check_outside(out: Path, spec: str, dataset) -> None:
    """ConfigError when `out` lies inside the source dataset (its image root or a folder its spec names): the copy
    would be written among the frames it is made of, and read back as frames by the next reader."""
    _, _, rest = spec.partition(":")
    roots = {Path(dataset.root).resolve()}
    roots.update(Path(part).expanduser().resolve() for part in rest.rsplit("@", 1) if Path(part).expanduser().is_dir())
    target = Path(out).resolve()
    for root in sorted(roots):
        if target == root or target.is_relative_to(root):
            raise ConfigError(f"--out {out} lies inside the source dataset {root}: write the copy elsewhere")


def _label_text(dataset, frame) -> str:
    if dataset.name == "kitti":
        source = Path(dataset.root).parent / "label_2" / f"{frame.frame_id}.txt"
        dataset.ground_truth(frame)  # a malformed label file fails this frame here
        return source.read_text(encoding="utf-8") if source.is_file() else ""
    return ground_truth_lines(dataset.ground_truth(frame))


def _attributes_csv(records: Sequence[dict], source_names: Sequence[str]) -> str:
    names = [name for name in source_names if name not in ("artifact", "level", "source_frame_id")]
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["frame_id", *names, "artifact", "level", "source_frame_id"])
    for record in records:
        attributes = record["attributes"]
        writer.writerow([record["frame_id"], *(attributes.get(name, "") for name in names),
                         record["params"]["name"], f"{record['params']['c']:.6f}", record["source_frame_id"]])
    return buffer.getvalue()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataset(parser)
    add_out(parser, "DIR", "output folder (KITTI layout); a rerun resumes")
    parser.add_argument("--artifacts", required=True, metavar="NAMES",
                        help="comma-separated artifacts to draw from, e.g. fog,darken,brighten,noise")
    parser.add_argument("--levels", default="0:1", metavar="LOW:HIGH", help="coefficient range of a degraded frame")
    parser.add_argument("--fraction", type=float, metavar="X", default=0.5, help="probability that a frame is degraded")
    parser.add_argument("--seed", type=int, metavar="N", default=0,
                        help="the draws depend on (seed, frame id, copy) only")
    parser.add_argument("--copies", type=int, default=1, metavar="N", help="output frames per source frame")
    parser.add_argument("--class-map", metavar="FILE", help="YAML class map for the source reader")
    add_restart(parser, "discard a previous run's output in --out")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from dqi._util.files import check_output
    from dqi.studies import split_names

    check_output(args.out, "dir")
    settings = AugmentSettings(tuple(split_names(args.artifacts)), parse_levels(args.levels), args.fraction,
                               args.seed, args.copies)
    class_map = None
    if args.class_map:
        from dqi.datasets.classmap import ClassMap

        class_map = ClassMap.from_yaml(args.class_map)
    summary = augment_dataset(args.dataset, args.out, settings, class_map=class_map, restart=args.restart,
                              progress=not args.no_progress)
    print(f"dqi augment: {summary['frames']} frames ({summary['degraded']} degraded: "
          f"{', '.join(f'{k} {v}' for k, v in sorted(summary['by_artifact'].items()) if k != 'none') or 'none'}) "
          f"in {args.out}")
    for error in summary["errors"]:
        print(f"dqi augment: frame {error['frame_id']} left out: {error['error']}")
    return 1 if summary["errors"] else 0
