"""`dqi show --labels FILE --out DIR`: frames with their saliency map, boxes and DQI (paper Fig. 9-11).

Writes `highest.png`, `lowest.png` and `random.png` (n frames each, one row per frame: the image
with its detections, and its fine-grained saliency map) and `selection.csv` naming the frames.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from dqi._util.arguments import add_dataset, add_labels, add_out
from dqi._util.files import write_csv
from dqi._util.images import read_bgr
from dqi.errors import ConfigError, DataError
from dqi.studies import read_labels, write_study_json


def _caption(row) -> str:
    parts = [f"{row['frame_id']}  DQI {row['dqi']:.2f}"]
    if "saliency_term" in row and "object_term" in row:
        parts.append(f"(S {row['saliency_term']:.2f} + O {row['object_term']:.2f})")
    if "f1" in row and "n_gt" in row:
        parts.append(f"F1 {row['f1']:.2f}, {int(row['n_gt'])} objects")
    return "  ".join(parts)


def panel(row, detections: dict | None = None) -> dict:
    """The image, saliency map, boxes and caption of one label row, for `plots.image_grid`."""
    from dqi.quality.saliency import fine_grained

    try:
        image = read_bgr(row["image_path"])
    except DataError as error:
        raise DataError(f"frame {row['frame_id']!r}: {error.message}", error.path) from None
    boxes = detections.get(str(row["frame_id"])) if detections else None
    return {"image": image[:, :, ::-1], "saliency": fine_grained(image), "caption": _caption(row),
            "boxes": np.zeros((0, 4)) if boxes is None else boxes.xyxy,
            "labels": () if boxes is None else [f"{label} {score:.2f}" for label, score in zip(boxes.labels,
                                                                                              boxes.scores)]}


def run_show(paths: list[str | Path], out: str | Path, *, n: int = 6, seed: int = 0,
             detections: str | Path | None = None, dataset: str | None = None) -> Path:
    """Draw the three grids into `out`; returns the path of `selection.csv`."""
    import pandas as pd

    from dqi.report import plots
    if n < 1:
        raise ConfigError(f"--n must be at least 1, got {n}")
    out = Path(out)
    labels = read_labels(paths, required=("frame_id", "dqi", "image_path")).reset_index(drop=True)
    found = None
    if detections is not None:
        from dqi.datasets import open_dataset, read_detections

        matched: set[str] = set()
        found = read_detections(detections, open_dataset(dataset) if dataset else None, matched=matched)
        frames = set(labels["frame_id"].astype(str))
        hits = len(frames & matched)
        if not hits:  # boxes keyed otherwise (a COCO file's image ids) would be drawn on no frame, silently
            hint = ("; a COCO results file is keyed by image ids: pass --dataset SPEC, the dataset it was written "
                    "for" if matched and not dataset else "")
            raise DataError(f"0 of {len(frames)} label frames matched these detections (the file names "
                            f"{len(matched)} frames{', e.g. ' + repr(sorted(matched)[0]) if matched else ''}){hint}",
                            detections)
        if hits < len(frames):
            print(f"dqi show: {hits} of {len(frames)} label frames matched {detections}; the others are drawn "
                  "without boxes", file=sys.stderr)
    order = labels["dqi"].to_numpy(float).argsort(kind="stable")
    chosen = {"highest": order[::-1][:n], "lowest": order[:n],
              "random": np.sort(np.random.default_rng(seed).choice(len(labels), min(n, len(labels)), replace=False))}
    rows = []
    for name, indices in chosen.items():
        panels = [panel(labels.iloc[i], found) for i in indices]
        plots.image_grid(panels, out / f"{name}.png", title=f"{name} DQI")
        rows.extend({"grid": name, "frame_id": labels.iloc[i]["frame_id"], "dqi": float(labels.iloc[i]["dqi"])}
                    for i in indices)
    write_csv(out / "selection.csv", pd.DataFrame(rows), float_format="%.6g")
    write_study_json(out, "show", {"labels": [str(p) for p in paths], "n": n, "seed": seed,
                                   "detections": None if detections is None else str(detections)},
                     f"the {n} highest-, {n} lowest-DQI and {n} random frames of {len(labels)}")
    return out / "selection.csv"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_labels(parser, many=True)
    add_out(parser, "DIR", "folder for the grids")
    parser.add_argument("--n", type=int, metavar="N", default=6, help="frames per grid")
    parser.add_argument("--seed", type=int, metavar="N", default=0, help="seed of the random sample")
    parser.add_argument("--detections", metavar="PATH",
                        help="detections to draw (KITTI result folder, COCO or BDD100K JSON)")
    add_dataset(parser, required=False, help="dataset FORMAT:PATH the detections refer to (optional)")


def run(args: argparse.Namespace) -> int:
    from dqi._util.files import check_output

    check_output(args.out, "dir")
    path = run_show(args.labels, args.out, n=args.n, seed=args.seed, detections=args.detections,
                    dataset=args.dataset)
    print(f"show: {path.parent}")
    return 0
