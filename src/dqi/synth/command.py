"""`dqi synth --out DIR --n N [--seed S] [--size WxH] [--workers N]`.

Frame i depends only on (seed, i), so a rerun resumes exactly (frames already written are kept) and
needs no `--restart`.
"""

from __future__ import annotations

import argparse

from dqi._util.arguments import add_out, add_workers, legacy_positional
from dqi.errors import ConfigError


def parse_size(text: str) -> tuple[int, int]:
    """'1242x375' -> (1242, 375)."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(part.strip().isdigit() for part in parts):
        raise ConfigError(f"--size must look like WIDTHxHEIGHT, e.g. 1242x375, got {text!r}")
    return int(parts[0]), int(parts[1])


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_out(parser, "DIR", "output folder (KITTI layout: image_2/, label_2/, calib/, attributes.csv); a rerun "
                           "resumes")
    legacy_positional(parser, "--out")
    parser.add_argument("--n", type=int, metavar="N", required=True, help="number of scenes")
    parser.add_argument("--seed", type=int, metavar="N", default=0,
                        help="world seed; frame i depends only on (seed, i)")
    parser.add_argument("--size", metavar="WxH", default="1242x375", help="image size WIDTHxHEIGHT (KITTI's)")
    add_workers(parser, "processes (the output does not depend on it); auto: every core")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from dqi._util.parallel import default_workers
    from dqi.synth.writer import generate

    size = parse_size(args.size)
    workers = args.workers or default_workers()
    rows = generate(args.out, args.n, args.seed, size=size, workers=workers, progress=not args.no_progress)
    objects = sum(int(row["n_objects"]) for row in rows)
    print(f"dqi synth: {len(rows)} scenes ({objects} labelled objects) in {args.out}")
    return 0
